"""The paper's claims on whole in-process runs (docs/algorithm.md section 7)."""

from __future__ import annotations

import math
from dataclasses import replace
from functools import cache

import numpy as np
import pytest

from sim.world.local import run_local
from sim.world.records import RunResult
from sim.world.scenario import bundled_scenarios, load_scenario


@cache
def _run(name: str, controller: str | None = None, kappa: float | None = None) -> RunResult:
    sc = load_scenario(name, controller=controller)
    if kappa is not None:
        sc = replace(sc, params=replace(sc.params, kappa=kappa))
    return run_local(sc)


def _tol(res: RunResult) -> float:
    return res.scenario.residual_tol * res.scenario.region.diameter


PAPER_20 = ["paper-uniform-20", "paper-gaussian-20", "paper-line-20", "paper-disk-20"]


@pytest.mark.parametrize("name", PAPER_20)
def test_paper_scenarios_converge_within_their_duration(name: str) -> None:
    """DRHCC reaches residual < 1e-3 diam before the scenario's duration ends."""
    res = _run(name)
    assert res.converged
    assert res.steps[-1].residual < _tol(res)
    assert res.steps[-1].t < res.scenario.duration


@pytest.mark.parametrize("name", ["paper-uniform-20", "paper-gaussian-20"])
@pytest.mark.parametrize("kappa", [math.inf, 200.0])
def test_h_star_decays_overall(name: str, kappa: float) -> None:
    """Theorem 1's H* falls by orders of magnitude over the run (not necessarily monotone)."""
    res = _run(name, kappa=kappa)
    hs = [s.H_star for s in res.steps if s.H_star is not None]
    assert len(hs) == len(res.steps) - 1
    assert hs[-1] < 1e-2 * hs[0]
    # and the late part is below the early part at every step: no blow-up after settling
    assert max(hs[len(hs) // 2 :]) < hs[0]


@pytest.mark.parametrize("name", PAPER_20 + ["paper-lqr-3-far", "paper-lqr-20"])
def test_drhcc_never_leaves_the_region(name: str) -> None:
    """Invariance: no DRHCC robot is ever outside S (every dt step, every robot)."""
    res = _run(name)
    assert res.left_region == 0
    traj = res.trajectory
    assert np.all(res.scenario.region.distance_outside(traj.reshape(-1, 2)) <= 1e-9)


def test_robots_stay_in_their_own_cells() -> None:
    """Under DRHCC no robot leaves its own Voronoi cell between two updates."""
    res = _run("paper-gaussian-20")
    from shapely.geometry import Point, Polygon

    for a, b in zip(res.steps, res.steps[1:], strict=False):
        for i, cell in enumerate(a.cells):
            assert Polygon(cell).buffer(1e-9).contains(Point(b.positions[i]))


def test_line_density_lines_robots_up_on_the_diagonal() -> None:
    """Fig. 3: with exp(-400 (x-y)^2) every robot ends within the ridge of y = x."""
    res = _run("paper-line-20")
    p = res.steps[-1].positions
    distance = np.abs(p[:, 0] - p[:, 1]) / math.sqrt(2)
    ridge = 1.0 / math.sqrt(2 * 400.0)  # one standard deviation of the ridge [m]
    assert np.all(distance < ridge)
    start = res.steps[0].positions
    assert np.max(np.abs(start[:, 0] - start[:, 1])) / math.sqrt(2) > 5 * ridge


def test_disk_density_spreads_robots_inside_the_disk() -> None:
    """Sec. 7: with the disk density every robot ends inside the disk."""
    res = _run("paper-disk-20")
    table = res.scenario.density_table
    c, r = np.array(table["center"]), float(table["r"])
    assert np.all(np.linalg.norm(res.steps[-1].positions - c, axis=1) < r)


def _robot_steps_outside(res: RunResult) -> tuple[int, set[int]]:
    """Robot-steps (dt steps) outside S, and the robots that made them, recounted from the
    run's own record: every update's positions and the first m inputs of its plans
    (zero-order hold, docs/algorithm.md section 3), checked to land on the next update's
    recorded positions."""
    sc = res.scenario
    a, b, dt, m = sc.region.A, sc.region.b, sc.params.dt, sc.params.update_every
    count, robots = 0, set()
    for rec, nxt in zip(res.steps, res.steps[1:], strict=False):
        assert rec.plans is not None and rec.ids == nxt.ids
        path = rec.positions[:, None, :] + dt * np.cumsum(rec.plans[:, :m, :], axis=1)
        assert np.allclose(path[:, -1], nxt.positions, rtol=0.0, atol=1e-9)
        out = np.max(path @ a.T - b, axis=-1) > 1e-9  # (robots, m)
        count += int(out.sum())
        robots |= {rec.ids[i] for i in np.flatnonzero(out.any(axis=1))}
    return count, robots


def _dragged_out(res: RunResult) -> set[int]:
    """The robots whose first update's tracking target lies outside S. At that update
    every estimated control is zero (Algorithm 1, docs/algorithm.md section 4.5), so
    phat_j(k) = p_j and robot i's cost (section 4.2) tracks, at every stage before the
    last, the weighted mean of its neighbours' p_j - d_ij = C_i + (p_j - C_j) (weight
    xi/2 each) and of C_i (weight xi); LQR ignores S, and a target outside S drags the
    robot out when its neighbours are far from their centroids (section 6)."""
    rec, sc = res.steps[0], res.scenario
    out = set()
    for i, nbrs in enumerate(rec.neighbours):
        c = rec.centroids
        pull = [c[i] + rec.positions[j] - c[j] for j in nbrs]
        target = (0.5 * np.sum(pull, axis=0) + c[i]) / (0.5 * len(nbrs) + 1.0)
        if np.max(sc.region.A @ target - sc.region.b) > 0.0:
            out.add(rec.ids[i])
    return out


def test_lqr_far_offset_report() -> None:
    """Sec. 8: with > 7 m offsets LQR's neighbour coupling drags a robot out of S and
    DRHCC stays in; with < 7 m offsets neither leaves. left_region is the count of
    robot-steps outside S that the record itself shows, and the robots that left are
    those whose first tracking target was outside S."""
    for name, far in [("paper-lqr-3-far", True), ("paper-lqr-3-near", False)]:
        drhcc = _run(name)
        lqr = _run(name, controller="lqr")
        assert lqr.converged and drhcc.converged
        assert drhcc.left_region == 0 and _robot_steps_outside(drhcc) == (0, set())
        count, robots = _robot_steps_outside(lqr)
        assert lqr.left_region == count
        assert robots == _dragged_out(lqr)
        assert (count > 0) == far, (name, count, robots)


@pytest.mark.parametrize("controller", ["crhcc", "lloyd", "lqr"])
def test_other_controllers_converge_on_the_gaussian_scenario(controller: str) -> None:
    """The baselines reach the same kind of CVT: residual below tolerance."""
    res = _run("paper-gaussian-20", controller=controller)
    assert res.converged and res.steps[-1].residual < _tol(res)


def test_distributed_and_centralised_reach_similar_cost() -> None:
    """DRHCC's final J is within 2 % of CRHCC's on the Gaussian scenario."""
    d = _run("paper-gaussian-20")
    c = _run("paper-gaussian-20", controller="crhcc")
    assert d.steps[-1].J == pytest.approx(c.steps[-1].J, rel=0.02)


@pytest.mark.parametrize("name", [n for n, _ in bundled_scenarios()])
@pytest.mark.parametrize("controller", ["drhcc", "crhcc", "lloyd", "lqr"])
def test_every_bundled_scenario_runs_briefly(name: str, controller: str) -> None:
    """Each bundled scenario runs a few updates with each controller, finite throughout
    (one update for the 1000-robot swarm: crhcc's single QP over every robot there costs
    about 25 s an update)."""
    sc = load_scenario(name, controller=controller)
    sc = replace(sc, duration=(1 if len(sc.ids) > 500 else 5) * sc.params.h_c)
    res = run_local(sc)
    assert len(res.steps) >= 2
    assert all(np.all(np.isfinite(s.positions)) and math.isfinite(s.J) for s in res.steps)
