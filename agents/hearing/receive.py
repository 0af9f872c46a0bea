"""Receiving and vetting: each sample that reaches an agent process, into ``Heard``.

A payload that fails ``agents.net.protocol`` (malformed) or ``agents.net.trust``
(contradicts what this process knows: the step's roster, the scenario's simulator, a
token's holder) is dropped and counted under its reason; nothing that arrives raises out
of here. Poses, rosters, controls and positions are vetted as they come; centroids and
plans, most of which are not a hosted robot's neighbours', are kept raw and vetted when a
hosted robot needs them (``decode_pending``, ``checked_plan``).

What came is told to the robots' phases through a ``Listener``: they decide who is due.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Collection
from typing import Any, Protocol

import numpy as np

from agents.arrays import FloatArray
from agents.hearing.heard import Heard
from agents.hearing.roster import Roster
from agents.hearing.setup import SwarmSetup
from agents.net import liveness, protocol, trust
from agents.net.bus import Event


class Listener(Protocol):
    """What the robots' phases are told of what came (``agents.machine.robot.Robots``)."""

    def heard_of(self, rid: int) -> None: ...

    def wake(self, rid: int) -> None: ...

    def wake_all(self) -> None: ...

    def position_came(self, rid: int, k: int) -> None: ...

    def token_gone(self, rid: int) -> None: ...


#: builds the link faults from a ``sim/faults`` table (raises ``ProtocolError`` on a bad one)
FaultTable = Callable[[dict[str, Any]], None]


class Receiver:
    """Vets the samples of one agent process of swarm ``swarm`` hosting ``hosted``."""

    def __init__(
        self,
        swarm: str,
        setup: SwarmSetup,
        heard: Heard,
        hosted: Collection[int],
        listener: Listener,
        on_faults: FaultTable,
    ) -> None:
        self.swarm = swarm
        self.setup = setup
        self.heard = heard
        self.hosted = frozenset(hosted)
        self.listener = listener
        self.on_faults = on_faults

    def handle(self, ev: Event) -> None:
        """Store one event in the tables (drop and count anything malformed)."""
        if ev.kind in ("alive", "gone"):
            self._token(ev)
            return
        if ev.kind != "put":
            return
        try:
            parsed = protocol.parse_key(self.swarm, ev.key)
            if parsed is None:
                return
            kind, rid = parsed
            if kind in protocol.BATCHED and rid is not None:
                process = protocol.key_process(ev.key) if kind == "centroid" else None
                if process is not None:
                    self.heard.holders.check_process(rid, process)
                for entry in protocol.unpack_batch(ev.payload, rid):
                    try:
                        self._entry(kind, rid, entry)
                    except protocol.ProtocolError as err:
                        self.heard.dropped.drop(err.reason)
            elif kind == "world":
                m = self._from_sim("world", ev.payload)
                self.heard.rosters[m["k"]] = Roster.of(m["k"], m["ids"], m["tiles"])
                self.heard.told(m["k"])
                self.listener.wake_all()
            elif kind == "control":
                self._control(protocol.decode("control", ev.payload))
            elif kind == "faults":
                self.on_faults(self._from_sim("faults", ev.payload)["faults"])
        except protocol.ProtocolError as err:
            self.heard.dropped.drop(err.reason)

    def _token(self, ev: Event) -> None:
        """A liveliness token came (``alive``) or went: the simulator's or a robot's."""
        parts = ev.key.split("/")
        if len(parts) >= 5 and parts[3] == "sim":
            self._sim_token(parts[4], ev.kind)
        elif len(parts) >= 5 and parts[3].isdigit():
            token_id, holder = int(parts[3]), parts[4]
            h = self.heard
            if ev.kind == "alive":
                try:
                    h.holders.alive(token_id, holder)
                except protocol.ProtocolError as err:
                    h.dropped.drop(err.reason)
                    return
                h.gone.discard(token_id)
                h.vanished.pop(token_id, None)
            elif h.holders.gone(token_id, holder):
                until = liveness.rejoin_until(holder, h.rejoin, time.monotonic())
                if until is None:
                    self._give_up(token_id)
                else:
                    h.vanished[token_id] = until

    def give_up_vanished(self, now: float) -> None:
        """The robots whose vanished tokens have been waited for long enough by monotonic
        time ``now`` [s] are gone."""
        h = self.heard
        for rid in [r for r, until in h.vanished.items() if until <= now]:
            del h.vanished[rid]
            self._give_up(rid)

    def _give_up(self, rid: int) -> None:
        """Robot rid's token is gone for good: nobody waits for it any more."""
        self.heard.gone.add(rid)
        self.listener.token_gone(rid)

    def _control(self, m: dict[str, Any]) -> None:
        """A ``sim/control``: stop, or the close (in full or in part) of a step."""
        h = self.heard
        trust.check_control(m, self.setup.sim, h.sim_seen, h.newest, h.stale_limit)
        if m["cmd"] == "stop":
            h.stop = True
        elif m["cmd"] == "close":
            if "due" not in m:
                h.closed = max(h.closed, m["k"])
            elif m["k"] >= h.closed_part[0]:
                h.closed_part = (m["k"], frozenset(m["due"]))
            h.closes += 1
            self.listener.wake_all()

    def _entry(self, kind: str, key_id: int, entry: Any) -> None:
        """One message of a sample on robot key_id's key (the sample's one message or an
        entry of its batch, not yet checked): stored in the tables. A pose is for a robot
        hosted here (the simulator batches the poses of one process; others are not this
        process's and are passed over); another robot's entries must come from key_id's
        process (``wrong_sender``)."""
        h = self.heard
        if kind == "pose":
            if not isinstance(entry, dict):
                raise protocol.ProtocolError("schema", "a pose that is not a map")
            if entry.get("id") in self.hosted:
                m = self._sim_says("pose", protocol.check("pose", entry))
                p = np.array(m["p"])
                trust.check_pose(p, self.setup.region)
                h.poses[m["id"]] = (m["k"], p)
                h.told(m["k"])
                self.listener.wake(m["id"])
            return
        rid = entry.get("id") if isinstance(entry, dict) else None
        if type(rid) is not int or rid < 0:
            raise protocol.ProtocolError("schema", f"a {kind} without a robot id")
        h.holders.check_batch(key_id, rid)
        self.listener.heard_of(rid)
        if kind in ("centroid", "plan"):
            # checked only when a hosted robot needs it (most are not neighbours)
            h.raw.setdefault(rid, []).append((kind, entry))
            return
        m = protocol.check("position", entry)
        p = np.array(m["p"])
        self._vet_position(m, p)
        h.positions.setdefault(m["k"], {})[rid] = p
        h.remember(h.latest_pos, rid, m["k"], p)
        self.listener.position_came(rid, m["k"])
        if "u" in m:  # checked once a hosted robot uses it (checked_plan)
            h.plans.setdefault(rid, {})[m["uk"]] = m["u"]

    def _from_sim(self, kind: str, raw: bytes) -> dict[str, Any]:
        """A decoded roster or link-fault table, checked by ``_sim_says``."""
        return self._sim_says(kind, protocol.decode(kind, raw))

    def _sim_says(self, kind: str, m: dict[str, Any]) -> dict[str, Any]:
        """A pose, roster or link-fault table, ``not_the_sim`` unless it names the
        simulator of the scenario (blind forgery only, as for controls)."""
        if self.setup.sim is not None and m.get("sim") != self.setup.sim:
            raise trust.refuse(trust.NOT_THE_SIM, f"a {kind} from {m.get('sim')!r}")
        return m

    def _sim_token(self, nonce: str, kind: str) -> None:
        """The simulator's token ``alive/sim/<nonce>`` came (``alive``) or went. Only the
        token of the simulator the scenario names counts: a stranger's token that comes
        and goes must not end the agent. A cut link makes every remote token vanish and
        come back on reconnect: only a simulator gone for its grace ends the agent."""
        if self.setup.sim is not None and nonce != self.setup.sim:
            return
        h = self.heard
        if kind == "alive":
            h.sim_seen.add(nonce)
            h.reconnects += h.sim_gone_since is not None
        h.sim_gone_since = time.monotonic() if kind == "gone" else None

    def _vet_position(self, m: dict[str, Any], p: FloatArray) -> None:
        """A decoded position p [m] checked against what this agent knows (its roster's
        step, members and tiles: ``wrong_step``, ``not_member``, ``wrong_position``),
        and the step of the plan it carries; the plan itself is checked when it is used
        (``checked_plan``)."""
        rid, k = m["id"], m["k"]
        trust.check_pose(p, self.setup.region)
        roster = roster_of(self.heard, rid, k)
        if roster is not None and roster.tiles[roster.order[rid]] != self.setup.grid.index(p):
            raise trust.refuse(trust.WRONG_POSITION, f"robot {rid} is not in that tile")
        if "uk" in m and m["uk"] > trust.newest_plan_step(k, self.setup.realtime):
            raise trust.refuse(trust.WRONG_STEP, f"a plan of step {m['uk']} sent at step {k}")


# -- the rules, shared by what comes and what is used ----------------------------------


def roster_of(heard: Heard, rid: int, k: int) -> Roster | None:
    """The roster of step k, for a sample robot rid sent at step k: ``wrong_step`` if
    it has not come (the simulator publishes a step's roster before its poses, and a
    robot's samples of the step follow its pose, so through the router the roster
    arrives first), ``not_member`` if rid is not in it; None for a step whose roster
    is forgotten already (a late sample, not checked against it)."""
    if k > max(heard.rosters, default=-1):
        raise trust.refuse(trust.WRONG_STEP, f"robot {rid}'s step {k} has no world yet")
    roster = heard.rosters.get(k)
    if roster is not None and rid not in roster.order:
        raise trust.refuse(trust.NOT_MEMBER, f"robot {rid} is not in the world of step {k}")
    return roster


def decode_pending(heard: Heard, setup: SwarmSetup, rid: int) -> None:
    """Vet robot rid's queued centroid and plan payloads into the tables."""
    h = heard
    pending = h.raw.pop(rid, None)
    if not pending:
        return
    for kind, entry in pending:
        try:
            m = protocol.check(kind, entry)
            roster_of(h, rid, m["k"])
            if kind == "centroid":
                c = np.array(m["c"])
                own = h.positions.get(m["k"], {}).get(rid)
                trust.check_centroid_point(c, setup.region, own)
                h.centroids.setdefault(m["k"], {})[rid] = c
                h.remember(h.latest_cen, rid, m["k"], c)
            else:
                trust.check_plan(m["u"], setup.params.horizon, setup.input_bound, m["cost"])
                h.plans.setdefault(rid, {})[m["k"]] = np.array(m["u"], dtype=float)
        except protocol.ProtocolError as err:
            h.dropped.drop(err.reason)


def checked_plan(heard: Heard, setup: SwarmSetup, j: int, k_plan: int) -> FloatArray | None:
    """Robot j's plan of step k_plan (N,2) [m/s], checked the first time it is used
    (one that rode on a position comes as it arrived); one that fails is dropped,
    counted, and forgotten."""
    u = heard.plans[j][k_plan]
    if isinstance(u, np.ndarray):
        return u
    try:
        pts = protocol.points(u, "u")
        trust.check_plan(pts, setup.params.horizon, setup.input_bound)
    except protocol.ProtocolError as err:
        heard.dropped.drop(err.reason)
        del heard.plans[j][k_plan]
        return None
    checked = np.array(pts, dtype=float)
    heard.plans[j][k_plan] = checked
    return checked


def neighbour_plan(heard: Heard, setup: SwarmSetup, j: int, k: int) -> FloatArray | None:
    """j's plan as if made at k-1: an older one is shifted by its extra age."""
    while True:  # a plan that fails its check is forgotten: then the one before it
        k_plan = heard.latest_plan_before(j, k)
        if k_plan is None:
            return None
        u = checked_plan(heard, setup, j, k_plan)
        if u is not None:
            break
    if k - 1 - k_plan > heard.stale_limit:
        return None
    extra = (k - 1 - k_plan) * setup.params.update_every
    if extra <= 0:
        return u
    out = np.zeros_like(u)
    if extra < len(u):
        out[: len(u) - extra] = u[extra:]
    return out
