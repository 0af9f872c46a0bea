"""The simulator process: true positions, the lockstep clock, the recording.

Per update k: publish every robot's ``robot/<id>/pose``; collect ``agent/<id>/plan`` for
step k from every robot in the world until all have arrived or the step deadline passes
(a late robot holds still and the miss is recorded); integrate p(t + dt) = p(t) + dt u
for m = update_every steps; compute cells, centroids and the metrics from the true
positions; record. Every sample seen on ``drhcc/<swarm>/**`` goes to the MCAP file as it
arrives (log time = receive time, publish time = the sim time of the current step), next
to the per-update ``world/*`` channels that the in-process runner writes too.

The ``Simulator`` is the process's life on the bus (start, waits, faults, the run and
its stop); the updates themselves are ``sim.node.source.NetworkSource``'s.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from agents.hearing.heard import STALE_LIMIT
from agents.net import protocol
from agents.net.bus import Bus, Event
from agents.net.liveness import rejoin_window
from sim.node.config import STARTUP_TIMEOUT, SimConfig, tile_grid
from sim.node.freeze import FreezeWatch
from sim.node.inbox import Inbox, Traffic
from sim.node.journal import Journal
from sim.node.linktable import LinkTable
from sim.node.realtime import RealtimeClock
from sim.node.source import NetworkSource
from sim.node.waits import Waits
from sim.record.foxglove import write_density
from sim.record.outputs import SCHEMA_VERSION
from sim.record.recording import LiveSink, Recorder
from sim.world.lockstep import Lockstep
from sim.world.membership import Membership
from sim.world.records import RunResult, StepRecord
from sim.world.scenario import Scenario
from sim.world.truth import Truth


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
    truth: Truth = field(init=False)  # what the agents' messages are checked against
    journal: Journal = field(init=False)  # what it writes down
    inbox: Inbox = field(init=False)  # what reaches it, and the current update ``k``
    waits: Waits = field(init=False)  # for events, for a step's plans, through outages

    def __post_init__(self) -> None:
        cfg = self.config
        self.truth = Truth.of(cfg.scenario, cfg.truth_limit, cfg.realtime)
        self.journal = Journal(self.recorder, cfg.scenario, cfg.swarm, cfg.scene_hz, cfg.step_time)
        hook = self.on_request
        requests = None if hook is None else partial(hook, self)
        self.inbox = Inbox(cfg.swarm, self.journal, self.members, self.truth, requests)
        self.inbox.rejoin = rejoin_window(cfg.lease)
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
        self.journal.event(t, text, kind="fault")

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
        source = self._source(lock.start)
        clock = None
        try:
            if self.config.realtime:
                clock = RealtimeClock(source, self.config.speed)
                clock.run(lock)
            else:
                self.inbox.on_return = source.resend
                lock.run(source)
        finally:
            if self.waits.watch is not None:
                self.waits.watch.stop()
        self.put(f"{self.prefix}/sim/control", self.stop_payload())
        steps = lock.steps
        measured = clock.stats.summary(lock, clock.speed) if clock is not None else {}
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
            failure=source.failure,
        )

    def stop_payload(self) -> bytes:
        """This simulator's ``stop`` at the current step (agents check who sends it)."""
        return stop_message(self.bus.nonce, self.k, self.config.step_time)

    def _source(self, started: float) -> NetworkSource:
        """The run's updates (``sim.node.source``), begun at ``started`` [s]
        (perf_counter), on this simulator's parts and hooks."""
        hook = self.before_step
        return NetworkSource(
            self.config,
            self.members,
            self.inbox,
            self.truth,
            self.journal,
            self.waits,
            put=self.put,
            nonce=self.bus.nonce,
            settled=self.settled,
            finish=self.finish,
            started=started,
            before_step=None if hook is None else partial(hook, self),
            on_step=self.on_step,
        )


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
