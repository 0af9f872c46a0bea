"""What reaches the simulator process: every sample and token, recorded, vetted, used.

Every sample on ``drhcc/<swarm>/**`` is recorded verbatim first (``sim.node.journal``), then
decoded (``agents.net.protocol``) and checked against what the simulator knows for sure
(``sim.world.truth``): what fails is dropped and counted under its reason (``Traffic``), and
never raises out of here. What passes is the current update's: each robot's centroid
and plan (a robot is ``pending`` until both came), its news (the first position,
centroid and plan of the step each robot sends: the step's silence is counted from the
latest), and the counters its agent reports on every plan. Tokens go to the membership;
a vanished one is waited for to rejoin (``agents.net.liveness``), and a pending robot
whose token returns is sent the step again (``on_return``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agents.control.controllers import StepResult
from agents.net import liveness, protocol, trust
from agents.net.bus import Event
from sim.node.journal import Journal
from sim.world.membership import Membership
from sim.world.records import RxMeter
from sim.world.truth import Truth

#: the kinds of message only the simulator publishes
SIM_KINDS = ("pose", "world", "control", "scenario", "metrics", "faults")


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


@dataclass
class Inbox:
    """The samples of one swarm's simulator (see the module docstring); ``k`` is the
    current update, the one the samples recorded now belong to."""

    swarm: str
    journal: Journal
    members: Membership
    truth: Truth
    #: a ``fault/request`` payload's handler (None: recorded, dropped, counted)
    on_request: Callable[[bytes], None] | None = None
    #: [s] how long a vanished token is waited for to rejoin (0: not at all)
    rejoin: float = 0.0
    #: a robot of the step whose vanished token came back before it answered: send it
    #: the step's world and pose again (what it was sent meanwhile is lost)
    on_return: Callable[[int], None] | None = None
    traffic: Traffic = field(default_factory=Traffic)
    k: int = 0
    handle_time: float = 0.0  # [s] spent handling samples, summed (the step's cost)
    plans: dict[int, dict[str, Any]] = field(default_factory=dict)  # step k's plans
    #: step k's centroids, each as vetted: its ``exact`` says whether it may stand for
    #: the true one (sim/world/truth.py)
    reported: dict[int, dict[str, Any]] = field(default_factory=dict)
    #: the world's robots of step k whose centroid or plan has not come yet
    pending: set[int] = field(default_factory=set)
    #: (robot, kind) of the step's first positions, centroids and plans heard: news
    news: set[tuple[int, str]] = field(default_factory=set)
    last_news: float = 0.0  # [s] monotonic time of the step's latest news
    stale: int = 0  # the agents' waits that the step's close ended, this step
    #: real time: every vetted plan is also kept here, in arrival order, until taken
    keep_plans: bool = False
    arrived: list[dict[str, Any]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._request_key = protocol.key(self.swarm, "fault", "request")  # checked often

    def begin(self, ids: list[int]) -> None:
        """Update k's robots are ``ids``: nothing of theirs came yet."""
        self.plans, self.reported, self.pending = {}, {}, set(ids)
        self.news, self.stale = set(), 0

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
        self.journal.raw(ev.key, ev.payload[: protocol.MAX_PAYLOAD * 4], ev.recv_ns, self.k)
        if ev.key == self._request_key:
            if self.on_request is None:
                self.traffic.dropped.drop("no_fault_support")
            else:
                self.on_request(ev.payload)
            return
        dropped = self.traffic.dropped
        try:
            parsed = protocol.parse_key(self.swarm, ev.key)
        except protocol.ProtocolError as err:
            dropped.drop(err.reason)
            return
        if parsed is None:  # not a key of the protocol (fault replies are the sim's)
            dropped.drop(trust.NOT_THE_SIM if "/fault/reply/" in ev.key else "bad_key")
            return
        kind, rid = parsed
        if kind in SIM_KINDS:  # its own samples are not heard back: someone else's
            dropped.drop(trust.FORGED_CONTROL if kind == "control" else trust.NOT_THE_SIM)
            return
        try:
            if kind not in protocol.SCHEMAS or rid is None:
                raise protocol.ProtocolError("bad_key", ev.key)
            if kind not in protocol.BATCHED:
                self._take(kind, rid, protocol.decode(kind, ev.payload, rid))
                return
            entries = protocol.unpack_batch(ev.payload, rid)
        except protocol.ProtocolError as err:
            dropped.drop(err.reason)
            return
        # everything is decoded, so malformed traffic is counted where it is seen, and
        # checked against the truth, so are lies (sim/world/truth.py); a batch entry by entry
        for entry in entries:
            try:
                msg = protocol.check(kind, entry)
                self.members.holders.check_batch(rid, msg["id"])
                self._take(kind, msg["id"], msg)
            except protocol.ProtocolError as err:
                dropped.drop(err.reason)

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
                self.traffic.dropped.drop("bad_key")
                return
            try:
                self._token_of(token_id, parts[4], ev.kind == "alive")
            except protocol.ProtocolError as err:
                self.traffic.dropped.drop(err.reason)
        self.journal.token(ev.kind, ev.key, ev.recv_ns, self.k)

    def _token_of(self, rid: int, holder: str, alive: bool) -> None:
        """Robot rid's token with ``holder`` came or went: a vanished one is waited for
        ``rejoin`` [s] unless its process is known dead; a returning one is news, and if
        the step still waits for its robot, that robot is sent the step again."""
        members = self.members
        if not alive:
            until = liveness.rejoin_until(holder, self.rejoin, time.monotonic())
            members.token_gone(rid, holder, until)
            return
        back = rid in members.vanished
        members.token_alive(rid, holder)
        if back:  # news: the step's silence counts from its return
            self.last_news = time.monotonic()
            if rid in self.pending and self.on_return is not None:
                self.on_return(rid)

    def _plan(self, rid: int, msg: dict[str, Any]) -> None:
        """A vetted ``agent/<rid>/plan``: its counters, and the plan if of this step."""
        traffic = self.traffic
        traffic.agent_dropped[rid] = msg["dropped"]
        stale = msg.get("stale", 0)  # a running total: what is new is this step's
        self.stale += max(stale - traffic.agent_stale.get(rid, 0), 0)
        traffic.agent_stale[rid] = stale
        if "faults" in msg:
            traffic.agent_link[rid] = msg["faults"]
        if "rx" in msg:
            traffic.rx.note(rid, msg["k"], msg["rx"], msg.get("rx_bytes", 0.0))
        if msg["k"] == self.k:
            self.plans[rid] = msg
            self._arrived(rid)
        if self.keep_plans:
            self.arrived.append(msg)

    def take_arrived(self) -> list[dict[str, Any]]:
        """The plans vetted since the last call (real time), in arrival order."""
        out, self.arrived = self.arrived, []
        return out

    def result(self, rid: int) -> StepResult | None:
        """Robot rid's ``plan`` of this step as the controller's step result (None: it
        did not come, and the robot holds still)."""
        msg = self.plans.get(rid)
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

    def _arrived(self, rid: int) -> None:
        """Robot rid's centroid or plan of this step came: no longer pending once both did."""
        if rid in self.plans and rid in self.reported:
            self.pending.discard(rid)
