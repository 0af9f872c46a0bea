"""Robots with bodies: the buffered Voronoi cell, and keeping to it (docs/algorithm.md,
"Bodies").

A robot i of radius r at p_i keeps every position it plans in its buffered cell

    B_i = S  n  { x : a_j^T x <= a_j^T (p_i + p_j) / 2 - r |a_j|,  a_j = p_j - p_i, j in N_i },

its Voronoi cell's neighbour half-planes moved r towards it (Zhou, Wang, Bandyopadhyay and
Schwager, RA-L 2017), N_i its Voronoi neighbours in S at this update. Robots in their
buffered cells of one update are at least 2 r apart (the proof is in docs/algorithm.md),
and standing still keeps a robot in its cell once robots are 2 r apart.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from agents.arrays import FloatArray
from agents.control.problem import rollout
from agents.geometry.region import ConvexRegion
from agents.geometry.voronoi import clip_polygon


def buffered_rows(
    p0: FloatArray, others: FloatArray, radius: float
) -> tuple[FloatArray, FloatArray]:
    """The buffered Voronoi cell of a robot at p0 [m] among robots at ``others`` (q,2) [m]
    (Zhou et al., RA-L 2017) as rows A_s x <= b_s: for each j, with a_j = p_j - p0,

        a_j^T x <= a_j^T (p0 + p_j) / 2 - r |a_j|,

    its Voronoi half-plane moved r [m] towards the robot. Robots in their buffered cells
    are at least 2 r apart; p0 itself is in its cell when every |a_j| >= 2 r."""
    a = np.asarray(others, dtype=float).reshape(-1, 2) - p0
    b = np.einsum("ij,ij->i", a, 0.5 * (p0 + a + p0)) - radius * np.hypot(a[:, 0], a[:, 1])
    return a, b


def scaled_into(
    p0: FloatArray, plan: FloatArray, dt: float, rows: tuple[FloatArray, FloatArray]
) -> FloatArray:
    """``plan`` (N,2) [m/s] times the largest s in [0, 1] for which every predicted
    position p0 + s (p(k) - p0), k = 1..N, obeys ``rows`` A x <= b (p0 does): for each row
    with a^T (p(k) - p0) > 0, s <= (b - a^T p0) / (a^T (p(k) - p0)). Positions between
    two predicted ones lie on the segment, in the (convex) cell too."""
    a, b = rows
    if len(b) == 0:
        return plan
    moves = rollout(np.zeros(2), plan, dt) @ a.T  # (N, q): a^T (p(k) - p0)
    room = np.maximum(b - a @ p0, 0.0)  # (q,)
    with np.errstate(divide="ignore", invalid="ignore"):
        limits = np.where(moves > 0, room / moves, np.inf)
    s = min(1.0, float(np.min(limits)))
    return plan if s >= 1.0 else plan * s


@dataclass(frozen=True)
class Guard:
    """Over the network, with bodies: the rows A x <= b a robot keeps every predicted
    position to at this update, in place of its neighbours' buffered rows, and whether it
    may move at all (``clear``; if not it holds still, for the reason ``why``)."""

    rows: tuple[FloatArray, FloatArray]
    clear: bool = True
    why: str = ""


def no_rows() -> tuple[FloatArray, FloatArray]:
    """No rows: A (0,2), b (0,)."""
    return np.zeros((0, 2)), np.zeros(0)


def held(why: str) -> Guard:
    """The robot holds still this update, for the reason ``why``."""
    return Guard(no_rows(), False, why)


def guard(
    p0: FloatArray,
    heard: FloatArray,
    squares: Sequence[tuple[FloatArray, FloatArray]],
    radius: float,
    move: float,
) -> Guard:
    """The rows of an update whose view did not all come (docs/algorithm.md, "Bodies over
    the network"): ``buffered_rows`` against every robot at ``heard`` (q,2) [m], the
    positions of this step the robot's cell was cut from, and ``keep_out`` of the squares
    of the rest of its view, 2 r + ``move`` [m] (the farthest a robot moves in one
    update) from each."""
    a, b = buffered_rows(p0, heard, radius)
    out = keep_out(p0, squares, 2.0 * radius + move)
    rows = (np.vstack([a, out.rows[0]]), np.concatenate([b, out.rows[1]]))
    return Guard(rows, out.clear, out.why)


def keep_out(
    p0: FloatArray, squares: Sequence[tuple[FloatArray, FloatArray]], distance: float
) -> Guard:
    """For robots known only by their tile (the step's roster says which; their position
    did not come: a partition, a lost sample): each may be anywhere in its square
    (lo, hi) [m], and move ``distance - 2 r`` before the next update. The robot at p0
    keeps ``distance`` [m] (2 r plus that move) from each square, by the half-plane at
    the square's point q nearest p0: n^T x <= n^T q - distance, n = (q - p0) / |q - p0|.
    The square lies beyond n^T y >= n^T q (q is its nearest point), so every x obeying
    the row is 2 r from wherever that robot can be. A p0 closer than ``distance`` to a
    square is not ``clear``: the robot holds still (the other keeps away from its tile
    by the same rule, or holds too)."""
    a, b, clear = [], [], True
    for lo, hi in squares:
        q = np.clip(p0, lo, hi)
        gap = float(np.hypot(*(q - p0)))
        clear = clear and gap >= distance
        if gap > 0.0:
            n = (q - p0) / gap
            a.append(n)
            b.append(float(n @ q) - distance)
    rows = (np.array(a, dtype=float).reshape(-1, 2), np.array(b, dtype=float))
    return Guard(rows, clear, "" if clear else "an unheard robot is near")


def buffered_cell(region: ConvexRegion, rows: tuple[FloatArray, FloatArray]) -> FloatArray:
    """The vertices (K,2) [m] of B_i = S n {A_s x <= b_s}, counter-clockwise (K = 0: empty),
    by clipping S's polygon with each row (``voronoi.clip_polygon``)."""
    poly = region.vertex_list
    for a, b in zip(*rows, strict=True):
        poly = clip_polygon(poly, float(a[0]), float(a[1]), float(b))
        if not poly:
            break
    return np.array(poly, dtype=float).reshape(-1, 2)


def reachable_centroids(
    region: ConvexRegion,
    ids: Sequence[int],
    positions: FloatArray,
    neighbours: Sequence[Sequence[int]],
    centroids: FloatArray,
    radius: float,
) -> FloatArray:
    """Each robot's centroid C_i (n,2) [m] projected into its buffered cell B_i: the
    point a robot of radius r [m] can aim for. Equal to C_i where C_i lies in B_i; the
    stop rule's residual with bodies is max_i |p_i - proj_B_i(C_i)| (docs/algorithm.md,
    "Bodies")."""
    row = {rid: n for n, rid in enumerate(ids)}
    out = np.array(centroids, dtype=float).reshape(-1, 2)
    for i, nbrs in enumerate(neighbours):
        others = positions[[row[j] for j in nbrs if j in row]]
        cell = buffered_cell(region, buffered_rows(positions[i], others, radius))
        out[i] = project(out[i], cell)
    return out


def project(point: FloatArray, polygon: FloatArray) -> FloatArray:
    """The point [m] of a convex polygon (K,2) closest to ``point`` (itself if inside);
    ``point`` if the polygon is empty."""
    p = np.asarray(point, dtype=float)
    if len(polygon) == 0:
        return p
    if len(polygon) < 3:
        return polygon[np.argmin(np.hypot(*(polygon - p).T))]
    start, end = polygon, np.roll(polygon, -1, axis=0)
    edge = end - start
    cross = edge[:, 0] * (p[1] - start[:, 1]) - edge[:, 1] * (p[0] - start[:, 0])
    if np.all(cross >= 0.0):  # left of every edge of a counter-clockwise polygon: inside
        return p
    length2 = np.maximum(np.einsum("ij,ij->i", edge, edge), 1e-300)
    s = np.clip(np.einsum("ij,ij->i", p - start, edge) / length2, 0.0, 1.0)
    feet = start + s[:, None] * edge
    return feet[np.argmin(np.hypot(*(feet - p).T))]
