"""The fast in-process paths give the reference's numbers to the bit.

The networked agents run the reference (voronoi_cell from every robot they hear,
cell_metrics per cell); the in-process runner takes faster routes to the same numbers.
Equality here is exact (array_equal, ==), never approximate.
"""

from __future__ import annotations

import math
from dataclasses import fields, replace
from typing import Any

import numpy as np
import pytest
import scipy.sparse as sp

from agents.control.controllers import RobotView, build_local_problem
from agents.control.params import ControllerParams
from agents.control.problem import LocalProblem, rollout, shift_and_pad
from agents.control.qp import QPData, QPSolver
from agents.geometry import integrate, voronoi
from agents.geometry.density import density_from_table
from agents.geometry.region import ConvexRegion
from agents.geometry.voronoi import (
    Cell,
    CellMetrics,
    all_cell_metrics,
    all_cells,
    cell_metrics,
    voronoi_cell,
)
from tests.problems import hexagon, random_positions, unit_square


def _reference_cells(region: ConvexRegion, ids: list[int], pos: np.ndarray) -> list[Cell]:
    """voronoi_cell of each robot from all the others, in world order."""
    return [
        voronoi_cell(region, rid, pos[i], ids[:i] + ids[i + 1 :], np.delete(pos, i, axis=0))
        for i, rid in enumerate(ids)
    ]


def _assert_same_cells(got: list[Cell], ref: list[Cell]) -> None:
    assert len(got) == len(ref)
    for a, b in zip(got, ref, strict=True):
        assert a.owner == b.owner
        assert np.array_equal(a.position, b.position)
        assert a.vertices.shape == b.vertices.shape
        assert np.array_equal(a.vertices, b.vertices)
        assert a.edge_owner == b.edge_owner
        assert a.neighbours == b.neighbours
        assert a.reach == b.reach


def _clusters_and_loners(n: int, seed: int) -> np.ndarray:
    """Tight clusters plus a few lone robots: cells of very different sizes."""
    rng = np.random.default_rng(seed)
    centres = rng.uniform(0.1, 0.9, (4, 2))
    pts = centres[rng.integers(0, 4, n - 5)] + rng.normal(0.0, 0.01, (n - 5, 2))
    lone = rng.uniform(0.0, 1.0, (5, 2))
    return np.clip(np.vstack([pts, lone]), 0.0, 1.0)


def _lattice(n_side: int) -> np.ndarray:
    """A square grid: many exact distance ties (the stable order must match)."""
    g = (np.arange(n_side) + 0.5) / n_side
    x, y = np.meshgrid(g, g)
    return np.column_stack([x.ravel(), y.ravel()])


def _tiny_edges(n_side: int, seed: int) -> np.ndarray:
    """A lattice shaken by about 1e-9: Voronoi edges about as long as the neighbour
    threshold EDGE_EPS * diam (the decision all_cells leaves to math.hypot)."""
    rng = np.random.default_rng(seed)
    return _lattice(n_side) + rng.normal(0.0, 1.5e-9, (n_side * n_side, 2))


def _rings(seed: int) -> np.ndarray:
    """Robots on concentric circles (many cocircular quadruples: vertices that meet)."""
    rng = np.random.default_rng(seed)
    pts = [[0.5, 0.5]]
    for radius, count in ((0.1, 8), (0.2, 16), (0.3, 24), (0.4, 32)):
        ang = 2 * np.pi * (np.arange(count) + rng.uniform(0, 1)) / count
        pts.extend(np.column_stack([0.5 + radius * np.cos(ang), 0.5 + radius * np.sin(ang)]))
    return np.array(pts)


def _triangle() -> ConvexRegion:
    return ConvexRegion.from_vertices([[0.0, 0.0], [2.0, 0.0], [0.3, 1.1]])


CASES = {
    "triangle-150": lambda: (_triangle(), random_positions(_triangle(), 150, 7)),
    "tiny-edges": lambda: (unit_square(), _tiny_edges(12, 8)),
    "rings": lambda: (unit_square(), _rings(9)),
    "near-boundary": lambda: (
        unit_square(),
        np.clip(random_positions(unit_square(), 200, 10) ** 6, 1e-12, 1.0),
    ),
    "uniform-300": lambda: (unit_square(), random_positions(unit_square(), 300, 0)),
    "hexagon-200": lambda: (hexagon(), random_positions(hexagon(), 200, 1)),
    "clustered-250": lambda: (unit_square(), _clusters_and_loners(250, 2)),
    "lattice-17": lambda: (unit_square(), _lattice(17)),
    "outside-and-double": lambda: (
        unit_square(),
        np.vstack(
            [random_positions(unit_square(), 120, 3), [[1.3, 0.4], [-0.2, -0.1], [0.5, 0.5]]]
        )[np.r_[0:123, 7]],  # robot 123 sits exactly on robot 7
    ),
}


@pytest.mark.parametrize(
    ("first_k", "band"),
    [(voronoi.FIRST_K, voronoi.DECISION_BAND), (3, voronoi.DECISION_BAND), (8, 1.0)],
)
@pytest.mark.parametrize("case", sorted(CASES))
def test_all_cells_equal_the_cut_from_every_other_robot(
    case: str, first_k: int, band: float, monkeypatch: pytest.MonkeyPatch
) -> None:
    """all_cells cuts from nearby robots only, all cells at once (first_k = 3 forces the
    widening, by voronoi_cell, on almost every cell; band = 1 leaves every cell to
    voronoi_cell); every cell is still the one voronoi_cell cuts from the whole swarm."""
    monkeypatch.setattr(voronoi, "FIRST_K", first_k)
    monkeypatch.setattr(voronoi, "DECISION_BAND", band)
    region, pos = CASES[case]()
    rng = np.random.default_rng(len(pos))
    ids = [int(i) for i in rng.permutation(10 * len(pos))[: len(pos)]]  # any ids, any order
    _assert_same_cells(all_cells(region, ids, pos), _reference_cells(region, ids, pos))


@pytest.mark.parametrize("seed", range(12))
def test_all_cells_random_swarms(seed: int) -> None:
    """Many small random swarms in random convex regions, some robots outside S."""
    rng = np.random.default_rng(100 + seed)
    ang = np.sort(rng.uniform(0, 2 * np.pi, rng.integers(3, 9)))
    region = ConvexRegion.from_vertices(np.column_stack([np.cos(ang), np.sin(ang)]))
    n = int(rng.integers(40, 160))
    pos = np.vstack([random_positions(region, n - 2, seed), rng.uniform(-1.5, 1.5, (2, 2))])
    ids = list(range(len(pos)))
    _assert_same_cells(all_cells(region, ids, pos), _reference_cells(region, ids, pos))


@pytest.mark.parametrize("n", [0, 1, 2, 5, 33, 34])
def test_all_cells_small_swarms(n: int) -> None:
    region = unit_square()
    pos = random_positions(region, n, 4) if n else np.zeros((0, 2))
    ids = list(range(n))
    _assert_same_cells(all_cells(region, ids, pos), _reference_cells(region, ids, pos))


DENSITIES: dict[str, dict[str, Any]] = {
    "uniform": {"kind": "uniform", "weight": 1.5},
    "gaussian": {"kind": "gaussian", "center": [0.8, 0.8], "k": 1.0},
    "gaussian-narrow": {"kind": "gaussian", "center": [0.3, 0.6], "std": 0.05, "weight": 2.0},
    "vanishing": {"kind": "gaussian", "center": [-3.0, -3.0], "k": 400.0},  # massless cells
    "mixture": {
        "kind": "mixture",
        "components": [
            {"weight": 1.0, "mean": [0.2, 0.3], "cov": [[0.01, 0.004], [0.004, 0.02]]},
            {"weight": 0.5, "mean": [0.7, 0.8], "cov": [[0.03, -0.01], [-0.01, 0.02]]},
        ],
    },
    "line": {"kind": "line", "k": 400.0, "a": 1.0, "b": -1.0, "c": 0.0},  # refines
    "disk": {"kind": "disk", "k": 20.0, "center": [0.5, 0.5], "r": 0.3, "sharpness": 50.0},
    "grid": {
        "kind": "grid",
        "values": [[0.1, 0.5, 1.0, 0.2], [0.3, 2.0, 0.1, 0.0], [1.0, 0.4, 0.6, 3.0]],
        "bounds": [0, 0, 1, 1],
    },
}


def _metric_cells() -> list[Cell]:
    """Cells of 3 to 10+ vertices, large and tiny, and empty ones (robots outside S)."""
    region = unit_square()
    pos = np.vstack([_clusters_and_loners(150, 5), random_positions(region, 60, 6), [[3.0, 3.0]]])
    cells = all_cells(region, list(range(len(pos))), pos)
    assert {len(c.vertices) for c in cells} >= {0, 3, 4, 5, 6, 7, 8, 9}
    return cells


def _assert_same_metrics(a: CellMetrics, b: CellMetrics) -> None:
    assert (a.mass, a.area, a.cost, a.massless) == (b.mass, b.area, b.cost, b.massless)
    assert np.array_equal(a.centroid, b.centroid)


@pytest.mark.parametrize("name", sorted(DENSITIES))
def test_batched_moments_equal_one_polygon_at_a_time(name: str) -> None:
    density = density_from_table(DENSITIES[name])
    cells = [c for c in _metric_cells() if len(c.vertices) >= 3]
    polys = [c.vertices for c in cells]
    for got, poly in zip(integrate.polygon_moments_many(polys, density), polys, strict=True):
        ref = integrate.polygon_moments(poly, density)
        assert (got.mass, got.second, got.area) == (ref.mass, ref.second, ref.area)
        assert np.array_equal(got.first, ref.first)


@pytest.mark.parametrize("name", sorted(DENSITIES))
def test_all_cell_metrics_equal_cell_metrics(name: str) -> None:
    density = density_from_table(DENSITIES[name])
    cells = _metric_cells()
    got = all_cell_metrics(cells, density)
    assert len(got) == len(cells)
    for a, cell in zip(got, cells, strict=True):
        _assert_same_metrics(a, cell_metrics(cell, density))


# --- the controller's QP: the construction as it was, term by term --------------------


def _reference_problem(
    params: ControllerParams, region: ConvexRegion, own: RobotView, neighbours: list[RobotView]
) -> LocalProblem:
    """build_local_problem as first written: one rollout of shift_and_pad per neighbour."""
    n, m = params.horizon, params.update_every
    first = own.plan is None
    if neighbours:
        traj = np.stack(
            [
                rollout(
                    nb.position,
                    np.zeros((n, 2)) if first else shift_and_pad(nb.plan, m, n),
                    params.dt,
                )
                for nb in neighbours
            ]
        )
        offsets = np.stack([nb.centroid - own.centroid for nb in neighbours])
    else:
        traj = np.zeros((0, n, 2))
        offsets = np.zeros((0, 2))
    compat_lo = compat_hi = None
    if not first and math.isfinite(params.delta):
        own_est = rollout(own.position, shift_and_pad(own.plan, m, n), params.dt)
        compat_lo, compat_hi = own_est - params.delta, own_est + params.delta
    return LocalProblem(
        p0=np.asarray(own.position, dtype=float),
        centroid=np.asarray(own.centroid, dtype=float),
        neighbour_traj=traj,
        offsets=offsets,
        xi=params.xi,
        eta=params.eta,
        sigma=params.sigma,
        dt=params.dt,
        u_max=params.u_max,
        region=region,
        compat_lo=compat_lo,
        compat_hi=compat_hi,
        terminal_half_width=params.terminal_half_width,
    )


def _reference_tracking(pr: LocalProblem, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
    n_j = len(pr.offsets)
    w_c = pr.dt * pr.xi
    w_j = 0.5 * pr.dt * pr.xi
    total = np.full(n_steps, w_c + n_j * w_j)
    acc = np.broadcast_to(w_c * pr.centroid, (n_steps, 2)).copy()
    if n_j:
        acc += w_j * np.sum(pr.neighbour_traj - pr.offsets[:, None, :], axis=0)
    total[-1] += pr.sigma
    acc[-1] += pr.sigma * pr.centroid
    return total, acc / total[:, None]


def _reference_staged(pr: LocalProblem) -> QPData:
    n = pr.horizon
    w, r = _reference_tracking(pr, n)
    nu = 2 * n
    p_diag = np.concatenate([np.full(nu, 2.0 * pr.dt * pr.eta), 2.0 * np.repeat(w, 2)])
    c = np.concatenate([np.zeros(nu), -2.0 * (w[:, None] * r).ravel()])
    eye2 = sp.identity(2)
    a_eq = sp.hstack(
        [-pr.dt * sp.identity(nu), sp.identity(nu) - sp.kron(sp.eye(n, k=-1), eye2)],
        format="csc",
    )
    g_mat = sp.hstack(
        [sp.csc_matrix((n * len(pr.region.b), nu)), sp.kron(sp.identity(n), pr.region.A)],
        format="csc",
    )
    b_eq = np.zeros(nu)
    b_eq[:2] = pr.p0
    lo, hi = pr.position_bounds()
    h_u = np.tile(pr.region.b, n)
    return QPData(
        P=sp.csc_matrix(np.diag(p_diag)),
        c=c,
        A=a_eq,
        b=b_eq,
        G=g_mat,
        h_l=np.full(len(h_u), -np.inf),
        h_u=h_u,
        x_l=np.concatenate([np.full(nu, -pr.u_max), lo.ravel()]),
        x_u=np.concatenate([np.full(nu, pr.u_max), hi.ravel()]),
    )


def _reference_cost(pr: LocalProblem, u: np.ndarray) -> float:
    p = rollout(pr.p0, u, pr.dt)
    coupling = p[None, :, :] - pr.neighbour_traj + pr.offsets[:, None, :]
    stage = 0.5 * pr.xi * np.sum(coupling**2) + pr.xi * np.sum((p - pr.centroid) ** 2)
    return float(
        pr.dt * stage
        + pr.dt * pr.eta * np.sum(u**2)
        + pr.sigma * np.sum((p[-1] - pr.centroid) ** 2)
    )


def _same_array(a: Any, b: Any) -> bool:
    if sp.issparse(a) or sp.issparse(b):
        # copies: sort_indices and eliminate_zeros work in place, and the QP's matrices
        # are shared between robots (cached); a view would corrupt the cache's CSC
        a, b = sp.csc_matrix(a, copy=True), sp.csc_matrix(b, copy=True)
        a.sort_indices()
        b.sort_indices()
        a.eliminate_zeros()
        b.eliminate_zeros()
        return bool(
            a.shape == b.shape
            and np.array_equal(a.indptr, b.indptr)
            and np.array_equal(a.indices, b.indices)
            and np.array_equal(a.data, b.data)
        )
    if a is None or b is None:
        return a is b
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b)


def _random_views(
    rng: np.random.Generator,
    n_nb: int,
    horizon: int,
    first: bool,
    missing: bool,
    ragged: bool = False,
) -> tuple[RobotView, list[RobotView]]:
    def view(i: int, plan: bool) -> RobotView:
        return RobotView(
            i,
            rng.uniform(0.0, 1.0, 2),
            rng.uniform(0.0, 1.0, 2),
            rng.normal(0.0, 0.5, (horizon, 2)) if plan else None,
        )

    own = view(0, not first)
    nbs = [view(j + 1, not first and not (missing and j % 2 == 0)) for j in range(n_nb)]
    if ragged and nbs:  # an older plan, shifted by the agent to another length
        nbs[0] = RobotView(nbs[0].id, nbs[0].position, nbs[0].centroid, rng.normal(0, 1, (3, 2)))
    return own, nbs


PARAMS: dict[str, dict[str, Any]] = {
    "paper": {},
    "m3": {"update_every": 3},
    "kappa-inf": {"kappa": math.inf},
    "eps": {"eps": 0.02},
    "horizon-5": {"horizon": 5, "update_every": 2, "u_max": 20.0},
}


@pytest.mark.parametrize("variant", sorted(PARAMS))
def test_fast_qp_build_equals_the_reference_construction(variant: str) -> None:
    """build_local_problem, tracking, staged and cost give the first-written numbers:
    every neighbour count, first steps, neighbours without a plan (a stale one) or with
    a plan of another length."""
    params = ControllerParams(
        xi=10.0, eta=0.01, sigma=1.0, u_max=2.0, dt=0.01, horizon=10, kappa=1000.0
    )
    params = replace(params, **PARAMS[variant])
    rng = np.random.default_rng(sorted(PARAMS).index(variant))
    for region in (unit_square(), hexagon()):
        for n_nb in range(10):
            for first, missing, ragged in (
                (True, False, False),
                (False, False, False),
                (False, True, False),
                (False, False, True),
            ):
                own, nbs = _random_views(rng, n_nb, params.horizon, first, missing, ragged)
                got = build_local_problem(params, region, own, nbs)
                ref = _reference_problem(params, region, own, nbs)
                for f in fields(LocalProblem):
                    assert _same_array(getattr(got, f.name), getattr(ref, f.name)) or (
                        getattr(got, f.name) == getattr(ref, f.name)
                    ), f.name
                w, r = got.tracking(params.horizon)
                w_ref, r_ref = _reference_tracking(ref, params.horizon)
                assert _same_array(w, w_ref) and _same_array(r, r_ref)
                data, data_ref = got.staged(), _reference_staged(ref)
                for f in fields(QPData):
                    assert _same_array(getattr(data, f.name), getattr(data_ref, f.name)), f.name
                u = rng.normal(0.0, 1.0, (params.horizon, 2))
                assert got.cost(u) == _reference_cost(ref, u)


def test_solver_takes_the_new_hessian_when_the_neighbour_count_changes() -> None:
    """The Hessians are shared per value (cached): the solver held for one robot must
    still hand piqp the new one when it changes, and the old one when it comes back."""
    params = ControllerParams(xi=10.0, eta=0.01, sigma=1.0, u_max=2.0, dt=0.01, horizon=10)
    region = unit_square()
    rng = np.random.default_rng(5)
    held = QPSolver("sparse")
    for n_nb in (3, 3, 6, 1, 3, 0, 6):
        own, nbs = _random_views(rng, n_nb, params.horizon, True, False)
        data = build_local_problem(params, region, own, nbs).staged()
        got, fresh = held.solve(data), QPSolver("sparse").solve(data)
        assert got.x is not None and fresh.x is not None
        assert np.max(np.abs(got.x - fresh.x)) < 1e-7


@pytest.mark.parametrize(("seed", "row"), [(19, 3), (21, 28), (42, 29)])
def test_reach_is_voronoi_cells_where_numpy_squares_differ(seed: int, row: int) -> None:
    """voronoi_cell's R^2 sums Python's squares (** is libm's pow), a last bit off numpy's
    x * x for about 1 in 1000 numbers; in these swarms that bit reaches Cell.reach of
    robot ``row``, and all_cells' reach is voronoi_cell's all the same."""
    region = unit_square()
    pos = random_positions(region, 40, seed)
    ids = list(range(len(pos)))
    ref = _reference_cells(region, ids, pos)
    _assert_same_cells(all_cells(region, ids, pos), ref)
    d = ref[row].vertices - ref[row].position
    by_numpy = 2.0 * math.sqrt(float(np.max(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])))
    assert by_numpy != ref[row].reach  # the case holds what it tests
