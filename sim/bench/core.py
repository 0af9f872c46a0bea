"""``drhcc bench core``: where a step's time goes, swarm step time, convergence.

Timings are medians and 90th percentiles of repeated wall-clock measurements on this
machine; compare ratios within one run, not across machines.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from agents.control.controllers import RobotView, build_local_problem
from agents.control.qp import QPSolver
from agents.geometry.voronoi import all_cells, cell_metrics, voronoi_cell
from sim.bench.common import PAPER, stats_us, swarm_scenario, table
from sim.world.local import run_local
from sim.world.records import RunResult
from sim.world.scenario import Scenario, load_scenario


def bench_step_split(horizons: Sequence[int] = (10, 20, 50), reps: int = 200) -> str:
    """Table 1: one robot's step split into cell, centroid, QP build, QP solve."""
    sc = swarm_scenario(60)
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
                row += list(stats_us(s))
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
        rows.append([n, "closed form", "", "", "", "", "", "", *stats_us(t_closed), "", ""])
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
        sc = swarm_scenario(n)
        sc = replace(sc, duration=updates * sc.params.h_c)
        walls: list[float] = []
        phases: dict[str, list[float]] = {}
        result = run_local(sc, on_step=None)
        for rec in result.steps[1:-1]:  # skip the initialisation step and the last
            walls.append(rec.wall)
            for k, v in {**rec.timings, "cells_centroids": rec.runner.cells}.items():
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
