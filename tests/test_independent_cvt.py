"""A run ends on a centroidal Voronoi configuration, checked from its final positions
alone with nothing of the product's geometry or quadrature (docs/algorithm.md sections 2
and 7): a run over Zenoh on a triangle, and in-process runs on a box and a hexagon.

The reference, also used by tests/test_scale.py:

- S is read from the scenario's ``[region]`` table; the cells are GEOS's Voronoi diagram
  of the positions (``shapely.voronoi_polygons``) intersected with S. Its own checks: the
  cells tile S (their areas sum to S's to ``AREA_EPS``) and each holds its robot.
- A cell's mass and first moment are closed forms. A uniform density: the shoelace sums.
  A Gaussian term ``w exp(-1/2 (s-m)^T Sigma^-1 (s-m))`` (the ``gaussian`` and
  ``mixture`` kinds): mapped by ``z = C^-1 (s - m)`` (``Sigma = C C^T``) onto the
  standard Gaussian over the mapped polygon, whose mass is a sum over the edges of
  Owen's T function (the polar integral over the triangle of the origin and the edge)
  and whose first moment is ``-sum_edges int e^{-|z|^2/2} n ds`` (the divergence
  theorem), an erf per edge. Nothing is integrated numerically, so the reference's
  error is the rounding of these formulas: ``references`` bounds it per cell from
  OWENS_T_EPS (Owen's T is accurate in absolute terms, which weighs in a density's
  tails) and ROUND_EPS, and two tests hold the formulas to tests/test_integrate.py's
  independent cubature within its error estimate plus that bound.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import shapely
from scipy.special import erf, erfc, owens_t

from sim.launch.launcher import Launch, run_zenoh
from sim.node.config import SimConfig
from sim.world.local import run_local
from sim.world.records import RunResult
from sim.world.scenario import load_scenario
from tests.test_integrate import DENSITIES, SHAPES, _reference

#: [1] the absolute accuracy of scipy's Owen's T: Patefield and Tandy's algorithm is
#: accurate to about 1e-16, here with a factor of 10 to spare
OWENS_T_EPS = 1e-15
#: [1] the relative rounding of the other formulas (erf, erfc, the sums, GEOS's vertices)
ROUND_EPS = 1e-13
#: [|S|] how closely the reference cells' areas must add up to S's (the same rounding)
AREA_EPS = 1e-12


def region_polygon(table: dict[str, Any]) -> shapely.Polygon:
    """S from a scenario's ``[region]`` table: ``box = [x0, y0, x1, y1]`` or ``vertices``."""
    region = table["region"]
    if "box" in region:
        return shapely.box(*region["box"])
    return shapely.geometry.polygon.orient(shapely.Polygon(region["vertices"]), 1.0)


def voronoi_cells(s: shapely.Polygon, positions: np.ndarray) -> list[np.ndarray]:
    """Each position's Voronoi cell in S, counter-clockwise vertices (K, 2) [m], in the
    positions' order; checked to tile S and to hold their robots."""
    diagram = shapely.voronoi_polygons(shapely.MultiPoint(positions), extend_to=s, ordered=True)
    cells = shapely.intersection(np.array(diagram.geoms), s)
    assert len(cells) == len(positions)
    assert all(c.geom_type == "Polygon" and not c.is_empty for c in cells)
    assert abs(shapely.area(cells).sum() - s.area) <= AREA_EPS * s.area * len(cells)
    held = shapely.contains(shapely.buffer(cells, 1e-12 * s.length), shapely.points(positions))
    assert held.all(), positions[~held]
    oriented = [shapely.geometry.polygon.orient(c, 1.0) for c in cells]
    return [np.array(c.exterior.coords[:-1]) for c in oriented]


def neighbour_bounds(cells: list[np.ndarray], diam: float) -> tuple[set, set]:
    """Pairs {i, j} (indices) whose cells share an edge longer than 1e-7 diam(S) (sure
    neighbours), and pairs whose shared boundary is between 1e-11 and 1e-7 diam(S) long,
    which rounding may make either (the product counts an edge above 1e-9 diam(S))."""
    polys = [shapely.Polygon(v) for v in cells]
    tree = shapely.STRtree(polys)
    left, right = tree.query(polys, predicate="intersects")
    keep = left < right
    left, right = left[keep], right[keep]
    shared = shapely.length(shapely.intersection(np.take(polys, left), np.take(polys, right)))
    pairs = [frozenset(pair) for pair in zip(left.tolist(), right.tolist(), strict=True)]
    sure = {pair for pair, n in zip(pairs, shared, strict=True) if n > 1e-7 * diam}
    maybe = {pair for pair, n in zip(pairs, shared, strict=True) if n > 1e-11 * diam}
    return sure, maybe - sure


def gaussian_terms(density: dict[str, Any]) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """A ``gaussian`` or ``mixture`` density table as terms (w, m, Sigma) of
    phi = sum w exp(-1/2 (s-m)^T Sigma^-1 (s-m))."""
    if density["kind"] == "gaussian":  # w exp(-k |s - c|^2): Sigma = I / (2 k)
        k = density["k"] if "k" in density else 0.5 / density["std"] ** 2
        cov = np.eye(2) / (2.0 * k)
        return [(density.get("weight", 1.0), np.array(density["center"], float), cov)]
    assert density["kind"] == "mixture", density["kind"]
    return [
        (c.get("weight", 1.0), np.array(c["mean"], float), np.array(c["cov"], float))
        for c in density["components"]
    ]


@dataclass(frozen=True)
class Edges:
    """Convex polygons as one array of edges: polygon ``owner[e]``'s edge from ``a[e]``
    to ``b[e]`` [m], counter-clockwise."""

    a: np.ndarray  # (E, 2)
    b: np.ndarray  # (E, 2)
    owner: np.ndarray  # (E,)
    count: int  # polygons

    @staticmethod
    def of(polygons: list[np.ndarray]) -> Edges:
        a = np.concatenate(polygons)
        b = np.concatenate([np.roll(v, -1, axis=0) for v in polygons])
        owner = np.repeat(np.arange(len(polygons)), [len(v) for v in polygons])
        return Edges(a, b, owner, len(polygons))

    def sum(self, values: np.ndarray) -> np.ndarray:
        """Per polygon, the sum of a value per edge."""
        return np.bincount(self.owner, weights=values, minlength=self.count)


def _standard_moments(edges: Edges) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per polygon, int [1, z] e^{-|z|^2/2} dz (n,) and (n, 2), and how many Owen's T
    values the mass took (n,).

    Edge a -> b at distance h from the origin, its ends at signed distances ta, tb from
    the foot of the perpendicular: the triangle (0, a, b) holds, in polar coordinates,
    dphi - e^{-h^2 / (2 cos^2 phi)} dphi over phi = atan(t / h), and with x = tan(phi)
    the second part is 2 pi (T(h, tb/h) - T(h, ta/h)), T Owen's function. The swept
    angles add up to 2 pi if the origin is inside, else 0. The first moment is
    -sum_edges (d_y, -d_x) int_0^1 e^{-|a + u d|^2/2} du with d = b - a, an erf
    difference (taken as erfc where both ends lie on one side, against cancellation)."""
    a, b = edges.a, edges.b
    d = b - a
    length = np.hypot(d[:, 0], d[:, 1])
    cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]  # > 0: the edge runs ccw about 0
    h = np.abs(cross) / length
    ta = np.einsum("ij,ij->i", a, d) / length
    tb = np.einsum("ij,ij->i", b, d) / length
    through = h <= 1e-300  # an edge on a line through the origin sweeps no area
    hs = np.where(through, 1.0, h)
    wedge = np.where(through, 0.0, owens_t(hs, tb / hs) - owens_t(hs, ta / hs))
    inside = edges.sum((cross <= 0).astype(float)) == 0
    mass = 2 * np.pi * (inside - edges.sum(np.sign(cross) * wedge))
    lo, hi = ta / np.sqrt(2), tb / np.sqrt(2)
    span = np.where(
        lo >= 0,
        erfc(lo) - erfc(hi),
        np.where(hi <= 0, erfc(-hi) - erfc(-lo), erf(hi) - erf(lo)),
    )
    along = np.exp(-0.5 * h * h) * np.sqrt(np.pi / 2) * span / length
    first = -np.column_stack([edges.sum(d[:, 1] * along), -edges.sum(d[:, 0] * along)])
    return mass, first, edges.sum(2.0 * ~through)


@dataclass(frozen=True)
class References:
    """Per cell: its mass, its centroid [m] (n, 2), and bounds on their errors."""

    mass: np.ndarray
    centroid: np.ndarray
    mass_error: np.ndarray
    centroid_error: np.ndarray  # [m]


def references(cells: list[np.ndarray], density: dict[str, Any]) -> References:
    """Convex polygons' masses and centroids (counter-clockwise vertices [m]) under a
    scenario's ``[density]`` table, in closed form, with error bounds.

    The bounds: each Owen's T value is off by at most OWENS_T_EPS (absolute), every other
    part by ROUND_EPS of its size. A term's mass m0_c (weight times |det C| s_c) enters
    the centroid as s_c (m_c - C) m0_c / M, so its error moves C by up to
    s_c (|m_c - C| + r) dm0_c / M, r the cell's radius about C; the vertices and C
    themselves are good to ROUND_EPS of the coordinates (|C| + r)."""
    edges = Edges.of(cells)
    terms: list[tuple[np.ndarray, np.ndarray]] = []  # (mean, error of the term's mass)
    if density["kind"] == "uniform":
        (x, y), (xj, yj) = edges.a.T, edges.b.T
        c = x * yj - xj * y
        mass = density.get("weight", 1.0) * 0.5 * edges.sum(c)
        first = np.column_stack([edges.sum((x + xj) * c), edges.sum((y + yj) * c)]) / 6
        centroid = first / (0.5 * edges.sum(c))[:, None]  # exact up to rounding
    else:
        mass, first = np.zeros(edges.count), np.zeros((edges.count, 2))
        for w, mean, cov in gaussian_terms(density):
            chol = np.linalg.cholesky(cov)
            a, b = (np.linalg.solve(chol, (v - mean).T).T for v in (edges.a, edges.b))
            m0, m1, evaluations = _standard_moments(Edges(a, b, edges.owner, edges.count))
            scale = w * abs(float(np.linalg.det(chol)))
            mass = mass + scale * m0
            first = first + scale * (m0[:, None] * mean + m1 @ chol.T)
            error = scale * (2 * np.pi * evaluations * OWENS_T_EPS + ROUND_EPS * np.abs(m0))
            terms.append((mean, error))
        centroid = first / mass[:, None]
    r = np.array(
        [np.max(np.linalg.norm(v - c, axis=1)) for v, c in zip(cells, centroid, strict=True)]
    )
    mass_error = sum((e for _, e in terms), ROUND_EPS * np.abs(mass))
    moved = sum(
        ((np.linalg.norm(centroid - m, axis=1) + r) * e for m, e in terms), np.zeros(len(r))
    )
    error = moved / np.abs(mass) + ROUND_EPS * (np.linalg.norm(centroid, axis=1) + r)
    return References(mass, centroid, mass_error, error)


def cvt_distance(table: dict[str, Any], positions: np.ndarray) -> tuple[float, float]:
    """max_i |p_i - C_i| [m] for the robots at ``positions``, each robot's distance to the
    centroid of its own Voronoi cell in S, all from the scenario's table and the
    positions; and the largest bound on a C_i's error [m]."""
    refs = references(voronoi_cells(region_polygon(table), positions), table["density"])
    distance = np.linalg.norm(positions - refs.centroid, axis=1)
    return float(np.max(distance)), float(np.max(refs.centroid_error))


def diameter(s: shapely.Polygon) -> float:
    """diam(S) [m]: the largest distance between two of its corners."""
    v = np.array(s.exterior.coords)
    return float(np.max(np.linalg.norm(v[:, None, :] - v[None, :, :], axis=-1)))


def _check_cvt(res: RunResult) -> None:
    """The run converged, and its final positions are a CVT to its residual tolerance
    plus the reference's error; the centroids it recorded are the reference's to the
    product's accuracy; and one robot moved by 3 cm fails the same check."""
    sc = res.scenario
    diam = diameter(region_polygon(sc.table))
    tol = sc.residual_tol * diam
    final = res.steps[-1]
    assert res.converged
    distance, error = cvt_distance(sc.table, final.positions)
    assert distance < tol + error, (distance, tol, error)
    cells = voronoi_cells(region_polygon(sc.table), final.positions)
    refs = references(cells, sc.table["density"]).centroid
    uniform = sc.table["density"]["kind"] == "uniform"
    accuracy = (1e-12 if uniform else 1e-6) * diam  # docs/algorithm.md section 2
    assert np.max(np.linalg.norm(final.centroids - refs, axis=1)) <= accuracy + error
    moved = final.positions.copy()
    moved[0] += [0.03, 0.0]
    distance, error = cvt_distance(sc.table, moved)
    assert not distance < tol + error, (distance, tol, error)


def test_a_networked_run_on_a_triangle_ends_on_a_cvt(tmp_path: Path) -> None:
    """triangle-uniform-10 over Zenoh (10 agent processes): its final positions are the
    centroids of their Voronoi cells in the triangle, to the run's tolerance."""
    res = run_zenoh(SimConfig(load_scenario("triangle-uniform-10")), Launch(tmp_path))
    assert res.exact
    _check_cvt(res)


@pytest.mark.parametrize("name", ["paper-gaussian-20", "hexagon-mixture-12"])
def test_an_in_process_run_ends_on_a_cvt(name: str) -> None:
    """In process: a Gaussian density on a box, a two-Gaussian mixture on a hexagon."""
    _check_cvt(run_local(load_scenario(name)))


def _agree_with_cubature(v: np.ndarray, density: dict[str, Any]) -> None:
    """The reference's mass and centroid of polygon v against tests/test_integrate.py's
    cubature (another method, with its own error estimate), within the two bounds."""
    got = references([v], density)
    ref, err = _reference(v, density, v.mean(axis=0))
    c_ref = ref[1:3] / ref[0]
    e_c = (np.hypot(err[1], err[2]) + np.linalg.norm(c_ref) * err[0]) / ref[0]
    assert abs(got.mass[0] - ref[0]) <= err[0] + got.mass_error[0], (got, ref[0], err[0])
    off = np.linalg.norm(got.centroid[0] - c_ref)
    assert off <= e_c + got.centroid_error[0], (got, c_ref, e_c)


@pytest.mark.parametrize("shape", sorted(SHAPES))
@pytest.mark.parametrize("name", ["uniform-weight", "gaussian-paper", "gaussian-std", "mixture"])
def test_the_closed_forms_agree_with_the_cubature_reference(name: str, shape: str) -> None:
    """Mass and centroid of a triangle, a pentagon and a 2 mm thin cell agree with the
    cubature, for a uniform density, two Gaussians and a mixture."""
    _agree_with_cubature(np.array(SHAPES[shape], dtype=float), DENSITIES[name])


def test_the_closed_forms_hold_in_the_tails() -> None:
    """swarm-1000's start cells where its mixture is thinnest (phi down to about 1e-5 of
    its peak), where Owen's T's absolute error weighs most on a centroid: the reference
    agrees with the cubature within the bounds, and its largest bound on any of the 1000
    centroids is below a tenth of the product's accuracy, 1e-6 diam(S)."""
    sc = load_scenario("swarm-1000")
    cells = voronoi_cells(region_polygon(sc.table), np.asarray(sc.positions))
    refs = references(cells, sc.table["density"])
    thinnest = np.argsort(refs.mass / shapely.area([shapely.Polygon(v) for v in cells]))
    for i in thinnest[:4]:
        _agree_with_cubature(cells[i], sc.table["density"])
    worst = float(np.max(refs.centroid_error))
    assert worst < 0.1 * 1e-6 * diameter(region_polygon(sc.table)), worst
