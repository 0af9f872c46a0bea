"""What the simulator knows for sure, and the checks of what agents say against it.

The simulator owns the true positions and cuts every cell from them. So it checks every
``agent/<id>/...`` message it hears (``agents.net.trust`` has the reasons):

- its step k: posed already, and not older than the staleness rule uses
  (``wrong_step``); its sender: in the world of step k (``not_member``);
- a position: the robot's true position of step k (``wrong_position``);
- a centroid: a mass and cost some cell can have and a point of S (``wrong_centroid``);
  claimed ``exact`` for the current step, also the simulator's neighbours and a point
  of the robot's true cell, else it is not exact (``wrong_centroid``);
- a plan (and the plan a position carries): the horizon's length, inputs within the
  controller's bound, a cost that is a cost (``infeasible_plan``).

What fails is dropped; the simulator uses its own values instead (it computes the
centroid itself; a robot without a plan holds still).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agents.arrays import FloatArray, Point
from agents.geometry.density import Density
from agents.geometry.integrate import polygon_moments
from agents.geometry.region import ConvexRegion
from agents.geometry.tessellation import Tessellation
from agents.geometry.voronoi import Cell, all_cell_metrics
from agents.net import protocol, trust
from agents.net.trust import NOT_MEMBER, WRONG_CENTROID, WRONG_POSITION, WRONG_STEP, refuse
from sim.world.scenario import Scenario

#: [1/m * diam(S)] a reported position differs from the true one by at most this (the
#: agent sends back the very floats it was posed at)
POSITION_TOL = 1e-12


@dataclass
class Truth:
    """The true positions of the last ``stale_limit + 1`` posed steps and the current
    step's cells: what the simulator checks the agents' messages against."""

    region: ConvexRegion
    horizon: int  # [steps] N
    bound: float  # [m/s] the input bound plans obey (trust.input_bound)
    stale_limit: int  # [steps] how late a message may legitimately be
    total_mass: float  # M(S), the density's mass over all of S
    realtime: bool = False  # the clock: step k is a sensing tick (dt), else an update
    k: int = -1  # the newest posed step
    posed: dict[int, dict[int, list[float]]] = field(default_factory=dict)  # k -> id -> p
    cells: Tessellation | None = None  # step k's cells, once cut
    rows: dict[int, int] = field(default_factory=dict)  # id -> row of ``cells``

    @classmethod
    def of(cls, scenario: Scenario, stale_limit: int, realtime: bool = False) -> Truth:
        """``stale_limit`` [steps k]: how old a message may be and still be checked."""
        region, params = scenario.region, scenario.params
        return cls(
            region,
            params.horizon,
            trust.input_bound(params, region),
            stale_limit,
            polygon_moments(region.vertices, scenario.density).mass,
            realtime,
        )

    # -- what the simulator tells it -------------------------------------------------------

    def pose(self, k: int, ids: list[int], positions: FloatArray) -> None:
        """Step k is posed: robots ``ids`` at ``positions`` (n,2) [m]; its cells follow."""
        self.k = k
        self.posed[k] = dict(zip(ids, np.asarray(positions, dtype=float).tolist(), strict=True))
        for old in [s for s in self.posed if s < k - self.stale_limit]:
            del self.posed[old]
        self.cells, self.rows = None, {}

    def cut(self, cells: Tessellation) -> None:
        """Step k's true cells (rows in world order)."""
        self.cells = cells
        self.rows = {rid: row for row, rid in enumerate(cells.ids)}

    # -- the checks ----------------------------------------------------------------------

    def true_position(self, rid: int, k: int) -> list[float]:
        """rid's true position [x, y] at step k [m]; ``wrong_step`` for a step not posed or too
        old, ``not_member`` for a robot not in that step's world."""
        if k > self.k:
            raise refuse(WRONG_STEP, f"step {k} is not posed yet (now {self.k})")
        if k not in self.posed:
            raise refuse(WRONG_STEP, f"step {k} is older than the staleness rule uses")
        p = self.posed[k].get(rid)
        if p is None:
            raise refuse(NOT_MEMBER, f"robot {rid} is not in the world of step {k}")
        return p

    def vet_position(self, rid: int, msg: dict[str, Any]) -> None:
        """A decoded ``position``: of a posed step, at the robot's true position, and its
        plan (if any) feasible."""
        (x, y), (px, py) = self.true_position(rid, msg["k"]), msg["p"]
        if max(abs(px - x), abs(py - y)) > POSITION_TOL * self.region.diameter:
            raise refuse(WRONG_POSITION, f"robot {rid} at step {msg['k']} is at {[x, y]}")
        if "u" in msg:
            if msg["uk"] > trust.newest_plan_step(msg["k"], self.realtime):
                raise refuse(WRONG_STEP, f"a plan of step {msg['uk']} sent at {msg['k']}")
            trust.check_plan(protocol.points(msg["u"], "u"), self.horizon, self.bound)

    def vet_plan(self, rid: int, msg: dict[str, Any]) -> None:
        """A decoded ``plan``: of a posed step and a member, and feasible."""
        self.true_position(rid, msg["k"])
        trust.check_plan(msg["u"], self.horizon, self.bound, msg["cost"])

    def vet_centroid(self, rid: int, msg: dict[str, Any]) -> bool:
        """A decoded ``centroid``: a plausible one, else ``wrong_centroid``. Returns whether
        it may stand for the true one: claimed exact, of the current step, with the
        simulator's neighbours and inside the robot's true cell. Its cell may be replaced
        by the reference's (``Tessellation.exact``) on the way, as ``_centroids`` would."""
        k = msg["k"]
        p = self.true_position(rid, k)
        c = msg["c"]
        trust.check_centroid_point(c, self.region, p)
        trust.check_mass_cost(msg["mass"], msg["cost"], p, self.region, self.total_mass)
        if msg.get("exact") is not True or k != self.k or self.cells is None:
            return False
        row = self.rows[rid]
        said = tuple(msg["neighbours"])
        if said != self.cells[row].neighbours:
            self.cells.exact(row)  # the vectorised cut may differ where rounding decides
        cell = self.cells[row]
        if said != cell.neighbours:
            raise refuse(WRONG_CENTROID, f"neighbours {list(said)}, not {list(cell.neighbours)}")
        tol = trust.CENTROID_TOL * self.region.diameter
        if not in_cell(c, cell, tol):
            raise refuse(WRONG_CENTROID, f"{c} is not in robot {rid}'s cell")
        return True


def in_cell(point: Point, cell: Cell, tol: float) -> bool:
    """Whether a point [m] lies in a (convex, counter-clockwise) cell, up to tol [m]; the
    centroid of a flat or empty cell is its generator (agents.geometry.voronoi), so there the
    point must be the robot's position, up to tol. (Python floats: a cell has a handful
    of vertices, and this runs for every centroid the simulator hears.)"""
    px, py = float(point[0]), float(point[1])
    v = cell.vertices.tolist()
    edges = list(zip(v, v[1:] + v[:1], strict=True))
    if not sum(x0 * y1 - x1 * y0 for (x0, y0), (x1, y1) in edges) > 0.0:  # no area
        gx, gy = cell.position.tolist()
        return math.hypot(px - gx, py - gy) <= tol
    for (x0, y0), (x1, y1) in edges:  # edge x point = length x the point's signed distance
        ex, ey = x1 - x0, y1 - y0
        if ex * (py - y0) - ey * (px - x0) < -tol * math.hypot(ex, ey):
            return False
    return True


def record_centroids(
    cells: Tessellation, reported: dict[int, dict[str, Any]], density: Density
) -> tuple[FloatArray, list[float], int]:
    """The true C_i [m] and J_i per robot for the record, and how many were the agents':
    a centroid as an agent ``reported`` it when it cut its cell from exact data (the same
    function on the same cell, so the same numbers); computed here where missing, made
    from partial data, or not consistent with the truth.

    ``cells`` are the vectorised cut's. A report stands for the true centroid only as
    vetted on arrival (``Truth.vet_centroid``: exact, with the neighbours of the cell,
    inside it), which also replaced the cell by the reference's where the vectorised one
    had other neighbours; every other robot's cell is cut again by the reference
    (voronoi_cell, what the agents run) for the record, and its centroid computed."""
    centroids = np.zeros((len(cells), 2))
    costs = [0.0] * len(cells)
    own = []  # rows whose centroid the simulator computes: in one batch, to the bit
    for row, cell in enumerate(cells):
        msg = reported.get(cell.owner)
        if msg is not None and msg["exact"]:
            centroids[row] = msg["c"]
            costs[row] = float(msg["cost"])
        else:
            own.append(row)
    exact = [cells.exact(row) for row in own]
    for row, met in zip(own, all_cell_metrics(exact, density), strict=True):
        centroids[row] = met.centroid
        costs[row] = met.cost
    return centroids, costs, len(cells) - len(own)
