"""Mass, first and second moments of a density over a convex polygon.

    M = int_V phi,   L = int_V s phi,   Q = int_V ||s||^2 phi    (s in V [m])

A uniform density has closed forms (shoelace sums). Any other density is integrated by
an adaptive, vectorised rule: the polygon is fanned into triangles, each triangle gets a
collapsed (Duffy) tensor Gauss-Legendre rule and an embedded lower-order one, and a
triangle where the two differ by more than its share of the tolerance is split into its
four midpoint children. That resolves the paper's sharp ridge exp(-400 (x-y)^2) to 1e-6 of the
region's diameter in the centroid, where any fixed coarse grid fails.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from agents.arrays import FloatArray
from agents.geometry.density import Density

#: points per axis of the reference rule; 8x8 = 64 points per triangle
RULE_ORDER = 8
#: relative tolerance on (M, L/diam) against the cell's mass
RTOL = 1e-6
MAX_LEVELS = 10
#: work cap: past this many unconverged triangles the finer estimate is accepted
MAX_ACTIVE = 256


@dataclass(frozen=True)
class Moments:
    """M [phi m^2], L [phi m^3] (2,), Q [phi m^4]; the cell's area [m^2]."""

    mass: float
    first: FloatArray
    second: float
    area: float


@lru_cache(maxsize=8)
def _reference_rule(order: int) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Barycentric coords (l1, l2) and weights on the unit triangle, weights sum to 1/2."""
    g, w = np.polynomial.legendre.leggauss(order)
    g = 0.5 * (g + 1.0)
    w = 0.5 * w
    xi, eta = np.meshgrid(g, g, indexing="ij")
    wi, wj = np.meshgrid(w, w, indexing="ij")
    l1 = xi.ravel()
    l2 = (eta * (1.0 - xi)).ravel()
    weights = (wi * wj * (1.0 - xi)).ravel()
    for a in (l1, l2, weights):
        a.setflags(write=False)
    return l1, l2, weights


def polygon_moments_uniform(vertices: FloatArray, weight: float = 1.0) -> Moments:
    """Closed forms for phi = w over a polygon (counter-clockwise vertices).

    A = 1/2 sum c_i, Lx = 1/6 sum (x_i + x_j) c_i, Ly likewise,
    Q = 1/12 sum (x_i^2 + x_i x_j + x_j^2 + y_i^2 + y_i y_j + y_j^2) c_i,
    with c_i = x_i y_j - x_j y_i, j = i + 1.
    """
    x, y = vertices[:, 0], vertices[:, 1]
    xj, yj = np.roll(x, -1), np.roll(y, -1)
    c = x * yj - xj * y
    area = 0.5 * float(c.sum())
    lx = float(((x + xj) * c).sum()) / 6.0
    ly = float(((y + yj) * c).sum()) / 6.0
    q = float(((x * x + x * xj + xj * xj + y * y + y * yj + yj * yj) * c).sum()) / 12.0
    return Moments(weight * area, np.array([weight * lx, weight * ly]), weight * q, area)


def _triangle_integrals(tris: FloatArray, density: Density, order: int) -> FloatArray:
    """(T, 4) integrals of [phi, x phi, y phi, (x^2+y^2) phi] over each triangle (T,3,2)."""
    l1, l2, w = _reference_rule(order)
    a = tris[:, 0, :]
    e1 = tris[:, 1, :] - a
    e2 = tris[:, 2, :] - a
    jac = np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])  # 2 |T|
    px = a[:, 0:1] + l1 * e1[:, 0:1] + l2 * e2[:, 0:1]
    py = a[:, 1:2] + l1 * e1[:, 1:2] + l2 * e2[:, 1:2]
    f = density(px, py) * (w * jac[:, None])
    out = np.empty((len(tris), 4))
    out[:, 0] = f.sum(axis=1)
    out[:, 1] = (f * px).sum(axis=1)
    out[:, 2] = (f * py).sum(axis=1)
    out[:, 3] = (f * (px * px + py * py)).sum(axis=1)
    return out


def _split(tris: FloatArray) -> FloatArray:
    """Each triangle (T,3,2) into its four midpoint children (T,4,3,2)."""
    a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]
    ab, bc, ca = 0.5 * (a + b), 0.5 * (b + c), 0.5 * (c + a)
    return np.stack(
        [
            np.stack([a, ab, ca], axis=1),
            np.stack([ab, b, bc], axis=1),
            np.stack([ca, bc, c], axis=1),
            np.stack([ab, bc, ca], axis=1),
        ],
        axis=1,
    )


def _fan(vertices: FloatArray) -> FloatArray:
    """Triangles (n-2, 3, 2) fanning a convex polygon from its first vertex."""
    n = len(vertices)
    return np.stack([np.repeat(vertices[:1], n - 2, axis=0), vertices[1:-1], vertices[2:]], axis=1)


def _areas(tris: FloatArray) -> FloatArray:
    e1 = tris[:, 1] - tris[:, 0]
    e2 = tris[:, 2] - tris[:, 0]
    return 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])


def polygon_moments(
    vertices: FloatArray, density: Density, rtol: float = RTOL, order: int = RULE_ORDER
) -> Moments:
    """Moments of ``density`` over a convex polygon; exact for a uniform density.

    Each active triangle gets the rule of ``order`` and an embedded lower-order rule
    (``order - 3``); where they differ by more than the triangle's share of
    ``rtol * M`` (mass and first moment over the polygon's extent), it is split in four.
    """
    if density.is_uniform:
        return polygon_moments_uniform(vertices, float(density(np.zeros(1), np.zeros(1))[0]))
    tris = _fan(vertices)
    area_total = float(_areas(tris).sum())
    extent = max(float(np.max(np.ptp(vertices, axis=0))), 1e-300)
    total = np.zeros(4)
    scale: float | None = None
    for level in range(MAX_LEVELS):
        fine = _triangle_integrals(tris, density, order)
        coarse = _triangle_integrals(tris, density, order - 3)
        if scale is None:
            # tolerance scale: the cell's mass estimate; floor so a vanishing density ends
            scale = max(abs(float(fine[:, 0].sum())), 1e-300)
        err = np.maximum(
            np.abs(fine[:, 0] - coarse[:, 0]),
            np.max(np.abs(fine[:, 1:3] - coarse[:, 1:3]), axis=1) / extent,
        )
        ok = err <= rtol * scale * _areas(tris) / area_total
        total += fine[ok].sum(axis=0)
        if ok.all():
            break
        if np.count_nonzero(~ok) > MAX_ACTIVE or level == MAX_LEVELS - 1:
            # cells where phi is vanishingly small relative to its peak (e^-100 tails)
            total += fine[~ok].sum(axis=0)
            break
        tris = _split(tris[~ok]).reshape(-1, 3, 2)
    return Moments(float(total[0]), total[1:3].copy(), float(total[3]), area_total)


#: most triangles in a polygon's fan that polygon_moments_many integrates in its batch:
#: numpy sums fewer than 8 numbers one after the other, which the batch repeats
BATCH_MAX_TRIANGLES = 7


def polygon_moments_many(
    polygons: Sequence[FloatArray], density: Density, rtol: float = RTOL, order: int = RULE_ORDER
) -> list[Moments]:
    """``[polygon_moments(v, density, rtol, order) for v in polygons]``, to the bit.

    The first level of every polygon of 3 to BATCH_MAX_TRIANGLES + 2 vertices is
    integrated in one batch: the same numbers per triangle (the rules act on each point
    alone) and the per-polygon sums in polygon_moments' order (from 0, triangle by
    triangle). A polygon that needs a finer level, a uniform density, or a polygon of
    other size goes through polygon_moments itself.
    """
    out: list[Moments | None] = [None] * len(polygons)
    groups: dict[int, list[int]] = {}
    for idx, v in enumerate(polygons):
        n_tri = len(v) - 2
        if density.is_uniform or not 1 <= n_tri <= BATCH_MAX_TRIANGLES:
            out[idx] = polygon_moments(v, density, rtol, order)
        else:
            groups.setdefault(n_tri, []).append(idx)
    if groups:
        verts = {t: np.stack([polygons[i] for i in members]) for t, members in groups.items()}
        tris = np.concatenate([_fan_many(v).reshape(-1, 3, 2) for v in verts.values()])
        fine_all = _triangle_integrals(tris, density, order)
        coarse_all = _triangle_integrals(tris, density, order - 3)
        areas_all = _areas(tris)
        start = 0
        for n_tri, members in groups.items():
            rows = slice(start, start + n_tri * len(members))
            start = rows.stop
            fine = fine_all[rows].reshape(len(members), n_tri, 4)
            coarse = coarse_all[rows].reshape(len(members), n_tri, 4)
            areas = areas_all[rows].reshape(len(members), n_tri)
            total = 0.0 + fine[:, 0]  # sum(axis=0) of each polygon's (T,4): 0 + t0 + t1 ...
            area_total = 0.0 + areas[:, 0]
            for k in range(1, n_tri):
                total = total + fine[:, k]
                area_total = area_total + areas[:, k]
            extent = np.maximum(np.max(np.ptp(verts[n_tri], axis=1), axis=1), 1e-300)
            scale = np.maximum(np.abs(total[:, 0]), 1e-300)
            err = np.maximum(
                np.abs(fine[:, :, 0] - coarse[:, :, 0]),
                np.max(np.abs(fine[:, :, 1:3] - coarse[:, :, 1:3]), axis=2) / extent[:, None],
            )
            ok = np.all(err <= (rtol * scale)[:, None] * areas / area_total[:, None], axis=1)
            for g, idx in enumerate(members):
                if ok[g]:
                    tot = total[g]
                    out[idx] = Moments(
                        float(tot[0]), tot[1:3].copy(), float(tot[3]), float(area_total[g])
                    )
                else:
                    out[idx] = polygon_moments(polygons[idx], density, rtol, order)
    return [m for m in out if m is not None]


def _fan_many(vertices: FloatArray) -> FloatArray:
    """_fan of G polygons of n vertices each (G,n,2): triangles (G, n-2, 3, 2)."""
    g, n = vertices.shape[:2]
    first = np.broadcast_to(vertices[:, :1], (g, n - 2, 2))
    return np.stack([first, vertices[:, 1:-1], vertices[:, 2:]], axis=2)
