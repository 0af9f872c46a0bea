"""The simulator on the wall clock: real time, beside the lockstep loop.

Sim time runs at ``speed`` sim seconds per wall second from the run's first tick. At
every sensing tick k (sim time t_k = k dt):

1. it waits, handling what arrives, until the tick's wall time ``start + t_k / speed``;
2. planned faults fire and the tokens say who is in the world, as in lockstep;
3. the world's roster and every robot's pose p_i(t_k) go out, stamped k;
4. the true cells, centroids, residual and J: the metrics of every tick, recorded;
5. physics: each robot applies the input of the newest plan of its that has arrived, the
   one for now: ``u_j``, ``j = k - k_plan`` (a plan is stamped with the tick of the pose
   it was made from), and holds still past the horizon
   (``agents.machine.timed.input_at``):
   ``p(t_k + dt) = p(t_k) + dt u_j``.

**The physics rate is the sensing rate, 1/dt of sim time.** A plan's inputs are constant
over each dt of the grid its stamp lies on, so integrating p' = u once per dt is exact;
a finer rate would give the same positions. A plan that arrives during a tick takes
effect at the next one: its latency is counted in whole ticks.

Nobody waits for anybody: a robot whose plan is late keeps following the one it
announced. What a tick measures of the robots' clocks is summed in ``ClockStats``.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from agents.arrays import FloatArray
from agents.geometry.density import Density
from agents.geometry.tessellation import Tessellation, tessellate
from agents.geometry.voronoi import all_cell_metrics
from agents.machine.timed import LEAD
from sim.node.inbox import Inbox
from sim.node.journal import Journal
from sim.node.waits import Waits
from sim.world.lockstep import Lockstep, covered
from sim.world.membership import Membership
from sim.world.records import RunnerTimings, StepRecord
from sim.world.scenario import Scenario


def _metrics(cells: Tessellation, density: Density) -> tuple[FloatArray, list[float]]:
    """The record's centroids C_i [m] and costs J_i of a tick, from the vectorised cut in
    one batch. No agent's centroid is of this very tick, so none stands for the true one
    (lockstep borrows the agents' exact ones, and cuts the others again with the agents'
    own code to equal them to the bit; real time has nothing to equal)."""
    metrics = all_cell_metrics([cells[row] for row in range(len(cells))], density)
    centroids = np.array([m.centroid for m in metrics], dtype=float).reshape(-1, 2)
    return centroids, [m.cost for m in metrics]


def _percentile(values: Sequence[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if len(values) else None


def _speed(lock: Lockstep) -> float | None:
    """[sim s / wall s] the sim time a run reached over its wall time (below the speed
    asked for when the simulator fell behind the wall clock)."""
    wall = lock.elapsed()
    return lock.steps[-1].t / wall if lock.steps and wall > 0 else None


@dataclass
class ClockStats:
    """What a real-time run measured of the robots' clocks: plans per robot, the ticks
    from a plan's pose to its first applied input, the ages of the neighbours' data each
    plan used, and every robot's timer (ticks due, skipped)."""

    dt: float  # [s]
    plans: dict[int, int] = field(default_factory=dict)  # robot -> plans applied
    in_world: dict[int, int] = field(default_factory=dict)  # robot -> ticks in the world
    latencies: list[int] = field(default_factory=list)  # [ticks] pose -> first input
    ages: list[float] = field(default_factory=list)  # [s] of sim time
    timers: dict[int, tuple[int, int]] = field(default_factory=dict)  # id -> (ticks, skipped)
    held: int = 0  # robot-ticks with no plan input (none came, or it ran out)
    #: plans the world took later than the tick after their pose, applied or overtaken:
    #: their robot moved, for a tick or more, otherwise than its plan announced (the
    #: bodies' guarantee in real time counts on none: docs/algorithm.md, "Bodies in real
    #: time")
    late_plans: int = 0
    #: ticks whose world (and poses) went out a whole tick behind the wall clock: counted
    #: when they are sent, so that what the recording shows (their send times) agrees
    late_ticks: int = 0

    def took(self, msg: dict[str, Any]) -> None:
        """A vetted plan message arrived: its robot's timer and its neighbours' ages."""
        rid = msg["id"]
        newer = msg.get("ticks", -1) >= self.timers.get(rid, (-1, 0))[0]
        if "ticks" in msg and "overruns" in msg and newer:  # a late plan's counts are older
            self.timers[rid] = (msg["ticks"], msg["overruns"])
        self.ages.extend(msg.get("ages", ()))

    def summary(self, lock: Lockstep, speed: float) -> dict[str, Any]:
        """The summary.json fields of a real-time run (rates in Hz of sim time), with
        the ``speed`` asked for and the speed achieved [sim s / wall s]: the sim time
        reached over the run's wall time."""
        rates = [
            self.plans.get(rid, 0) / (n * self.dt) for rid, n in self.in_world.items() if n > 0
        ]
        lat_ms = [n * self.dt * 1e3 for n in self.latencies]
        ages_ms = [a * 1e3 for a in self.ages]
        due = sum(t for t, _ in self.timers.values())
        skipped = sum(s for _, s in self.timers.values())
        return {
            "control_rate_hz": {
                "median": _percentile(rates, 50),
                "min": min(rates) if rates else None,
            },
            "plan_latency_ms": {"median": _percentile(lat_ms, 50), "p99": _percentile(lat_ms, 99)},
            "neighbour_age_ms": {
                "median": _percentile(ages_ms, 50),
                "p99": _percentile(ages_ms, 99),
            },
            "overruns": skipped,
            "ticks": due,
            "ticks_kept": (due - skipped) / due if due else None,
            "held_robot_ticks": self.held,
            "late_plans": self.late_plans,
            "sim_late_ticks": self.late_ticks,
            "speed": speed,
            "speed_achieved": _speed(lock),
        }


class TickedWorld(Protocol):
    """What the real-time clock needs of the networked world it runs (the simulator's
    updates, ``sim.node.source.NetworkSource``): its parts, and the phases of an update
    that lockstep runs too."""

    @property
    def scenario(self) -> Scenario: ...

    @property
    def members(self) -> Membership: ...

    @property
    def inbox(self) -> Inbox: ...

    @property
    def journal(self) -> Journal: ...

    @property
    def waits(self) -> Waits: ...

    @property
    def finish(self) -> threading.Event: ...

    def begin(self, k: int) -> None:
        """Tick k begins: what is recorded now is of it."""
        ...

    def world_at(self, t: float) -> bool:
        """Who is in the world at t [s] (planned faults, tokens); True: it is empty."""
        ...

    def publish_poses(self, k: int, t: float, ids: list[int], positions: FloatArray) -> None:
        """The world's roster and every robot's pose p_i(t_k) [m] out, stamped k."""
        ...

    def settled(self, t: float) -> bool:
        """Whether the stop rule may stop at t [s] (no fault still to come)."""
        ...

    def ended(self, k: int) -> bool:
        """Whether the run must end at tick k (Ctrl-C, the wall-time limit)."""
        ...

    def recorded(self, rec: StepRecord) -> None:
        """Tick ``rec`` is finished: record it and publish its metrics."""
        ...


class RealtimeClock:
    """Runs a networked world on the wall clock (the module docstring)."""

    def __init__(self, world: TickedWorld, speed: float) -> None:
        self.world = world
        self.speed = speed  # [sim s / wall s]
        self.dt = world.scenario.params.dt
        self.stats = ClockStats(self.dt)
        #: robot -> (tick of the pose it was made from, plan (N,2) [m/s]): the newest
        self.newest: dict[int, tuple[int, FloatArray]] = {}
        self._applied: dict[int, int] = {}  # robot -> k_plan of the plan it applies

    def run(self, lock: Lockstep) -> None:
        """Tick until the stop rule (converged and settled, the duration, forced)."""
        world = self.world
        lock.moves_per_step = 1  # a tick is one dt
        last = math.ceil(world.scenario.duration / self.dt - 1e-9)
        start = time.monotonic()
        for k in range(last + 1):
            due = start + k * self.dt / self.speed
            world.waits.pump(due, world.finish.is_set)
            if self._tick(lock, k, k * self.dt, k == last, due):
                return

    def _tick(self, lock: Lockstep, k: int, t: float, at_end: bool, due: float) -> bool:
        """Sensing tick k at t [s], due at monotonic time ``due`` [s] (the module
        docstring, 2-5); True: it was the last."""
        world, t0 = self.world, time.perf_counter()
        world.begin(k)
        emptied = world.world_at(t)
        ids, positions = world.members.ids(), world.members.positions()
        world.publish_poses(k, t, ids, positions)
        published = time.perf_counter()
        if time.monotonic() - due > self.dt / self.speed:  # sent a tick late or more
            self.stats.late_ticks += 1
        fallbacks = self._take_plans(k)
        cells = tessellate(world.scenario.region, ids, positions)
        world.journal.neighbours(t, cells)
        centroids, costs = _metrics(cells, world.scenario.density)
        runner = RunnerTimings(publish=published - t0, cells=time.perf_counter() - published)
        rec = lock.measure(k, t, ids, positions, cells, centroids, costs, runner)
        rec.fallbacks = fallbacks
        lock.fallbacks += fallbacks
        done = covered(world.scenario, ids, rec.residual) and world.settled(t)
        last = done or at_end or emptied or world.ended(k)
        lock.converged = done or (last and covered(world.scenario, ids, rec.residual))
        if not last:
            rec.plans = self._inputs(k, ids)
            world.members.move(ids, lock.advance(positions, rec.plans))
        lock.finish(rec, t0)
        world.recorded(rec)
        return last

    def _take_plans(self, k: int) -> int:
        """The plans that came since the last tick, taken at tick k: each robot's newest
        is kept, and every one taken after the tick after its pose counts as late
        (applied or overtaken: either way its robot's neighbours heard a plan the world
        did not move it along). Returns how many of them were fallbacks."""
        fallbacks = 0
        for msg in self.world.inbox.take_arrived():
            self.stats.took(msg)
            fallbacks += bool(msg["fallback"])
            rid, k_plan = msg["id"], msg["k"]
            self.stats.late_plans += int(k - k_plan > LEAD)
            if rid not in self.newest or k_plan > self.newest[rid][0]:
                self.newest[rid] = (k_plan, np.array(msg["u"], dtype=float))
        return fallbacks

    def _inputs(self, k: int, ids: Sequence[int]) -> FloatArray:
        """(n,N,2) [m/s] the plans in effect over tick k, each from its input for now
        on (the first is applied); counts plans applied, first inputs' latencies and
        robot-ticks held still."""
        horizon = self.world.scenario.params.horizon
        out = np.zeros((len(ids), horizon, 2))
        for gone in set(self.newest) - set(ids):  # a robot back from absence starts anew
            del self.newest[gone]
        for row, rid in enumerate(ids):
            self.stats.in_world[rid] = self.stats.in_world.get(rid, 0) + 1
            entry = self.newest.get(rid)
            if entry is None or k - entry[0] >= horizon:
                self.stats.held += 1
                continue
            k_plan, plan = entry
            if self._applied.get(rid) != k_plan:  # its first input applied now
                self._applied[rid] = k_plan
                self.stats.plans[rid] = self.stats.plans.get(rid, 0) + 1
                self.stats.latencies.append(k - k_plan)
            j = k - k_plan  # u_j, u_j+1, ... from now on (input_at, for the horizon)
            out[row, : horizon - j] = plan[j:]
        return out
