"""The networked world's updates: the lockstep's ``StepSource`` over the network.

Per update k at t_k [s]: planned faults fire and the tokens say who is in the world; the
world's roster and every robot's pose go out; while the agents work, the true cells are
cut for the record; then the agents' centroids and plans come in (``Waits.collect``),
the centroids trusted or computed; the robots move; the update is recorded and its
metrics published. Each phase is timed (``RunnerTimings``). The real-time clock
(``sim.node.realtime``) drives the same phases on the wall clock.
"""

from __future__ import annotations

import sys
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field

from agents.arrays import FloatArray
from agents.control.controllers import StepResult
from agents.geometry.tessellation import Tessellation, tessellate
from agents.net import protocol
from sim.node.config import SimConfig
from sim.node.inbox import Inbox
from sim.node.journal import Journal
from sim.node.waits import Waits
from sim.world.lockstep import Lockstep, Sensed
from sim.world.membership import Membership
from sim.world.records import RunnerTimings, StepRecord
from sim.world.scenario import Scenario
from sim.world.truth import Truth, record_centroids


def close_message(sim: str, k: int, t: float, due: list[int] | None = None) -> bytes:
    """The ``sim/control`` ``close`` of step k at t [s] of the simulator ``sim`` (its
    token's nonce): in part (``due``: the robots whose centroids are still to come, the
    only ones still waited for), or for good (None: nobody waits for anything of that
    step any more)."""
    extra = {} if due is None else {"due": due}
    return protocol.encode("control", k, t, cmd="close", sim=sim, **extra)


@dataclass
class StepClocks:
    """[s] the clocks of one update at its phases (perf_counter, thread CPU time, and the
    simulator's running totals of handling and raw recording)."""

    wall: float
    cpu: float
    handled: float
    raw_wall: float
    raw_cpu: float
    published: float = 0.0  # the poses are out
    cut: float = 0.0  # the true cells are cut
    collected: float = 0.0  # the agents' centroids and plans are in

    @classmethod
    def now(cls, inbox: Inbox, journal: Journal) -> StepClocks:
        return cls(
            time.perf_counter(),
            time.thread_time(),
            inbox.handle_time,
            journal.raw_time,
            journal.raw_cpu,
        )


@dataclass
class NetworkSource:
    """The updates of one networked run (the module docstring), on the simulator's parts.

    ``put`` publishes and records one of the simulator's own samples, ``nonce`` names
    the simulator (its token's), ``before_step`` is called at each update's t [s] before
    the tokens are applied, and ``settled`` says whether the stop rule may stop at t [s].
    """

    config: SimConfig
    members: Membership
    inbox: Inbox
    truth: Truth
    journal: Journal
    waits: Waits
    put: Callable[[str, bytes], None]
    nonce: str
    settled: Callable[[float], bool]
    finish: threading.Event  # set: end at the next step
    started: float  # [s] perf_counter: the run began
    before_step: Callable[[float], None] | None = None
    on_step: Callable[[StepRecord], None] | None = None
    #: why the run ended before its time, if it failed (the world emptied): one line
    failure: str | None = None
    _finish_at: int | None = field(default=None, init=False)  # the last step, once finish
    _clocks: StepClocks = field(init=False)  # the step's clocks at its phases
    _cells: Tessellation = field(init=False)  # the step's true cells
    _world: bytes = field(init=False)  # the step's sim/world payload
    _step: tuple[int, float, list[int], FloatArray] = field(init=False)  # k, t, ids, poses

    @property
    def scenario(self) -> Scenario:
        return self.config.scenario

    def sense(self, k: int, t: float) -> Sensed:
        """Update k at t [s] begins: planned faults, the tokens, the world's poses out;
        while the agents work, the true cells for the record; then the agents' centroids
        and plans (``Waits.collect``), the centroids trusted or computed (``_centroids``)."""
        self.begin(k)
        emptied = self.world_at(t)
        ids, positions = self.members.ids(), self.members.positions()
        self.inbox.begin(ids)
        self.publish_poses(k, t, ids, positions)
        clocks = self._clocks
        clocks.published = time.perf_counter()
        self._cells = tessellate(self.scenario.region, ids, positions)
        self.truth.cut(self._cells)
        clocks.cut = time.perf_counter()
        self.waits.collect(k, t, self._close)
        clocks.collected = time.perf_counter()
        centroids, costs, borrowed = self._centroids(self._cells)
        self.journal.neighbours(t, self._cells)
        forced = self.ended(k) or emptied
        return Sensed(
            ids,
            positions,
            self._cells,
            centroids,
            costs,
            RunnerTimings(cells=clocks.cut - clocks.published),
            settled=self.settled(t),
            forced=forced,
            borrowed=borrowed,
            stale=self.inbox.stale,
            inexact=[
                c.owner
                for c in self._cells
                if not self.inbox.reported.get(c.owner, {}).get("exact")
            ],
        )

    def begin(self, k: int) -> None:
        """Step k begins: what is recorded now is of it; its clocks start."""
        self.inbox.k = k
        self._clocks = StepClocks.now(self.inbox, self.journal)

    def world_at(self, t: float) -> bool:
        """Who is in the world at sim time t [s]: planned faults fire, what came is
        handled (tokens too), the simulator's own freezes outlived, the tokens applied;
        an emptied world waits for a robot that may come back. True if it stays empty."""
        if self.before_step is not None:
            self.before_step(t)
        waits = self.waits
        waits.drain()  # what came in since the last step, tokens too
        waits.check_freeze()
        waits.outlive(t, self.finish)
        waits.update_membership(t)
        if not self.members.world:
            self.failure = waits.await_return(t, self.finish)
        return not self.members.world

    def ended(self, k: int) -> bool:
        """Whether the run must end at step k: Ctrl-C (one more step after it, to take in
        what was noticed until then) or the wall-time limit."""
        if self.finish.is_set() and self._finish_at is None:
            self._finish_at = k + 1
        wall_limit = self.config.wall_limit
        return (self._finish_at is not None and k >= self._finish_at) or (
            wall_limit is not None and time.perf_counter() - self.started > wall_limit
        )

    def own_centroids(self, sensed: Sensed) -> tuple[FloatArray, list[float]]:
        centroids, costs, _ = self._centroids(self._cells, borrow=False)
        return centroids, costs

    def plans(self, rec: StepRecord) -> list[StepResult | None]:
        """The plans of the step that came, as step results (None: missed)."""
        return [self.inbox.result(rid) for rid in rec.ids]

    def move(self, rec: StepRecord, positions: FloatArray) -> None:
        """The robots' true positions [m] after the update, and where the step's wall
        time went (``RunnerTimings``)."""
        self.members.move(rec.ids, positions)
        clocks, runner = self._clocks, rec.runner
        runner.publish = clocks.published - clocks.wall
        runner.wait_plans = clocks.collected - clocks.cut
        runner.handle = self.inbox.handle_time - clocks.handled
        runner.finish = time.perf_counter() - clocks.collected

    def recorded(self, rec: StepRecord) -> None:
        """Record update ``rec`` and publish its metrics, timed (``RunnerTimings``: the
        step's CPU time and its raw samples' recording, then the update's)."""
        clocks, runner = self._clocks, rec.runner
        raw_cpu = self.journal.raw_cpu - clocks.raw_cpu
        runner.cpu = time.thread_time() - clocks.cpu - raw_cpu
        runner.record_raw = self.journal.raw_time - clocks.raw_wall
        t_record, cpu_record = time.perf_counter(), time.thread_time()
        self._finish_step(rec)
        runner.record = time.perf_counter() - t_record
        runner.record_cpu = raw_cpu + time.thread_time() - cpu_record

    def failed(self, lock: Lockstep, k: int, t: float, err: Exception) -> None:
        """Update k raised: the error as a world event (and on stderr). A run that failed
        before finishing any update gets one of the world as it is, measured by the
        simulator alone, so that it still has a summary."""
        traceback.print_exception(err, file=sys.stderr)
        self.journal.event(t, f"step {k} failed: {type(err).__name__}: {err}", kind="error")
        if lock.steps:
            return
        ids, positions = self.members.ids(), self.members.positions()
        cells = tessellate(self.scenario.region, ids, positions)
        centroids, costs, _ = self._centroids(cells, borrow=False)
        rec = lock.measure(k, t, ids, positions, cells, centroids, costs)
        lock.finish(rec, time.perf_counter())
        self._finish_step(rec)

    def publish_poses(self, k: int, t: float, ids: list[int], positions: FloatArray) -> None:
        """B1's input: the world of step k once (who is in it, and in which tile), then
        every robot's sensed pose p_i(t_k) [m]; the truth the agents' messages of step k
        are checked against."""
        self.truth.pose(k, ids, positions)
        self._world = protocol.encode(
            "world", k, t, ids=ids, tiles=self.config.grid.indices(positions), sim=self.nonce
        )
        self._step = (k, t, ids, positions)
        self.put(f"{self.config.prefix}/sim/world", self._world)
        for group in self.members.by_process(ids):
            self._put_poses(group)

    def resend(self, rid: int) -> None:
        """Robot rid's token came back while the step waited for it (a link that lapsed
        and reconnected, ``agents.net.liveness``): what was sent to its process meanwhile
        may be lost, so the step's world and rid's pose go out again (an agent takes a
        step's world and a pose it has already as they were)."""
        _, _, ids, _ = self._step
        if rid in ids:
            self.put(f"{self.config.prefix}/sim/world", self._world)
            self._put_poses([(ids.index(rid), rid)])

    def _put_poses(self, group: list[tuple[int, int]]) -> None:
        """The step's poses of one process's robots ((row, id) of the step), batched."""
        k, t, _, positions = self._step
        poses = [
            protocol.message("pose", k, t, id=rid, p=positions[row].tolist(), sim=self.nonce)
            for row, rid in group
        ]
        for first, payload in protocol.batches(poses):
            self.put(protocol.key(self.config.swarm, "robot", first, "pose"), payload)

    def _close(self, k: int, t: float, due: list[int] | None) -> None:
        self.put(f"{self.config.prefix}/sim/control", close_message(self.nonce, k, t, due))

    def _centroids(
        self, cells: Tessellation, borrow: bool = True
    ) -> tuple[FloatArray, list[float], int]:
        """The record's centroids and costs, and how many were the agents' (``borrow``:
        may any be; ``sim.world.truth.record_centroids``)."""
        reported = self.inbox.reported if borrow else {}
        return record_centroids(cells, reported, self.scenario.density)

    def _finish_step(self, rec: StepRecord) -> None:
        """Record update ``rec`` (``Journal.update``) and publish its metrics."""
        missed = rec.missed
        dropped = self.inbox.traffic.dropped_counts()
        self.journal.update(rec, dropped)
        self.put(
            f"{self.config.prefix}/sim/metrics",
            protocol.encode(
                "metrics",
                rec.k,
                rec.t,
                residual=rec.residual,
                J=rec.J,
                H_star=rec.H_star,
                missed=missed,
                dropped=dropped,
            ),
        )
        if self.on_step:
            self.on_step(rec)
