"""The in-process runner: every robot's step in one process, lockstep, no network.

Per update k (the paper's Table I): cells and centroids from the true positions (B1-B3),
each robot's controller with its neighbours' positions, centroids and previous plans
(B4-B7), then the world integrates p(t + dt) = p(t) + dt u for m = update_every steps
(C1). crhcc replaces the per-robot steps with one centralised QP.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.centralised import centralised_cost, solve_centralised
from agents.controllers import Controller, RobotView, make_controller
from agents.problem import shift_and_pad
from agents.qp import QPSolver
from agents.region import ConvexRegion
from agents.voronoi import Cell, CellMetrics, all_cells, cell_metrics
from sim.scenario import Scenario

FloatArray = NDArray[np.float64]


@dataclass
class StepRecord:
    """One update: the state at t_k and the plans computed from it."""

    k: int
    t: float  # [s]
    positions: FloatArray  # (n,2) [m]
    centroids: FloatArray  # (n,2) [m]
    cells: list[FloatArray]  # vertices per robot [m]
    neighbours: list[tuple[int, ...]]
    residual: float  # max_i |p_i - C_i| [m]
    J: float  # coverage cost
    H_star: float | None = None  # sum of local optimal costs
    plans: FloatArray | None = None  # (n,N,2) [m/s]
    fallbacks: int = 0
    wall: float = 0.0  # [s] compute time of this update
    timings: dict[str, float] = field(default_factory=dict)  # [s] summed over robots
    missed: list[int] = field(default_factory=list)  # robots whose plan missed the deadline
    ids: list[int] = field(default_factory=list)  # robots in the world (rows); [] = the run's


@dataclass
class RunResult:
    scenario: Scenario
    controller: str
    ids: list[int]
    steps: list[StepRecord]
    converged: bool
    wall_time: float  # [s]
    left_region: int  # robot-steps (dt steps) outside S
    fallbacks: int
    missed: int = 0  # robot-updates whose plan missed the deadline (networked runs)
    dropped: dict[str, int] = field(default_factory=dict)  # malformed payloads by reason
    stale: int = 0  # agent waits that hit their deadline (networked runs)
    removed: list[dict[str, Any]] = field(default_factory=list)  # {id, t [s], cause}
    added: list[dict[str, Any]] = field(default_factory=list)  # {id, t [s], cause}
    events: list[tuple[float, str]] = field(default_factory=list)  # (t [s], text)
    link: dict[str, int] = field(default_factory=dict)  # link-fault decisions by kind

    def step_ids(self, step: StepRecord) -> list[int]:
        """The robots of one step's rows (they change when robots leave or join)."""
        return step.ids or self.ids

    @property
    def all_ids(self) -> list[int]:
        """Every robot that was ever in the world, first appearance first."""
        seen: dict[int, None] = {}
        for s in self.steps:
            seen.update(dict.fromkeys(self.step_ids(s)))
        return list(seen)

    @property
    def trajectory(self) -> FloatArray:
        """(updates, robots, 2) positions [m], one column per robot of ``all_ids``; NaN
        where a robot was not in the world."""
        cols = {rid: n for n, rid in enumerate(self.all_ids)}
        out = np.full((len(self.steps), len(cols), 2), np.nan)
        for i, s in enumerate(self.steps):
            for rid, p in zip(self.step_ids(s), s.positions, strict=True):
                out[i, cols[rid]] = p
        return out


def integrate(
    region: ConvexRegion, positions: FloatArray, plans: FloatArray, dt: float, m: int
) -> tuple[FloatArray, int]:
    """C1, the world's dynamics: p(t + dt) = p(t) + dt u for the first m inputs of every
    plan (n,N,2) [m/s] (zero-order hold). Returns the positions [m] and the robot-steps
    spent outside S."""
    outside = 0
    for step in range(m):
        positions = positions + dt * plans[:, step, :]
        outside += int(np.sum(region.distance_outside(positions) > 1e-9))
    return positions, outside


def residual_of(positions: FloatArray, centroids: FloatArray) -> float:
    """r(P) = max_i ||p_i - C_i|| [m]."""
    return float(np.max(np.linalg.norm(positions - centroids, axis=1)))


def measure(
    scenario: Scenario, ids: list[int], positions: FloatArray
) -> tuple[list[Cell], list[CellMetrics]]:
    """B1-B3 for every robot: cells and their metrics from the true positions."""
    cells = all_cells(scenario.region, ids, positions)
    return cells, [cell_metrics(c, scenario.density) for c in cells]


def run_local(
    scenario: Scenario,
    on_step: Callable[[StepRecord], None] | None = None,
) -> RunResult:
    """Run the scenario to convergence (residual < tol * diam) or its duration."""
    params = scenario.params
    region = scenario.region
    ids = list(scenario.ids)
    positions = np.array(scenario.positions, dtype=float)
    n_rob, m = len(ids), params.update_every
    max_updates = math.ceil(scenario.duration / params.h_c - 1e-9)
    tol = scenario.residual_tol * region.diameter
    controllers: list[Controller] = (
        [] if params.kind == "crhcc" else [make_controller(params, region) for _ in ids]
    )
    central_solver = QPSolver("sparse")
    plans: list[FloatArray | None] = [None] * n_rob
    steps: list[StepRecord] = []
    left = fallbacks = 0
    converged = False
    start = time.perf_counter()
    for k in range(max_updates + 1):
        t0 = time.perf_counter()
        cells, metrics = measure(scenario, ids, positions)
        t1 = time.perf_counter()
        centroids = np.array([mt.centroid for mt in metrics])
        residual = residual_of(positions, centroids)
        rec = StepRecord(
            k=k,
            t=k * params.h_c,
            positions=positions.copy(),
            centroids=centroids,
            cells=[c.vertices for c in cells],
            neighbours=[c.neighbours for c in cells],
            residual=residual,
            J=float(sum(mt.cost for mt in metrics)),
            timings={"cells_centroids": t1 - t0},
        )
        if residual < tol or k == max_updates:
            converged = residual < tol
            rec.wall = time.perf_counter() - t0
            steps.append(rec)
            if on_step:
                on_step(rec)
            break
        index = {rid: n for n, rid in enumerate(ids)}
        new_plans = np.zeros((n_rob, params.horizon, 2))
        if params.kind == "crhcc":
            edges = sorted(
                {
                    (min(i, index[j]), max(i, index[j]))
                    for i, c in enumerate(cells)
                    for j in c.neighbours
                }
            )
            u, result = solve_centralised(
                params, region, positions, centroids, edges, central_solver
            )
            if u is None:
                rec.fallbacks = n_rob
                for i in range(n_rob):
                    new_plans[i] = shift_and_pad(plans[i], m, params.horizon)
            else:
                new_plans[:] = u
                rec.H_star = centralised_cost(params, positions, u, centroids, edges)
            rec.timings["qp_solve"] = result.solve_time
        else:
            costs: list[float | None] = []
            for i, rid in enumerate(ids):
                own = RobotView(rid, positions[i], centroids[i], plans[i])
                nbrs = [
                    RobotView(j, positions[index[j]], centroids[index[j]], plans[index[j]])
                    for j in cells[i].neighbours
                ]
                res = controllers[i].step(own, nbrs)
                new_plans[i] = res.plan
                rec.fallbacks += int(res.fallback)
                costs.append(res.cost)
                for key, val in res.timings.items():
                    rec.timings[key] = rec.timings.get(key, 0.0) + val
            if all(c is not None for c in costs):
                rec.H_star = float(sum(c for c in costs if c is not None))
        fallbacks += rec.fallbacks
        rec.plans = new_plans
        plans = [new_plans[i] for i in range(n_rob)]
        positions, outside = integrate(region, positions, new_plans, params.dt, m)
        left += outside
        rec.wall = time.perf_counter() - t0
        steps.append(rec)
        if on_step:
            on_step(rec)
    return RunResult(
        scenario, params.kind, ids, steps, converged, time.perf_counter() - start, left, fallbacks
    )
