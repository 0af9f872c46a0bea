"""``drhcc bench realtime``: robots on their own clocks, against lockstep, in one run.

Table 1: n = 20 (paper-gaussian-20), 100 and 1000 (swarm-1000's density at that size),
each robot on its own timer in 20 agent processes, at the speeds given: the control
rate achieved [Hz of sim time], the plan latency and the neighbours' data ages [ms of
sim time], the ticks kept and the speed achieved; then the sim time to converge and J
at the end, beside the in-process lockstep run of the same scenario (its time to
converge, and its J at the real-time run's last sim time).

Table 2: n = 20 with every agent link delayed 0, 10, 50, 100 and 300 ms (jitter half
the mean) of wall time: the time to converge and the final J, for compatibility bounds
delta = h_c^2 kappa from none (kappa = inf) to 1 mm, the paper's knob for trusting the
trajectory a robot announced.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from faults.plan import FaultPlan, plan_from_table
from sim.bench.common import scratch, swarm_at_scale, table
from sim.record.outputs import KEPT_UP
from sim.world.local import run_local
from sim.world.records import RunResult
from sim.world.scenario import Scenario, load_scenario, scenario_from_table

#: (robots, sim duration [s], speeds [sim s / wall s]) of table 1; --quick: the first
#: speed of each and a third of the duration
SIZES: tuple[tuple[int, float, tuple[float, ...]], ...] = (
    (20, 3.0, (0.5, 0.25, 0.1)),
    (100, 0.6, (0.1, 0.05, 0.025)),
    (1000, 0.1, (0.01, 0.005, 0.002)),
)
#: [s] of wall time, table 2: the sweep asked for, and 300 ms, 3 ticks of sim time at
#: SWEEP_SPEED
DELAYS = (0.0, 0.01, 0.05, 0.1, 0.3)
KAPPAS = (float("inf"), 1000.0, 100.0, 10.0)  # [1/s^2], table 2
SWEEP_SPEED = 0.1  # [sim s / wall s] of table 2: the speed 20 robots keep up with here
PROCESSES = 20


def _scenario(n: int, duration: float) -> Scenario:
    sc = load_scenario("paper-gaussian-20") if n == 20 else swarm_at_scale(n)
    return replace(sc, duration=duration)


def _run(sc: Scenario, speed: float, root: Path | None, plan: FaultPlan | None = None) -> RunResult:
    from sim.launch.launcher import Launch, run_zenoh
    from sim.node.config import SimConfig

    config = SimConfig(sc, clock="realtime", speed=speed)
    with scratch("drhcc-bench-rt-", root) as out:
        return run_zenoh(config, Launch(out, max_processes=PROCESSES, faults=plan))


def _converged_at(res: RunResult) -> float | None:
    """[s] the sim time a run converged at (None: it did not)."""
    return res.steps[-1].t if res.converged else None


def _lockstep_j_at(local: RunResult, t: float) -> float:
    """J of the in-process run at sim time t [s] (its last update if it ended before)."""
    before = [s for s in local.steps if s.t <= t + 1e-9]
    return (before[-1] if before else local.steps[0]).J


def _clock_row(n: int, speed: float, res: RunResult, local: RunResult) -> list[Any]:
    rt = res.realtime
    return [
        n,
        speed,
        rt["speed_achieved"],
        rt["control_rate_hz"]["median"],
        rt["control_rate_hz"]["min"],
        rt["plan_latency_ms"]["median"],
        rt["plan_latency_ms"]["p99"],
        rt["neighbour_age_ms"]["median"],
        rt["neighbour_age_ms"]["p99"],
        f"{100 * rt['ticks_kept']:.1f}" if rt["ticks_kept"] is not None else "-",
        _converged_at(res) or "-",
        _converged_at(local) or "-",
        res.steps[-1].J,
        _lockstep_j_at(local, res.steps[-1].t),
    ]


CLOCK_HEADERS = (
    "robots",
    "speed",
    "achieved",
    "rate [Hz] median",
    "rate [Hz] min",
    "latency [ms] median",
    "latency [ms] p99",
    "age [ms] median",
    "age [ms] p99",
    "ticks kept [%]",
    "converged at [s]",
    "lockstep converged at [s]",
    "final J",
    "lockstep J then",
)


def _kept_up(rows: Sequence[Sequence[Any]]) -> str:
    """For each size, the fastest speed that kept at least KEPT_UP of its ticks."""
    lines = []
    for n in dict.fromkeys(r[0] for r in rows):
        kept = [r[1] for r in rows if r[0] == n and r[9] != "-" and float(r[9]) >= 100 * KEPT_UP]
        best = f"speed {max(kept):g}" if kept else "none of the speeds run"
        lines.append(f"- {n} robots keep {100 * KEPT_UP:.0f} % of their ticks at: {best}")
    return "\n".join(lines)


def _delay_plan(mean: float) -> FaultPlan | None:
    if mean <= 0:
        return None
    event = {"t": 0.0, "kind": "delay", "mean": mean, "jitter": mean / 2}
    return plan_from_table({"name": "delay", "events": [event]}, "delay")


def _with_kappa(sc: Scenario, kappa: float) -> Scenario:
    tab = copy.deepcopy(sc.table)
    tab["controller"]["kappa"] = kappa
    return scenario_from_table(tab, f"{sc.name}.toml")


def bench_realtime(quick: bool = False, out_root: Path | None = None) -> str:
    """Both tables (see the module docstring), as text."""
    rows = []
    for n, duration, speeds in SIZES:
        sc = _scenario(n, duration / 3 if quick else duration)
        local = run_local(sc)
        for speed in speeds[:1] if quick else speeds:
            rows.append(_clock_row(n, speed, _run(sc, speed, out_root), local))
    delay_rows = []
    base = load_scenario("paper-gaussian-20")
    for kappa in KAPPAS[:2] if quick else KAPPAS:
        sc = _with_kappa(base, kappa)
        for mean in DELAYS[::3] if quick else DELAYS:
            res = _run(sc, SWEEP_SPEED, out_root, _delay_plan(mean))
            rt = res.realtime
            delay_rows.append(
                [
                    kappa,
                    sc.params.delta,
                    mean * 1e3,
                    rt["neighbour_age_ms"]["p99"],
                    _converged_at(res) or "-",
                    res.steps[-1].J,
                    res.fallbacks,
                ]
            )
    delays = table(
        [
            "kappa [1/s^2]",
            "delta [m]",
            "delay [ms] (wall)",
            "age [ms] p99",
            "converged at [s]",
            "final J",
            "fallbacks",
        ],
        delay_rows,
    )
    return (
        f"Each robot on its own timer, {PROCESSES} agent processes; rates, latencies and "
        "ages in sim time:\n\n"
        f"{table(CLOCK_HEADERS, rows)}\n\n{_kept_up(rows)}\n\n"
        f"paper-gaussian-20 at speed {SWEEP_SPEED} with every agent link delayed (jitter "
        f"half the mean; a wall delay d is d x {SWEEP_SPEED} of sim time):\n\n{delays}"
    )
