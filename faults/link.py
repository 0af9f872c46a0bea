"""Link faults in the message path: drop, delay, duplicate, reorder, corrupt, partition.

They act where a sample reaches an agent process (the receiving side, where a real lossy
link or a partition is felt; a sender-side drop would look the same to everyone). Each
decision is a pure function of (plan seed, event, receiving process, key, step k, copy):
a hash, not a shared random stream, so the same plan and seed give the same decisions
whatever order the samples arrive in.

- drop: the sample is lost with probability ``rate``.
- corrupt: with probability ``rate`` its bytes are garbled (the receiver's hardened
  decode then drops and counts it).
- duplicate: with probability ``rate`` it is delivered twice.
- delay: delivered after max(0, mean + U(-jitter, jitter)) [s] of wall time.
- reorder: with probability ``rate`` held back by one update period, so that later
  samples overtake it.
- partition: a receiver in one group hears nobody of another group until ``heal``.
- slow: the robot's step takes ``extra`` [s] more (compute fault, not a link fault).

``robots`` on a link event are the senders whose traffic is affected, ``to`` the
receivers (empty: all); the key pattern is matched against the key relative to
``drhcc/<swarm>/`` without its tile or process: ``agent/<id>/position`` for
``agent/<id>/tile/<tx>/<ty>/position``, ``agent/<id>/centroid`` for
``agent/<id>/process/<process>/centroid``.
"""

from __future__ import annotations

import hashlib
import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from agents.net import protocol
from agents.net.bus import Event
from faults.plan import LOSING_KINDS, FaultEvent, FaultPlan, plan_from_table

Delivery = tuple[float, Event]  # (delay [s] wall time, the sample to deliver)


def plan_to_table(plan: FaultPlan) -> dict[str, Any]:
    """The plan as a TOML-shaped table (for the scenario message agents fetch)."""
    events = []
    for e in plan.events:
        entry: dict[str, Any] = {"t": e.t, "kind": e.kind}
        if e.kind == "add":
            entry["id"] = int(e.params["id"])
            if e.params.get("position") is not None:
                entry["position"] = list(e.params["position"])
        elif e.kind == "partition":
            entry["groups"] = [list(g) for g in e.params["groups"]]
        else:
            if e.kind not in ("heal",):
                entry["robots"] = list(e.robots)
            for name, value in e.params.items():
                if value is not None:
                    entry[name] = list(value) if isinstance(value, tuple) else value
        events.append(entry)
    return {"name": plan.name, "description": plan.description, "seed": plan.seed, "events": events}


def partition_at(plan: FaultPlan, t: float) -> tuple[tuple[int, ...], ...] | None:
    """The groups of the partition in force at sim time t [s], or None (healed or never
    split); the plan's events are sorted by time."""
    groups = None
    for e in plan.events:
        if e.t > t:
            break
        if e.kind == "partition":
            groups = e.params["groups"]
        elif e.kind == "heal":
            groups = None
    return groups


def _uniform(*parts: object) -> float:
    """A deterministic uniform number in [0, 1) from the parts (blake2b)."""
    digest = hashlib.blake2b(repr(parts).encode(), digest_size=8).digest()
    return struct.unpack(">Q", digest)[0] / 2.0**64


@dataclass
class LinkFaults:
    """Link faults felt by one agent process (``hosts``: the robots it holds)."""

    plan: FaultPlan
    hosts: Sequence[int]
    h_c: float  # [s] sim time per step k (t = k h_c): the update period, dt in real time
    decisions: dict[str, int] = field(default_factory=dict)  # kind -> count
    log: list[list[Any]] = field(default_factory=list)  # [kind, key, k] not yet reported

    @classmethod
    def from_message(cls, table: dict[str, Any], hosts: Sequence[int], h_c: float) -> LinkFaults:
        return cls(plan_from_table(table, "sim/scenario#faults"), hosts, h_c)

    def _active(self, kind: str, t: float) -> list[tuple[int, FaultEvent]]:
        return [(n, e) for n, e in enumerate(self.plan.events) if e.kind == kind and e.active(t)]

    def _count(self, kind: str, rel: str, k: int) -> None:
        self.decisions[kind] = self.decisions.get(kind, 0) + 1
        self.log.append([kind, rel, k])

    def take_log(self, limit: int) -> list[list[Any]]:
        """Up to ``limit`` of the decisions not reported yet, oldest first: [kind, key, k]
        each (the rest wait for the next call)."""
        out, self.log = self.log[:limit], self.log[limit:]
        return out

    def filter(self, ev: Event, swarm: str) -> list[Delivery]:
        """What becomes of one incoming sample: deliveries (possibly none)."""
        if ev.kind != "put":
            return [(0.0, ev)]
        try:
            parsed = protocol.parse_key(swarm, ev.key)
        except protocol.ProtocolError:
            return [(0.0, ev)]
        kind, sender = parsed or ("", None)
        if sender is None or ev.key.split("/")[2] != "agent":
            return [(0.0, ev)]  # only agent traffic crosses links; the sim is the world
        try:
            k = int(protocol.unpack_batch(ev.payload, sender)[0]["k"])  # a batch: its first
        except (protocol.ProtocolError, KeyError, TypeError, ValueError):
            return [(0.0, ev)]  # malformed anyway: the decode will count it
        t = k * self.h_c
        rel = f"agent/{sender}/{kind}"  # the key without its tile or process: what patterns name
        me = min(self.hosts)
        groups = partition_at(self.plan, t)
        if groups is not None:
            mine = next((g for g in groups if me in g), None)
            theirs = next((g for g in groups if sender in g), None)
            if mine is not None and theirs is not None and mine is not theirs:
                self._count("partition", rel, k)
                return []

        def applies(e: FaultEvent) -> bool:
            to = e.params.get("to", ())
            return (
                (not e.robots or sender in e.robots)
                and (not to or any(h in to for h in self.hosts))
                and protocol.key_matches(e.params["keys"], rel)
            )

        out: list[Delivery] = [(0.0, ev)]
        for n, e in self._active("drop", t):
            if applies(e) and _uniform(self.plan.seed, n, me, rel, k) < e.params["rate"]:
                self._count("drop", rel, k)
                return []
        for n, e in self._active("corrupt", t):
            if applies(e) and _uniform(self.plan.seed, n, me, rel, k) < e.params["rate"]:
                self._count("corrupt", rel, k)
                data = bytearray(ev.payload)
                for i in range(len(data)):
                    data[i] ^= 0xA5 ^ (i * 31 & 0xFF)
                out = [(0.0, Event(ev.kind, ev.key, bytes(data), ev.recv_ns))]
        for n, e in self._active("delay", t):
            if applies(e):
                u = _uniform(self.plan.seed, n, me, rel, k)
                d = max(0.0, e.params["mean"] + (2 * u - 1) * e.params.get("jitter", 0.0))
                self._count("delay", rel, k)
                out = [(d0 + d, x) for d0, x in out]
        for n, e in self._active("reorder", t):
            if applies(e) and _uniform(self.plan.seed, n, me, rel, k) < e.params["rate"]:
                self._count("reorder", rel, k)
                out = [(d0 + self.h_c, x) for d0, x in out]
        for n, e in self._active("duplicate", t):
            if applies(e) and _uniform(self.plan.seed, n, me, rel, k) < e.params["rate"]:
                self._count("duplicate", rel, k)
                out = out + out
        return out

    def lossy(self, k: int) -> bool:
        """Whether samples may be lost on their way to this process at step k: a drop or
        corrupt fault acts on it, or a partition is in force. (A delayed, reordered or
        duplicated sample comes, late, and a ``slow`` robot is late, not lost: lockstep
        waits for them.)"""
        t = k * self.h_c
        if partition_at(self.plan, t) is not None:
            return True
        hosts = set(self.hosts)
        for e in self.plan.events:
            to = e.params.get("to", ())
            if e.kind in LOSING_KINDS and e.active(t) and (not to or hosts & set(to)):
                return True
        return False

    def extra_compute(self, rid: int, k: int) -> float:
        """Extra seconds robot rid's step takes at step k (the ``slow`` fault)."""
        t = k * self.h_c
        return sum(
            float(e.params["extra"])
            for _, e in self._active("slow", t)
            if not e.robots or rid in e.robots
        )
