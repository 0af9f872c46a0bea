"""Bodies in real time (docs/algorithm.md, "Bodies in real time"): the packed start over
Zenoh, every robot on its own clock, with and without a delay on every agent link, keeps
every pair 2 r apart at every tick: DRHCC, and LQR (scaled into the same rows; Lloyd's
runs are in ``drhcc bench bodies``). Checked from the recording's positions, pair by
pair, not from the simulator's own count alone."""

from __future__ import annotations

import copy
from itertools import combinations
from pathlib import Path

import numpy as np
import pytest

from faults.plan import plan_from_table
from sim.launch.launcher import Launch, run_zenoh
from sim.node.config import SimConfig
from sim.record.recording import read_messages
from sim.world.scenario import load_scenario, scenario_from_table

SPEED = 0.1  # [sim s / wall s]: the speed this machine keeps up with at 30 robots
DURATION = 1.0  # [s] of sim time
#: every agent link delayed 20 ms +- 10 ms of wall time
DELAY = {"t": 0.0, "kind": "delay", "mean": 0.02, "jitter": 0.01}


def _closest_pairs(out: Path) -> tuple[int, float, int]:
    """From run.mcap: the ticks recorded, the smallest distance between two centres
    over all of them [m] (every pair, no k-d tree), and the pairs closer than 2 r."""
    msgs, _ = read_messages(out / "run.mcap")
    ticks, closest, close = 0, np.inf, 0
    for m in msgs:
        if not m.topic.endswith("world/positions"):
            continue
        pos = np.array(m.decode()["positions"])
        ticks += 1
        for i, j in combinations(range(len(pos)), 2):
            d = float(np.hypot(*(pos[i] - pos[j])))
            closest = min(closest, d)
            close += d < 0.06 * (1 - 1e-9)
    return ticks, closest, close


@pytest.mark.parametrize(("kind", "delayed"), [("drhcc", False), ("drhcc", True), ("lqr", True)])
def test_the_packed_start_in_real_time_never_collides(
    kind: str, delayed: bool, tmp_path: Path
) -> None:
    """30 robots of 3 cm packed 7.5 cm apart, on their own clocks at speed 0.1: no two
    centres ever closer than 2 r in any recorded tick (the simulator's count agrees),
    and the swarm moves towards its density (J falls)."""
    table = copy.deepcopy(load_scenario("packed-corner-30").table)
    table["controller"]["kind"] = kind
    table["timing"]["duration"] = DURATION
    sc = scenario_from_table(table, "packed-corner-30.toml")
    plan = plan_from_table({"name": "delay", "events": [DELAY]}, "delay") if delayed else None
    out = tmp_path / "out"
    res = run_zenoh(SimConfig(sc, clock="realtime", speed=SPEED), Launch(out, faults=plan))
    ticks, closest, close = _closest_pairs(out)
    assert ticks == len(res.steps) > 50
    assert close == 0 and res.collisions == 0, (closest, res.realtime)
    assert closest >= 0.06 * (1 - 1e-9) and res.min_separation == pytest.approx(closest)
    assert res.steps[-1].J < res.steps[0].J
    if delayed:
        assert res.link.get("delay", 0) > 0
