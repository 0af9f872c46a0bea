"""``drhcc bench faults`` and ``bench soak``: recovery from each fault kind, and a long
run under a mix of faults.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from sim.bench.common import scratch, table
from sim.world.records import RunResult
from sim.world.scenario import load_scenario


def _fault_run(
    plan_table: dict[str, Any] | None, plan_name: str | None, duration: float, step_timeout: float
) -> RunResult:
    from faults.plan import load_plan, plan_from_table
    from sim.launch.launcher import Launch, run_zenoh
    from sim.node.config import SimConfig

    sc = load_scenario("paper-uniform-20", duration=duration)
    plan = None
    if plan_name:
        plan = load_plan(plan_name)
    elif plan_table:
        plan = plan_from_table(plan_table, "bench")
    with scratch("bench-faults-") as out:
        return run_zenoh(SimConfig(sc, step_timeout=step_timeout), Launch(out, faults=plan))


def _names_robot(text: str, rid: int) -> bool:
    """Whether a 'fault kill: robots 3, 7' record names robot rid."""
    _, _, robots = text.partition("robots ")
    return str(rid) in [part.split()[0] for part in robots.split(", ") if part]


def _recovery_row(label: str, res: RunResult, base: RunResult) -> list[Any]:
    sc = res.scenario
    tol = sc.residual_tol * sc.region.diameter
    faults = [t for t, text in res.events if text.startswith("fault")]
    t_fault = min(faults) if faults else 0.0
    t_last = max(faults) if faults else 0.0
    walls = {s.k: s.wall for s in res.steps}
    # time to notice: from the fault that hit a robot to its removal, in wall time of the
    # steps between (an upper bound: removal happens at the next step boundary)
    fired = [(t, text) for t, text in res.events if text.startswith("fault")]
    notice_ms = []
    for r in res.removed:
        hits = [t for t, text in fired if t <= r["t"] and _names_robot(text, r["id"])]
        if hits:
            k0, k1 = round(max(hits) / sc.params.h_c), round(r["t"] / sc.params.h_c)
            notice_ms.append(sum(walls.get(k, 0.0) for k in range(k0, k1)) * 1e3)
    after = [s for s in res.steps if s.t >= t_last]
    back = next((s for s in after if s.residual < tol), None)
    rec_sim = (back.t - t_fault) if back else float("nan")
    rec_wall = sum(s.wall for s in res.steps if t_fault <= s.t < back.t) if back else float("nan")
    before = [s.J for s in res.steps if s.t < t_fault]
    worst = max((s.J for s in res.steps if s.t >= t_fault), default=float("nan"))
    return [
        label,
        f"{np.median(notice_ms):.0f} / {max(notice_ms):.0f}" if notice_ms else "-",
        rec_sim,
        rec_wall,
        len(res.steps) - len(base.steps),
        before[-1] if before else float("nan"),
        worst,
        res.steps[-1].J,
        res.converged,
    ]


def bench_faults(quick: bool = False) -> str:
    """Per fault kind: notice time, recovery time, extra steps, J before/worst/end; and
    recovery against the fraction of robots killed at once."""
    duration = 4.0
    base = _fault_run(None, None, duration, 2.0)
    rows = []
    plans = ["kill-5", "kill-5-at-once", "pause-1", "add-3"]
    if not quick:
        plans += ["drop-20", "partition-halves"]
    halves = ""
    for name in plans:
        link = name in ("drop-20", "partition-halves")
        res = _fault_run(None, name, duration, 0.3 if link else 2.0)
        rows.append(_recovery_row(name, res, base))
        if name == "partition-halves":
            halves = _halves_table(res, name)
    headers = [
        "plan",
        "notice med / worst [ms]",
        "recovery sim [s]",
        "recovery wall [s]",
        "extra steps",
        "J before",
        "J worst",
        "J end",
        "converged",
    ]
    out = table(headers, rows)
    frac_rows = []
    for frac in (0.1, 0.25, 0.5):
        victims = list(range(0, 20, round(1 / frac)))[: round(20 * frac)]
        tab = {
            "name": f"kill-{int(frac * 100)}pct",
            "seed": 1,
            "events": [{"t": 0.5, "kind": "kill", "robots": victims}],
        }
        res = _fault_run(tab, None, duration, 2.0)
        frac_rows.append(_recovery_row(f"{int(frac * 100)} % ({len(victims)} robots)", res, base))
    out += "\n\nKilled at once at t = 0.5 s:\n\n" + table(["killed"] + headers[1:], frac_rows)
    if halves:
        out += "\n\npartition-halves, what each half does while split:\n\n" + halves
    return out


def _halves_table(res: RunResult, plan_name: str) -> str:
    """Per group of the plan's partition: its own residual and J (cells of its robots
    only) at the split and at the heal, and when its own residual fell under tolerance;
    then the whole swarm's true residual at the same moments."""
    from faults.plan import load_plan
    from sim.world.groups import group_course

    plan = load_plan(plan_name)
    split = next(e for e in plan.events if e.kind == "partition")
    heal = next(e for e in plan.events if e.kind == "heal")
    tol = res.scenario.residual_tol * res.scenario.region.diameter
    rows = []
    for half in group_course(res, split.params["groups"], split.t, heal.t):
        under = next((t for t, r in zip(half.t, half.residual, strict=True) if r < tol), None)
        rows.append(
            [
                f"robots {half.robots[0]}-{half.robots[-1]} (own cells)",
                half.residual[0],
                half.residual[-1],
                half.J[0],
                half.J[-1],
                "-" if under is None else round(under - split.t, 2),
            ]
        )
    before = [s for s in res.steps if s.t < heal.t]
    at_split = next(s for s in res.steps if s.t >= split.t)
    back = next((s for s in res.steps if s.t >= heal.t and s.residual < tol), None)
    rows.append(
        [
            "whole swarm (true cells)",
            at_split.residual,
            before[-1].residual,
            at_split.J,
            before[-1].J,
            "-" if back is None else f"{back.t - heal.t:.2f} after the heal",
        ]
    )
    headers = [
        "who",
        f"residual at split t={split.t:g} s [m]",
        f"residual at heal t={heal.t:g} s [m]",
        "J at split",
        "J at heal",
        "under tolerance after [s]",
    ]
    return table(headers, rows)


def bench_soak(minutes: float = 10.0) -> str:
    """A fault-free 20-robot swarm over Zenoh for ``minutes`` of wall time: any removal
    is a false one (the lease or the staleness rule fired on a healthy robot)."""
    from sim.launch.launcher import Launch, run_zenoh
    from sim.node.config import SimConfig

    sc = load_scenario("paper-uniform-20")
    sc = replace(sc, duration=1e6 * sc.params.h_c, residual_tol=1e-12)
    with scratch("bench-soak-") as out:
        res = run_zenoh(SimConfig(sc, wall_limit=minutes * 60.0), Launch(out))
    walls = np.array([s.wall for s in res.steps[1:-1]])
    return table(
        [
            "wall [min]",
            "steps",
            "steps/s (median)",
            "false removals",
            "missed",
            "stale waits",
            "dropped",
        ],
        [
            [
                round(res.wall_time / 60.0, 2),
                len(res.steps) - 1,
                1.0 / float(np.median(walls)),
                len(res.removed),
                res.missed,
                res.stale,
                sum(res.dropped.values()),
            ]
        ],
    )
