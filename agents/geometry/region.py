"""The mission space S: a validated convex polygon with its half-plane form A p <= b."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from agents.arrays import FloatArray
from agents.errors import DrhccError


class RegionError(DrhccError, ValueError):
    """A polygon that cannot be a mission space (the message says which rule it breaks)."""


def polygon_area(vertices: FloatArray) -> float:
    """Signed area [m^2] by the shoelace formula, A = 1/2 sum (x_i y_{i+1} - x_{i+1} y_i)."""
    x, y = vertices[:, 0], vertices[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


@dataclass(frozen=True)
class ConvexRegion:
    """A convex polygon, vertices counter-clockwise [m].

    ``A @ p <= b`` holds exactly for points p inside (one row per edge, unit normals),
    so ``A p - b`` is the signed distance [m] to each edge's line.
    """

    vertices: FloatArray
    A: FloatArray = field(repr=False)
    b: FloatArray = field(repr=False)

    @classmethod
    def from_vertices(cls, vertices: Sequence[Sequence[float]] | FloatArray) -> ConvexRegion:
        """Validate and build. Clockwise input is reversed; collinear vertices are dropped."""
        v = np.asarray(vertices, dtype=float)
        if v.ndim != 2 or v.shape[1] != 2:
            raise RegionError(f"vertices must be a list of [x, y] pairs, got shape {v.shape}")
        if len(v) < 3:
            raise RegionError(f"a polygon needs at least 3 vertices, got {len(v)}")
        if not np.all(np.isfinite(v)):
            raise RegionError("vertices contain a non-finite number (nan or inf)")
        area = polygon_area(v)
        scale = float(np.max(np.ptp(v, axis=0)))
        if scale == 0.0 or abs(area) <= 1e-12 * scale * scale:
            raise RegionError("the polygon has zero area (all vertices on one line or point)")
        if area < 0:
            v = v[::-1].copy()
        v = _drop_collinear(v, 1e-12 * scale)
        _check_convex_simple(v)
        edges = np.roll(v, -1, axis=0) - v
        lengths = np.hypot(edges[:, 0], edges[:, 1])
        if np.any(lengths <= 1e-12 * scale):
            raise RegionError("the polygon repeats a vertex (an edge of zero length)")
        normals = np.column_stack([edges[:, 1], -edges[:, 0]]) / lengths[:, None]
        b = np.einsum("ij,ij->i", normals, v)
        v.setflags(write=False)
        normals.setflags(write=False)
        b.setflags(write=False)
        return cls(vertices=v, A=normals, b=b)

    @classmethod
    def box(cls, xmin: float, ymin: float, xmax: float, ymax: float) -> ConvexRegion:
        """The axis-aligned rectangle [xmin, xmax] x [ymin, ymax] [m]."""
        return cls.from_vertices([[xmin, ymin], [xmax, ymin], [xmax, ymax], [xmin, ymax]])

    @property
    def area(self) -> float:
        """Area [m^2]."""
        return polygon_area(self.vertices)

    @cached_property
    def diameter(self) -> float:
        """Largest distance between two points of S [m] (attained at two vertices)."""
        d = self.vertices[:, None, :] - self.vertices[None, :, :]
        return float(np.sqrt(np.max(np.einsum("ijk,ijk->ij", d, d))))

    @cached_property
    def inradius(self) -> float:
        """Radius [m] of the largest disc inside S (Chebyshev's): max t such that
        A x + t <= b for some x (A's rows are unit normals), a linear program."""
        from scipy.optimize import linprog

        n_rows = len(self.b)
        a_ub = np.column_stack([self.A, np.ones(n_rows)])
        res = linprog(
            c=[0.0, 0.0, -1.0], A_ub=a_ub, b_ub=self.b, bounds=[(None, None)] * 3, method="highs"
        )
        return float(res.x[2]) if res.status == 0 else 0.0

    def contains(self, points: FloatArray, tol: float = 1e-9) -> NDArray[np.bool_]:
        """True for points (shape (..., 2)) with A p <= b + tol [m]."""
        p = np.asarray(points, dtype=float)
        return np.all(p @ self.A.T <= self.b + tol, axis=-1)

    def distance_outside(self, points: FloatArray) -> FloatArray:
        """Largest edge violation max(A p - b, 0) [m] per point; 0 inside."""
        p = np.asarray(points, dtype=float)
        return np.maximum(np.max(p @ self.A.T - self.b, axis=-1), 0.0)

    def outside(self, x: float, y: float) -> float:
        """``distance_outside`` of the one point (x, y) [m], in Python floats: the checks
        of every message a process hears call it, where numpy's per-call cost dominates."""
        return max(0.0, max(a0 * x + a1 * y - b for a0, a1, b in self.halfplanes))

    @cached_property
    def halfplanes(self) -> list[tuple[float, float, float]]:
        """The rows (A_j0, A_j1, b_j) of ``A p <= b`` as Python floats."""
        return [(float(a[0]), float(a[1]), float(c)) for a, c in zip(self.A, self.b, strict=True)]

    @cached_property
    def vertex_list(self) -> list[tuple[float, float]]:
        """The vertices [m] as Python floats."""
        return [(float(x), float(y)) for x, y in self.vertices]


def _drop_collinear(v: FloatArray, tol: float) -> FloatArray:
    keep = []
    n = len(v)
    for i in range(n):
        a, b, c = v[i - 1], v[i], v[(i + 1) % n]
        cross = (b[0] - a[0]) * (c[1] - b[1]) - (b[1] - a[1]) * (c[0] - b[0])
        if abs(cross) > tol * max(np.hypot(*(c - a)), tol):
            keep.append(i)
    return v[keep].copy()


def _check_convex_simple(v: FloatArray) -> None:
    """Counter-clockwise, every turn left, and the turning adds up to one full turn."""
    if len(v) < 3:
        raise RegionError("the polygon has fewer than 3 distinct corners")
    e = np.roll(v, -1, axis=0) - v
    e_next = np.roll(e, -1, axis=0)
    cross = e[:, 0] * e_next[:, 1] - e[:, 1] * e_next[:, 0]
    if np.any(cross < 0):
        i = int(np.argmax(cross < 0)) + 1
        raise RegionError(
            f"the polygon is not convex (it turns right at vertex {i % len(v)}); "
            "the method needs a convex mission space: list the vertices of its convex hull"
        )
    turning = np.sum(np.arctan2(cross, np.einsum("ij,ij->i", e, e_next)))
    if abs(turning - 2 * np.pi) > 1e-6:
        raise RegionError("the polygon is self-intersecting (its edges wind around more than once)")
