"""Robots with bodies: the buffered Voronoi cell keeps robots of radius r at least 2 r
apart (agents/control/bodies.py), every controller keeps to it, the simulator counts collisions
independently, and a scenario with bodies is checked before it runs."""

from __future__ import annotations

import copy
import json
from dataclasses import replace
from itertools import combinations
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from agents.control.bodies import buffered_cell, buffered_rows, project, scaled_into
from agents.control.controllers import RobotView, make_controller
from agents.control.params import ControllerParams
from agents.control.problem import rollout
from agents.geometry.density import density_from_table
from agents.geometry.region import ConvexRegion
from agents.geometry.voronoi import all_cell_metrics, all_cells
from faults.plan import plan_from_table
from sim.cli.main import main
from sim.launch.launcher import Launch, run_zenoh
from sim.node.config import SimConfig
from sim.record.outputs import summary_dict, summary_table, write_mcap
from sim.record.recording import read_messages
from sim.record.replay import load_recording
from sim.world.local import run_local
from sim.world.membership import Membership
from sim.world.records import RunResult
from sim.world.scenario import ScenarioError, load_scenario, random_positions, scenario_from_table

RADIUS = 0.03  # [m]
PACKED = "packed-corner-30"
#: a density away from the packed robots: every one of them is pulled towards the others
PULL = {"kind": "gaussian", "center": [0.9, 0.9], "std": 0.2}


def _cells_and_rows(
    seed: int, n: int = 25
) -> tuple[ConvexRegion, np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
    region = ConvexRegion.box(0.0, 0.0, 1.0, 1.0)
    pos = random_positions(region, n, seed, 2 * RADIUS)
    cells = all_cells(region, list(range(n)), pos)
    rows = [buffered_rows(pos[i], pos[list(c.neighbours)], RADIUS) for i, c in enumerate(cells)]
    return region, pos, rows


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_buffered_cells_of_neighbours_alone_are_2r_apart(seed: int) -> None:
    """Built from the Voronoi neighbours only, any two robots' buffered cells are at least
    2 r apart: points drawn in them never come closer (docs/algorithm.md, "Bodies"); each
    robot's own position lies in its cell."""
    region, pos, rows = _cells_and_rows(seed)
    rng = np.random.default_rng(seed)
    polys = [buffered_cell(region, r) for r in rows]
    samples = []
    for i, poly in enumerate(polys):
        a, b = rows[i]
        assert np.all(a @ pos[i] <= b + 1e-12)  # standing still is in the cell
        w = rng.dirichlet(np.ones(len(poly)), size=200)  # points of the convex polygon
        samples.append(np.vstack([w @ poly, poly]))
    closest = min(
        float(np.min(np.linalg.norm(samples[i][:, None] - samples[j][None], axis=2)))
        for i, j in combinations(range(len(pos)), 2)
    )
    assert closest >= 2 * RADIUS * (1 - 1e-9)


def test_a_scaled_plan_stays_in_the_cell_and_a_projection_is_the_nearest_point() -> None:
    """``scaled_into`` shortens a plan that would leave the cell until every predicted
    position is in it, and leaves one inside alone; ``project`` gives the cell's nearest
    point (checked against a fine sampling of the cell's boundary)."""
    region, pos, rows = _cells_and_rows(5)
    rng = np.random.default_rng(5)
    for i in range(len(pos)):
        plan = rng.uniform(-1.0, 1.0, (10, 2))
        safe = scaled_into(pos[i], plan, 0.05, rows[i])
        a, b = rows[i]
        assert np.all(rollout(pos[i], safe, 0.05) @ a.T <= b + 1e-12)
        tiny = plan * 1e-9
        assert np.array_equal(scaled_into(pos[i], tiny, 0.05, rows[i]), tiny)
        poly = buffered_cell(region, rows[i])
        target = rng.uniform(-0.5, 1.5, 2)
        near = project(target, poly)
        edges = [
            poly[k] + s * (poly[(k + 1) % len(poly)] - poly[k])
            for k in range(len(poly))
            for s in np.linspace(0.0, 1.0, 400)
        ]
        inside = np.all(a @ target <= b) and region.contains(target, tol=0.0)
        best = 0.0 if inside else min(float(np.linalg.norm(target - e)) for e in edges)
        assert np.linalg.norm(target - near) <= best + 1e-6
        # the projection is a point of the cell: its rows and S (a project that returns
        # its input passes the distance check above for a target inside, never this)
        assert np.all(a @ near <= b + 1e-12) and region.contains(near, tol=1e-12)
        assert inside or not np.array_equal(near, target)


@pytest.mark.parametrize("kind", ["drhcc", "lqr", "lloyd"])
def test_every_controller_keeps_its_plan_in_the_buffered_cell(kind: str) -> None:
    """One step of each per-robot controller, robots packed at 2.2 r and pulled towards a
    density past them: every input is in the box |u|_inf <= u_max (LQR's too, which is
    unconstrained without bodies) and every position the plan predicts is in S and in the
    robot's buffered cell (with safety none, some of lloyd's are not)."""
    region = ConvexRegion.box(0.0, 0.0, 1.0, 1.0)
    grid = np.array([[0.3 + 0.066 * i, 0.3 + 0.066 * j] for i in range(4) for j in range(4)])
    cells = all_cells(region, list(range(16)), grid)
    centroids = [m.centroid for m in all_cell_metrics(cells, density_from_table(PULL))]
    params = ControllerParams(kind=kind, radius=RADIUS, u_max=2.0, lloyd_gain=50.0)
    views = [RobotView(i, grid[i], centroids[i], None) for i in range(16)]
    for i, cell in enumerate(cells):
        nbrs = [views[j] for j in cell.neighbours]
        plan = make_controller(params, region).step(views[i], nbrs).plan
        a, b = buffered_rows(grid[i], grid[list(cell.neighbours)], RADIUS)
        predicted = rollout(grid[i], plan, params.dt)
        assert np.all(predicted @ a.T <= b + 1e-7), (kind, i)
        assert np.all(region.contains(predicted, tol=1e-9)), (kind, i)
        assert np.max(np.abs(plan)) <= params.u_max * (1 + 1e-6), (kind, i)
    unsafe = replace(params, kind="lloyd", safety="none")
    moves = [
        rollout(grid[i], make_controller(unsafe, region).step(views[i], []).plan, unsafe.dt)
        for i in range(16)
    ]
    assert any(
        np.any(
            m @ buffered_rows(grid[i], grid[list(c.neighbours)], RADIUS)[0].T
            > buffered_rows(grid[i], grid[list(c.neighbours)], RADIUS)[1] + 1e-7
        )
        for i, (m, c) in enumerate(zip(moves, cells, strict=True))
    )


def test_a_scaled_plan_stays_in_s() -> None:
    """With bodies, a robot 0.1 m from S's edge pulled to a density at the edge: every
    position Lloyd's scaled plan predicts is in S (the plan repeats its saturated input
    over the horizon, which would carry it 0.1 m past the edge)."""
    region = ConvexRegion.box(0.0, 0.0, 1.0, 1.0)
    starts = np.array([[0.9, 0.5], [0.5, 0.5]])
    edge = {"kind": "gaussian", "center": [0.99, 0.5], "std": 0.02}
    cells = all_cells(region, [0, 1], starts)
    centroids = [m.centroid for m in all_cell_metrics(cells, density_from_table(edge))]
    params = ControllerParams(kind="lloyd", radius=RADIUS, u_max=2.0, lloyd_gain=50.0)
    views = [RobotView(i, starts[i], centroids[i], None) for i in range(2)]
    plan = make_controller(params, region).step(views[0], [views[1]]).plan
    assert np.any(plan != 0.0)  # it moves towards the edge
    assert np.all(region.contains(rollout(starts[0], plan, params.dt), tol=1e-9))


def _pairs_closer(positions: np.ndarray, distance: float) -> int:
    """Every pair, the plain way: how many are closer than ``distance`` [m]."""
    d = np.linalg.norm(positions[:, None] - positions[None], axis=2)
    return int(np.sum(np.triu(d < distance, k=1)))


def test_a_packed_start_with_bodies_never_collides_and_without_does(tmp_path: Path) -> None:
    """30 robots of 3 cm packed 7.5 cm apart: with the buffered cells no update has a
    pair closer than 2 r and the swarm converges; with safety none the simulator counts
    collisions, as many as a pairwise count of the recorded positions finds, and not
    zero (so the check can fail)."""
    table = copy.deepcopy(load_scenario(PACKED).table)
    table["stop"]["residual_tol"] = 1e-2  # converged to 1 % of diam(S): 2.8 cm, about r
    safe = run_local(scenario_from_table(table, "packed.toml"))
    assert safe.converged and safe.collisions == 0
    assert safe.min_separation >= 2 * RADIUS * (1 - 1e-9)
    out = tmp_path / "unsafe"
    argv = ["run", PACKED, "--duration", "1.0", "--out", str(out), "--safety", "none"]
    assert main([*argv, "--transport", "local"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    msgs, _ = read_messages(out / "run.mcap")
    counted = sum(
        _pairs_closer(np.array(m.decode()["positions"]), 2 * RADIUS * (1 - 1e-9))
        for m in msgs
        if m.topic.endswith("world/positions")
    )
    assert summary["collisions"] == counted > 0
    assert summary["min_separation"] < 2 * RADIUS


def test_no_collision_is_counted_from_the_solvers_tolerance() -> None:
    """8 robots of 3 cm drawn to a narrow Gaussian with update_every = 3: PIQP meets the
    buffered rows to its feasibility tolerance, which put pairs 2e-10 m inside 2 r (22
    pair-samples counted as collisions); the plan scaled into the rows after the solve
    keeps every pair 2 r apart to rounding."""
    table = {
        "name": "narrow-8",
        "region": {"box": [0.0, 0.0, 1.0, 1.0]},
        "robots": {"count": 8, "seed": 5, "radius": RADIUS},
        "density": {"kind": "gaussian", "center": [0.5, 0.5], "std": 0.02},
        "controller": {"kind": "drhcc", "u_max": 1.0},
        "timing": {"dt": 0.01, "horizon": 10, "update_every": 3, "duration": 3.0},
    }
    res = run_local(scenario_from_table(table, "narrow-8.toml"))
    assert res.collisions == 0
    assert res.min_separation >= 2 * RADIUS * (1 - 1e-9)


def test_separation_is_measured_at_every_dt_sample_between_updates(tmp_path: Path) -> None:
    """With update_every = 3 and safety none, the pairs closer than 2 r are counted at
    every step of dt, not only at updates: the summary a replay recomputes equals a
    pairwise count over the positions rebuilt from the recording (each update's positions
    moved by its plans, one dt at a time), which finds more than the updates alone."""
    table = copy.deepcopy(load_scenario(PACKED).table)
    table["timing"] |= {"update_every": 3, "duration": 0.9}
    table["controller"]["safety"] = "none"
    out = tmp_path / "run.mcap"
    write_mcap(out, run_local(scenario_from_table(table, "packed-m3.toml")))
    replayed, _ = load_recording(out)  # the totals recomputed from the recording
    summary = summary_dict(replayed)
    msgs, _ = read_messages(out)
    by_kind: dict[str, dict[int, Any]] = {"positions": {}, "plans": {}}
    for m in msgs:
        kind = m.topic.rsplit("/", 1)[-1]
        if m.topic.split("/")[-2:-1] == ["world"] and kind in by_kind:
            msg = m.decode()
            by_kind[kind][msg["k"]] = np.array(msg[kind])
    distance, dt = 2 * RADIUS * (1 - 1e-9), float(table["timing"]["dt"])
    at_updates = inside = 0
    closest = np.inf
    for k, positions in by_kind["positions"].items():
        at_updates += _pairs_closer(positions, distance)
        closest = min(closest, _closest(positions))
        plans = by_kind["plans"].get(k)
        for step in range(2 if plans is not None else 0):
            positions = positions + dt * plans[:, step, :]
            inside += _pairs_closer(positions, distance)
            closest = min(closest, _closest(positions))
    assert inside > 0
    assert summary["collisions"] == at_updates + inside
    assert summary["min_separation"] == pytest.approx(closest, abs=1e-12)


def _closest(positions: np.ndarray) -> float:
    d = np.linalg.norm(positions[:, None] - positions[None], axis=2)
    return float(np.min(d[np.triu_indices(len(positions), k=1)]))


def test_bodies_that_keep_the_swarm_from_its_cvt_are_reported_as_a_deadlock() -> None:
    """Four robots of radius 0.3 in the unit square: their CVT (the quarters' centres,
    0.5 apart) is closer than 2 r, so each comes to rest 0.3 from the bisectors, short of
    its centroid. The run converges by the safe residual and says that every robot is
    blocked and the swarm deadlocked; with radius 0.2 the CVT fits and nothing is."""
    corners = [[0.15, 0.15], [0.85, 0.15], [0.15, 0.85], [0.85, 0.85]]
    table = {**_table(positions=corners, radius=0.3), "timing": {"duration": 2.0}}
    stuck = run_local(scenario_from_table(table, "stuck.toml"))
    assert stuck.converged and stuck.blocked == [0, 1, 2, 3] and stuck.deadlocked
    assert np.allclose(np.abs(stuck.steps[-1].positions - 0.5), 0.3, atol=0.01)
    summary = summary_dict(stuck)
    assert summary["deadlocked"] and summary["blocked"] == [0, 1, 2, 3]
    assert "4 (deadlocked" in summary_table(summary)
    table["robots"]["radius"] = 0.2
    free = run_local(scenario_from_table(table, "free.toml"))
    assert free.converged and free.blocked == [] and not free.deadlocked


def _table(**robots: object) -> dict[str, Any]:
    return {
        "region": {"box": [0.0, 0.0, 1.0, 1.0]},
        "density": {"kind": "uniform"},
        "robots": {"positions": [[0.2, 0.2], [0.3, 0.2]], **robots},
    }


def test_a_scenario_with_bodies_is_checked_before_it_runs() -> None:
    """Starts closer than 2 r, a radius too large for the region, a negative radius and an
    unknown safety are refused, each naming its key; radius 0 is points, as before."""
    with pytest.raises(ScenarioError, match=r"robots.positions\[0\] and robots.positions\[1\]"):
        scenario_from_table(_table(radius=0.06), "near.toml")
    with pytest.raises(ScenarioError, match="robots.radius: 0.6 m does not fit"):
        scenario_from_table(_table(radius=0.6), "big.toml")
    with pytest.raises(ScenarioError, match="robots.radius: must be >= 0"):
        scenario_from_table(_table(radius=-0.01), "negative.toml")
    bad = {**_table(radius=0.01), "controller": {"safety": "sometimes"}}
    with pytest.raises(ScenarioError, match="controller.safety: unknown safety"):
        scenario_from_table(bad, "safety.toml")
    points = scenario_from_table(_table(), "points.toml").params
    assert points.radius == 0.0 and not points.buffered
    assert scenario_from_table(_table(radius=0.01), "bodies.toml").params.buffered


def test_over_zenoh_bodies_keep_apart_exactly_as_in_one_process(tmp_path: Path) -> None:
    """The packed start over Zenoh (agent processes on a real router): no new message is
    needed for the buffered cells (each agent has its neighbours' positions of the step),
    so the run is exact, bit for bit the in-process trajectory, with no collision; and
    the in-process run of the same start converges with none (above)."""
    sc = load_scenario(PACKED, duration=0.3)
    net = run_zenoh(SimConfig(sc), Launch(tmp_path / "net", max_processes=4))
    local = run_local(sc)
    assert net.exact and net.collisions == 0 and net.fallbacks == 0
    assert np.array_equal(net.trajectory, local.trajectory)
    assert net.min_separation == local.min_separation >= 2 * RADIUS * (1 - 1e-9)


def test_compare_runs_each_controller_and_tabulates_its_own_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """drhcc compare writes one row per controller, each the numbers of that controller's
    own run of the scenario, and one overlay figure; an unknown controller exits 2."""
    out = tmp_path / "cmp"
    assert (
        main(["compare", "paper-lqr-3-far", "--controllers", "drhcc,lqr", "--out", str(out)]) == 0
    )
    rows = json.loads((out / "compare.json").read_text())
    assert [r["controller"] for r in rows] == ["drhcc", "lqr"]
    for row in rows:
        own = run_local(load_scenario("paper-lqr-3-far", controller=row["controller"]))
        assert row["steps"] == len(own.steps) - 1 and row["converged"] == own.converged
        assert row["final_J"] == own.steps[-1].J and row["left_region"] == own.left_region
        assert row["collisions"] == own.collisions == 0
    assert "| lqr |" in (out / "compare.md").read_text()
    assert (out / "compare.png").stat().st_size > 10_000
    capsys.readouterr()
    assert main(["compare", "paper-lqr-3-far", "--controllers", "x"]) == 2
    assert "--controllers: unknown x" in capsys.readouterr().err


def test_two_hundred_robots_with_bodies_keep_apart(tmp_path: Path) -> None:
    """200 robots of 3 cm packed 7.5 cm apart in a corner of [0,4]^2 (a jittered 20 x 10
    grid), pulled across S to a Gaussian, in one process: no pair ever closer than 2 r;
    the same start as points (safety none) has thousands of pair-samples of collision,
    so the check can fail."""
    rng = np.random.default_rng(3)
    grid = np.array([(0.1 + 0.075 * i, 0.1 + 0.075 * j) for j in range(10) for i in range(20)])
    table = copy.deepcopy(load_scenario("swarm-200").table)
    table["region"] = {"box": [0.0, 0.0, 4.0, 4.0]}
    table["robots"] = {"positions": (grid + rng.uniform(-0.005, 0.005, grid.shape)).tolist()}
    table["robots"]["radius"] = RADIUS
    table["density"] = {"kind": "gaussian", "center": [2.5, 2.5], "std": 0.8}
    table["timing"]["duration"] = 0.3
    runs = {}
    for safety in ("bvc", "none"):
        table["controller"]["safety"] = safety
        runs[safety] = run_local(scenario_from_table(table, "packed-200.toml"))
    assert len(runs["bvc"].ids) == 200 and runs["bvc"].collisions == 0
    assert runs["bvc"].min_separation >= 2 * RADIUS * (1 - 1e-9)
    assert runs["none"].collisions > 0 and runs["none"].min_separation < 2 * RADIUS


def test_a_robot_added_next_to_another_joins_without_a_collision(tmp_path: Path) -> None:
    """Over Zenoh, a robot added mid-run 2.25 r from a running one's start: it joins the
    world and no update has a pair closer than 2 r."""
    radius = 0.04
    table = {
        "region": {"box": [0.0, 0.0, 1.0, 1.0]},
        "density": {"kind": "gaussian", "center": [0.8, 0.8], "std": 0.2},
        "robots": {
            "radius": radius,
            "positions": [[0.2, 0.2], [0.4, 0.2], [0.2, 0.4], [0.6, 0.6], [0.3, 0.7]],
        },
        "timing": {"duration": 1.0},
    }
    near = 0.2 + 2.25 * radius * 0.7071
    add = {"t": 0.1, "kind": "add", "id": 5, "position": [near, near]}
    res = _over_zenoh(table, [add], tmp_path)
    assert [a["id"] for a in res.added] == [5] and 5 in res.ids
    assert res.collisions == 0 and res.min_separation >= 2 * radius * (1 - 1e-9)


def _over_zenoh(table: dict[str, Any], events: list[dict[str, Any]], tmp_path: Path) -> RunResult:
    """The scenario ``table`` over Zenoh with a fault plan of ``events``."""
    plan = plan_from_table({"name": "plan", "events": events}, "plan")
    sc = scenario_from_table(table, f"{tmp_path.name}.toml")
    return run_zenoh(SimConfig(sc), Launch(tmp_path / "out", faults=plan))


def test_a_robot_whose_spot_is_taken_joins_once_it_is_free() -> None:
    """A robot expected (or returning) where a body already is stays out of the world
    until that robot has moved 2 r away; points join at once, as before."""
    bodies = Membership.starting([0], [[0.5, 0.5]], radius=RADIUS)
    points = Membership.starting([0], [[0.5, 0.5]])
    for members in (bodies, points):
        members.token_alive(0, "1-a-host")
        members.expect_robot(1, np.array([0.5 + RADIUS, 0.5]))
        members.token_alive(1, "2-b-host")
    assert points.update(0.1)[0].id == 1 and 1 in points.world
    assert bodies.update(0.1) == [] and 1 not in bodies.world
    bodies.move([0], np.array([[0.5 - 1.1 * RADIUS, 0.5]]))  # 2.1 r away now
    assert [c.id for c in bodies.update(0.2)] == [1] and 1 in bodies.world


def test_a_partitioned_swarm_with_bodies_keeps_apart_and_heals(tmp_path: Path) -> None:
    """Ten robots of 3 cm in two packed rows, cut into a left and a right group that both
    head for the same Gaussian: each group hears only itself, yet with bodies no pair
    ever comes closer than 2 r (the robots it does not hear are kept away from by their
    tiles, or it holds still); after the heal the swarm goes on as one."""
    radius = 0.03
    positions = [[0.1 + 0.075 * i, 0.1 + 0.075 * j] for j in range(2) for i in range(5)]
    table = {
        "region": {"box": [0.0, 0.0, 2.0, 2.0]},
        "density": {"kind": "gaussian", "center": [1.4, 1.3], "std": 0.5},
        "robots": {"radius": radius, "positions": positions},
        "timing": {"duration": 0.8},
    }
    cut = {"t": 0.02, "kind": "partition", "groups": [[0, 1, 5, 6], [2, 3, 4, 7, 8, 9]]}
    res = _over_zenoh(table, [cut, {"t": 0.4, "kind": "heal"}], tmp_path)
    assert res.link.get("partition", 0) > 0 and len(res.ids) == 10
    assert res.collisions == 0 and res.min_separation >= 2 * radius * (1 - 1e-9)
    assert res.steps[-1].residual < res.steps[0].residual  # it went on covering
