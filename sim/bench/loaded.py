"""``drhcc bench loaded``: 1000 robots over Zenoh at default options beside busy loops,
run after run: is each exact, and bit-equal to the in-process run?

A busy loop is a ``python -c 'while True: pass'`` process of its own, started before the
runs and killed after them (by PID, also on Ctrl-C). It takes a core's share from the
simulator, its router and the agents, as other work on a shared machine does.
"""

from __future__ import annotations

import subprocess
import sys
import time
from typing import Any

import numpy as np

from sim.bench.common import fixed_steps, scratch, table
from sim.world.records import RunResult
from sim.world.scenario import load_scenario

RUNS, QUICK_RUNS = 10, 3
BUSY_LOOPS = 2
UPDATES = 10

_COLUMNS = (
    "run",
    "exact",
    "missed plans",
    "robots at the end",
    "bit-equal",
    "max |dp| [m]",
    "wall [s]",
)


def _row(i: int, net: RunResult, local: RunResult, wall: float) -> list[Any]:
    """One run's row: its exactness, missed plans, and how far it is from in-process."""
    pairs = list(zip(net.steps, local.steps, strict=False))
    same_shape = len(net.steps) == len(local.steps) and all(
        a.positions.shape == b.positions.shape for a, b in pairs
    )
    equal = same_shape and all(np.array_equal(a.positions, b.positions) for a, b in pairs)
    dp = (
        max(float(np.abs(a.positions - b.positions).max()) for a, b in pairs)
        if same_shape
        else float("nan")  # robots left the world: not comparable robot by robot
    )
    return [i, net.exact, net.missed, len(net.steps[-1].ids), equal, dp, wall]


def bench_loaded(quick: bool = False, runs: int | None = None, loops: int = BUSY_LOOPS) -> str:
    """``runs`` runs (RUNS, or QUICK_RUNS if ``quick``) of swarm-1000 for UPDATES updates
    over Zenoh, default options, beside ``loops`` busy loops; the table as text."""
    from sim.launch.launcher import Launch, run_zenoh
    from sim.node.config import SimConfig
    from sim.world.local import run_local

    runs = runs if runs is not None else QUICK_RUNS if quick else RUNS
    sc = fixed_steps(load_scenario("swarm-1000"), UPDATES)
    local = run_local(sc)
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(loops)]
    rows = []
    try:
        for i in range(1, runs + 1):
            t0 = time.monotonic()
            with scratch("bench-loaded-") as out:
                net = run_zenoh(SimConfig(sc), Launch(out))
            rows.append(_row(i, net, local, time.monotonic() - t0))
    finally:
        for proc in busy:
            proc.kill()
            proc.wait()
    kept = sum(1 for r in rows if r[1] and r[4])
    return (
        table(_COLUMNS, rows)
        + f"\n\n{kept} of {len(rows)} runs exact and bit-equal to the in-process run, "
        + f"beside {loops} busy loops"
    )
