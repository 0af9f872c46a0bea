"""The in-process runner: every robot's step in one process, lockstep, no network.

Per update k (the paper's Table I): cells and centroids from the true positions (B1-B3),
each robot's controller with its neighbours' positions, centroids and previous plans
(B4-B7), then the world integrates p(t + dt) = p(t) + dt u for m = update_every steps
(C1). crhcc replaces the per-robot steps with one centralised QP.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from agents.arrays import FloatArray
from agents.centralised import centralised_cost, solve_centralised
from agents.controllers import Controller, RobotView, StepResult, make_controller
from agents.problem import shift_and_pad
from agents.qp import QPSolver
from agents.voronoi import Cell, CellMetrics, all_cell_metrics, all_cells
from sim.lockstep import Lockstep
from sim.records import RunResult, StepRecord
from sim.scenario import Scenario


def measure(
    scenario: Scenario, ids: list[int], positions: FloatArray
) -> tuple[list[Cell], list[CellMetrics]]:
    """B1-B3 for every robot: cells and their metrics from the true positions."""
    cells = all_cells(scenario.region, ids, positions)
    return cells, all_cell_metrics(cells, scenario.density)


def run_local(
    scenario: Scenario,
    on_step: Callable[[StepRecord], None] | None = None,
) -> RunResult:
    """Run the scenario to convergence (residual < tol * diam) or its duration."""
    params = scenario.params
    ids = list(scenario.ids)
    positions = np.array(scenario.positions, dtype=float)
    controllers: list[Controller] = (
        [] if params.kind == "crhcc" else [make_controller(params, scenario.region) for _ in ids]
    )
    central_solver = QPSolver("sparse")
    plans: list[FloatArray | None] = [None] * len(ids)
    lock = Lockstep(scenario)
    for k, t in lock.updates():
        t0 = time.perf_counter()
        cells, metrics = measure(scenario, ids, positions)
        centroids = np.array([mt.centroid for mt in metrics]).reshape(-1, 2)
        rec = lock.measure(
            k,
            t,
            ids,
            positions,
            cells,
            centroids,
            [mt.cost for mt in metrics],
            {"cells_centroids": time.perf_counter() - t0},
        )
        last = lock.is_last(rec)
        if not last:
            if params.kind == "crhcc":
                results = _central_step(scenario, rec, cells, plans, central_solver)
            else:
                index = {rid: n for n, rid in enumerate(ids)}
                results = [
                    controllers[i].step(
                        _view(rec, i, plans),
                        [_view(rec, index[j], plans) for j in cells[i].neighbours],
                    )
                    for i in range(len(ids))
                ]
            new_plans = lock.take_plans(rec, results)
            if params.kind == "crhcc" and rec.fallbacks == 0:
                edges = _edges(rec, cells)
                rec.H_star = centralised_cost(params, positions, new_plans, centroids, edges)
            plans = list(new_plans)
            positions = lock.advance(positions, new_plans)
        lock.finish(rec, t0)
        if on_step:
            on_step(rec)
        if last:
            break
    return lock.result(ids)


def _view(rec: StepRecord, i: int, plans: list[FloatArray | None]) -> RobotView:
    """Robot i's own view at update k: p_i, C_i and its previous plan."""
    return RobotView(rec.ids[i], rec.positions[i], rec.centroids[i], plans[i])


def _edges(rec: StepRecord, cells: list[Cell]) -> list[tuple[int, int]]:
    """The neighbour pairs (i < j, as row indices) of the tessellation."""
    index = {rid: n for n, rid in enumerate(rec.ids)}
    return sorted(
        {(min(i, index[j]), max(i, index[j])) for i, c in enumerate(cells) for j in c.neighbours}
    )


def _central_step(
    scenario: Scenario,
    rec: StepRecord,
    cells: list[Cell],
    plans: list[FloatArray | None],
    solver: QPSolver,
) -> list[StepResult | None]:
    """crhcc: one centralised QP for the whole swarm; on failure every robot falls back to
    its shifted previous plan."""
    params = scenario.params
    u, result = solve_centralised(
        params, scenario.region, rec.positions, rec.centroids, _edges(rec, cells), solver
    )
    rec.timings["qp_solve"] = result.solve_time
    if u is None:
        m, horizon = params.update_every, params.horizon
        return [StepResult(shift_and_pad(p, m, horizon), True, result.status, None) for p in plans]
    return [StepResult(u[i], False, result.status, None) for i in range(len(plans))]
