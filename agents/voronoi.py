"""One robot's Voronoi cell inside S, its neighbours, and what it weighs under phi.

V_i = {s in S : ||s - p_i|| <= ||s - p_j|| for all j} is S clipped by one half-plane per
other robot, ``(p_j - p_i) . s <= (||p_j||^2 - ||p_i||^2) / 2``. Robots are taken nearest
first; once the next one is farther than twice the cell's circumradius R around p_i its
bisector (at distance > R from p_i) cannot cut the cell, nor can anyone farther, so the
cell is certain (ALGORITHM.md section 2).

Each edge of the cell remembers which robot's bisector made it (or -1 for the region's
boundary). Neighbours are the robots owning an edge of positive length: the Delaunay
graph restricted to S, so a Delaunay edge whose common Voronoi edge lies outside S does
not count.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from agents.arrays import FloatArray
from agents.density import Density
from agents.integrate import (
    Moments,
    polygon_moments,
    polygon_moments_many,
    polygon_moments_uniform,
)
from agents.region import ConvexRegion

BOUNDARY = -1
#: relative edge length [1/m * diam] below which a shared edge is a mere touch
EDGE_EPS = 1e-9
#: mass per area [phi] below which the density has vanished (underflow, not a small tail)
MASS_EPS = 1e-280


@dataclass(frozen=True)
class Cell:
    """The cell of robot ``owner`` at ``position`` [m].

    ``vertices`` (K,2) counter-clockwise [m]; ``edge_owner[k]`` is the robot whose
    bisector makes the edge from vertex k to k+1, or -1 for the region's boundary.
    ``reach`` [m]: the cell comes out the same, to the bit, from any set of other robots
    that holds every robot within this distance of ``position``: max(2 R, d_last), R the
    cell's circumradius around the owner, d_last the distance of the farthest robot the
    cut took in (robots are taken nearest first, and one farther than 2 R ends the cut).
    """

    owner: int
    position: FloatArray
    vertices: FloatArray
    edge_owner: tuple[int, ...]
    neighbours: tuple[int, ...]
    reach: float = math.inf


@dataclass(frozen=True)
class CellMetrics:
    """Mass M_i, centroid C_i [m], area [m^2], local cost J_i = int 1/2||s-p_i||^2 phi."""

    mass: float
    centroid: FloatArray
    area: float
    cost: float
    massless: bool  # density vanished on the cell: centroid is the area centroid


def _clip(
    poly: list[tuple[float, float]],
    labels: list[int],
    nx: float,
    ny: float,
    c: float,
    label: int,
) -> tuple[list[tuple[float, float]], list[int]]:
    """Keep the part of a convex polygon with nx x + ny y <= c (Sutherland-Hodgman).

    labels[k] belongs to the edge poly[k] -> poly[k+1]; the new edge gets ``label``.
    """
    n = len(poly)
    d = [nx * x + ny * y - c for x, y in poly]
    if max(d) <= 0.0:
        return poly, labels
    out: list[tuple[float, float]] = []
    out_labels: list[int] = []
    for k in range(n):
        x0, y0 = poly[k]
        d0 = d[k]
        k1 = k + 1 if k + 1 < n else 0
        d1 = d[k1]
        if d0 <= 0.0:
            out.append((x0, y0))
            if d1 <= 0.0:
                out_labels.append(labels[k])
            else:
                t = d0 / (d0 - d1)
                x1, y1 = poly[k1]
                out_labels.append(labels[k])
                out.append((x0 + t * (x1 - x0), y0 + t * (y1 - y0)))
                out_labels.append(label)
        elif d1 <= 0.0:
            t = d0 / (d0 - d1)
            x1, y1 = poly[k1]
            out.append((x0 + t * (x1 - x0), y0 + t * (y1 - y0)))
            out_labels.append(labels[k])
    return out, out_labels


def voronoi_cell(
    region: ConvexRegion,
    owner: int,
    position: Sequence[float] | FloatArray,
    other_ids: Sequence[int],
    other_positions: FloatArray,
) -> Cell:
    """Cell of robot ``owner`` at ``position`` given other robots' ids and positions (M,2).

    Robots exactly at ``position`` have no bisector: the tie is broken by id with the
    half-plane through ``position`` normal to the x axis (lower id takes the left side).
    """
    px, py = float(position[0]), float(position[1])
    poly = [(float(x), float(y)) for x, y in region.vertices]
    labels = [BOUNDARY] * len(poly)
    others = np.asarray(other_positions, dtype=float).reshape(-1, 2)
    r2 = max((x - px) ** 2 + (y - py) ** 2 for x, y in poly)
    last2 = 0.0  # squared distance of the farthest robot taken in
    if len(others):
        dist2 = (others[:, 0] - px) ** 2 + (others[:, 1] - py) ** 2
        order = np.argsort(dist2, kind="stable")
        for idx in order:
            d2 = float(dist2[idx])
            if d2 > 4.0 * r2:  # farther than 2R: no bisector can reach the cell
                break
            last2 = d2
            qx, qy = float(others[idx, 0]), float(others[idx, 1])
            oid = int(other_ids[idx])
            if d2 == 0.0:
                sign = 1.0 if owner < oid else -1.0
                poly, labels = _clip(poly, labels, sign, 0.0, sign * px, oid)
            else:
                nx, ny = qx - px, qy - py
                c = 0.5 * (qx * qx + qy * qy - px * px - py * py)
                poly, labels = _clip(poly, labels, nx, ny, c, oid)
            if len(poly) < 3:
                break
            r2 = max((x - px) ** 2 + (y - py) ** 2 for x, y in poly)
    vertices = np.array(poly, dtype=float).reshape(-1, 2)
    min_len = EDGE_EPS * region.diameter
    nbrs = set()
    for k, lab in enumerate(labels):
        if lab == BOUNDARY:
            continue
        x0, y0 = poly[k]
        x1, y1 = poly[(k + 1) % len(poly)]
        if math.hypot(x1 - x0, y1 - y0) > min_len:
            nbrs.add(lab)
    vertices.setflags(write=False)
    pos = np.array([px, py])
    pos.setflags(write=False)
    reach = max(2.0 * math.sqrt(r2), math.sqrt(last2))
    return Cell(owner, pos, vertices, tuple(labels), tuple(sorted(nbrs)), reach)


def cell_metrics(cell: Cell, density: Density) -> CellMetrics:
    """M_i, C_i = L_i / M_i and J_i = 1/2 (Q - 2 p.L + ||p||^2 M) over the cell."""
    if len(cell.vertices) < 3:
        return CellMetrics(0.0, cell.position.copy(), 0.0, 0.0, True)
    mom = polygon_moments(cell.vertices, density)
    p = cell.position
    if mom.mass <= MASS_EPS * mom.area:
        area_mom = polygon_moments_uniform(cell.vertices)
        return CellMetrics(mom.mass, area_mom.first / area_mom.mass, mom.area, 0.0, True)
    centroid = mom.first / mom.mass
    cost = 0.5 * (mom.second - 2.0 * float(p @ mom.first) + float(p @ p) * mom.mass)
    return CellMetrics(mom.mass, centroid, mom.area, max(cost, 0.0), False)


def all_cell_metrics(cells: Sequence[Cell], density: Density) -> list[CellMetrics]:
    """``[cell_metrics(c, density) for c in cells]``, to the bit, with the moments of all
    the cells integrated in one batch (polygon_moments_many)."""
    cut = [c for c in cells if len(c.vertices) >= 3]
    moments = iter(polygon_moments_many([c.vertices for c in cut], density))
    return [
        _metrics_of(c, next(moments)) if len(c.vertices) >= 3 else cell_metrics(c, density)
        for c in cells
    ]


def _metrics_of(cell: Cell, mom: Moments) -> CellMetrics:
    """cell_metrics of a cell of 3 or more vertices from its moments ``mom``."""
    p = cell.position
    if mom.mass <= MASS_EPS * mom.area:
        area_mom = polygon_moments_uniform(cell.vertices)
        return CellMetrics(mom.mass, area_mom.first / area_mom.mass, mom.area, 0.0, True)
    centroid = mom.first / mom.mass
    cost = 0.5 * (mom.second - 2.0 * float(p @ mom.first) + float(p @ p) * mom.mass)
    return CellMetrics(mom.mass, centroid, mom.area, max(cost, 0.0), False)


#: others first handed to voronoi_cell in all_cells: the k nearest (most cells need fewer)
FIRST_K = 24
#: relative margin on Cell.reach against the rounding of the k-d tree's distances
REACH_MARGIN = 1e-9


def all_cells(region: ConvexRegion, ids: Sequence[int], positions: FloatArray) -> list[Cell]:
    """Every robot's cell, each the same to the bit as voronoi_cell from all the others.

    voronoi_cell gets only the robots near the owner, in world order (ascending row, so
    its stable sort breaks distance ties as with the full set): first the FIRST_K
    nearest; if the cell's reach is not inside the distance that set is complete to,
    every robot within (a margin over) the reach, again until it is.
    """
    positions = np.asarray(positions, dtype=float).reshape(-1, 2)
    ids = list(ids)
    n = len(ids)
    if n == 0:
        return []
    id_arr = np.asarray(ids)
    if n <= FIRST_K + 1:
        rows = np.arange(n)
        return [
            voronoi_cell(region, rid, positions[i], ids[:i] + ids[i + 1 :], positions[rows != i])
            for i, rid in enumerate(ids)
        ]
    tree = cKDTree(positions)
    dist, near = tree.query(positions, k=FIRST_K + 1)
    cells = []
    for i, rid in enumerate(ids):
        row = near[i]
        sel = np.sort(row[row != i])
        # every robot closer than dist[i, -1] is in row
        cells.append(_cell_near(region, tree, rid, i, positions, id_arr, sel, dist[i, -1]))
    return cells


def _cell_near(
    region: ConvexRegion,
    tree: cKDTree,
    rid: int,
    i: int,
    positions: FloatArray,
    id_arr: NDArray[np.int_],
    sel: NDArray[np.intp],
    complete_to: float,
) -> Cell:
    """Robot ``rid``'s (row i) cell from the rows ``sel`` (ascending), which hold every
    robot closer than ``complete_to`` [m]; widened until the cell's reach is inside."""
    n = len(positions)
    while True:
        cell = voronoi_cell(region, rid, positions[i], id_arr[sel].tolist(), positions[sel])
        need = cell.reach * (1.0 + REACH_MARGIN)
        if need < complete_to or len(sel) == n - 1:
            return cell
        complete_to = max(need, 1.5 * complete_to)
        ball = np.array(tree.query_ball_point(positions[i], complete_to), dtype=np.intp)
        sel = np.sort(ball[ball != i])  # every robot within complete_to
