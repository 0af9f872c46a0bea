"""The lockstep core: the clock, the stop rule, the step record and its sums, the world's
dynamics, and the one loop that drives them (``Lockstep.run``). A runner is a
``StepSource``: the in-process one (``sim.world.local``) and the simulator process's
(``sim.node.simulator``); a replay counts its recorded updates through the same sums
(``Lockstep.replayed``).

One update k (the paper's Table I), as ``run`` drives a source::

    for k, t in lock.updates():
        sensed = source.sense(k, t)                  # B1-B4: who, where, cells, C_i, J_i
        rec = lock.measure(k, t, ...sensed...)
        if lock.is_last(rec, sensed.settled, sensed.forced):  # the stop rule
            ...                                      # the final update: no plans
        else:
            plans = lock.take_plans(rec, source.plans(rec))   # B5-B7: missed, fallbacks, H*
            source.move(rec, lock.advance(rec.positions, plans, rec))  # C1
        lock.finish(rec, t0); source.recorded(rec)
    result = lock.result(ids)
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from scipy.spatial import cKDTree

from agents.arrays import FloatArray
from agents.control.bodies import reachable_centroids
from agents.control.controllers import StepResult
from agents.geometry.region import ConvexRegion
from agents.geometry.voronoi import Cell
from sim.world.records import RunnerTimings, RunResult, StepRecord
from sim.world.scenario import Scenario


@dataclass(frozen=True)
class Moved:
    """The world after one update's moves: the positions [m], the robot-steps spent
    outside S, and how close the robots came at the dt samples strictly inside the
    update (t_k + s dt, s = 1..m-1; the update's own instant t_k is its record's): the
    smallest distance between two centres [m] (inf: none, or fewer than two robots) and
    the pairs closer than 2 r summed over those samples."""

    positions: FloatArray
    outside: int
    closest: float = math.inf
    collisions: int = 0


def integrate(
    region: ConvexRegion, positions: FloatArray, plans: FloatArray, dt: float, m: int, radius: float
) -> Moved:
    """C1, the world's dynamics: p(t + dt) = p(t) + dt u for the first m inputs of every
    plan (n,N,2) [m/s] (zero-order hold), with ``separation`` at every dt sample the
    update passes through for robots of radius r [m] (``Moved``)."""
    outside, closest, collisions = 0, math.inf, 0
    for step in range(m):
        positions = positions + dt * plans[:, step, :]
        outside += int(np.sum(region.distance_outside(positions) > 1e-9))
        if step < m - 1:
            near, pairs = separation(positions, radius)
            closest, collisions = min(closest, near), collisions + pairs
    return Moved(positions, outside, closest, collisions)


def residual_of(positions: FloatArray, centroids: FloatArray) -> float:
    """r(P) = max_i ||p_i - C_i|| [m] (0 for an empty world)."""
    if len(positions) == 0:
        return 0.0
    return float(np.max(np.linalg.norm(positions - centroids, axis=1)))


#: a pair of robots collides when its centres are closer than 2 r (1 - COLLISION_TOL): two
#: robots on the edges of their buffered cells are 2 r apart to rounding, not closer
COLLISION_TOL = 1e-9


def separation(positions: FloatArray, radius: float) -> tuple[float, int]:
    """The smallest distance between two centres [m] (inf with fewer than two robots) and
    the pairs closer than 2 r, for robots of radius r [m] (none for points), with a k-d
    tree (scipy's cKDTree: O(n log n), not the O(n^2) of every pair)."""
    if len(positions) < 2:
        return math.inf, 0
    tree = cKDTree(positions)
    nearest, _ = tree.query(positions, k=2)
    collisions = len(tree.query_pairs(2.0 * radius * (1.0 - COLLISION_TOL))) if radius > 0 else 0
    return float(np.min(nearest[:, 1])), collisions


def max_updates(scenario: Scenario) -> int:
    """The last update index of a run: ceil(duration / h_c)."""
    return math.ceil(scenario.duration / scenario.params.h_c - 1e-9)


def covered(scenario: Scenario, ids: Sequence[int], residual: float) -> bool:
    """The stop rule's test: robots in the world, and residual [m] under
    residual_tol * diam(S) (an empty world has nothing covered)."""
    return bool(ids) and residual < scenario.residual_tol * scenario.region.diameter


@dataclass
class Sensed:
    """What a runner knows at the start of update k: the robots in the world (``ids``,
    its order), their true positions (n,2) [m], their cells, centroids C_i [m] and costs
    J_i, and whether the stop rule may stop here (``settled``) or must (``forced``)."""

    ids: list[int]
    positions: FloatArray
    cells: Sequence[Cell]
    centroids: FloatArray
    costs: Sequence[float]
    runner: RunnerTimings = field(default_factory=RunnerTimings)  # [s] so far
    settled: bool = True  # no fault is still to come (a run does not stop before it)
    forced: bool = False  # Ctrl-C, a wall-time limit, an emptied world
    #: how many centroids are the robots' word, not computed by the runner: a run stops
    #: as converged only on its own (``StepSource.own_centroids``)
    borrowed: int = 0
    #: networked: the robots' waits that the step's close ended, and the robots whose
    #: centroid was not taken from them as exact (``StepRecord.stale``, ``inexact``)
    stale: int = 0
    inexact: list[int] = field(default_factory=list)


class StepSource(Protocol):
    """One runner's side of the lockstep: where the world comes from and goes to."""

    def sense(self, k: int, t: float) -> Sensed:
        """Update k at t [s] begins: the world, its cells and centroids (B1-B4)."""
        ...

    def own_centroids(self, sensed: Sensed) -> tuple[FloatArray, list[float]]:
        """The centroids [m] and costs the runner computes itself, for every robot."""
        ...

    def plans(self, rec: StepRecord) -> Sequence[StepResult | None]:
        """Every robot's step result (B5-B7) in ``rec.ids`` order; None: no plan came."""
        ...

    def move(self, rec: StepRecord, positions: FloatArray) -> None:
        """The world's positions [m] after update ``rec`` (C1), in ``rec.ids`` order."""
        ...

    def recorded(self, rec: StepRecord) -> None:
        """Update ``rec`` is finished: record it, publish it, tell who watches."""
        ...

    def failed(self, lock: Lockstep, k: int, t: float, err: Exception) -> None:
        """Update k raised ``err``: re-raise it, or end the run with what it has."""
        ...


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
    #: dt steps the world moves per step k: m = update_every in lockstep (one update), 1
    #: in real time (one sensing tick); None: m
    moves_per_step: int | None = None

    def elapsed(self) -> float:
        """[s] wall time since the run's core began."""
        return time.perf_counter() - self.start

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
        runner: RunnerTimings | None = None,
    ) -> StepRecord:
        """The record of update k: the state at t_k [s], its cells, centroids C_i [m],
        residual max_i |p_i - C_i| [m], cost J = sum_i J_i, and how close the robots
        came (``separation``)."""
        positions = np.array(positions, dtype=float).reshape(-1, 2)
        params = self.scenario.params
        closest, collisions = separation(positions, params.radius)
        nbrs = [c.neighbours for c in cells]
        targets, blocked = self.reachable(ids, positions, nbrs, centroids)
        return StepRecord(
            k=k,
            t=t,
            positions=positions,
            centroids=centroids,
            cells=[c.vertices for c in cells],
            neighbours=[c.neighbours for c in cells],
            residual=residual_of(positions, targets),
            J=float(sum(costs)),
            runner=runner if runner is not None else RunnerTimings(),
            ids=list(ids),
            min_separation=closest,
            collisions=collisions,
            blocked=blocked,
        )

    def reachable(
        self,
        ids: Sequence[int],
        positions: FloatArray,
        neighbours: Sequence[Sequence[int]],
        centroids: FloatArray,
    ) -> tuple[FloatArray, list[int]]:
        """The points the robots aim for, (n,2) [m], and the robots their bodies keep from
        their centroid. Points aim for C_i itself. With bodies, a robot aims for C_i
        projected into its buffered cell B_i, and is *blocked* when that point is farther
        than the stop rule's tolerance from C_i: |C_i - proj_B_i(C_i)| > residual_tol
        diam(S), so even at rest it stays off its centroid."""
        params = self.scenario.params
        if not params.buffered:
            return centroids, []
        region = self.scenario.region
        targets = reachable_centroids(region, ids, positions, neighbours, centroids, params.radius)
        gap = np.linalg.norm(np.asarray(centroids) - targets, axis=1)
        tol = self.scenario.residual_tol * region.diameter
        return targets, [rid for rid, g in zip(ids, gap, strict=True) if g > tol]

    def is_last(self, rec: StepRecord, settled: bool = True, forced: bool = False) -> bool:
        """The stop rule: converged (and settled: no fault still to come), the duration
        reached, or ``forced`` (Ctrl-C, a wall-time limit). Sets ``converged``; a run whose
        world is empty has nothing covered and is never converged."""
        done = covered(self.scenario, rec.ids, rec.residual)
        if (done and settled) or rec.k >= max_updates(self.scenario) or forced:
            self.converged = done
            return True
        return False

    def run(self, source: StepSource) -> None:
        """Drive ``source`` update by update until the stop rule says the last."""
        for k, t in self.updates():
            try:
                if self._update(source, k, t):
                    return
            except Exception as err:  # noqa: BLE001 - the source says what a failure does
                source.failed(self, k, t, err)
                return

    def _update(self, source: StepSource, k: int, t: float) -> bool:
        """One update k at t [s] of ``source``; True: it was the last (the stop rule)."""
        t0 = time.perf_counter()
        sensed = source.sense(k, t)
        rec = self._measured(k, t, sensed, sensed.centroids, sensed.costs)
        rec.stale, rec.inexact = sensed.stale, list(sensed.inexact)
        last = self.is_last(rec, sensed.settled, sensed.forced)
        if last and self.converged and sensed.borrowed:
            # converged on the robots' word: a run stops as converged on its own centroids
            # (the record then holds only the runner's: nothing of it is stale or inexact)
            rec = self._measured(k, t, sensed, *source.own_centroids(sensed))
            last = self.is_last(rec, sensed.settled, sensed.forced)
        if not last:
            plans = self.take_plans(rec, source.plans(rec))
            source.move(rec, self.advance(rec.positions, plans, rec))
        self.finish(rec, t0)
        source.recorded(rec)
        return last

    def _measured(
        self, k: int, t: float, sensed: Sensed, centroids: FloatArray, costs: Sequence[float]
    ) -> StepRecord:
        return self.measure(
            k, t, sensed.ids, sensed.positions, sensed.cells, centroids, costs, sensed.runner
        )

    def take_plans(self, rec: StepRecord, results: Sequence[StepResult | None]) -> FloatArray:
        """B5-B7 summed over the robots of ``rec``: each robot's plan (N,2) [m/s] (None:
        no plan came, the robot holds still and is ``missed``), fallbacks, H* = sum_i H_i*
        (when every robot has a cost) and the timings [s] summed over robots. Returns the
        (n,N,2) plans."""
        horizon = self.scenario.params.horizon
        plans = np.zeros((len(results), horizon, 2))
        costs: list[float | None] = []
        rec.missed = [rid for rid, res in zip(rec.ids, results, strict=True) if res is None]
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

    def advance(
        self, positions: FloatArray, plans: FloatArray, rec: StepRecord | None = None
    ) -> FloatArray:
        """C1 over one update: m = update_every steps of dt [s]; counts steps outside S
        and, into ``rec`` (the update moved from), how close the robots came at the dt
        samples inside it."""
        params = self.scenario.params
        moves = params.update_every if self.moves_per_step is None else self.moves_per_step
        moved = integrate(self.scenario.region, positions, plans, params.dt, moves, params.radius)
        self.left_region += moved.outside
        if rec is not None:
            rec.min_separation = min(rec.min_separation, moved.closest)
            rec.collisions += moved.collisions
        return moved.positions

    def finish(self, rec: StepRecord, t0: float) -> None:
        """Close update ``rec``: its compute time since ``t0`` [s] (perf_counter)."""
        rec.wall = time.perf_counter() - t0
        self.steps.append(rec)

    def replayed(self, rec: StepRecord) -> None:
        """A recorded update, summed as the run summed it: its fallbacks, its robot-steps
        outside S (its recorded positions moved again by its recorded plans: the same
        function on the same numbers) and, for the last one, the stop rule's verdict."""
        self.fallbacks += rec.fallbacks
        rec.min_separation, rec.collisions = separation(rec.positions, self.scenario.params.radius)
        if len(rec.positions):
            _, rec.blocked = self.reachable(rec.ids, rec.positions, rec.neighbours, rec.centroids)
        if rec.plans is not None and len(rec.positions):
            self.advance(rec.positions, rec.plans, rec)
        self.converged = covered(self.scenario, rec.ids, rec.residual)
        self.steps.append(rec)

    def result(self, ids: Sequence[int], wall_time: float | None = None, **extra: Any) -> RunResult:
        """The run so far (``wall_time`` [s]: since the core began, unless given);
        ``extra`` are the networked run's fields (dropped, stale, ...)."""
        sc = self.scenario
        return RunResult(
            sc,
            sc.params.kind,
            list(ids),
            self.steps,
            self.converged,
            time.perf_counter() - self.start if wall_time is None else wall_time,
            self.left_region,
            self.fallbacks,
            missed=sum(len(s.missed) for s in self.steps),
            **extra,
        )
