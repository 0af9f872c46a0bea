"""The simulator's side of runtime fault requests (``faults.runtime``).

``handle_request`` is the simulator's ``on_request`` hook (the launcher wires it): it is
called from the simulator's event loop with one sample on
``fault/request``; it stamps and checks the event, applies what the simulator owns (the
link-fault table the agents follow, an expected new robot, a robot that will return),
records it as a fault marker, and replies on ``fault/reply/<nonce>``.
"""

from __future__ import annotations

import re
from typing import TYPE_CHECKING, Any

import numpy as np

from agents.net import protocol
from faults.plan import LINK_KINDS, FaultPlanError, check_pause_resume
from faults.process import join_position
from faults.runtime import describe, stamp, with_event

if TYPE_CHECKING:
    from sim.node.simulator import Simulator

_NONCE = re.compile(r"[A-Za-z0-9_-]{1,64}")


def handle_request(sim: Simulator, payload: bytes) -> None:
    """One ``fault/request`` sample: dropped and counted if malformed, else answered."""
    try:
        msg = protocol.decode("inject", payload)
        if not _NONCE.fullmatch(msg["nonce"]):
            raise protocol.ProtocolError("bad_key", "nonce must be [A-Za-z0-9_-]{1,64}")
    except protocol.ProtocolError as err:
        sim.dropped.drop(err.reason)
        return
    ok, text = True, ""
    entry: dict[str, Any] = {}
    pids: dict[str, Any] = {}
    try:
        entry, pids = _apply(sim, msg)
        text = describe(entry)
    except (FaultPlanError, RuntimeError) as err:  # refused; or no free position left
        ok, text = False, str(err)
        sim.dropped.drop("refused_request")  # answered, and counted: it changed nothing
    h_c = sim.scenario.params.h_c
    sim.put(
        protocol.key(sim.swarm, "fault", "reply", msg["nonce"]),
        protocol.encode(
            "injected",
            sim.k,
            sim.k * h_c,
            ok=ok,
            text=text,
            event=entry,
            **({"pids": pids} if pids else {}),
        ),
    )


def _apply(sim: Simulator, msg: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """Stamp, check and apply one request; returns (stamped entry, robot -> [pid, host])."""
    sc, h_c = sim.scenario, sim.scenario.params.h_c
    request = dict(msg["event"])
    kind = request.get("kind")
    members = sim.members
    ever = members.ever(sc.ids)
    if kind in LINK_KINDS:
        t_start = (sim.k + 1) * h_c + max(msg["after"], 0.0)  # agents have it by then
    else:
        if msg["after"] != 0:
            raise FaultPlanError(f"{kind}: takes effect now (after is only for link faults)")
        t_start = sim.k * h_c
    if kind == "add":
        rid = request.setdefault("id", max(ever, default=-1) + 1)
        if request.get("position") is None:
            valid = rid if isinstance(rid, int) and rid >= 0 else 0  # stamp refuses a bad id
            others = list(members.world.values())
            start = join_position(sc.region, others, sim.config.seed, valid, sc.params.radius)
            request["position"] = start.tolist()
    event, entry = stamp(
        request,
        t_start,
        msg.get("span"),
        known=ever,
        duration=sc.duration,
        partition_in_force=sim.links.partition_in_force(t_start),
        region_contains=lambda p: bool(sc.region.contains(np.array([p]), tol=1e-12)[0]),
    )
    pids: dict[str, Any] = {}
    if kind in LINK_KINDS:
        sim.set_link_faults(with_event(sim.links.table, entry))
    elif kind == "add":
        rid = int(event.params["id"])
        members.expect_robot(rid, np.asarray(event.params["position"], dtype=float))
    else:  # kill, terminate, pause, resume: the caller signals the processes
        if kind in ("pause", "resume"):
            check_pause_resume(kind, event.robots, members.paused, "robots")
        for rid in event.robots:
            if not members.is_here(rid):
                raise FaultPlanError(
                    f"robots: robot {rid} is not in swarm {sim.swarm!r} "
                    f"(in the world: {sorted(members.world)})"
                )
            holder = members.token_holders[rid]
            if "host" in msg and holder[1] != msg["host"]:  # refused before any record
                raise FaultPlanError(
                    f"robots: robot {rid} runs on host {holder[1]!r}, not {msg['host']!r}: "
                    f"run drhcc faults {kind} on that host"
                )
            pids[str(rid)] = list(holder)
        members.note_signal(event.kind, event.robots)
    sim.fault_until(event.until if event.until is not None else event.t)
    sim.record_event(event.t, f"fault {describe(entry)} (runtime)")
    return entry, pids
