"""One robot's Voronoi cell inside S, its neighbours, and what it weighs under phi.

V_i = {s in S : ||s - p_i|| <= ||s - p_j|| for all j} is S clipped by one half-plane per
other robot, ``(p_j - p_i) . s <= (||p_j||^2 - ||p_i||^2) / 2``. Robots are taken nearest
first; once the next one is farther than twice the cell's circumradius R around p_i its
bisector (at distance > R from p_i) cannot cut the cell, nor can anyone farther, so the
cell is certain (docs/algorithm.md section 2).

Each edge of the cell remembers which robot's bisector made it (or -1 for the region's
boundary). Neighbours are the robots owning an edge of positive length: the Delaunay
graph restricted to S, so a Delaunay edge whose common Voronoi edge lies outside S does
not count.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from numpy.typing import NDArray

from agents.arrays import FloatArray
from agents.geometry.density import Density
from agents.geometry.integrate import (
    Moments,
    polygon_moments,
    polygon_moments_many,
    polygon_moments_uniform,
)
from agents.geometry.region import ConvexRegion

if TYPE_CHECKING:
    from scipy.spatial import cKDTree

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
    massless: bool  # density vanished on the cell: the area centroid (flat: the generator)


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


def clip_polygon(
    poly: list[tuple[float, float]], nx: float, ny: float, c: float
) -> list[tuple[float, float]]:
    """The part of a convex polygon [m] with nx x + ny y <= c (``_clip``, edge labels
    dropped)."""
    return _clip(poly, [0] * len(poly), nx, ny, c, 0)[0]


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
    return _metrics_of(cell, polygon_moments(cell.vertices, density))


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
    """cell_metrics of a cell of 3 or more vertices from its moments ``mom``: the
    centroid C = L / M, and J = 1/2 (Q - 2 p.L + ||p||^2 M) (J = 0 and the area centroid
    where the density vanished; a flat cell, of no area, has none: the generator, as a
    cell of fewer than 3 vertices)."""
    p = cell.position
    if mom.mass <= MASS_EPS * mom.area:
        area_mom = polygon_moments_uniform(cell.vertices)
        flat = not area_mom.mass > 0.0  # two robots at one point on S's boundary, say
        centroid = p.copy() if flat else area_mom.first / area_mom.mass
        return CellMetrics(mom.mass, centroid, mom.area, 0.0, True)
    centroid = mom.first / mom.mass
    cost = 0.5 * (mom.second - 2.0 * float(p @ mom.first) + float(p @ p) * mom.mass)
    return CellMetrics(mom.mass, centroid, mom.area, max(cost, 0.0), False)


#: others first handed to the cut in all_cells: the k nearest (most cells need fewer)
FIRST_K = 32
#: relative margin on Cell.reach against the rounding of the k-d tree's distances
REACH_MARGIN = 1e-9
#: relative band around a decision (the 2R stop, the edge-length threshold) inside which
#: all_cells' vectorised cut leaves the cell to voronoi_cell: voronoi_cell squares with
#: Python's ** (libm pow) and measures with math.hypot, both a last bit off numpy's at times
DECISION_BAND = 1e-12


def all_cells(region: ConvexRegion, ids: Sequence[int], positions: FloatArray) -> list[Cell]:
    """Every robot's cell, each the same to the bit as voronoi_cell from all the others.

    Each cut gets only the robots near the owner, in world order (ascending row, so the
    stable sort breaks distance ties as with the full set): first the FIRST_K nearest,
    cut for every robot at once (_cut_all, voronoi_cell's arithmetic on arrays); a cell
    whose reach is not inside the distance that set is complete to, or that _cut_all
    leaves, goes to voronoi_cell, with every robot within (a margin over) the reach, again
    until it is.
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
    # imported here: scipy.spatial costs about 0.3 s of CPU to import, paid by every agent
    # process at start-up otherwise, and agents never tessellate the whole swarm
    from scipy.spatial import cKDTree

    tree = cKDTree(positions)
    dist, near = tree.query(positions, k=FIRST_K + 1)
    rows = np.arange(n)
    keep = near != rows[:, None]
    keep[keep.all(axis=1), -1] = False  # the row itself not among them: drop the farthest
    cand = np.sort(near[keep].reshape(n, FIRST_K), axis=1)
    complete_to = dist[:, -1]  # every robot closer than this is in the row's candidates
    plain = bool(np.all(np.abs(positions) < 1e100))  # finite, far from overflow
    fast = _cut_all(region, ids, positions, cand) if plain else [None] * n
    cells = []
    for i, rid in enumerate(ids):
        cell = fast[i]
        if cell is None or not cell.reach * (1.0 + REACH_MARGIN) < complete_to[i]:
            cell = _cell_near(region, tree, rid, i, positions, id_arr, cand[i], complete_to[i])
        cells.append(cell)
    return cells


def _cut_all(
    region: ConvexRegion, ids: list[int], positions: FloatArray, cand: NDArray[np.intp]
) -> list[Cell | None]:
    """voronoi_cell(region, ids[i], positions[i], others = rows cand[i]) for every row i at
    once, with its arithmetic in its order on arrays: robots taken nearest first (stable
    sort), one Sutherland-Hodgman clip per round for every cell still open, the 2R stop.
    None where voronoi_cell must decide: a 2R stop or an edge length within DECISION_BAND,
    two robots at one point, a cell cut to fewer than 3 vertices, or the candidates used
    up (their set is then not known to be enough)."""
    n, k = cand.shape
    id_arr = np.asarray(ids, dtype=np.int64)
    px, py = positions[:, 0:1], positions[:, 1:2]
    dist2 = (positions[cand, 0] - px) ** 2 + (positions[cand, 1] - py) ** 2
    order = np.argsort(dist2, axis=1, kind="stable")
    cand = np.take_along_axis(cand, order, axis=1)
    dist2 = np.take_along_axis(dist2, order, axis=1)
    n_reg = len(region.vertices)
    width = n_reg + 4
    xs = np.zeros((n, width))
    ys = np.zeros((n, width))
    labels = np.full((n, width), BOUNDARY, dtype=np.int64)
    xs[:, :n_reg] = region.vertices[:, 0]
    ys[:, :n_reg] = region.vertices[:, 1]
    count = np.full(n, n_reg)
    # R^2 with numpy's squares: it only steers the stop, and only outside DECISION_BAND
    r2 = np.max((xs[:, :n_reg] - px) ** 2 + (ys[:, :n_reg] - py) ** 2, axis=1)
    last2 = np.zeros(n)
    left = np.zeros(n, dtype=bool)  # for voronoi_cell
    open_ = np.arange(n)
    for j in range(k):
        d2 = dist2[open_, j]
        lim = 4.0 * r2[open_]
        unsure = (np.abs(d2 - lim) <= DECISION_BAND * lim) | (d2 == 0.0)
        left[open_[unsure]] = True
        go = ~unsure & ~(d2 > lim)
        rows = open_[go]
        if len(rows) == 0:
            open_ = rows
            break
        last2[rows] = d2[go]
        q = cand[rows, j]
        qx, qy = positions[q, 0], positions[q, 1]
        ox, oy = positions[rows, 0], positions[rows, 1]
        nx, ny = qx - ox, qy - oy
        c = 0.5 * (qx * qx + qy * qy - ox * ox - oy * oy)
        wide = int(count[rows].max())
        nxs, nys, nls, ncount = _clip_all(
            xs[rows, :wide], ys[rows, :wide], labels[rows, :wide], count[rows], nx, ny, c, id_arr[q]
        )
        if nxs.shape[1] > xs.shape[1]:
            grow = nxs.shape[1] - xs.shape[1]
            xs = np.pad(xs, ((0, 0), (0, grow)))
            ys = np.pad(ys, ((0, 0), (0, grow)))
            labels = np.pad(labels, ((0, 0), (0, grow)), constant_values=BOUNDARY)
        nw = nxs.shape[1]
        xs[rows, :nw], ys[rows, :nw], labels[rows, :nw] = nxs, nys, nls
        count[rows] = ncount
        small = ncount < 3
        left[rows[small]] = True
        rows, nxs, nys, ncount = rows[~small], nxs[~small], nys[~small], ncount[~small]
        valid = np.arange(nw) < ncount[:, None]
        rad = (nxs - positions[rows, 0:1]) ** 2 + (nys - positions[rows, 1:2]) ** 2
        r2[rows] = np.max(np.where(valid, rad, -np.inf), axis=1)
        open_ = rows
    left[open_] = True  # candidates used up
    return _cells_of(region, ids, positions, _Polygons(xs, ys, labels, count), last2, left)


def _clip_all(
    xs: FloatArray,
    ys: FloatArray,
    labels: NDArray[np.int64],
    count: NDArray[np.int_],
    nx: FloatArray,
    ny: FloatArray,
    c: FloatArray,
    label: NDArray[np.int64],
) -> tuple[FloatArray, FloatArray, NDArray[np.int64], NDArray[np.int_]]:
    """_clip of m polygons at once (rows of xs, ys, labels, the first count[i] valid) by
    nx x + ny y <= c, the new edge labelled ``label``: the same vertices in the same order."""
    m, wide = xs.shape
    k = np.arange(wide)
    valid = k < count[:, None]
    k1 = np.where(k + 1 < count[:, None], k + 1, 0)
    d = nx[:, None] * xs + ny[:, None] * ys - c[:, None]
    d1 = np.take_along_axis(d, k1, axis=1)
    x1 = np.take_along_axis(xs, k1, axis=1)
    y1 = np.take_along_axis(ys, k1, axis=1)
    in0 = d <= 0.0
    in1 = d1 <= 0.0
    keep = valid & in0  # vertex k stays
    cross = valid & (in0 != in1)  # edge k -> k+1 crosses the line: its point comes next
    emit = keep.astype(np.int_) + cross
    new_count = emit.sum(axis=1)
    slot = np.cumsum(emit, axis=1) - emit
    with np.errstate(divide="ignore", invalid="ignore"):
        t = d / (d - d1)
        ix = xs + t * (x1 - xs)
        iy = ys + t * (y1 - ys)
    out_w = max(int(new_count.max()), 1)
    out_x = np.zeros((m, out_w))
    out_y = np.zeros((m, out_w))
    out_l = np.full((m, out_w), BOUNDARY, dtype=np.int64)
    r, kk = np.nonzero(keep)
    s = slot[r, kk]
    out_x[r, s], out_y[r, s], out_l[r, s] = xs[r, kk], ys[r, kk], labels[r, kk]
    r, kk = np.nonzero(cross)
    s = slot[r, kk] + keep[r, kk]
    out_x[r, s], out_y[r, s] = ix[r, kk], iy[r, kk]
    out_l[r, s] = np.where(in0[r, kk], label[r], labels[r, kk])
    return out_x, out_y, out_l, new_count


class _Polygons(NamedTuple):
    """m polygons at once, as _clip_all cuts them: row i's first sizes[i] vertices
    (xs, ys) [m], and the label of the edge from each vertex to the next."""

    xs: FloatArray
    ys: FloatArray
    labels: NDArray[np.int64]
    sizes: NDArray[np.int_]


def _cells_of(
    region: ConvexRegion,
    ids: list[int],
    positions: FloatArray,
    polygons: _Polygons,
    last2: FloatArray,
    left: NDArray[np.bool_],
) -> list[Cell | None]:
    """The Cells of _cut_all's polygons (None where ``left``), finished as voronoi_cell
    finishes them: R^2 with Python's squares, neighbours by math.hypot near the threshold."""
    xs, ys, labels, count = polygons
    n, wide = xs.shape
    valid = np.arange(wide) < count[:, None]
    px, py = positions[:, 0:1], positions[:, 1:2]
    # R^2 = max (x - px) ** 2 + (y - py) ** 2 with Python floats' ** (an object array's)
    dx, dy = (xs - px)[valid].astype(object), (ys - py)[valid].astype(object)
    rad = np.full((n, wide), -np.inf)
    rad[valid] = (dx**2 + dy**2).astype(float)
    r2 = np.where(left, 0.0, np.max(rad, axis=1))  # (a cell left to voronoi_cell: unused)
    reach = np.maximum(2.0 * np.sqrt(r2), np.sqrt(last2))
    k1 = np.where(np.arange(wide) + 1 < count[:, None], np.arange(wide) + 1, 0)
    ex = np.take_along_axis(xs, k1, axis=1) - xs
    ey = np.take_along_axis(ys, k1, axis=1) - ys
    length = np.hypot(ex, ey)
    min_len = EDGE_EPS * region.diameter
    edge = valid & (labels != BOUNDARY)
    long_edge = edge & (length > min_len)
    near_threshold = edge & (np.abs(length - min_len) <= DECISION_BAND * min_len)
    for r, kk in zip(*np.nonzero(near_threshold), strict=True):
        long_edge[r, kk] = math.hypot(float(ex[r, kk]), float(ey[r, kk])) > min_len
    verts = np.stack([xs, ys], axis=2)
    verts.setflags(write=False)
    label_rows = labels.tolist()
    long_rows = long_edge.tolist()
    reach_list = reach.tolist()
    count_list = count.tolist()
    cells: list[Cell | None] = []
    for i, rid in enumerate(ids):
        if left[i]:
            cells.append(None)
            continue
        m = count_list[i]
        labs = label_rows[i][:m]
        nbrs = {lab for lab, ok in zip(labs, long_rows[i][:m], strict=True) if ok}
        pos = positions[i].copy()
        pos.setflags(write=False)
        cells.append(Cell(rid, pos, verts[i, :m], tuple(labs), tuple(sorted(nbrs)), reach_list[i]))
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
