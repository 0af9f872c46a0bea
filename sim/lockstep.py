"""The lockstep core: the clock, the stop rule, the step record and its sums, the world's
dynamics. Written once; the in-process runner (``sim.local``) and the simulator process
(``sim.world``) both drive it.

One update k (the paper's Table I) as both runners drive it::

    lock = Lockstep(scenario)
    for k, t in lock.updates():
        rec = lock.measure(k, t, ids, positions, cells, centroids, costs)   # B1-B4
        if lock.is_last(rec):                                                # stop rule
            lock.finish(rec, t0); break
        plans = lock.take_plans(rec, results)      # B5-B7: plans, H*, fallbacks, timings
        positions = lock.advance(positions, plans)                           # C1
        lock.finish(rec, t0)
    result = lock.result(ids)
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agents.arrays import FloatArray
from agents.controllers import StepResult
from agents.region import ConvexRegion
from agents.voronoi import Cell
from sim.records import RunResult, StepRecord
from sim.scenario import Scenario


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
    """r(P) = max_i ||p_i - C_i|| [m] (0 for an empty world)."""
    if len(positions) == 0:
        return 0.0
    return float(np.max(np.linalg.norm(positions - centroids, axis=1)))


def max_updates(scenario: Scenario) -> int:
    """The last update index of a run: ceil(duration / h_c)."""
    return math.ceil(scenario.duration / scenario.params.h_c - 1e-9)


def covered(scenario: Scenario, ids: Sequence[int], residual: float) -> bool:
    """The stop rule's test: robots in the world, and residual [m] under
    residual_tol * diam(S) (an empty world has nothing covered)."""
    return bool(ids) and residual < scenario.residual_tol * scenario.region.diameter


@dataclass
class Lockstep:
    """One run's clock and running sums. ``updates()`` yields (k, t_k = k h_c [s]) up to
    the duration; the run stops at the first update whose residual is under
    ``residual_tol * diam(S)`` (and that the caller calls settled), or at the last one."""

    scenario: Scenario
    steps: list[StepRecord] = field(default_factory=list)
    left_region: int = 0  # robot-steps (dt steps) outside S
    fallbacks: int = 0
    converged: bool = False
    start: float = field(default_factory=time.perf_counter)  # [s] perf_counter

    def updates(self) -> Iterator[tuple[int, float]]:
        """(k, t_k [s]) for k = 0 .. max_updates."""
        h_c = self.scenario.params.h_c
        for k in range(max_updates(self.scenario) + 1):
            yield k, k * h_c

    def measure(
        self,
        k: int,
        t: float,
        ids: Sequence[int],
        positions: FloatArray,
        cells: Sequence[Cell],
        centroids: FloatArray,
        costs: Sequence[float],
        timings: dict[str, float] | None = None,
    ) -> StepRecord:
        """The record of update k: the state at t_k [s], its cells, centroids C_i [m],
        residual max_i |p_i - C_i| [m] and cost J = sum_i J_i."""
        return StepRecord(
            k=k,
            t=t,
            positions=np.array(positions, dtype=float).reshape(-1, 2),
            centroids=centroids,
            cells=[c.vertices for c in cells],
            neighbours=[c.neighbours for c in cells],
            residual=residual_of(positions, centroids),
            J=float(sum(costs)),
            timings=dict(timings or {}),
            ids=list(ids),
        )

    def is_last(self, rec: StepRecord, settled: bool = True, forced: bool = False) -> bool:
        """The stop rule: converged (and settled: no fault still to come), the duration
        reached, or ``forced`` (Ctrl-C, a wall-time limit). Sets ``converged``; a run whose
        world is empty has nothing covered and is never converged."""
        done = covered(self.scenario, rec.ids, rec.residual)
        if (done and settled) or rec.k >= max_updates(self.scenario) or forced:
            self.converged = done
            return True
        return False

    def take_plans(self, rec: StepRecord, results: Sequence[StepResult | None]) -> FloatArray:
        """B5-B7 summed over the robots of ``rec``: each robot's plan (N,2) [m/s] (None:
        no plan, the robot holds still), fallbacks, H* = sum_i H_i* (when every robot
        has a cost) and the timings [s] summed over robots. Returns the (n,N,2) plans."""
        horizon = self.scenario.params.horizon
        plans = np.zeros((len(results), horizon, 2))
        costs: list[float | None] = []
        for i, res in enumerate(results):
            if res is None:
                costs.append(None)
                continue
            plans[i] = res.plan
            rec.fallbacks += int(res.fallback)
            costs.append(res.cost)
            for key, val in res.timings.items():
                rec.timings[key] = rec.timings.get(key, 0.0) + val
        if costs and all(c is not None for c in costs):
            rec.H_star = float(sum(c for c in costs if c is not None))
        rec.plans = plans
        self.fallbacks += rec.fallbacks
        return plans

    def advance(self, positions: FloatArray, plans: FloatArray) -> FloatArray:
        """C1 over one update: m = update_every steps of dt [s]; counts steps outside S."""
        params = self.scenario.params
        positions, outside = integrate(
            self.scenario.region, positions, plans, params.dt, params.update_every
        )
        self.left_region += outside
        return positions

    def finish(self, rec: StepRecord, t0: float) -> None:
        """Close update ``rec``: its compute time since ``t0`` [s] (perf_counter)."""
        rec.wall = time.perf_counter() - t0
        self.steps.append(rec)

    def result(self, ids: Sequence[int], **extra: Any) -> RunResult:
        """The run so far; ``extra`` are the networked run's fields (missed, dropped...)."""
        sc = self.scenario
        return RunResult(
            sc,
            sc.params.kind,
            list(ids),
            self.steps,
            self.converged,
            time.perf_counter() - self.start,
            self.left_region,
            self.fallbacks,
            **extra,
        )
