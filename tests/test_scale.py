"""Neighbourhood-scoped traffic over a real Zenoh router: every agent hears only the tiles
its cell can depend on, and still cuts exactly the simulator's cells, step by step, and
the true cells, as an independent reference (tests/test_independent_cvt.py) makes them."""

from __future__ import annotations

import copy
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from agents.net import protocol
from sim.launch.launcher import Launch, run_zenoh
from sim.node.config import SimConfig, tile_grid
from sim.record.recording import read_messages
from sim.world.local import run_local
from sim.world.records import RunResult
from sim.world.scenario import Scenario, load_scenario, scenario_from_table
from tests.test_independent_cvt import (
    diameter,
    neighbour_bounds,
    references,
    region_polygon,
    voronoi_cells,
)


def _steps(sc: Scenario, updates: int) -> Scenario:
    """The scenario for exactly ``updates`` updates (no early stop)."""
    return replace(sc, duration=updates * sc.params.h_c, residual_tol=1e-12)


def _corner_swarm(n: int) -> Scenario:
    """n robots that all start in the lower-left metre of [0,10]^2 and spread out over
    many tiles (fast robots: up to 0.1 m per update)."""
    table = copy.deepcopy(load_scenario("swarm-200").table)
    rng = np.random.default_rng(5)
    table["name"] = f"corner-{n}"
    table["density"] = {"kind": "uniform"}
    table["robots"] = {"positions": rng.uniform(0.05, 1.0, (n, 2)).tolist()}
    table["controller"]["u_max"] = 5.0
    table["timing"]["dt"] = 0.02
    return scenario_from_table(table, f"corner-{n}")


def _agent_centroids(mcap: Path) -> dict[tuple[int, int], dict]:
    """(k, robot) -> the centroid message the robot's agent published at step k."""
    msgs, complete = read_messages(mcap)
    assert complete
    out = {}
    for m in msgs:
        parsed = protocol.parse_key("default", m.topic)
        if parsed is not None and parsed[0] == "centroid" and parsed[1] is not None:
            for msg in protocol.decode_batch("centroid", m.data, parsed[1]):
                out[(msg["k"], msg["id"])] = msg
    return out


def _mismatches(sc: Scenario, net: RunResult, reports: dict[tuple[int, int], dict]) -> dict:
    """Per kind, the robot-steps where an agent's neighbour set or centroid differs from
    the simulator's, or from the independent reference of tests/test_independent_cvt.py
    (GEOS's Voronoi cells of the true positions in S, their centroids in closed form):
    the neighbours are every robot whose cell shares an edge with the agent's (give or
    take the edges too short for rounding to tell), and the centroid is the reference's to
    the product's accuracy (docs/algorithm.md section 2) plus the reference's own bound."""
    counts = {"missing": 0, "inexact": 0, "neighbours": 0, "centroid": 0, "reference": 0}
    s = region_polygon(sc.table)
    diam = diameter(s)
    uniform = sc.table["density"]["kind"] == "uniform"
    accuracy = (1e-12 if uniform else 1e-6) * diam
    for step in net.steps[:-1]:
        cells = voronoi_cells(s, step.positions)
        refs = references(cells, sc.table["density"])
        sure, unsure = neighbour_bounds(cells, diam)
        must: dict[int, set[int]] = {rid: set() for rid in step.ids}
        may: dict[int, set[int]] = {rid: set() for rid in step.ids}
        for pairs, into in ((sure, must), (sure | unsure, may)):
            for i, j in map(tuple, pairs):
                into[step.ids[i]].add(step.ids[j])
                into[step.ids[j]].add(step.ids[i])
        for i, rid in enumerate(step.ids):
            msg = reports.get((step.k, rid))
            if msg is None:
                counts["missing"] += 1
                continue
            counts["inexact"] += msg.get("exact") is not True
            counts["neighbours"] += tuple(msg["neighbours"]) != step.neighbours[i]
            counts["centroid"] += not np.array_equal(np.array(msg["c"]), step.centroids[i])
            said = set(msg["neighbours"])
            off = float(np.linalg.norm(np.array(msg["c"]) - refs.centroid[i]))
            bound = accuracy + float(refs.centroid_error[i])
            counts["reference"] += not must[rid] <= said <= may[rid] or off > bound
    return counts


CASES = {
    "gaussian-20": (lambda: load_scenario("paper-gaussian-20"), 60),
    "swarm-1000": (lambda: load_scenario("swarm-1000"), 10),
    "corner-60": (lambda: _corner_swarm(60), 80),
}


@pytest.mark.parametrize("case", list(CASES))
def test_every_agent_cuts_the_simulators_cell_on_every_step(case: str, tmp_path: Path) -> None:
    """Fault-free lockstep with 20 agent processes, up to 1000 robots at the default
    step timeout: no agent's neighbour set or centroid differs from the simulator's, on any
    step, and the trajectory equals the in-process run to the bit; each process received
    a share of the swarm's samples, not all."""
    make, updates = CASES[case]
    sc = _steps(make(), updates)
    # default options: lockstep waits for liveness, so a loaded machine is slow, not
    # inexact. The first steps of 1000 robots saturate the 2 cores for seconds, and a
    # link's 1 s lease then lapses now and then: the robots' tokens vanish for a moment,
    # and the step waits for them to come back (docs/reliability.md, "Lease lapses")
    net = run_zenoh(SimConfig(sc), Launch(tmp_path))
    local = run_local(sc)
    assert net.exact and net.missed == 0 and net.stale == 0 and net.inexact == 0
    assert len(net.steps) == len(local.steps)
    for a, b in zip(net.steps, local.steps, strict=True):
        assert np.array_equal(a.positions, b.positions), f"step {a.k} differs"
    counts = _mismatches(sc, net, _agent_centroids(tmp_path / "run.mcap"))
    assert counts == dict.fromkeys(counts, 0), counts
    rx = net.received_per_robot_step
    n = len(sc.ids)
    # all-to-all would be 2 n per robot and step (positions and centroids of everyone)
    assert 0 < rx["median"] and (n < 100 or rx["max"] < 0.5 * 2 * n), rx
    if case.startswith("corner"):
        grid = tile_grid(sc)
        tiles = {grid.index(p) for s in net.steps for p in s.positions}
        assert len(tiles) >= grid.nx * grid.ny // 3, "the swarm did not sweep across tiles"
