"""A uniform grid of square tiles over the region's bounding box: where a robot's
messages are published, so that a robot hears only the tiles its cell can depend on.

A robot's cell is certain once it has every robot within ``Cell.reach`` of it
(``agents.geometry.voronoi``). Positions are published under the tile of the sender's
position (``agent/<id>/tile/<tx>/<ty>/position``); an agent subscribes to the tiles
that meet the discs of radius reach + margin around its robots, so what it receives per
step depends on the density of robots around it, not on their number.

Tiles are numbered ``index = ty * nx + tx``; (tx, ty) counts from the box's lower-left
corner. Points outside the box belong to the nearest tile.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from agents.arrays import FloatArray
from agents.geometry.region import ConvexRegion

#: tile side in mean robot spacings sqrt(|S| / n): about four robots per tile, a tile
#: about a cell's reach across. One robot per tile made a sample of each robot's
#: position (and then its centroid); at 1000 robots four per tile halve the samples every process
#: receives (docs/architecture.md, "Tiles and views")
SPACINGS_PER_TILE = 2.0
#: at most this many tiles in all (a swarm of one robot needs one tile)
MAX_TILES = 4096


@dataclass(frozen=True)
class TileGrid:
    """nx by ny tiles of side ``side`` [m] from the corner (x0, y0) [m]."""

    x0: float
    y0: float
    side: float
    nx: int
    ny: int

    @classmethod
    def for_swarm(cls, region: ConvexRegion, n_robots: int) -> TileGrid:
        """Tiles of about four robots each: side = 2 sqrt(|S| / n) [m] (fewer for a small
        swarm, never more than MAX_TILES in all)."""
        lo, hi = region.vertices.min(axis=0), region.vertices.max(axis=0)
        width, height = float(hi[0] - lo[0]), float(hi[1] - lo[1])
        side = SPACINGS_PER_TILE * math.sqrt(region.area / max(n_robots, 1))
        side = max(side, math.sqrt(width * height / MAX_TILES))
        nx, ny = max(1, math.ceil(width / side)), max(1, math.ceil(height / side))
        return cls(float(lo[0]), float(lo[1]), side, nx, ny)

    # -- the wire ------------------------------------------------------------------------

    def as_dict(self) -> dict[str, Any]:
        return {"x0": self.x0, "y0": self.y0, "side": self.side, "nx": self.nx, "ny": self.ny}

    @classmethod
    def from_dict(cls, raw: dict[str, Any]) -> TileGrid:
        """The grid the simulator served; ValueError names what is wrong."""
        try:
            grid = cls(
                float(raw["x0"]),
                float(raw["y0"]),
                float(raw["side"]),
                int(raw["nx"]),
                int(raw["ny"]),
            )
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"tiles: expected x0, y0, side, nx, ny ({err})") from err
        finite = all(math.isfinite(v) for v in (grid.x0, grid.y0, grid.side))
        if not finite or grid.side <= 0 or not 1 <= grid.nx * grid.ny <= MAX_TILES:
            raise ValueError(f"tiles: {raw!r} is not a grid of 1..{MAX_TILES} positive tiles")
        return grid

    # -- where ---------------------------------------------------------------------------

    def xy(self, p: FloatArray | Iterable[float]) -> tuple[int, int]:
        """(tx, ty) of the tile holding point p [m] (clamped into the grid)."""
        x, y = (float(c) for c in p)
        tx = min(max(int((x - self.x0) // self.side), 0), self.nx - 1)
        ty = min(max(int((y - self.y0) // self.side), 0), self.ny - 1)
        return tx, ty

    def index(self, p: FloatArray | Iterable[float]) -> int:
        tx, ty = self.xy(p)
        return ty * self.nx + tx

    def indices(self, points: FloatArray) -> list[int]:
        """The tile index of every row of points (n,2) [m]."""
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        tx = np.clip(((pts[:, 0] - self.x0) // self.side).astype(int), 0, self.nx - 1)
        ty = np.clip(((pts[:, 1] - self.y0) // self.side).astype(int), 0, self.ny - 1)
        return (ty * self.nx + tx).tolist()

    def split(self, index: int) -> tuple[int, int]:
        """(tx, ty) of a tile index."""
        return index % self.nx, index // self.nx

    def square(self, index: int) -> tuple[FloatArray, FloatArray]:
        """The corners (lo, hi) [m] of a tile, by its index."""
        tx, ty = self.split(index)
        lo = np.array([self.x0 + tx * self.side, self.y0 + ty * self.side])
        return lo, lo + self.side

    def within(self, p: FloatArray | Iterable[float], r: float) -> set[int]:
        """Every tile that meets the disc of radius r [m] around p (r = inf: all)."""
        x, y = (float(c) for c in p)
        if not math.isfinite(r):
            return set(range(self.nx * self.ny))
        lo_x = max(int((x - r - self.x0) // self.side), 0)
        hi_x = min(int((x + r - self.x0) // self.side), self.nx - 1)
        lo_y = max(int((y - r - self.y0) // self.side), 0)
        hi_y = min(int((y + r - self.y0) // self.side), self.ny - 1)
        # a point outside the box is in its nearest tile: the border tiles reach outward
        lo_x, lo_y = min(lo_x, self.nx - 1), min(lo_y, self.ny - 1)
        hi_x, hi_y = max(hi_x, 0), max(hi_y, 0)
        out = set()
        r2 = r * r
        for ty in range(lo_y, hi_y + 1):
            y_lo = -math.inf if ty == 0 else self.y0 + ty * self.side
            y_hi = math.inf if ty == self.ny - 1 else self.y0 + (ty + 1) * self.side
            dy = max(y_lo - y, 0.0, y - y_hi)
            for tx in range(lo_x, hi_x + 1):
                x_lo = -math.inf if tx == 0 else self.x0 + tx * self.side
                x_hi = math.inf if tx == self.nx - 1 else self.x0 + (tx + 1) * self.side
                dx = max(x_lo - x, 0.0, x - x_hi)
                if dx * dx + dy * dy <= r2:
                    out.add(ty * self.nx + tx)
        return out
