"""Every robot's Voronoi cell at once: the whole tessellation of S, vectorised (GEOS).

:func:`tessellate` cuts the cells of n robots in a few GEOS and numpy calls instead of n
calls of :func:`agents.geometry.voronoi.voronoi_cell` (the reference every agent runs):

1. ``shapely.voronoi_polygons(..., ordered=True)`` of the distinct positions, extended
   to the envelope of S; the cells with a vertex outside S are clipped to S
   (``shapely.intersection``, over the array), the others are already inside.
2. Each edge of a cell is labelled like the reference's ``edge_owner``: -1 if both ends
   lie on the same face of S, else the other robot nearest to the edge's midpoint (the
   two nearest robots of a point inside a Voronoi edge are the robots it separates).
3. Neighbours are the labels whose edges add up to more than ``EDGE_EPS * diam(S)``:
   the Delaunay graph restricted to S, the definition of :mod:`agents.geometry.voronoi`.

The numbers are the reference's to rounding (vertices, areas), and so are the
neighbours, except where rounding could decide: a row is ``suspect`` when its cell is
empty or flat, a label is ambiguous (a third robot about as near to the midpoint), an
edge is within a factor of 10 of the length threshold, the robot is within
``_CLOSE * diam(S)`` of another one (GEOS gets one point for such a group; the reference
splits a shared position's cell by id) or borders such a group, or GEOS failed. For a
suspect row, or any row a caller wants exact, :meth:`Tessellation.exact` runs the
reference on the robots of a ball around the robot (a k-d tree), grown until it holds
every robot within the cell's ``reach``: the result is ``all_cells``'s, to the bit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import shapely
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from agents.arrays import FloatArray
from agents.geometry.region import ConvexRegion
from agents.geometry.voronoi import BOUNDARY, EDGE_EPS, REACH_MARGIN, Cell, voronoi_cell

#: relative distance [1/m * diam] within which a point lies on a face of S, or a third
#: robot ties with the two an edge separates
_ON_EPS = 1e-12
#: relative distance [1/m * diam] below which two robots are one point for GEOS
_CLOSE = 1e-6
#: an edge this many times longer or shorter than the threshold is decided by rounding
#: in neither the reference nor here
_BAND = 10.0

IntArray = NDArray[np.intp]
BoolArray = NDArray[np.bool_]


class _Refused(Exception):
    """GEOS's diagram does not match its input."""


def tessellate(region: ConvexRegion, ids: Sequence[int], positions: FloatArray) -> Tessellation:
    """Every robot's cell in S from the full position set (n,2) [m], rows as ``ids``."""
    return Tessellation(region, ids, positions)


class Tessellation(list[Cell]):
    """The cells of robots ``ids`` at ``positions``, one per row (a list of Cell).

    ``suspect``: the rows whose vectorised cell may differ from the reference's in its
    neighbours (module docstring), already replaced by the reference's; ``exact(row)``
    replaces a row's cell with the reference's and returns it.
    """

    def __init__(self, region: ConvexRegion, ids: Sequence[int], positions: FloatArray) -> None:
        self.region = region
        self.ids = [int(i) for i in ids]
        self.positions = np.array(positions, dtype=float).reshape(-1, 2)
        self.positions.setflags(write=False)  # the cells' positions are its rows
        if len(self.ids) != len(self.positions):
            raise ValueError(f"{len(self.ids)} ids for {len(self.positions)} positions")
        self._tree = cKDTree(self.positions) if len(self.ids) else None
        self._exact: set[int] = set()
        self._radius: list[float] = []  # circumradius of each vectorised cell [m]
        try:
            cells, suspect = self._vectorised()
        except (shapely.errors.GEOSException, _Refused):
            # GEOS refused the input: every cell by the reference
            cells = [self._empty(row) for row in range(len(self.ids))]
            suspect = set(range(len(self.ids)))
            self._radius = [math.inf] * len(self.ids)
        super().__init__(cells)
        self.suspect = frozenset(suspect)
        for row in sorted(suspect):
            self.exact(row)

    # -- the reference -------------------------------------------------------------------

    def exact(self, row: int) -> Cell:
        """Row ``row``'s cell as ``all_cells`` gives it (the reference, to the bit): the
        reference on the robots of a ball around it (in row order, as all_cells passes
        them), the ball grown until it holds every robot within the cell's reach, so that
        no robot left out could have cut the cell. Replaces the row's cell, returns it."""
        if row in self._exact:
            return self[row]
        assert self._tree is not None
        n = len(self.ids)
        p = self.positions[row]
        radius = self._radius[row] if row < len(self._radius) else math.inf
        if not math.isfinite(radius):  # no vectorised cell: start from the 8 nearest
            dist, _ = self._tree.query(p, k=min(n, 8))
            radius = float(np.max(dist))
        r = 2.0 * radius * (1.0 + 1e-6) + _ON_EPS * self.region.diameter
        while True:
            near = self._tree.query_ball_point(p, r, return_sorted=True)
            others = [j for j in near if j != row]
            cell = voronoi_cell(
                self.region,
                self.ids[row],
                p,
                [self.ids[j] for j in others],
                self.positions[others],
            )
            need = cell.reach * (1.0 + REACH_MARGIN)
            if need < r or len(others) == n - 1:
                break
            r = max(need, 2.0 * r)
        self[row] = cell
        self._exact.add(row)
        return cell

    # -- the vectorised cut --------------------------------------------------------------

    def _empty(self, row: int) -> Cell:
        pos = self.positions[row]
        vertices = np.zeros((0, 2))
        vertices.setflags(write=False)
        return Cell(self.ids[row], pos, vertices, (), ())

    def _vectorised(self) -> tuple[list[Cell], set[int]]:
        """Cells of every row by GEOS, and the rows to check against the reference."""
        n = len(self.ids)
        if n == 0:
            return [], set()
        assert self._tree is not None
        region = self.region
        diam = region.diameter
        on_tol = _ON_EPS * diam
        min_len = EDGE_EPS * diam
        groups = _points_to_cut(self._tree, n, _CLOSE * diam)
        point_of = groups.point_of
        points = self.positions[groups.distinct]
        m = len(points)
        suspect = set(np.flatnonzero(groups.counts[point_of] > 1).tolist())

        rings = _ccw_rings(_clipped_cells(region, points), m)
        flat = (rings.size < 3) | (rings.area <= on_tol * diam)
        ids = np.asarray(self.ids)
        edges = _edges(rings, region, points, groups, ids, on_tol, min_len)
        bad = flat | (np.bincount(rings.index, weights=edges.doubt, minlength=m) > 0)
        nbr_start, nbr_ids = _neighbour_lists(rings.index, edges, ids, m, min_len)
        radius = _circumradii(rings, points, flat)

        labels = edges.label.tolist()
        by_point = [
            (
                rings.coords[s : s + z],
                tuple(labels[s : s + z]),
                tuple(nbr_ids[nbr_start[q] : nbr_start[q + 1]]),
            )
            for q, (s, z) in enumerate(zip(rings.start.tolist(), rings.size.tolist(), strict=True))
        ]
        positions = self.positions
        cells = []
        for row, q in enumerate(point_of.tolist()):
            vertices, edge_owner, nbrs = by_point[q]
            cells.append(Cell(self.ids[row], positions[row], vertices, edge_owner, nbrs))
        self._radius = [radius[q] for q in point_of.tolist()]
        suspect.update(np.flatnonzero(bad[point_of]).tolist())
        return cells, suspect


# -- the steps of the vectorised cut ---------------------------------------------------


@dataclass(frozen=True)
class _Points:
    """The points GEOS cuts, one per group of robots closer than ``_CLOSE * diam(S)``
    (a chain of such pairs is one group), at the position of the group's lowest row."""

    distinct: IntArray  # (m,) the lowest row of each point
    point_of: IntArray  # (n,) row -> its point
    counts: IntArray  # (m,) the robots of each point


@dataclass(frozen=True)
class _Rings:
    """The cells' exterior rings, counter-clockwise, without their closing vertex, one
    after the other: ring q is ``coords[start[q] : start[q] + size[q]]``."""

    coords: FloatArray  # (V, 2) [m] the vertices (read-only: the cells' are views of it)
    index: IntArray  # (V,) vertex -> its point
    size: IntArray  # (m,) the vertices of each ring
    start: IntArray  # (m,) the first vertex of each ring
    nxt: IntArray  # (V,) the next vertex along its ring
    area: NDArray[np.floating[Any]]  # (m,) [m^2] each ring's area


@dataclass(frozen=True)
class _Edges:
    """Edge k of a ring runs from vertex k to the next one (``_Rings.nxt``)."""

    length: FloatArray  # (V,) [m]
    label: IntArray  # (V,) the id of the robot across it, or BOUNDARY (an edge on S's)
    doubt: BoolArray  # (V,) rounding could decide its label or whether it counts


def _points_to_cut(tree: cKDTree, n: int, close: float) -> _Points:
    """The points GEOS cuts for the n robots of ``tree``: one per group of robots closer
    than ``close`` [m] (the lowest row's position). The robots of a group are cut by the
    reference, which splits a shared position's cell by id, and so are the robots next
    to a group."""
    first = np.arange(n)
    pairs = tree.query_pairs(close, output_type="ndarray")
    if len(pairs):
        graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
        _, group = connected_components(graph, directed=False)
        lowest = np.full(n, n)
        np.minimum.at(lowest, group, np.arange(n))
        first = lowest[group]
    rep = first == np.arange(n)
    distinct = np.flatnonzero(rep)  # the lowest row of each point
    point_of = (np.cumsum(rep) - 1)[first]  # row -> its point
    counts = np.bincount(point_of, minlength=len(distinct))
    return _Points(distinct, point_of, counts)


def _clipped_cells(region: ConvexRegion, points: FloatArray) -> NDArray[np.object_]:
    """GEOS's Voronoi cell of each of the points (m, 2) [m], in their order, in S: the
    diagram extended to S's envelope, the cells with a vertex outside S clipped to it
    (the others lie inside already), a cell that is empty or not a polygon made the
    empty polygon. ``_Refused`` if GEOS does not give one cell per point."""
    m = len(points)
    shape = shapely.Polygon(region.vertices)
    if m == 1:
        polys = np.array([shape], dtype=object)
    else:
        diagram = shapely.voronoi_polygons(
            shapely.multipoints(points), extend_to=shape, ordered=True
        )
        polys = shapely.get_parts(diagram)
        if len(polys) != m:
            raise _Refused(f"GEOS gave {len(polys)} cells for {m} points")
        coords, index = shapely.get_coordinates(polys, return_index=True)
        out = np.any(coords @ region.A.T - region.b > 0.0, axis=1)
        clip = np.bincount(index, weights=out, minlength=m) > 0
        if clip.any():
            polys[clip] = shapely.intersection(polys[clip], shape)
    empty = (shapely.get_type_id(polys) != shapely.GeometryType.POLYGON) | shapely.is_empty(polys)
    if empty.any():
        polys[empty] = shapely.Polygon()
    return polys


def _ccw_rings(polys: NDArray[np.object_], m: int) -> _Rings:
    """The exterior rings of the m polygons, without their closing vertex, each turned
    counter-clockwise (its signed area [m^2], half the sum of its vertices' cross
    products, made positive)."""
    coords, index = shapely.get_coordinates(shapely.get_exterior_ring(polys), return_index=True)
    ring = np.bincount(index, minlength=m)
    keep = np.ones(len(coords), dtype=bool)
    keep[np.cumsum(ring)[ring > 0] - 1] = False
    coords, index = coords[keep], index[keep]
    size = np.bincount(index, minlength=m)
    start = np.cumsum(size) - size
    at = np.arange(len(coords))
    local = at - start[index]
    nxt = np.where(local + 1 < size[index], at + 1, start[index])
    cross = coords[:, 0] * coords[nxt, 1] - coords[nxt, 0] * coords[:, 1]
    area = 0.5 * np.bincount(index, weights=cross, minlength=m)
    flip = area < 0.0
    if flip.any():
        rev = flip[index]
        order = at.copy()
        order[rev] = start[index[rev]] + size[index[rev]] - 1 - local[rev]
        coords = coords[order]
        area = np.abs(area)
    coords.setflags(write=False)  # the cells' vertices are views of it
    return _Rings(coords, index, size, start, nxt, area)


def _edges(
    rings: _Rings,
    region: ConvexRegion,
    points: FloatArray,
    groups: _Points,
    ids: IntArray,
    on_tol: float,
    min_len: float,
) -> _Edges:
    """Each ring edge's length [m] and label, like the reference's ``edge_owner``: on S's
    boundary (BOUNDARY) if both ends lie within ``on_tol`` [m] of one face of S, else the
    id of the other of the two points (m, 2) [m] nearest to its midpoint, the robots it
    separates. In doubt when the cell's point is not among those two, the midpoint is
    off their bisector or a third point is as near (by ``on_tol``), or the other point
    is a group (the reference says who); and rounding decides only for an edge within a
    factor ``_BAND`` of the length threshold ``min_len`` [m]."""
    coords, index, nxt = rings.coords, rings.index, rings.nxt
    m = len(points)
    seg = coords[nxt] - coords
    length = np.hypot(seg[:, 0], seg[:, 1])
    on_face = np.abs(coords @ region.A.T - region.b) <= on_tol
    boundary = np.any(on_face & on_face[nxt], axis=1)
    label = np.full(len(coords), BOUNDARY)
    doubt = np.zeros(len(coords), dtype=bool)
    if m > 1:
        k = min(3, m)
        dist, near = cKDTree(points).query(0.5 * (coords + coords[nxt]), k=k)
        self_first = near[:, 0] == index
        other = np.where(self_first, near[:, 1], near[:, 0])
        d_self = np.where(self_first, dist[:, 0], dist[:, 1])
        d_other = np.where(self_first, dist[:, 1], dist[:, 0])
        third = dist[:, 2] if k == 3 else np.full(len(coords), np.inf)
        doubt = ~boundary & (
            ~(self_first | (near[:, 1] == index))  # the cell's point is not nearest
            | (np.abs(d_other - d_self) > on_tol)  # not on their bisector
            | (third - d_other <= on_tol)  # a third point as near
            | (groups.counts[other] > 1)  # the other is a group: the reference says who
        )
        label = np.where(boundary, BOUNDARY, ids[groups.distinct[other]])
    # rounding decides only for edges near the length threshold
    doubt = (doubt & (length > min_len / _BAND)) | (
        ~boundary & (length > min_len / _BAND) & (length < min_len * _BAND)
    )
    return _Edges(length, label, doubt)


def _neighbour_lists(
    index: IntArray, edges: _Edges, ids: IntArray, m: int, min_len: float
) -> tuple[IntArray, list[int]]:
    """The neighbours of each of the m points: the labels whose edges in its cell
    (``index``: edge -> its point) add up to more than ``min_len`` [m], by id. Point q's
    are ``nbr_ids[nbr_start[q] : nbr_start[q + 1]]``; returns (nbr_start, nbr_ids)."""
    label = edges.label
    inner = label != BOUNDARY
    width = int(ids.max()) + 1
    keys, where = np.unique(index[inner] * width + label[inner], return_inverse=True)
    total = np.bincount(where.reshape(-1), weights=edges.length[inner], minlength=len(keys))
    keys = keys[total > min_len]
    nbr_start = np.searchsorted(keys // width, np.arange(m + 1))
    nbr_ids = (keys % width).tolist()
    return nbr_start, nbr_ids


def _circumradii(rings: _Rings, points: FloatArray, flat: BoolArray) -> list[float]:
    """The radius [m] of each point's cell about the point (its farthest vertex), inf
    for a ``flat`` cell: where ``Tessellation.exact`` starts its ball."""
    radius2 = np.zeros(len(points))
    filled = rings.size > 0
    if filled.any():
        d2 = np.sum((rings.coords - points[rings.index]) ** 2, axis=1)
        radius2[filled] = np.maximum.reduceat(d2, rings.start[filled])
    radius: list[float] = np.where(flat, np.inf, np.sqrt(radius2)).tolist()
    return radius
