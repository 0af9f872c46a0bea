"""``drhcc bench net``: the networked swarm against in-process, in the same run: rates,
CPU per robot-step, samples and bytes per robot-step, exactness; plain and secure.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agents.net.tls import SecureDir
from sim.bench.common import fixed_steps, median_period, scratch, step_period, swarm_at_scale, table
from sim.bench.cpu import CpuMeter
from sim.node.config import DEFAULT_STEP_TIMEOUT
from sim.world.local import run_local
from sim.world.records import RunResult
from sim.world.scenario import Scenario

#: (robots, agent processes, updates, step timeout [s]) of ``drhcc bench net``; --quick
#: takes a fifth of the updates. Every size runs with the default step timeout: lockstep
#: waits for liveness, so a slow step is slow, not inexact (the ``exact`` column). The
#: second row packs the 20 robots into 4 processes (``drhcc run --max-processes 4``): what
#: a process costs, beside what a robot does
NET_SIZES = (
    (20, 20, 150, DEFAULT_STEP_TIMEOUT),
    (20, 4, 150, DEFAULT_STEP_TIMEOUT),
    (100, 20, 100, DEFAULT_STEP_TIMEOUT),
    (1000, 20, 20, DEFAULT_STEP_TIMEOUT),
)


def _keys_for(sc: Scenario, procs: int, root: Path) -> SecureDir:
    """A secure directory with one agent identity per process of a plain run of sc with
    ``procs`` processes, so that both runs group the robots alike."""
    from sim.launch.keys import make_keys
    from sim.launch.launcher import agent_groups

    groups = agent_groups(sc.ids, sc.positions, procs)
    make_keys(root, sc.ids, [f"p{i}={','.join(map(str, g))}" for i, g in enumerate(groups)])
    return SecureDir.load(root)


@dataclass(frozen=True)
class _SizeRuns:
    """The runs of one size of ``drhcc bench net``: ``robots`` robots in ``procs`` agent
    processes with step deadline ``deadline`` [s]; the in-process run, the plain
    networked one and the secure one, with the CPU the first two took."""

    robots: int
    procs: int
    deadline: float
    local: RunResult
    local_cpu: CpuMeter
    net: RunResult
    net_cpu: CpuMeter
    secure: RunResult

    @property
    def rate(self) -> float:
        """The plain networked run's rate [steps/s]: 1 / its median step period."""
        return 1.0 / median_period(self.net)


def bench_net(
    sizes: Sequence[tuple[int, int, int, float]] = NET_SIZES,
    quick: bool = False,
    out_root: Path | None = None,
) -> str:
    """Lockstep rate over Zenoh beside the in-process rate of the same scenario (same
    run), what each robot's process receives, and where a step's time goes. The swarm
    keeps swarm-1000's density at every size (swarm_at_scale).

    sizes: (robots, agent processes, updates, step deadline [s]). A step's period is its
    wall time plus the recording after it. Returns the tables as text.
    """
    rate_rows: list[list[Any]] = []
    phase_rows: list[list[Any]] = []
    secure_rows: list[list[Any]] = []
    for n, procs, updates, deadline in sizes:
        runs = _run_size(n, procs, updates, deadline, quick, out_root)
        rate_rows.append(_rate_row(runs))
        secure_rows.append(_secure_row(runs))
        phase_rows.extend(_phase_rows(runs))
    return _report(rate_rows, phase_rows, secure_rows)


def _run_size(
    n: int, procs: int, updates: int, deadline: float, quick: bool, out_root: Path | None
) -> _SizeRuns:
    """Run one size: ``n`` robots for ``updates`` updates (a fifth, at least 6, if
    ``quick``) over Zenoh in ``procs`` agent processes with step deadline ``deadline``
    [s], plain and then secure, beside at most 10 of its updates in process."""
    from sim.launch.launcher import Launch, run_zenoh
    from sim.node.config import SimConfig

    updates = max(updates // 5, 6) if quick else updates
    sc = fixed_steps(swarm_at_scale(n), updates)
    local_cpu = CpuMeter()
    local = run_local(fixed_steps(sc, min(updates, 10)), on_step=local_cpu.on_step)
    net_cpu = CpuMeter()
    with scratch(f"bench-net-{n}-", out_root) as out:
        net = run_zenoh(
            SimConfig(sc, step_timeout=deadline),
            Launch(
                out, max_processes=procs, on_started=net_cpu.on_started, on_step=net_cpu.on_step
            ),
        )
        secure_dir = _keys_for(sc, procs, out / "keys")
        secure = run_zenoh(
            SimConfig(sc, step_timeout=deadline), Launch(out / "secure", secure=secure_dir)
        )
    return _SizeRuns(n, procs, deadline, local, local_cpu, net, net_cpu, secure)


def _rate_row(runs: _SizeRuns) -> list[Any]:
    """The ``_RATE_COLUMNS`` of one size: rates, samples and bytes received, the
    simulator's own and recording times [ms/step], CPU per robot-step, exactness."""
    n, net = runs.robots, runs.net
    mid = net.steps[1:-1]
    own = np.array([s.runner.own_wall for s in mid])
    record = np.array([s.runner.record_wall for s in mid])
    record_cpu = np.array([s.runner.record_cpu for s in mid])
    period = np.array([step_period(s) for s in mid])
    own_cpu = np.array([s.runner.cpu for s in mid])
    rx = net.received_per_robot_step
    rate = runs.rate
    local_walls = np.array([s.wall for s in runs.local.steps[1:-1]])
    local_rate = 1.0 / float(np.median(local_walls))
    cpu, cpu_local = runs.net_cpu.per_robot_step(n), runs.local_cpu.per_robot_step(n)
    return [
        n,
        runs.procs,
        runs.deadline,
        rate,
        local_rate,
        rate / local_rate,
        rx.get("median", math.nan),
        rx.get("max", math.nan),
        rx.get("bytes_median", math.nan),
        float(np.median(own)) * 1e3,
        float(np.median(own_cpu)) * 1e3,
        float(np.median(record)) * 1e3,
        float(np.median(record_cpu)) * 1e3,
        float(np.median(record / period)),
        cpu * 1e3,
        cpu_local * 1e3,
        cpu / cpu_local,
        net.missed,
        net.stale,
        net.exact,
    ]


def _secure_row(runs: _SizeRuns) -> list[Any]:
    """The ``_SECURE_COLUMNS`` of one size: the secure run's rate beside the plain one's."""
    secure_rate = 1.0 / median_period(runs.secure)
    return [
        runs.robots,
        runs.procs,
        runs.deadline,
        runs.rate,
        secure_rate,
        secure_rate / runs.rate,
        runs.secure.missed,
    ]


def _phase_rows(runs: _SizeRuns) -> list[list[Any]]:
    """The ``_PHASE_COLUMNS`` of one size, a row per phase by name: its median and 90th
    percentile per step [ms], the simulator's as they are, an agent's over the robots."""
    n = runs.robots
    named = [{**s.timings, **s.runner.named()} for s in runs.net.steps[1:-1]]
    rows = []
    for key in sorted({k for p in named for k in p}):
        vals = np.array([p.get(key, 0.0) for p in named])
        per = 1 if key.startswith("sim") else n
        rows.append(
            [
                n,
                runs.deadline,
                key,
                "sim" if per == 1 else "agent (mean over robots)",
                float(np.median(vals)) / per * 1e3,
                float(np.percentile(vals, 90)) / per * 1e3,
            ]
        )
    return rows


_RATE_COLUMNS = (
    "robots",
    "agent processes",
    "deadline [s]",
    "steps/s (median)",
    "in-process steps/s",
    "ratio",
    "samples rx/robot/step (median)",
    "max",
    "bytes rx/robot/step (median)",
    "sim own [ms/step]",
    "sim own CPU [ms/step]",
    "sim record [ms/step]",
    "sim record CPU [ms/step]",
    "record share",
    "CPU/robot-step [ms]",
    "in-process CPU/robot-step [ms]",
    "CPU ratio",
    "missed",
    "stale waits",
    "exact",
)
_SECURE_COLUMNS = (
    "robots",
    "agent processes",
    "deadline [s]",
    "plain steps/s",
    "secure steps/s",
    "secure/plain",
    "secure missed",
)
_PHASE_COLUMNS = ("robots", "deadline [s]", "phase", "who", "median [ms]", "p90 [ms]")


def _report(
    rate_rows: list[list[Any]], phase_rows: list[list[Any]], secure_rows: list[list[Any]]
) -> str:
    """The three tables as text, secure against plain first, each with what it shows."""
    return (
        "Secure (mutual TLS, one certificate per agent process, the router's access "
        "control) against plain TCP, back to back:\n\n"
        + table(_SECURE_COLUMNS, secure_rows)
        + "\n\n"
        + table(_RATE_COLUMNS, rate_rows)
        + "\n\nsim own = sim_publish + sim_cells + sim_handle + sim_finish"
        + " less the raw samples they record, wall time; sim own CPU: the CPU time of its "
        + "thread in those phases (its waits take none), recording excluded, without the "
        + "time the agent processes sharing the two cores take from it; sim record: the "
        + "raw samples and the update written to run.mcap (wall and CPU time), record "
        + "share: its wall time's part of the step's period; CPU/robot-step: user plus "
        + "system time of every process of the run (the simulator with its router, every "
        + "agent), from its third update to its last, over updates x robots, beside the "
        + "same for the in-process run (sim/bench/cpu.py). "
        + "Phase split per step (agent phases are each robot's own wall time):\n\n"
        + table(_PHASE_COLUMNS, phase_rows)
    )
