"""``drhcc bench core``: where a step's time goes, swarm step time, convergence.

Timings are medians and 90th percentiles of repeated wall-clock measurements on this
machine; compare ratios within one run, not across machines.
"""

from __future__ import annotations

import copy
import math
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from agents.controllers import RobotView, build_local_problem
from agents.node.tls import SecureDir
from agents.qp import QPSolver
from agents.voronoi import all_cells, cell_metrics, voronoi_cell
from sim.cli.cpu import CpuMeter
from sim.local import run_local
from sim.records import RunResult, StepRecord
from sim.scenario import Scenario, load_scenario, scenario_from_table
from sim.world import DEFAULT_STEP_TIMEOUT

PAPER = (
    "paper-uniform-20",
    "paper-gaussian-20",
    "paper-line-20",
    "paper-disk-20",
    "paper-lqr-3-near",
    "paper-lqr-3-far",
    "paper-lqr-20",
)


@contextmanager
def _scratch(prefix: str, root: Path | None = None) -> Iterator[Path]:
    """A fresh directory for one bench run's outputs (recordings, keys): under root if
    given (kept), else a temporary one, removed when the block ends, also on Ctrl-C."""
    if root is not None:
        yield Path(tempfile.mkdtemp(prefix=prefix, dir=root))
        return
    with tempfile.TemporaryDirectory(prefix=prefix) as path:
        yield Path(path)


def table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A plain fixed-width table (markdown-compatible)."""
    cells = [[str(h) for h in headers]] + [[_fmt(v) for v in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(headers))]
    lines = [
        "| " + " | ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) + " |" for r in cells
    ]
    lines.insert(1, "|" + "|".join("-" * (w + 2) for w in widths) + "|")
    return "\n".join(lines)


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        if v == 0 or (1e-3 <= abs(v) < 1e5):
            return f"{v:.4g}"
        return f"{v:.3e}"
    return str(v)


def _stats_us(samples: list[float]) -> tuple[float, float]:
    a = np.array(samples) * 1e6
    return float(np.median(a)), float(np.percentile(a, 90))


def _swarm_scenario(n: int, seed: int = 11, density: str = "gaussian") -> Scenario:
    dens = (
        {"kind": "gaussian", "center": [0.8, 0.8], "k": 1.0}
        if density == "gaussian"
        else {"kind": "uniform"}
    )
    base = load_scenario("paper-gaussian-20").table
    tab = copy.deepcopy(base)
    tab.update({"name": f"bench-{n}", "density": dens, "robots": {"count": n, "seed": seed}})
    return scenario_from_table(tab, f"bench-{n}")


def _swarm_at_scale(n: int) -> Scenario:
    """swarm-1000's world for n robots at its density (10 robots per m^2): the box and
    the mixture shrunk by sqrt(n / 1000), so a robot has the same neighbourhood at any n."""
    tab = copy.deepcopy(load_scenario("swarm-1000").table)
    f = math.sqrt(n / 1000)
    side = tab["region"]["box"][2] * f
    tab["region"] = {"box": [0.0, 0.0, side, side]}
    tab["density"]["components"] = [
        {**c, "mean": [m * f for m in c["mean"]], "cov": [[v * f * f for v in r] for r in c["cov"]]}
        for c in tab["density"]["components"]
    ]
    tab.update({"name": f"swarm-at-scale-{n}", "robots": {"count": n, "seed": 7}})
    return scenario_from_table(tab, f"swarm-at-scale-{n}")


def bench_step_split(horizons: Sequence[int] = (10, 20, 50), reps: int = 200) -> str:
    """Table 1: one robot's step split into cell, centroid, QP build, QP solve."""
    sc = _swarm_scenario(60)
    pos = np.array(sc.positions)
    ids = list(sc.ids)
    cells = all_cells(sc.region, ids, pos)
    cen = np.array([cell_metrics(c, sc.density).centroid for c in cells])
    # robots with about 6 neighbours (5-7)
    chosen = [i for i, c in enumerate(cells) if 5 <= len(c.neighbours) <= 7][:10]
    rows = []
    for n in horizons:
        params = replace(sc.params, horizon=n, kappa=1000.0)
        rng = np.random.default_rng(0)
        plans = [rng.normal(0, 0.1, (n, 2)) for _ in ids]
        for form in ("sparse", "dense"):
            pform = replace(params, qp_form=form)
            solvers = {i: QPSolver(form) for i in chosen}
            t_cell, t_cen, t_build, t_solve, t_total = [], [], [], [], []
            for r in range(-len(chosen), reps):  # the first round warms up, unmeasured
                i = chosen[r % len(chosen)]
                others = np.delete(pos, i, axis=0)
                oids = ids[:i] + ids[i + 1 :]
                t0 = time.perf_counter()
                cell = voronoi_cell(sc.region, ids[i], pos[i], oids, others)
                t1 = time.perf_counter()
                met = cell_metrics(cell, sc.density)
                t2 = time.perf_counter()
                own = RobotView(i, pos[i], met.centroid, plans[i])
                nbrs = [RobotView(j, pos[j], cen[j], plans[j]) for j in cell.neighbours]
                prob = build_local_problem(pform, sc.region, own, nbrs)
                data = prob.staged() if form == "sparse" else prob.condensed()
                t3 = time.perf_counter()
                res = solvers[i].solve(data)
                t4 = time.perf_counter()
                if res.x is None:
                    raise RuntimeError(f"bench QP failed: {res.status}")
                if r < 0:
                    continue
                t_cell.append(t1 - t0)
                t_cen.append(t2 - t1)
                t_build.append(t3 - t2)
                t_solve.append(t4 - t3)
                t_total.append(t4 - t0)
            row: list[Any] = [n, f"piqp {form}"]
            for s in (t_cell, t_cen, t_build, t_solve, t_total):
                row += list(_stats_us(s))
            rows.append(row)
        # the floor: closed-form unconstrained solve of the same problem
        t_closed = []
        for r in range(reps):
            i = chosen[r % len(chosen)]
            own = RobotView(i, pos[i], cen[i], plans[i])
            nbrs = [RobotView(j, pos[j], cen[j], plans[j]) for j in cells[i].neighbours]
            prob = build_local_problem(params, sc.region, own, nbrs, constrained=False)
            t0 = time.perf_counter()
            prob.unconstrained()
            t_closed.append(time.perf_counter() - t0)
        rows.append([n, "closed form", "", "", "", "", "", "", *_stats_us(t_closed), "", ""])
    return table(
        [
            "N",
            "solver",
            "cell med",
            "cell p90",
            "centroid med",
            "centroid p90",
            "build med",
            "build p90",
            "solve med",
            "solve p90",
            "total med",
            "total p90",
        ],
        rows,
    )


def bench_swarm_step(sizes: Sequence[int] = (20, 100, 1000), updates: int = 4) -> str:
    """Table 2: one in-process update of the whole swarm (all robots, DRHCC)."""
    rows = []
    for n in sizes:
        sc = _swarm_scenario(n)
        sc = replace(sc, duration=updates * sc.params.h_c)
        walls: list[float] = []
        phases: dict[str, list[float]] = {}
        result = run_local(sc, on_step=None)
        for rec in result.steps[1:-1]:  # skip the initialisation step and the last
            walls.append(rec.wall)
            for k, v in rec.timings.items():
                phases.setdefault(k, []).append(v)
        med = float(np.median(walls))
        rows.append(
            [
                n,
                med * 1e3,
                med / n * 1e6,
                float(np.median(phases["cells_centroids"])) * 1e3,
                float(np.median(phases["qp_build"])) * 1e3,
                float(np.median(phases["qp_solve"])) * 1e3,
            ]
        )
    return table(
        [
            "robots",
            "step med [ms]",
            "per robot [us]",
            "cells+centroids [ms]",
            "QP build [ms]",
            "QP solve [ms]",
        ],
        rows,
    )


def _until(result: RunResult) -> tuple[int | None, float | None]:
    tol = result.scenario.residual_tol * result.scenario.region.diameter
    for s in result.steps:
        if s.residual < tol:
            return s.k, s.t
    return None, None


def _h_star_monotonicity(result: RunResult) -> tuple[int, int, float, float]:
    hs = [s.H_star for s in result.steps if s.H_star is not None]
    rises = [(b - a) / a for a, b in zip(hs, hs[1:], strict=False) if a > 0 and b > a]
    ratio = hs[-1] / hs[0] if hs and hs[0] > 0 else math.nan
    return len(rises), max(len(hs) - 1, 0), max(rises) if rises else 0.0, ratio


def bench_convergence(
    names: Sequence[str] = PAPER,
    controllers: Sequence[str] = ("drhcc", "crhcc", "lloyd", "lqr"),
    runner: Callable[[Scenario], RunResult] = run_local,
) -> str:
    """Table 3: steps and sim time to residual < tol * diam, J, robot-steps outside S."""
    rows = []
    for name in names:
        for kind in controllers:
            sc = load_scenario(name, controller=kind)
            res = runner(sc)
            k, t = _until(res)
            at = [s.residual for s in res.steps if abs(s.t - 0.2) < 1e-9]
            rows.append(
                [
                    name,
                    kind,
                    "-" if k is None else k,
                    "-" if t is None else t,
                    at[0] if at else "-",
                    res.steps[-1].residual,
                    res.steps[-1].J,
                    res.left_region,
                    res.fallbacks,
                    round(res.wall_time, 2),
                ]
            )
    return table(
        [
            "scenario",
            "controller",
            "steps to tol",
            "sim time [s]",
            "residual @0.2 s [m]",
            "final residual [m]",
            "final J",
            "outside S [robot-steps]",
            "fallbacks",
            "wall [s]",
        ],
        rows,
    )


def bench_h_star(
    names: Sequence[str] = ("paper-uniform-20", "paper-gaussian-20"),
    kappas: Sequence[float] = (math.inf, 1000.0, 200.0),
) -> str:
    """Table 4: how far H* (Theorem 1's Lyapunov function) is from monotone."""
    rows = []
    for name in names:
        for kappa in kappas:
            sc = load_scenario(name)
            sc = replace(sc, params=replace(sc.params, kappa=kappa))
            res = run_local(sc)
            count, of, largest, ratio = _h_star_monotonicity(res)
            rows.append([name, kappa, f"{count} / {of}", largest, ratio, res.converged])
    return table(
        [
            "scenario",
            "kappa [1/s^2]",
            "H* rises",
            "largest rise (rel.)",
            "H* end / start",
            "converged",
        ],
        rows,
    )


def bench_core(quick: bool = False) -> None:
    """Print every core table."""
    reps = 40 if quick else 300
    print("## 1. One robot's step (about 6 neighbours), [us]\n")
    print(bench_step_split(reps=reps), flush=True)
    print("\n## 2. In-process swarm step (DRHCC, Gaussian density, horizon 10)\n")
    print(bench_swarm_step((20, 100) if quick else (20, 100, 1000)), flush=True)
    print("\n## 3. Convergence on the paper scenarios (tol = residual_tol * diam)\n")
    names = PAPER[:2] if quick else PAPER
    print(bench_convergence(names), flush=True)
    print("\n## 4. H* monotonicity (DRHCC)\n")
    print(
        bench_h_star(kappas=(math.inf, 200.0) if quick else (math.inf, 1000.0, 200.0)), flush=True
    )


def _fixed_steps(sc: Scenario, updates: int) -> Scenario:
    """The same scenario, run for exactly ``updates`` updates (no early stop)."""
    return replace(sc, duration=updates * sc.params.h_c, residual_tol=1e-12)


#: (robots, agent processes, updates, step timeout [s]) of ``drhcc bench net``; --quick
#: takes a fifth of the updates. Every size runs with the default step timeout: lockstep
#: waits for liveness, so a slow step is slow, not inexact (the ``exact`` column)
NET_SIZES = (
    (20, 20, 150, DEFAULT_STEP_TIMEOUT),
    (100, 20, 100, DEFAULT_STEP_TIMEOUT),
    (1000, 20, 20, DEFAULT_STEP_TIMEOUT),
)
#: the simulator's own phases of a step: publish the world and the poses, cut the true
#: cells, handle the agents' samples, trust or compute the centroids and integrate; the
#: raw samples they record (``sim_record_raw``) are recording, not counted in
SIM_OWN = ("sim_publish", "sim_cells", "sim_handle", "sim_finish")


def _own_wall(step: StepRecord) -> float:
    """[s] the simulator's own phases of a step, wall time, recording excluded."""
    t = step.timings
    return sum(t.get(key, 0.0) for key in SIM_OWN) - t.get("sim_record_raw", 0.0)


def _record_wall(step: StepRecord) -> float:
    """[s] recording a step: its update (after it) and the raw samples (during it)."""
    return step.timings.get("sim_record", 0.0) + step.timings.get("sim_record_raw", 0.0)


def _period(step: StepRecord) -> float:
    """[s] a step's period: its wall time and the recording after it."""
    return step.wall + step.timings.get("sim_record", 0.0)


def _median_period(res: RunResult) -> float:
    """Median period [s] of a step (``_period``), first and last left out."""
    return float(np.median([_period(s) for s in res.steps[1:-1]]))


def _keys_for(sc: Scenario, procs: int, root: Path) -> SecureDir:
    """A secure directory with one agent identity per process of a plain run of sc with
    ``procs`` processes, so that both runs group the robots alike."""
    from sim.keys import make_keys
    from sim.launcher import agent_groups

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
    keeps swarm-1000's density at every size (_swarm_at_scale).

    sizes: (robots, agent processes, updates, step deadline [s]). A step's period is its
    wall time plus the recording after it. Returns the tables as text.
    """
    from sim.launcher import run_zenoh

    rate_rows, phase_rows, secure_rows = [], [], []
    for n, procs, updates, deadline in sizes:
        updates = max(updates // 5, 6) if quick else updates
        sc = _fixed_steps(_swarm_at_scale(n), updates)
        local_cpu = CpuMeter()
        local = run_local(_fixed_steps(sc, min(updates, 10)), on_step=local_cpu.on_step)
        local_walls = np.array([s.wall for s in local.steps[1:-1]])
        net_cpu = CpuMeter()
        with _scratch(f"bench-net-{n}-", out_root) as out:
            net = run_zenoh(
                sc,
                out,
                max_processes=procs,
                step_timeout=deadline,
                on_started=net_cpu.on_started,
                on_step=net_cpu.on_step,
            )
            secure_dir = _keys_for(sc, procs, out / "keys")
            secure = run_zenoh(sc, out / "secure", secure=secure_dir, step_timeout=deadline)
        mid = net.steps[1:-1]
        own = np.array([_own_wall(s) for s in mid])
        record = np.array([_record_wall(s) for s in mid])
        record_cpu = np.array([s.timings.get("sim_record_cpu", 0.0) for s in mid])
        period = np.array([_period(s) for s in mid])
        own_cpu = np.array([s.timings.get("sim_cpu", 0.0) for s in mid])
        rx = net.received_per_robot_step
        rate = 1.0 / _median_period(net)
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
        secure_rate = 1.0 / _median_period(secure)
        secure_rows.append(
            [n, procs, deadline, rate, secure_rate, secure_rate / rate, secure.missed]
        )
        keys = sorted({k for s in mid for k in s.timings})
        for key in keys:
            vals = np.array([s.timings.get(key, 0.0) for s in mid])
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
        + "\n\nsim own = "
        + " + ".join(SIM_OWN)
        + " less the raw samples they record, wall time; sim own CPU: the CPU time of its "
        + "thread in those phases (its waits take none), recording excluded, without the "
        + "time the agent processes sharing the two cores take from it; sim record: the "
        + "raw samples and the update written to run.mcap (wall and CPU time), record "
        + "share: its wall time's part of the step's period; CPU/robot-step: user plus "
        + "system time of every process of the run (the simulator with its router, every "
        + "agent), from its third update to its last, over updates x robots, beside the "
        + "same for the in-process run (sim/cli/cpu.py). "
        + "Phase split per step (agent phases are each robot's own wall time):\n\n"
        + phases
    )


def _fault_run(
    plan_table: dict[str, Any] | None, plan_name: str | None, duration: float, step_timeout: float
) -> RunResult:
    from faults.plan import load_plan, plan_from_table
    from sim.launcher import run_zenoh

    sc = load_scenario("paper-uniform-20", duration=duration)
    plan = None
    if plan_name:
        plan = load_plan(plan_name)
    elif plan_table:
        plan = plan_from_table(plan_table, "bench")
    with _scratch("bench-faults-") as out:
        return run_zenoh(sc, out, faults=plan, step_timeout=step_timeout)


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
    from sim.groups import group_course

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
    from sim.launcher import run_zenoh

    sc = load_scenario("paper-uniform-20")
    sc = replace(sc, duration=1e6 * sc.params.h_c, residual_tol=1e-12)
    with _scratch("bench-soak-") as out:
        res = run_zenoh(sc, out, wall_limit=minutes * 60.0)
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


def watch(url: str) -> None:
    """A Foxglove WebSocket client on url (websockets, the dev extra's): subscribes to
    every channel it is told of and counts message frames until SIGTERM, then prints the
    count. ``bench_live`` runs it as a process of its own, as Foxglove would be."""
    import json
    import signal

    from websockets.sync.client import connect

    frames = 0

    def done(_signum: int, _frame: object) -> None:
        print(frames, flush=True)
        raise SystemExit(0)

    signal.signal(signal.SIGTERM, done)
    with connect(url, subprotocols=["foxglove.sdk.v1"], open_timeout=10) as ws:  # type: ignore[list-item]
        subscribed = 0
        while True:
            frame = ws.recv()
            if isinstance(frame, str):
                op = json.loads(frame)
                if op["op"] == "advertise":
                    subs = [
                        {"id": subscribed + i + 1, "channelId": ch["id"]}
                        for i, ch in enumerate(op["channels"])
                    ]
                    subscribed += len(subs)
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            else:
                frames += 1


def bench_live(quick: bool = False, out_root: Path | None = None) -> str:
    """paper-uniform-20 over Zenoh (20 agent processes) without and with ``--live`` and a
    Foxglove client (a process of its own) subscribed to every channel, alternately
    (twice each; once with --quick); steps/s is the median step rate of each run."""
    import importlib.util
    import subprocess
    import sys

    from sim.launcher import run_zenoh
    from sim.record.live import LiveView

    has_client = importlib.util.find_spec("websockets") is not None
    sc = _fixed_steps(load_scenario("paper-uniform-20"), 30 if quick else 150)
    rows = []
    for rep in range(1 if quick else 2):
        with _scratch("bench-live-", out_root) as out:
            plain = run_zenoh(sc, out / "plain")
            frames = 0
            with LiveView("127.0.0.1", 0) as view:
                watcher = None
                if has_client:
                    code = f"from sim.cli.bench import watch; watch({view.url!r})"
                    watcher = subprocess.Popen(
                        [sys.executable, "-c", code], stdout=subprocess.PIPE, text=True
                    )
                try:
                    live = run_zenoh(sc, out / "live", live=view)
                finally:
                    if watcher is not None:
                        watcher.terminate()
                        out_text, _ = watcher.communicate(timeout=30)
                        frames = int(out_text.strip() or 0)
        plain_rate, live_rate = 1.0 / _median_period(plain), 1.0 / _median_period(live)
        rows.append([rep + 1, plain_rate, live_rate, live_rate / plain_rate, frames])
    note = "" if has_client else " (websockets not installed: no client)"
    return (
        f"--live cost, {len(sc.ids)} robots, {len(plain.steps)} updates per run{note}:\n\n"
        + table(
            ["run", "plain steps/s", "--live steps/s", "live/plain", "frames to the client"],
            rows,
        )
    )
