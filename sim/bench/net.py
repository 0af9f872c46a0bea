"""``drhcc bench net``: the networked swarm against in-process, in the same run: rates,
CPU per robot-step, samples and bytes per robot-step, exactness; plain and secure.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from agents.net.tls import SecureDir
from sim.bench.common import fixed_steps, median_period, scratch, step_period, swarm_at_scale, table
from sim.bench.cpu import CpuMeter
from sim.node.config import DEFAULT_STEP_TIMEOUT
from sim.world.local import run_local
from sim.world.scenario import Scenario

#: (robots, agent processes, updates, step timeout [s]) of ``drhcc bench net``; --quick
#: takes a fifth of the updates. Every size runs with the default step timeout: lockstep
#: waits for liveness, so a slow step is slow, not inexact (the ``exact`` column)
NET_SIZES = (
    (20, 20, 150, DEFAULT_STEP_TIMEOUT),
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
    from sim.launch.launcher import Launch, run_zenoh
    from sim.node.config import SimConfig

    rate_rows, phase_rows, secure_rows = [], [], []
    for n, procs, updates, deadline in sizes:
        updates = max(updates // 5, 6) if quick else updates
        sc = fixed_steps(swarm_at_scale(n), updates)
        local_cpu = CpuMeter()
        local = run_local(fixed_steps(sc, min(updates, 10)), on_step=local_cpu.on_step)
        local_walls = np.array([s.wall for s in local.steps[1:-1]])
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
        mid = net.steps[1:-1]
        own = np.array([s.runner.own_wall for s in mid])
        record = np.array([s.runner.record_wall for s in mid])
        record_cpu = np.array([s.runner.record_cpu for s in mid])
        period = np.array([step_period(s) for s in mid])
        own_cpu = np.array([s.runner.cpu for s in mid])
        rx = net.received_per_robot_step
        rate = 1.0 / median_period(net)
        local_rate = 1.0 / float(np.median(local_walls))
        cpu, cpu_local = net_cpu.per_robot_step(n), local_cpu.per_robot_step(n)
        rate_rows.append(
            [
                n,
                procs,
                deadline,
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
        )
        secure_rate = 1.0 / median_period(secure)
        secure_rows.append(
            [n, procs, deadline, rate, secure_rate, secure_rate / rate, secure.missed]
        )
        named = [{**s.timings, **s.runner.named()} for s in mid]
        keys = sorted({k for p in named for k in p})
        for key in keys:
            vals = np.array([p.get(key, 0.0) for p in named])
            per = 1 if key.startswith("sim") else n
            phase_rows.append(
                [
                    n,
                    deadline,
                    key,
                    "sim" if per == 1 else "agent (mean over robots)",
                    float(np.median(vals)) / per * 1e3,
                    float(np.percentile(vals, 90)) / per * 1e3,
                ]
            )
    rates = table(
        [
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
        ],
        rate_rows,
    )
    phases = table(
        ["robots", "deadline [s]", "phase", "who", "median [ms]", "p90 [ms]"], phase_rows
    )
    secured = table(
        [
            "robots",
            "agent processes",
            "deadline [s]",
            "plain steps/s",
            "secure steps/s",
            "secure/plain",
            "secure missed",
        ],
        secure_rows,
    )
    return (
        "Secure (mutual TLS, one certificate per agent process, the router's access "
        "control) against plain TCP, back to back:\n\n"
        + secured
        + "\n\n"
        + rates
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
        + phases
    )
