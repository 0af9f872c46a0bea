"""A stranger on the router throws 10^5 hostile payloads at a running swarm (plain mode).

Every key of the protocol gets garbage, truncated and mutated msgpack, wrong types,
inf/nan, huge, deep and oversize payloads, and well-formed lies about robot 3 (the
victim): positions metres off, centroids far away, plans at the input bound, steps
from the future, departures, stops, fault requests, and forged liveliness tokens.

What the swarm does with them, asserted: nothing crashes (the run returns, no agent
logs a traceback, the recording is complete and the summary is written); the
simulator counts every payload it hears under a reason, except the lies it cannot
tell from the truth: feasible plans (at the bound) and plausible centroids it does not
use, which plain mode has no way to refuse (secure mode's router does:
tests/test_secure.py);
the true positions never take a forged value, robot 3 is never removed, and the swarm,
robot 3 included (only its inputs were forged, within the bound), converges once the
barrage is over.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from agents.net import protocol
from agents.net.bus import Bus, make_config
from agents.net.tls import SecureDir
from sim.launch.keys import make_keys
from sim.launch.launcher import Launch, free_port, run_zenoh
from sim.node.config import SimConfig
from sim.record.outputs import write_report
from sim.record.recording import read_messages
from sim.world.local import run_local
from sim.world.records import RunResult, StepRecord
from sim.world.scenario import load_scenario
from tests.hostile import Barrage, Hostile

SWARM = "hostile"
VICTIM = 3
TOTAL = 100_000
CHUNKS = 10  # sent between the steps 2 .. 2 + CHUNKS - 1
PROCESSES = 2  # agent processes (of 5 robots each)
SCENARIO = load_scenario("triangle-uniform-10")
HORIZON, U_MAX = SCENARIO.params.horizon, SCENARIO.params.u_max


@dataclass
class Outcome:
    """A run under the barrage: its result and summary, and what the stranger sent."""

    net: RunResult | None = None
    summary: dict[str, Any] = field(default_factory=dict)
    sent: Counter[str] = field(default_factory=Counter)
    may_be_true: int = 0  # well-formed plans and centroids of members
    forged_positions: list[np.ndarray] = field(default_factory=list)


def _under_barrage(tmp_path: Path, secure: SecureDir | None = None, identity: str = "") -> Outcome:
    """SCENARIO over Zenoh while a stranger (with ``identity``'s certificate of
    ``secure``, if given) sends the barrage; the outputs written as drhcc run does."""
    params = SCENARIO.params
    port = free_port()
    endpoint = f"{'tls' if secure else 'tcp'}/127.0.0.1:{port}"
    barrage = Barrage(
        SWARM, list(SCENARIO.ids), [VICTIM], params.horizon, params.u_max, grid_side=4, seed=1
    )
    stranger: list[Bus] = []
    tokens: list[object] = []
    out = Outcome()

    def send(rec: StepRecord) -> None:  # on the simulator's thread, between steps
        if not 2 <= rec.k < 2 + CHUNKS:
            if rec.k == 2 + CHUNKS and tokens:
                for tok in tokens:
                    stranger[0].undeclare(tok)
            return
        if not stranger:
            config = make_config("client", connect=[endpoint], secure=secure, identity=identity)
            stranger.append(Bus(config))
            for key in ("alive/3/999-forged-elsewhere", "alive/42/999-forged-elsewhere",
                        "alive/sim/999-forged-elsewhere"):  # fmt: skip
                tokens.append(stranger[0].token(protocol.key(SWARM, key)))
        session = stranger[0].session
        for h in barrage.payloads(rec.k, TOTAL // CHUNKS):
            session.put(h.key, h.payload, congestion_control=zenoh.CongestionControl.BLOCK)
            out.sent[h.kind] += 1
            out.may_be_true += _may_be_true(h)
            if h.kind == "lie" and h.message == "position":
                out.forged_positions.append(np.asarray(protocol.unpack(h.payload)["p"]))

    try:
        out.net = run_zenoh(
            SimConfig(SCENARIO, swarm=SWARM),
            Launch(tmp_path, port=port, on_step=send, max_processes=PROCESSES, secure=secure),
        )
    finally:
        for bus in stranger:
            bus.close()
    write_report(out.net, tmp_path)  # as drhcc run does
    out.summary = json.loads((tmp_path / "summary.json").read_text())
    return out


def test_a_barrage_of_hostile_payloads_crashes_nothing_and_is_counted(tmp_path: Path) -> None:
    outcome = _under_barrage(tmp_path)
    assert outcome.net is not None
    net, summary, sent = outcome.net, outcome.summary, outcome.sent
    may_be_true, forged_positions = outcome.may_be_true, outcome.forged_positions
    assert sum(sent.values()) == TOTAL
    # nothing crashed: the run returned, every output is there and whole
    _, complete = read_messages(tmp_path / "run.mcap")
    assert complete
    tracebacks = [p.name for p in (tmp_path / "logs").glob("*.log") if "Traceback" in p.read_text()]
    assert tracebacks == []
    # every payload the simulator heard is counted, but for the lies it cannot refuse
    dropped = {k: v for k, v in summary["dropped"].items() if k != "agents"}
    print(f"\nsent by kind: {dict(sent)}\ncounted by the simulator: {dropped}")
    print(f"agents counted: {summary['dropped'].get('agents', 0)}; well-formed plans and "
          f"centroids of members: {may_be_true}")  # fmt: skip
    assert sum(dropped.values()) >= TOTAL - may_be_true
    for reason in ("not_msgpack", "schema", "too_large", "non_finite", "wrong_position",
                   "wrong_step", "wrong_centroid", "forged_control", "not_the_sim"):  # fmt: skip
        assert dropped.get(reason, 0) > 0, (reason, dropped)
    assert summary["dropped"].get("agents", 0) > 0  # the agents counted theirs
    # the world was never moved by a lie, robot 3 never removed, and all converge
    for step in net.steps:
        for p in forged_positions:
            assert not np.any(np.all(step.positions == p, axis=1))
    assert summary["removed"] == []
    assert summary["converged"] is True
    assert all(np.isfinite(s.residual) and np.isfinite(s.J) for s in net.steps)


def _may_be_true(h: Hostile) -> int:
    """1 if h is a well-formed plan or centroid of a robot of the world, however it came
    about (a lie, or a mutation that happened to decode): one that agrees with all the
    simulator knows (a feasible plan; a centroid not claimed exact, which it then does
    not use) cannot be told from the robot's own in plain mode, and is not counted."""
    parsed = protocol.parse_key(SWARM, h.key) if h.message in ("plan", "centroid") else None
    if parsed is None or parsed[1] not in SCENARIO.ids:
        return 0
    try:
        protocol.decode(h.message, h.payload, parsed[1])
    except protocol.ProtocolError:
        return 0
    return 1


def test_in_secure_mode_the_barrage_reaches_nobody(tmp_path: Path) -> None:
    """The same 10^5 payloads from a certificate of the swarm that owns none of the keys
    (identity ``intruder``, robot 10, not in the world): the router drops every one, so
    nothing is counted anywhere and the run equals the in-process one to the bit."""
    make_keys(tmp_path / "keys", [*SCENARIO.ids, 10], ["a=0-4", "b=5-9", "intruder=10"])
    outcome = _under_barrage(tmp_path / "run", SecureDir.load(tmp_path / "keys"), "intruder")
    assert sum(outcome.sent.values()) == TOTAL
    assert outcome.summary["dropped"] == {}, outcome.summary["dropped"]
    assert outcome.summary["removed"] == [] and outcome.summary["converged"] is True
    local = run_local(SCENARIO)
    assert outcome.net is not None and len(local.steps) == len(outcome.net.steps)
    for a, b in zip(outcome.net.steps, local.steps, strict=True):
        assert np.array_equal(a.positions, b.positions), f"step {a.k} differs"
