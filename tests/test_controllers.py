"""Problem 2 and its solvers: closed form, constraints, fallback, Propositions 2 and 3."""

import math
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from agents.control.centralised import centralised_cost, solve_centralised
from agents.control.controllers import DRHCC, LQR, Lloyd, RobotView, build_local_problem
from agents.control.params import ControllerParams
from agents.control.problem import rollout, shift_and_pad
from agents.geometry.density import Uniform
from agents.geometry.voronoi import all_cells, cell_metrics
from tests.problems import random_positions, unit_square

BASE: dict[str, Any] = dict(xi=10.0, eta=0.01, sigma=1.0, u_max=2.0, dt=0.01, horizon=10)


def _views(positions, centroids, plans=None):
    n = len(positions)
    plans = plans if plans is not None else [None] * n
    return [RobotView(i, positions[i], centroids[i], plans[i]) for i in range(n)]


def _swarm(n=12, seed=3):
    region = unit_square()
    pos = random_positions(region, n, seed)
    cells = all_cells(region, range(n), pos)
    cen = np.array([cell_metrics(c, Uniform()).centroid for c in cells])
    return region, pos, cells, cen


@pytest.mark.parametrize("form", ["sparse", "dense"])
def test_qp_without_active_constraint_equals_closed_form(form: str) -> None:
    """With loose bounds the PIQP solution is the unconstrained minimiser -P^-1 c."""
    region, pos, cells, cen = _swarm()
    params = ControllerParams(**{**BASE, "u_max": 100.0, "qp_form": form})
    views = _views(pos, cen)
    for i in range(len(pos)):
        nbrs = [views[j] for j in cells[i].neighbours]
        res = DRHCC(params, region).step(views[i], nbrs)
        closed = build_local_problem(params, region, views[i], nbrs).unconstrained()
        assert not res.fallback
        assert np.max(np.abs(res.plan - closed)) < 1e-6 * max(1.0, np.max(np.abs(closed)))


def test_sparse_and_dense_forms_agree() -> None:
    """The staged and condensed QPs reach the same optimal cost (inputs differ only along
    directions the cost barely sees: eta dt = 1e-4)."""
    region, pos, cells, cen = _swarm()
    views = _views(pos, cen)
    for i in range(len(pos)):
        nbrs = [views[j] for j in cells[i].neighbours]
        a = DRHCC(ControllerParams(**BASE, qp_form="sparse"), region).step(views[i], nbrs)
        b = DRHCC(ControllerParams(**BASE, qp_form="dense"), region).step(views[i], nbrs)
        assert a.cost == pytest.approx(b.cost, rel=1e-6)
        assert np.max(np.abs(a.plan - b.plan)) < 1e-3


@pytest.mark.parametrize("form", ["sparse", "dense"])
def test_active_constraints_all_hold(form: str) -> None:
    """Input box, region, compatibility and terminal box hold at the optimum, some active."""
    region = unit_square()
    params = ControllerParams(
        **{**BASE, "u_max": 0.8, "kappa": 300.0, "eps": 0.02, "qp_form": form}
    )
    p0 = np.array([0.03, 0.04])
    # neighbours and centroid pull the robot out through the corner
    own_plan = np.tile([-0.5, -0.5], (10, 1))
    own = RobotView(0, p0, np.array([0.06, 0.06]), own_plan)
    nbrs = [
        RobotView(1, np.array([0.3, 0.05]), np.array([0.6, 0.4]), np.zeros((10, 2))),
        RobotView(2, np.array([0.05, 0.3]), np.array([0.4, 0.6]), np.zeros((10, 2))),
    ]
    res = DRHCC(params, region).step(own, nbrs)
    assert not res.fallback, res.status
    tol = 1e-7
    u = res.plan
    p = rollout(p0, u, params.dt)
    est = rollout(p0, shift_and_pad(own_plan, 1, 10), params.dt)
    assert np.max(np.abs(u)) <= params.u_max + tol
    assert np.all(p @ region.A.T <= region.b + tol)
    assert np.max(np.abs(p - est)) <= params.delta + tol
    assert np.max(np.abs(p[-1] - own.centroid)) <= params.terminal_half_width + tol
    slack = min(float(np.min(region.b - p @ region.A.T)), params.delta - np.max(np.abs(p - est)))
    assert slack < 1e-6  # some constraint is active: the test means something


def test_infeasible_problem_falls_back_to_estimated_control() -> None:
    """An unreachable terminal box: the step reports a fallback and applies uhat_i."""
    region = unit_square()
    params = ControllerParams(**{**BASE, "eps": 1e-8, "u_max": 0.1})
    own_plan = np.tile([0.05, 0.0], (10, 1))
    own = RobotView(0, np.array([0.1, 0.1]), np.array([0.9, 0.9]), own_plan)
    res = DRHCC(params, region).step(own, [])
    assert res.fallback and res.status != "PIQP_SOLVED"
    assert np.array_equal(res.plan, shift_and_pad(own_plan, 1, 10))


def test_cvt_is_an_equilibrium() -> None:
    """Proposition 3: robots on a CVT (3x3 grid, uniform) get zero inputs."""
    region = unit_square()
    g = (np.arange(3) + 0.5) / 3
    pos = np.array([[x, y] for x in g for y in g])
    cells = all_cells(region, range(9), pos)
    cen = np.array([cell_metrics(c, Uniform()).centroid for c in cells])
    assert np.max(np.abs(cen - pos)) < 1e-12
    views = _views(pos, cen, [np.zeros((10, 2))] * 9)
    for ctrl in (
        DRHCC(ControllerParams(**BASE, kappa=100.0), region),
        LQR(ControllerParams(**BASE), region),
        Lloyd(ControllerParams(**BASE), region),
    ):
        for i in range(9):
            res = ctrl.step(views[i], [views[j] for j in cells[i].neighbours])
            assert np.max(np.abs(res.plan)) < 1e-7


def test_sum_of_local_costs_equals_centralised_cost() -> None:
    """Proposition 2: with every phat_j the true trajectory, sum_i H_i = H (each edge once)."""
    region, pos, cells, cen = _swarm(10, 5)
    params = ControllerParams(**BASE)
    rng = np.random.default_rng(0)
    u = rng.normal(0, 0.5, (10, 10, 2))
    traj = pos[:, None, :] + params.dt * np.cumsum(u, axis=1)
    total = 0.0
    edges = set()
    for i, c in enumerate(cells):
        own = RobotView(i, pos[i], cen[i], np.zeros((10, 2)))
        nbrs = [RobotView(j, pos[j], cen[j], None) for j in c.neighbours]
        prob = build_local_problem(params, region, own, nbrs)
        prob = replace(prob, neighbour_traj=traj[list(c.neighbours)])
        total += prob.cost(u[i])
        edges |= {(min(i, j), max(i, j)) for j in c.neighbours}
    assert total == pytest.approx(centralised_cost(params, pos, u, cen, sorted(edges)), rel=1e-12)


def test_centralised_qp_minimises_the_centralised_cost() -> None:
    """CRHCC's plan has a lower cost than random feasible perturbations of it.

    Each perturbation is feasible by construction: clipping into the input box moves no
    input farther from u (u is in the box), so every position moves by at most
    dt N max|dv| per axis, and its distance to an edge of S (unit normals) by at most
    sqrt(2) times that; the perturbation is scaled so that this stays below half the
    least slack of u's own trajectory."""
    region, pos, cells, cen = _swarm(8, 2)
    params = ControllerParams(**BASE)
    edges = sorted({(min(i, j), max(i, j)) for i, c in enumerate(cells) for j in c.neighbours})
    u, result = solve_centralised(params, region, pos, cen, edges)
    assert u is not None, result.status
    best = centralised_cost(params, pos, u, cen, edges)
    slack = float(np.min(region.b - _rollout_all(pos, u, params.dt) @ region.A.T))
    assert slack > 0.0  # u keeps every robot strictly inside S: there is room to perturb
    reach = params.dt * params.horizon * math.sqrt(2.0)  # [m] per unit of max|dv| [m/s]
    rng = np.random.default_rng(1)
    for _ in range(20):
        dv = rng.normal(0, 0.01, u.shape)
        dv *= min(1.0, 0.5 * slack / (reach * np.max(np.abs(dv))))
        v = np.clip(u + dv, -params.u_max, params.u_max)
        assert np.all(_rollout_all(pos, v, params.dt) @ region.A.T <= region.b)
        assert np.max(np.abs(v - u)) > 0.0
        assert centralised_cost(params, pos, v, cen, edges) >= best - 1e-12


def _rollout_all(p0: np.ndarray, controls: np.ndarray, dt: float) -> np.ndarray:
    """Positions (n,N,2) [m] of every robot under controls (n,N,2) [m/s] from p0 (n,2)."""
    return p0[:, None, :] + dt * np.cumsum(controls, axis=1)


def test_lloyd_saturates_keeping_direction() -> None:
    """u = -k_p (p - C) scaled to |u|_inf <= u_max."""
    region = unit_square()
    params = ControllerParams(**BASE, lloyd_gain=100.0)
    res = Lloyd(params, region).step(
        RobotView(0, np.array([0.1, 0.2]), np.array([0.5, 0.4]), None), []
    )
    u = res.plan[0]
    assert np.max(np.abs(u)) == pytest.approx(params.u_max)
    assert math.isclose(u[1] / u[0], 0.2 / 0.4)
