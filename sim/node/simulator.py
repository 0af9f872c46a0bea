"""The simulator process: true positions, the lockstep clock, the recording.

Per update k: publish every robot's ``robot/<id>/pose``; collect ``agent/<id>/plan`` for
step k from every robot in the world until all have arrived or the step deadline passes
(a late robot holds still and the miss is recorded); integrate p(t + dt) = p(t) + dt u
for m = update_every steps; compute cells, centroids and the metrics from the true
positions; record. Every sample seen on ``drhcc/<swarm>/**`` goes to the MCAP file as it
arrives (log time = receive time, publish time = the sim time of the current step), next
to the per-update ``world/*`` channels that the in-process runner writes too.
"""

from __future__ import annotations

import json
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from agents.arrays import FloatArray
from agents.control.controllers import StepResult
from agents.geometry.tessellation import Tessellation, tessellate
from agents.machine.heard import STALE_LIMIT
from agents.net import protocol
from agents.net.bus import Bus, Event
from sim.node.config import STARTUP_TIMEOUT, SimConfig, tile_grid
from sim.node.freeze import FreezeWatch
from sim.node.inbox import Inbox, Traffic
from sim.node.journal import Journal
from sim.node.linktable import LinkTable
from sim.node.realtime import RealtimeClock
from sim.node.waits import Waits
from sim.record.foxglove import write_density
from sim.record.outputs import SCHEMA_VERSION
from sim.record.recording import LiveSink, Recorder
from sim.world.lockstep import Lockstep, Sensed
from sim.world.membership import Membership
from sim.world.records import RunnerTimings, RunResult, StepRecord
from sim.world.scenario import Scenario
from sim.world.truth import Truth, record_centroids


def scenario_message(
    scenario: Scenario,
    swarm: str,
    step_timeout: float,
    extra_ids: tuple[int, ...] = (),
    faults: dict[str, Any] | None = None,
    stale_limit: int = STALE_LIMIT,
    sim: str | None = None,
    clock: tuple[str, float] = ("lockstep", 1.0),
) -> bytes:
    """The ``sim/scenario`` payload agents fetch at start; ``sim`` names the simulator
    (the nonce of its token ``alive/sim/<sim>``), whose controls alone agents obey;
    ``clock``: (how time runs, speed [sim s / wall s]), sent unless lockstep."""
    params = asdict(scenario.params)
    return protocol.encode(
        "scenario",
        0,
        0.0,
        swarm=swarm,
        region=scenario.region.vertices.tolist(),
        density=scenario.density_table,
        params=params,
        ids=list(scenario.ids) + [i for i in extra_ids if i not in scenario.ids],
        positions=np.asarray(scenario.positions).tolist(),
        step_timeout=step_timeout,
        tiles=tile_grid(scenario).as_dict(),
        stale_limit=stale_limit,
        **({"faults": faults} if faults else {}),
        **({"sim": sim} if sim is not None else {}),
        **({"clock": clock[0], "speed": clock[1]} if clock[0] != "lockstep" else {}),
    )


def stop_message(sim: str, k: int, h_c: float) -> bytes:
    """The ``sim/control`` ``stop`` of the simulator ``sim`` (its token's nonce) at step
    k (t = k h_c [s]; h_c: the sim time per step, dt in real time): agents leave on it,
    and on no one else's (docs/reliability.md)."""
    return protocol.encode("control", k, k * h_c, cmd="stop", sim=sim)


@dataclass
class _StepClocks:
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
    def now(cls, sim: Simulator) -> _StepClocks:
        return cls(
            time.perf_counter(),
            time.thread_time(),
            sim.inbox.handle_time,
            sim.journal.raw_time,
            sim.journal.raw_cpu,
        )


#: the simulator's hooks: called before each update with (simulator, t [s]), and with
#: each ``fault/request`` payload
BeforeStep = Callable[["Simulator", float], None]
RequestHandler = Callable[["Simulator", bytes], None]


@dataclass
class Simulator:
    """Owns the world of one swarm on an open Bus; ``run()`` steps it to the end.

    ``config`` is fixed; ``members`` says who is in the world; the hooks are wired by the
    launcher (``before_step`` fires planned faults, ``on_request`` answers runtime fault
    requests: without it such requests are recorded and dropped).
    """

    bus: Bus
    config: SimConfig
    recorder: Recorder | None
    members: Membership
    on_step: Callable[[StepRecord], None] | None = None
    before_step: BeforeStep | None = None
    on_request: RequestHandler | None = None
    links: LinkTable = field(default_factory=LinkTable)  # the agents' link faults
    last_fault_time: float | None = None  # [s] no convergence stop before this
    finish: threading.Event = field(default_factory=threading.Event)  # end at next step
    #: why the run ended before its time, if it failed (the world emptied): one line
    failure: str | None = None
    truth: Truth = field(init=False)  # what the agents' messages are checked against
    journal: Journal = field(init=False)  # what it writes down
    inbox: Inbox = field(init=False)  # what reaches it, and the current update ``k``
    waits: Waits = field(init=False)  # for events, for a step's plans, through outages
    _finish_at: int | None = field(default=None, init=False)  # the last step, once finish
    _started: float = field(default=0.0, init=False)  # [s] perf_counter: the run began
    _clocks: _StepClocks = field(init=False)  # the step's clocks at its phases
    _cells: Tessellation = field(init=False)  # the step's true cells

    def __post_init__(self) -> None:
        cfg = self.config
        self.truth = Truth.of(cfg.scenario, cfg.truth_limit, cfg.realtime)
        self.journal = Journal(self.recorder, cfg.scenario, cfg.swarm, cfg.scene_hz, cfg.step_time)
        hook = self.on_request
        requests = None if hook is None else partial(hook, self)
        self.inbox = Inbox(cfg.swarm, self.journal, self.members, self.truth, requests)
        self.inbox.keep_plans = cfg.realtime
        self.waits = Waits(self.bus, cfg, self.inbox, self.members, self.journal)

    @property
    def k(self) -> int:
        """The current update."""
        return self.inbox.k

    @property
    def traffic(self) -> Traffic:
        return self.inbox.traffic

    @property
    def events(self) -> list[tuple[float, str]]:
        """The world events that are markers, (t [s], text)."""
        return self.journal.events

    @property
    def scenario(self) -> Scenario:
        return self.config.scenario

    @property
    def swarm(self) -> str:
        return self.config.swarm

    @property
    def prefix(self) -> str:
        return self.config.prefix

    @property
    def alive(self) -> set[int]:
        """Robots whose liveliness token is alive."""
        return self.members.alive

    @property
    def dropped(self) -> protocol.DropCounter:
        return self.traffic.dropped

    def start(self) -> None:
        """Subscribe, serve the scenario, declare the sim's token."""
        cfg = self.config
        # what the sim publishes itself is recorded as it goes out (put), not heard back
        self.bus.subscribe(f"{self.prefix}/**", remote_only=True)
        self.bus.watch_liveliness(f"{self.prefix}/alive/**")
        self.bus.serve(  # built per query: runtime faults change ids and link faults
            f"{self.prefix}/sim/scenario",
            lambda: scenario_message(
                cfg.scenario,
                cfg.swarm,
                cfg.step_timeout,
                self.members.extra_ids,
                self.links.table,
                cfg.stale_limit,
                self.bus.nonce,
                (cfg.clock, cfg.speed),
            ),
        )
        self.bus.token(f"{self.prefix}/alive/sim/{self.bus.nonce}")
        self.waits.watch = FreezeWatch().start()

    # -- samples -----------------------------------------------------------------------

    def put(self, key: str, payload: bytes) -> None:
        """Publish one of the simulator's own samples, and record it (log time: now)."""
        self.journal.raw(key, payload, time.time_ns(), self.k)
        self.bus.put(key, payload)

    def handle(self, ev: Event) -> None:
        """One event, into the inbox (recorded, vetted, used)."""
        self.inbox.handle(ev)

    def wait_for_robots(
        self, timeout: float = STARTUP_TIMEOUT, failed: Callable[[], str | None] | None = None
    ) -> None:
        """Block until every scenario robot's token is alive (``Waits.wait_for_robots``)."""
        self.waits.wait_for_robots(timeout, failed)

    def wait_for_added(self, t: float, rids: Iterable[int], timeout: float) -> None:
        """Block until robots added at t [s] are up (``Waits.wait_for_added``)."""
        self.waits.wait_for_added(t, rids, timeout)

    def _close(self, k: int, t: float, due: list[int] | None) -> None:
        self.put(f"{self.prefix}/sim/control", self.close_payload(k, t, due))

    # -- faults and world events ---------------------------------------------------------

    def set_link_faults(self, table: dict[str, Any]) -> None:
        """A new link-fault table (a runtime fault): the agents get it on ``sim/faults``
        before the next step's poses, late joiners with the scenario."""
        self.links.table = table
        message = self.links.message(self.k, self.config.step_time, self.bus.nonce)
        self.put(f"{self.prefix}/sim/faults", message)

    def fault_until(self, t: float) -> None:
        """A fault acts until sim time t [s]: the run does not stop on convergence before."""
        self.last_fault_time = max(self.last_fault_time or 0.0, t)

    def record_event(self, t: float, text: str) -> None:
        """A fault or other world event at sim time t [s], in the recording and plots."""
        self._event(t, text, kind="fault")

    def _event(self, t: float, text: str, marker: bool = True, **fields: Any) -> None:
        self.journal.event(t, text, marker, **fields)

    def settled(self, t: float) -> bool:
        """No scheduled fault is still to come (a run does not stop before its faults),
        no robot is expected back, and the run is not held open for runtime faults."""
        if self.config.hold or self.members.waiting_for_someone:
            return False
        return self.last_fault_time is None or t > self.last_fault_time

    # -- the run -----------------------------------------------------------------------

    def run(self) -> RunResult:
        """Step the world to the end (the lockstep core's stop rule) and say stop.

        A step that raises ends the run cleanly: the error is a world event (recorded,
        and in the result's events, so in summary.json), the agents are told to stop,
        and the result holds every update finished before it."""
        lock = Lockstep(self.scenario)
        self._started = lock.start
        clock = None
        try:
            if self.config.realtime:
                clock = RealtimeClock(self, self.config.speed)
                clock.run(lock)
            else:
                lock.run(self)
        finally:
            if self.waits.watch is not None:
                self.waits.watch.stop()
        self.put(f"{self.prefix}/sim/control", self.stop_payload())
        steps = lock.steps
        measured = clock.stats.summary(lock) if clock is not None else {}
        self.journal.clock(steps[-1].t if steps else 0.0, self.config.clock, measured)
        return lock.result(
            steps[-1].ids if steps else list(self.scenario.ids),
            clock=self.config.clock,
            realtime=measured,
            dropped=self.traffic.dropped_counts(),
            stale=sum(self.traffic.agent_stale.values()),
            link=self.traffic.link_decisions(),
            received_per_robot_step=self.traffic.rx.per_robot_step(),
            removed=list(self.members.removed),
            added=list(self.members.added),
            events=list(self.events),
            failure=self.failure,
        )

    def stop_payload(self) -> bytes:
        """This simulator's ``stop`` at the current step (agents check who sends it)."""
        return stop_message(self.bus.nonce, self.k, self.config.step_time)

    def close_payload(self, k: int, t: float, due: list[int] | None = None) -> bytes:
        """This simulator's ``close`` of step k at t [s]: in part (``due``: the robots
        whose centroids are still to come, the only ones still waited for), or for good
        (None: nobody waits for anything of that step any more)."""
        extra = {} if due is None else {"due": due}
        return protocol.encode("control", k, t, cmd="close", sim=self.bus.nonce, **extra)

    # -- the lockstep's source (sim.world.lockstep.StepSource) --------------------------------

    def sense(self, k: int, t: float) -> Sensed:
        """Update k at t [s] begins: planned faults, the tokens, the world's poses out;
        while the agents work, the true cells for the record; then the agents' centroids
        and plans (``_collect``), the centroids trusted or computed (``_centroids``)."""
        self.begin(k)
        emptied = self.world_at(t)
        waits = self.waits
        ids, positions = self.members.ids(), self.members.positions()
        self.inbox.begin(ids)
        self.publish_poses(k, t, ids, positions)
        clocks = self._clocks
        clocks.published = time.perf_counter()
        self._cells = tessellate(self.scenario.region, ids, positions)
        self.truth.cut(self._cells)
        clocks.cut = time.perf_counter()
        waits.collect(k, t, self._close)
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
        self._clocks = _StepClocks.now(self)

    def world_at(self, t: float) -> bool:
        """Who is in the world at sim time t [s]: planned faults fire, what came is
        handled (tokens too), the simulator's own freezes outlived, the tokens applied;
        an emptied world waits for a robot that may come back. True if it stays empty."""
        if self.before_step is not None:
            self.before_step(self, t)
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
            wall_limit is not None and time.perf_counter() - self._started > wall_limit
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
        self._event(t, f"step {k} failed: {type(err).__name__}: {err}", kind="error")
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
        self.put(
            f"{self.prefix}/sim/world",
            protocol.encode(
                "world",
                k,
                t,
                ids=ids,
                tiles=self.config.grid.indices(positions),
                sim=self.bus.nonce,
            ),
        )
        sim = self.bus.nonce
        for group in self.members.by_process(ids):
            poses = [
                protocol.message("pose", k, t, id=rid, p=positions[row].tolist(), sim=sim)
                for row, rid in group
            ]
            for first, payload in protocol.batches(poses):
                self.put(protocol.key(self.swarm, "robot", first, "pose"), payload)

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
        dropped = self.traffic.dropped_counts()
        self.journal.update(rec, dropped)
        self.put(
            f"{self.prefix}/sim/metrics",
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


def run_metadata(scenario: Scenario, swarm: str, transport: str) -> dict[str, dict[str, str]]:
    """MCAP metadata records: the scenario and how it ran."""
    return {
        "scenario": {
            "name": scenario.name,
            "source": scenario.source,
            "table": json.dumps(scenario.table, default=str),
        },
        "run": {
            "controller": scenario.params.kind,
            "transport": transport,
            "swarm": swarm,
            "schema_version": str(SCHEMA_VERSION),
        },
    }


def open_recorder(
    path: Path, scenario: Scenario, swarm: str, live: LiveSink | None = None
) -> Recorder:
    """The recorder of a networked run, the density written; ``live``: where its Foxglove
    channels also go."""
    path.parent.mkdir(parents=True, exist_ok=True)
    recorder = Recorder(path, metadata=run_metadata(scenario, swarm, "zenoh"))
    recorder.live = live
    write_density(
        recorder, scenario.density, scenario.region.vertices, swarm, log_time_ns=time.time_ns()
    )
    return recorder
