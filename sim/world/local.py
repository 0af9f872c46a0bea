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
from agents.control.centralised import centralised_cost, solve_centralised
from agents.control.controllers import Controller, RobotView, StepResult, make_controller
from agents.control.problem import shift_and_pad
from agents.control.qp import QPSolver
from agents.geometry.voronoi import Cell, CellMetrics, all_cell_metrics, all_cells
from sim.world.lockstep import Lockstep, Sensed
from sim.world.records import RunnerTimings, RunResult, StepRecord
from sim.world.scenario import Scenario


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
    lock = Lockstep(scenario)
    lock.run(LocalSource(scenario, on_step))
    return lock.result(scenario.ids)


class LocalSource:
    """The in-process world of ``sim.world.lockstep.StepSource``: the true positions, every
    robot's controller (or crhcc's one QP), no network."""

    def __init__(
        self, scenario: Scenario, on_step: Callable[[StepRecord], None] | None = None
    ) -> None:
        self.scenario = scenario
        self.on_step = on_step
        params = scenario.params
        self.ids = list(scenario.ids)
        self.positions = np.array(scenario.positions, dtype=float)
        self.controllers: list[Controller] = (
            []
            if params.kind == "crhcc"
            else [make_controller(params, scenario.region) for _ in self.ids]
        )
        self.central_solver = QPSolver("sparse")
        self.previous: list[FloatArray | None] = [None] * len(self.ids)  # plans of k-1
        self.cells: list[Cell] = []

    def sense(self, k: int, t: float) -> Sensed:
        """B1-B3 from the true positions, timed as ``RunnerTimings.cells``."""
        t0 = time.perf_counter()
        self.cells, metrics = measure(self.scenario, self.ids, self.positions)
        centroids = np.array([mt.centroid for mt in metrics]).reshape(-1, 2)
        runner = RunnerTimings(cells=time.perf_counter() - t0)
        costs = [mt.cost for mt in metrics]
        return Sensed(self.ids, self.positions, self.cells, centroids, costs, runner)

    def own_centroids(self, sensed: Sensed) -> tuple[FloatArray, list[float]]:
        return sensed.centroids, list(sensed.costs)  # they are all its own

    def plans(self, rec: StepRecord) -> list[StepResult | None]:
        """B4-B7: each robot's controller on its neighbours' positions, centroids and
        previous plans (crhcc: one centralised QP)."""
        if self.scenario.params.kind == "crhcc":
            return _central_step(self.scenario, rec, self.cells, self.previous, self.central_solver)
        index = {rid: n for n, rid in enumerate(self.ids)}
        return [
            self.controllers[i].step(
                _view(rec, i, self.previous),
                [_view(rec, index[j], self.previous) for j in self.cells[i].neighbours],
            )
            for i in range(len(self.ids))
        ]

    def move(self, rec: StepRecord, positions: FloatArray) -> None:
        """C1; crhcc's H* is the centralised cost of its plans (the controller's own)."""
        assert rec.plans is not None  # taken before the world moves
        if self.scenario.params.kind == "crhcc" and rec.fallbacks == 0:
            edges = _edges(rec, self.cells)
            rec.H_star = centralised_cost(
                self.scenario.params, rec.positions, rec.plans, rec.centroids, edges
            )
        self.previous = list(rec.plans)
        self.positions = positions

    def recorded(self, rec: StepRecord) -> None:
        if self.on_step:
            self.on_step(rec)

    def failed(self, lock: Lockstep, k: int, t: float, err: Exception) -> None:
        raise err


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
    if u is None and params.buffered:  # shifted plans may leave the cells: hold still
        still = np.zeros((params.horizon, 2))
        return [StepResult(still, True, f"hold: {result.status}", None) for _ in plans]
    if u is None:
        m, horizon = params.update_every, params.horizon
        return [StepResult(shift_and_pad(p, m, horizon), True, result.status, None) for p in plans]
    return [StepResult(u[i], False, result.status, None) for i in range(len(plans))]
