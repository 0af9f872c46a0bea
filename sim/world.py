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
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from agents.arrays import FloatArray
from agents.controllers import StepResult
from agents.errors import DrhccError
from agents.node import protocol, trust
from agents.node.agent import SIM_GRACE
from agents.node.args import format_ids
from agents.node.bus import LEASE_MS, Bus, Event
from agents.node.heard import STALE_LIMIT
from agents.tessellation import Tessellation, tessellate
from agents.tiles import TileGrid
from agents.voronoi import Cell, all_cell_metrics
from faults.link import partition_at
from faults.plan import plan_from_table
from sim.freeze import FreezeWatch, Outage
from sim.lockstep import Lockstep
from sim.membership import Membership
from sim.record.foxglove import write_density, write_foxglove, write_log, write_metrics
from sim.record.outputs import SCENE_HZ, SCHEMA_VERSION, scene_due, step_messages
from sim.record.recording import LiveSink, Recorder
from sim.records import RunResult, RxMeter, StepRecord
from sim.scenario import Scenario
from sim.truth import Truth

#: [s] how long a step may go without news (no robot's first position, centroid or plan of
#: the step arriving) before the simulator closes it, and then before it gives up the
#: plans still missing (docs/reliability.md, "Lockstep waits for liveness")
DEFAULT_STEP_TIMEOUT = 2.0
LINK_FAULT_STEP_TIMEOUT = 0.3  # [s] where waiting out losses is normal


def step_timeout_for(given: float | None, link_faults: bool, hold: bool) -> float:
    """The step timeout [s] of a run: the one given, else LINK_FAULT_STEP_TIMEOUT when
    link faults are planned or may be injected (a held run), else DEFAULT_STEP_TIMEOUT."""
    if given is not None:
        return float(given)
    return LINK_FAULT_STEP_TIMEOUT if link_faults or hold else DEFAULT_STEP_TIMEOUT


STARTUP_TIMEOUT = 120.0  # [s] for every scenario robot's token to appear


class StartupError(DrhccError, RuntimeError):
    """Not every robot of the scenario showed up in time, or their agents failed."""

    exit_code = 1


#: the kinds of message only the simulator publishes
SIM_KINDS = ("pose", "world", "control", "scenario", "metrics", "faults")


def scenario_message(
    scenario: Scenario,
    swarm: str,
    step_timeout: float,
    extra_ids: tuple[int, ...] = (),
    faults: dict[str, Any] | None = None,
    stale_limit: int = STALE_LIMIT,
    sim: str | None = None,
) -> bytes:
    """The ``sim/scenario`` payload agents fetch at start; ``sim`` names the simulator
    (the nonce of its token ``alive/sim/<sim>``), whose controls alone agents obey."""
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
    )


def stop_message(sim: str, k: int, h_c: float) -> bytes:
    """The ``sim/control`` ``stop`` of the simulator ``sim`` (its token's nonce) at step
    k (t = k h_c [s]): agents leave on it, and on no one else's (docs/reliability.md)."""
    return protocol.encode("control", k, k * h_c, cmd="stop", sim=sim)


def tile_grid(scenario: Scenario) -> TileGrid:
    """The swarm's tiles (served to every agent with the scenario)."""
    return TileGrid.for_swarm(scenario.region, len(scenario.ids))


@dataclass(frozen=True)
class SimConfig:
    """How the simulator runs one swarm: fixed for the whole run."""

    scenario: Scenario
    swarm: str = "default"  # the key prefix drhcc/<swarm>/ of all its traffic
    step_timeout: float = DEFAULT_STEP_TIMEOUT  # [s] of silence before a step closes
    stale_limit: int = STALE_LIMIT  # [steps] the agents' staleness rule (served to them)
    #: [s] an outage the run outlives: an emptied world waits this long for its robots
    #: to come back, and so does the simulator after its own freeze
    sim_grace: float = SIM_GRACE
    lease: float = LEASE_MS / 1000  # [s] the Zenoh lease of every session of the swarm
    hold: bool = False  # run to the end of the duration even once converged
    wall_limit: float | None = None  # [s] of wall time: end the run then (soak tests)
    seed: int = 0  # for random choices of runtime faults (an added robot's position)
    scene_hz: float = SCENE_HZ  # [1/s of sim time] the scene and world/cells (first, last)

    @property
    def prefix(self) -> str:
        return protocol.key(self.swarm)

    @property
    def request_key(self) -> str:
        """Where ``drhcc faults`` sends its requests."""
        return protocol.key(self.swarm, "fault", "request")

    @cached_property
    def grid(self) -> TileGrid:
        return tile_grid(self.scenario)


@dataclass
class Traffic:
    """What the simulator heard: drops by reason, and what agents reported."""

    dropped: protocol.DropCounter = field(default_factory=protocol.DropCounter)
    agent_dropped: dict[int, int] = field(default_factory=dict)  # per robot
    agent_stale: dict[int, int] = field(default_factory=dict)  # deadline hits per robot
    agent_link: dict[int, dict[str, int]] = field(default_factory=dict)  # fault decisions
    rx: RxMeter = field(default_factory=RxMeter)  # what the agents' processes received

    def dropped_counts(self) -> dict[str, int]:
        """Payloads the sim dropped, by reason, plus ``agents``: what agents reported."""
        dropped = dict(self.dropped)
        agent_total = sum(self.agent_dropped.values())
        if agent_total:
            dropped["agents"] = agent_total
        return dropped

    def link_decisions(self) -> dict[str, int]:
        """Link-fault decisions the agents reported (kind -> count, all robots)."""
        total: dict[str, int] = {}
        for counts in self.agent_link.values():
            for kind, n in counts.items():
                total[kind] = total.get(kind, 0) + n
        return dict(sorted(total.items()))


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
    link_faults: dict[str, Any] | None = None  # the table of the agents' link faults
    last_fault_time: float | None = None  # [s] no convergence stop before this
    finish: threading.Event = field(default_factory=threading.Event)  # end at next step
    traffic: Traffic = field(default_factory=Traffic)
    events: list[tuple[float, str]] = field(default_factory=list)  # (t [s], text) markers
    k: int = 0  # the current update
    handle_time: float = 0.0  # [s] spent handling samples, summed (the step's cost)
    #: [s] wall and thread CPU time spent recording raw samples (the simulator's own and
    #: those it hears), summed: recording, not the simulator's own work
    raw_record_time: float = 0.0
    raw_record_cpu: float = 0.0
    plans: dict[int, dict[str, Any]] = field(default_factory=dict)  # step k's plans
    #: step k's centroids, each as vetted: its ``exact`` says whether it may stand for
    #: the true one (sim/truth.py)
    reported: dict[int, dict[str, Any]] = field(default_factory=dict)
    #: the world's robots of step k whose centroid or plan has not come yet
    pending: set[int] = field(default_factory=set)
    #: (robot, kind) of the step's first positions, centroids and plans heard: news
    news: set[tuple[int, str]] = field(default_factory=set)
    last_news: float = 0.0  # [s] monotonic time of the step's latest news
    step_stale: int = 0  # the agents' waits that the step's close ended, this step
    #: the simulator's own freezes (FreezeWatch, from start()) and the outage after one
    watch: FreezeWatch | None = None
    outage: Outage | None = None
    #: why the run ended before its time, if it failed (the world emptied): one line
    failure: str | None = None
    truth: Truth = field(init=False)  # what the agents' messages are checked against
    _finish_at: int | None = field(default=None, init=False)  # the last step, once finish

    def __post_init__(self) -> None:
        self.truth = Truth.of(self.config.scenario, self.config.stale_limit)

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

    @cached_property
    def _request_key(self) -> str:  # checked on every sample: built once
        return self.config.request_key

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
                self.link_faults,
                cfg.stale_limit,
                self.bus.nonce,
            ),
        )
        self.bus.token(f"{self.prefix}/alive/sim/{self.bus.nonce}")
        self.watch = FreezeWatch().start()

    # -- events ------------------------------------------------------------------------

    def put(self, key: str, payload: bytes) -> None:
        """Publish one of the simulator's own samples, and record it (log time: now)."""
        self._record_raw(key, payload, time.time_ns())
        self.bus.put(key, payload)

    def _record_raw(self, key: str, payload: bytes, log_time_ns: int) -> None:
        """Record one sample verbatim; its wall and CPU time add to ``raw_record_time``
        and ``raw_record_cpu`` [s]."""
        if self.recorder is None:
            return
        t0, cpu0 = time.perf_counter(), time.thread_time()
        self.recorder.write_raw(
            key, payload, log_time_ns=log_time_ns, publish_time_ns=self._sim_time_ns()
        )
        self.raw_record_cpu += time.thread_time() - cpu0
        self.raw_record_time += time.perf_counter() - t0

    def _sim_time_ns(self) -> int:
        return int(round(self.k * self.scenario.params.h_c * 1e9))

    def handle(self, ev: Event) -> None:
        """Record the sample, then use what the sim needs (plans, tokens); the time it
        takes adds to ``handle_time`` [s]."""
        t0 = time.perf_counter()
        try:
            self._handle(ev)
        finally:
            self.handle_time += time.perf_counter() - t0

    def _handle(self, ev: Event) -> None:
        if ev.kind in ("alive", "gone"):
            self._token(ev)
            return
        self._record_raw(ev.key, ev.payload[: protocol.MAX_PAYLOAD * 4], ev.recv_ns)
        if ev.key == self._request_key:
            if self.on_request is None:
                self.dropped.drop("no_fault_support")
            else:
                self.on_request(self, ev.payload)
            return
        try:
            parsed = protocol.parse_key(self.swarm, ev.key)
        except protocol.ProtocolError as err:
            self.dropped.drop(err.reason)
            return
        if parsed is None:  # not a key of the protocol (fault replies are the sim's)
            reason = trust.NOT_THE_SIM if "/fault/reply/" in ev.key else "bad_key"
            self.dropped.drop(reason)
            return
        kind, rid = parsed
        if kind in SIM_KINDS:  # its own samples are not heard back: someone else's
            self.dropped.drop(trust.FORGED_CONTROL if kind == "control" else trust.NOT_THE_SIM)
            return
        try:
            if kind not in protocol.SCHEMAS or rid is None:
                raise protocol.ProtocolError("bad_key", ev.key)
            if kind not in protocol.BATCHED:
                self._take(kind, rid, protocol.decode(kind, ev.payload, rid))
                return
            entries = protocol.unpack_batch(ev.payload, rid)
        except protocol.ProtocolError as err:
            self.dropped.drop(err.reason)
            return
        # everything is decoded, so malformed traffic is counted where it is seen, and
        # checked against the truth, so are lies (sim/truth.py); a batch entry by entry
        for entry in entries:
            try:
                msg = protocol.check(kind, entry)
                self.members.holders.check_batch(rid, msg["id"])
                self._take(kind, msg["id"], msg)
            except protocol.ProtocolError as err:
                self.dropped.drop(err.reason)

    def _take(self, kind: str, rid: int, msg: dict[str, Any]) -> None:
        """A decoded message of robot rid, used once it agrees with the truth (else
        ProtocolError with the reason it is dropped for)."""
        if kind == "bye":
            if rid not in self.members.world and rid not in self.members.absent:
                raise trust.refuse(trust.NOT_MEMBER, f"robot {rid} says bye")
            self.members.said_bye(rid, msg["holder"])
        elif kind == "position":
            self.truth.vet_position(rid, msg)
            self._news(rid, kind, msg["k"])
        elif kind == "centroid":
            exact = self.truth.vet_centroid(rid, msg)
            if msg["k"] == self.k:
                self.reported[rid] = {**msg, "exact": exact}
                self._arrived(rid)
                self._news(rid, kind, msg["k"])
        elif kind == "plan":
            self.truth.vet_plan(rid, msg)
            self._plan(rid, msg)
            self._news(rid, kind, msg["k"])

    def _news(self, rid: int, kind: str, k: int) -> None:
        """A vetted message of robot rid: news of the step if it is the robot's first of
        its kind for the current step (each robot brings at most three per step)."""
        if k == self.k and (rid, kind) not in self.news:
            self.news.add((rid, kind))
            self.last_news = time.monotonic()

    def _token(self, ev: Event) -> None:
        """A liveliness token of a robot appeared or vanished; recorded in the log."""
        parts = ev.key.split("/")
        if len(parts) >= 5 and parts[3] != "sim":
            try:
                token_id = int(parts[3])
            except ValueError:
                self.dropped.drop("bad_key")
                return
            try:
                if ev.kind == "alive":
                    self.members.token_alive(token_id, parts[4])
                else:
                    self.members.token_gone(token_id, parts[4])
            except protocol.ProtocolError as err:
                self.dropped.drop(err.reason)
        if self.recorder is not None:
            t = self.k * self.scenario.params.h_c
            write_log(
                self.recorder,
                self.swarm,
                t,
                f"{ev.kind} {ev.key}",
                log_time_ns=ev.recv_ns,
                publish_time_ns=self._sim_time_ns(),
            )

    def _plan(self, rid: int, msg: dict[str, Any]) -> None:
        """A vetted ``agent/<rid>/plan``: its counters, and the plan if of this step."""
        self.traffic.agent_dropped[rid] = msg["dropped"]
        stale = msg.get("stale", 0)  # a running total: what is new is this step's
        self.step_stale += max(stale - self.traffic.agent_stale.get(rid, 0), 0)
        self.traffic.agent_stale[rid] = stale
        if "faults" in msg:
            self.traffic.agent_link[rid] = msg["faults"]
        if "rx" in msg:
            self.traffic.rx.note(rid, msg["k"], msg["rx"], msg.get("rx_bytes", 0.0))
        if msg["k"] == self.k:
            self.plans[rid] = msg
            self._arrived(rid)

    def _arrived(self, rid: int) -> None:
        """Robot rid's centroid or plan of this step came: no longer pending once both did."""
        if rid in self.plans and rid in self.reported:
            self.pending.discard(rid)

    def _pump(self, until: float, done: Callable[[], bool]) -> None:
        """Handle events until done() or the monotonic deadline."""
        while not done():
            self._check_freeze()
            remaining = until - time.monotonic()
            if remaining <= 0:
                return
            ev = self.bus.next_event(min(remaining, 0.25))
            if ev is not None:
                self.handle(ev)

    def _collect(self, k: int, t: float) -> None:
        """Handle events until every robot in the world that can answer has sent its
        centroid and plan of step k (``_step_complete``). Lockstep waits for liveness,
        not for speed: the wait ends early only once the step has gone ``step_timeout``
        [s] without news (``_news``), which a healthy swarm, however large or slow,
        never does. Then the step is closed (``sim/control`` ``close``) in the order its
        data flows: first in part, naming the robots whose centroids are still to come
        (``_centroids_due``): the agents stop waiting for positions and cut their cells
        from what they have, so those centroids come, and wait for no other centroid;
        after another ``step_timeout`` without news, for good: they stop waiting for
        anything (the staleness rule). The simulator then waits for their plans until
        the step has gone ``step_timeout`` without news once more; a plan still missing
        then is missed (the robot holds still). Events that queued up while the
        simulator did not run (it was busy, or frozen) are handled before the silence is
        judged."""
        self.last_news = time.monotonic()
        for due in (self._centroids_due, None):  # in part, then for good
            if self._quiet_wait():
                return
            names = None if due is None else due()
            self.put(f"{self.prefix}/sim/control", self.close_payload(k, t, names))
            self.last_news = time.monotonic()
        self._quiet_wait()

    def _centroids_due(self) -> list[int]:
        """The robots of the step that can answer and whose centroid has not come yet:
        blocked, most likely, on a position that was lost."""
        can = self._can_answer()
        return sorted(rid for rid in self.pending if rid not in self.reported and can(rid))

    def _can_answer(self) -> Callable[[int], bool]:
        """Whether a robot can answer this step, so is waited for: its token is alive
        (or the simulator is in an outage of its own, after which it comes back), and it
        is not paused by a fault (frozen: its token goes once its lease runs out)."""
        answering = self.alive if self.outage is None else self.alive | self.outage.robots
        paused = self.members.paused
        return lambda rid: rid in answering and rid not in paused

    def _quiet_wait(self) -> bool:
        """Handle events until the step is complete (True) or has gone ``step_timeout``
        [s] without news (False)."""
        timeout = self.config.step_timeout
        while not self._step_complete():
            self._check_freeze()
            ev = self.bus.next_event(max(self.last_news + timeout - time.monotonic(), 0.0))
            if ev is not None:
                self.handle(ev)
            elif time.monotonic() >= self.last_news + timeout:
                return False
        return True

    def _drain(self) -> None:
        """Handle every event already queued, without waiting."""
        while (ev := self.bus.next_event(0)) is not None:
            self.handle(ev)

    def wait_for_robots(
        self, timeout: float = STARTUP_TIMEOUT, failed: Callable[[], str | None] | None = None
    ) -> None:
        """Block until every scenario robot's token is alive (event-driven); ``failed``
        (polled) names robots whose agents died before their tokens came: raised at once."""
        want = set(self.scenario.ids)
        until = time.monotonic() + timeout
        while not want <= self.alive and time.monotonic() < until:
            self._pump(min(until, time.monotonic() + 0.25), lambda: want <= self.alive)
            if failed is not None and (why := failed()) is not None:
                raise StartupError(why)
        if not want <= self.alive:
            raise StartupError(
                f"robots {sorted(want - self.alive)} did not come up within {timeout:.0f} s; "
                "start their agents (drhcc agent --id I --connect ...) or raise the timeout"
            )

    # -- faults and world events ---------------------------------------------------------

    def set_link_faults(self, table: dict[str, Any]) -> None:
        """A new link-fault table (a runtime fault): the agents get it on ``sim/faults``
        before the next step's poses, late joiners with the scenario."""
        self.link_faults = table
        self.put(
            f"{self.prefix}/sim/faults",
            protocol.encode(
                "faults",
                self.k,
                self.k * self.scenario.params.h_c,
                faults=table,
                sim=self.bus.nonce,
            ),
        )

    def partition_in_force(self, t: float) -> bool:
        """Whether the link-fault table has the swarm split at sim time t [s]."""
        if not self.link_faults:
            return False
        return partition_at(plan_from_table(self.link_faults, "link faults"), t) is not None

    def fault_until(self, t: float) -> None:
        """A fault acts until sim time t [s]: the run does not stop on convergence before."""
        self.last_fault_time = max(self.last_fault_time or 0.0, t)

    def record_event(self, t: float, text: str) -> None:
        """A fault or other world event at sim time t [s], in the recording and plots."""
        self._event(t, text, kind="fault")

    def _event(self, t: float, text: str, marker: bool = True, **fields: Any) -> None:
        """A world event in the recording (foxglove.Log and world/events); markers (faults,
        departures, arrivals) also go on the time plots."""
        if marker:
            self.events.append((t, text))
        if self.recorder is None:
            return
        t_ns = int(round(t * 1e9))
        write_log(
            self.recorder,
            self.swarm,
            t,
            text,
            level={"fault": 3, "error": 4}.get(fields.get("kind", ""), 2),  # WARNING, ERROR, INFO
            log_time_ns=time.time_ns(),
            publish_time_ns=t_ns,
        )
        self.recorder.write(
            f"{self.prefix}/world/events",
            {"v": SCHEMA_VERSION, "t": t, "text": text, "marker": marker, **fields},
            log_time_ns=time.time_ns(),
            publish_time_ns=t_ns,
        )

    def _update_membership(self, t: float) -> None:
        """Apply the tokens (adaptivity): leavers and joiners, each a world event."""
        keep = () if self.outage is None else self.outage.robots
        for ch in self.members.update(t, keep):
            self._event(t, ch.text, kind=ch.kind, id=ch.id, cause=ch.cause)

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
        previous_neighbours: dict[int, tuple[int, ...]] = {}
        try:
            for k, t in lock.updates():
                self.k = k
                try:
                    if self._step(lock, k, t, previous_neighbours):
                        break
                except Exception as err:  # noqa: BLE001 - any error: recorded, the run ends
                    self._failed(lock, k, t, err)
                    break
        finally:
            if self.watch is not None:
                self.watch.stop()
        self.put(f"{self.prefix}/sim/control", self.stop_payload())
        steps = lock.steps
        return lock.result(
            steps[-1].ids if steps else list(self.scenario.ids),
            missed=sum(len(s.missed) for s in steps),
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
        return stop_message(self.bus.nonce, self.k, self.scenario.params.h_c)

    def close_payload(self, k: int, t: float, due: list[int] | None = None) -> bytes:
        """This simulator's ``close`` of step k at t [s]: in part (``due``: the robots
        whose centroids are still to come, the only ones still waited for), or for good
        (None: nobody waits for anything of that step any more)."""
        extra = {} if due is None else {"due": due}
        return protocol.encode("control", k, t, cmd="close", sim=self.bus.nonce, **extra)

    def _step(
        self, lock: Lockstep, k: int, t: float, previous_neighbours: dict[int, tuple[int, ...]]
    ) -> bool:
        """Update k at t [s]: pose, collect, measure, integrate, record. True: it was the
        last (the stop rule), and it is recorded as the final update."""
        t0, cpu0 = time.perf_counter(), time.thread_time()
        handled_before = self.handle_time
        raw_before = (self.raw_record_time, self.raw_record_cpu)
        if self.before_step is not None:
            self.before_step(self, t)
        self._drain()  # what came in since the last step, tokens too
        self._check_freeze()
        self._outlive(t)
        self._update_membership(t)
        emptied = not self.members.world and not self._await_return(t)
        ids, positions = self.members.ids(), self.members.positions()
        self.plans, self.reported, self.pending = {}, {}, set(ids)
        self.news, self.step_stale = set(), 0
        self._publish_poses(k, t, ids, positions)
        # while the agents work the sim cuts the cells for the record
        t_pub = time.perf_counter()
        cells = tessellate(self.scenario.region, ids, positions)
        self.truth.cut(cells)
        t_cells = time.perf_counter()
        self._collect(k, t)
        t_plans = time.perf_counter()
        timings = {"sim_cells": t_cells - t_pub}
        centroids, costs, borrowed = self._centroids(cells)
        rec = lock.measure(k, t, ids, positions, cells, centroids, costs, timings)
        rec.stale = self.step_stale
        rec.inexact = [c.owner for c in cells if not self.reported.get(c.owner, {}).get("exact")]
        self._neighbour_events(t, cells, previous_neighbours)
        if self.finish.is_set() and self._finish_at is None:
            self._finish_at = k + 1  # one more step: it takes in what was noticed until now
        forced = (
            emptied
            or (self._finish_at is not None and k >= self._finish_at)
            or (
                self.config.wall_limit is not None
                and time.perf_counter() - lock.start > self.config.wall_limit
            )
        )
        last = lock.is_last(rec, settled=self.settled(t), forced=forced)
        if last and lock.converged and borrowed:
            # converged on the agents' word: a run stops as converged on its own centroids
            centroids, costs, _ = self._centroids(cells, borrow=False)
            rec = lock.measure(k, t, ids, positions, cells, centroids, costs, timings)
            last = lock.is_last(rec, settled=self.settled(t), forced=forced)
        if last:
            self._close_step(lock, rec, (t0, cpu0, *raw_before), [])
            return True
        missed = [rid for rid in ids if rid not in self.plans]
        plans = lock.take_plans(rec, [self._result(self.plans.get(rid)) for rid in ids])
        self.members.move(ids, lock.advance(positions, plans))
        rec.timings["sim_publish"] = t_pub - t0
        rec.timings["sim_wait_plans"] = t_plans - t_cells
        rec.timings["sim_handle"] = self.handle_time - handled_before
        rec.timings["sim_finish"] = time.perf_counter() - t_plans
        self._close_step(lock, rec, (t0, cpu0, *raw_before), missed)
        return False

    def _close_step(
        self,
        lock: Lockstep,
        rec: StepRecord,
        start: tuple[float, float, float, float],
        missed: list[int],
    ) -> None:
        """End update ``rec`` and record it. ``start``: the step's wall and thread CPU
        clocks and the raw recording's wall and CPU totals when it began [s].

        Timings [s]: ``sim_cpu``, the CPU time of the simulator's own phases (its waits
        take none; the other processes that share its cores take none of it), recording
        excluded; ``sim_record_raw``, the wall time of the raw samples recorded in them;
        ``sim_record``, the wall time of recording the update after it; ``sim_record_cpu``,
        the CPU time of both recordings."""
        t0, cpu0, raw_wall0, raw_cpu0 = start
        raw_cpu = self.raw_record_cpu - raw_cpu0
        rec.timings["sim_cpu"] = time.thread_time() - cpu0 - raw_cpu
        rec.timings["sim_record_raw"] = self.raw_record_time - raw_wall0
        lock.finish(rec, t0)
        t_record, cpu_record = time.perf_counter(), time.thread_time()
        self._finish_step(rec, missed)
        rec.timings["sim_record"] = time.perf_counter() - t_record
        rec.timings["sim_record_cpu"] = raw_cpu + time.thread_time() - cpu_record

    def _failed(self, lock: Lockstep, k: int, t: float, err: Exception) -> None:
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
        self._finish_step(rec, [])

    def _publish_poses(self, k: int, t: float, ids: list[int], positions: FloatArray) -> None:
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
        for group in self._by_process(ids):
            poses = [
                protocol.message("pose", k, t, id=rid, p=positions[row].tolist(), sim=sim)
                for row, rid in group
            ]
            for first, payload in protocol.batches(poses):
                self.put(protocol.key(self.swarm, "robot", first, "pose"), payload)

    def _by_process(self, ids: list[int]) -> list[list[tuple[int, int]]]:
        """The world's robots as (row, id) grouped by the process holding their tokens,
        in world order; a robot whose token is not alive is a group of its own. Its
        group's poses go in one sample to ``robot/<first id>/pose`` (the process hears
        the pose keys of all its robots)."""
        groups: dict[str, list[tuple[int, int]]] = {}
        alone = []
        holder = self.members.holders.holder
        for row, rid in enumerate(ids):
            h = holder.get(rid)
            if h is None:
                alone.append([(row, rid)])
            else:
                groups.setdefault(h, []).append((row, rid))
        return [*groups.values(), *alone]

    @staticmethod
    def _result(msg: dict[str, Any] | None) -> StepResult | None:
        """A robot's ``plan`` message as the controller's step result (None: it missed
        the deadline and holds still)."""
        if msg is None:
            return None
        cost = msg["cost"]
        return StepResult(
            plan=np.array(msg["u"], dtype=float),
            fallback=bool(msg["fallback"]),
            status=str(msg.get("status", "")),
            cost=None if cost is None else float(cost),
            timings={key: float(val) for key, val in msg.get("timings", {}).items()},
        )

    def _neighbour_events(
        self, t: float, cells: list[Cell], previous: dict[int, tuple[int, ...]]
    ) -> None:
        """A world event for every robot whose neighbour set changed since last update."""
        for cell in cells:
            if previous.get(cell.owner) != cell.neighbours:
                if cell.owner in previous:
                    self._event(
                        t,
                        f"robot {cell.owner} neighbours {list(cell.neighbours)}",
                        False,
                        kind="neighbours",
                        id=cell.owner,
                        neighbours=list(cell.neighbours),
                    )
                previous[cell.owner] = cell.neighbours

    def _step_complete(self) -> bool:
        """Every robot in the world has sent its centroid and plan, or cannot
        (``_can_answer``)."""
        can = self._can_answer()
        return not any(can(rid) for rid in self.pending)

    # -- outages -------------------------------------------------------------------------

    def _check_freeze(self) -> None:
        """If this process did not run for half a lease or more (frozen, or starved), the
        links of its robots may have run out meanwhile (the simulator's session is their
        router, or their way to it): an outage starts, during which robots whose tokens
        vanish are still waited for (docs/reliability.md, "Outages"). The step's silence
        is counted from now."""
        if self.watch is None:
            return
        frozen, now = self.watch.take(), time.monotonic()
        if frozen >= self.config.lease / 2:
            self.last_news = now
            robots = set(self.members.world) - self.members.departed
            if self.outage is not None:
                robots |= self.outage.robots
            self.outage = Outage(robots, now, self.config.lease, self.config.sim_grace)
            if frozen >= self.config.lease:  # the links ran out (a shorter one: a hiccup)
                t = self.k * self.scenario.params.h_c
                self._event(t, f"the simulator did not run for {frozen:.1f} s", kind="outage")
        elif self.outage is not None and self.outage.over(self.alive, now):
            self.outage = None

    def _outlive(self, t: float) -> None:
        """In an outage of the simulator's own, before the tokens are applied at t [s]:
        wait until every robot of the outage whose token vanished has it back, or the
        grace ran out, so that no robot whose link ran out during the freeze leaves the
        world (while the outage lasts, ``_update_membership`` keeps them)."""
        outage = self.outage
        if outage is None or outage.robots <= self.alive:
            return
        self._event(
            t,
            f"after the simulator's outage: waiting up to {self.config.sim_grace:g} s for "
            f"robots {format_ids(sorted(outage.robots - self.alive))} to come back",
            kind="outage",
        )
        self._pump(outage.until, lambda: self.finish.is_set() or outage.robots <= self.alive)
        self._check_freeze()

    def _await_return(self, t: float) -> bool:
        """The world emptied at t [s]: wait up to ``sim_grace`` [s] for a robot that was
        lost (not departed) or is expected to come; True if the world has robots again."""
        may_come = (set(self.members.absent) - self.members.departed) | set(self.members.pending)
        if may_come:
            self._event(
                t,
                f"the world is empty: waiting up to {self.config.sim_grace:g} s for "
                f"robots {sorted(may_come)} to come back",
                kind="outage",
            )
            until = time.monotonic() + self.config.sim_grace
            self._pump(until, lambda: self.finish.is_set() or bool(may_come & self.alive))
            self._update_membership(t)
        if self.members.world:
            return True
        self.failure = (
            f"the world emptied at t = {t:g} s: every robot left"
            + (f" and none came back within {self.config.sim_grace:g} s" if may_come else "")
            + " (the run ends here; see the removals in summary.json)"
        )
        self._event(t, self.failure, kind="error")
        return False

    def _centroids(
        self, cells: Tessellation, borrow: bool = True
    ) -> tuple[FloatArray, list[float], int]:
        """The true C_i and J_i per robot, and how many were the agents' (``borrow``): as
        an agent reported them when it cut its cell from exact data (the same function on
        the same cell, so the same numbers); computed here where missing, made from
        partial data, or not consistent with the truth.

        ``cells`` are the vectorised cut's. A report stands for the true centroid only as
        vetted on arrival (``Truth.vet_centroid``: exact, with the neighbours of the cell,
        inside it), which also replaced the cell by the reference's where the vectorised
        one had other neighbours; every other robot's cell is cut again by the reference
        (voronoi_cell, what the agents run) for the record, and its centroid computed."""
        centroids = np.zeros((len(cells), 2))
        costs = [0.0] * len(cells)
        own = []  # rows whose centroid the simulator computes: in one batch, to the bit
        for row, cell in enumerate(cells):
            msg = self.reported.get(cell.owner) if borrow else None
            if msg is not None and msg["exact"]:
                centroids[row] = msg["c"]
                costs[row] = float(msg["cost"])
            else:
                own.append(row)
        exact = [cells.exact(row) for row in own]
        for row, met in zip(own, all_cell_metrics(exact, self.scenario.density), strict=True):
            centroids[row] = met.centroid
            costs[row] = met.cost
        return centroids, costs, len(cells) - len(own)

    def _finish_step(self, rec: StepRecord, missed: list[int]) -> None:
        """Record update ``rec`` (world/*; the cells and the Foxglove scene at the scene's
        rate, the first and the final update always), publish its metrics."""
        rec.missed = missed
        ids = rec.ids
        dropped = self.traffic.dropped_counts()
        if self.recorder is not None:
            t_ns = int(round(rec.t * 1e9))
            h_c = self.scenario.params.h_c
            scene = scene_due(rec.k, h_c, self.config.scene_hz, final=rec.plans is None)
            for kind, payload in step_messages(rec, ids, cells=scene).items():
                if kind == "metrics":
                    payload = {
                        **payload,
                        "missed": missed,
                        "dropped": dropped,
                        "stale": rec.stale,
                        "inexact": rec.inexact,
                    }
                self.recorder.write(
                    f"{self.prefix}/world/{kind}",
                    payload,
                    log_time_ns=time.time_ns(),
                    publish_time_ns=t_ns,
                )
            write_metrics(self.recorder, rec, self.swarm, log_time_ns=time.time_ns())
            if scene:
                write_foxglove(
                    self.recorder,
                    rec,
                    ids,
                    self.swarm,
                    region=self.scenario.region.vertices,
                    dt=self.scenario.params.dt,
                    log_time_ns=time.time_ns(),
                )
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
