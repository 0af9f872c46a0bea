"""The real swarm: agent processes over a Zenoh router on loopback, the simulator, MCAP."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import msgpack
import numpy as np
import pytest

from agents.net import protocol
from agents.net.bus import Bus, make_config
from sim.launch.launcher import Launch, free_port, run_zenoh
from sim.node.config import SimConfig
from sim.record.recording import read_messages
from sim.record.replay import load_recording
from sim.world.local import run_local
from sim.world.records import RunResult
from sim.world.scenario import load_scenario
from tests.processes import agent_pids, pid_gone, reap, start_run, wait_for_progress

ROOT = Path(__file__).resolve().parents[1]


def _same_trajectory(a: RunResult, b: RunResult) -> None:
    """Every position of every step equal, bit for bit."""
    assert len(a.steps) == len(b.steps)
    for sa, sb in zip(a.steps, b.steps, strict=True):
        assert np.array_equal(sa.positions, sb.positions), f"step {sa.k} differs"


@pytest.fixture(scope="module")
def gaussian_local() -> RunResult:
    return run_local(load_scenario("paper-gaussian-20"))


def test_gaussian_over_zenoh_converges_matches_local_and_replays(
    tmp_path: Path, gaussian_local: RunResult
) -> None:
    """Fig. 2 with 20 agent processes: converges, equals the in-process run to the bit,
    and the recording replays to the same final positions."""
    net = run_zenoh(SimConfig(load_scenario("paper-gaussian-20")), Launch(tmp_path))
    assert net.converged and net.missed == 0 and net.stale == 0 and net.exact
    _same_trajectory(net, gaussian_local)
    replayed, info = load_recording(tmp_path / "run.mcap")
    assert info.complete
    assert np.array_equal(replayed.steps[-1].positions, net.steps[-1].positions)
    assert len(replayed.steps) == len(net.steps)
    msgs, _ = read_messages(tmp_path / "run.mcap")
    plan_senders = {m.topic.split("/")[3] for m in msgs if m.topic.endswith("/plan")}
    assert plan_senders == {str(i) for i in range(20)}


def _malformed(k: int) -> list[tuple[str, bytes, str]]:
    """(key suffix, payload, reason) for every kind of bad payload."""
    good = {"v": 1, "k": k, "t": 0.0, "id": 3, "p": [0.5, 0.5]}
    return [
        ("agent/3/position", b"\xc1\xc1 not msgpack", "not_msgpack"),
        ("agent/3/centroid", msgpack.packb({**good, "v": 99}), "version"),
        ("agent/3/plan", msgpack.packb({**good, "k": "seven"}), "schema"),
        (
            "agent/4/position",
            msgpack.packb({**good, "id": 4, "p": [float("nan"), 0.1]}),
            "non_finite",
        ),
        ("agent/5/plan", b"\x00" * (protocol.MAX_PAYLOAD + 1), "too_large"),
        ("agent/5/centroid", b"\x91" * 3000 + b"\xc0", "not_msgpack"),
        ("agent/6/position", msgpack.packb({**good, "id": 7}), "id_mismatch"),
        ("agent/x/position", msgpack.packb(good), "bad_key"),
        # batches (a process's robots in one sample): the key's robot first, each robot
        # once, at most BATCH_ENTRIES, and only robots of the key robot's process
        ("agent/6/position", msgpack.packb([{**good, "id": 7}, {**good, "id": 6}]), "id_mismatch"),
        ("agent/3/centroid", msgpack.packb([good, good]), "schema"),
        ("agent/3/position", msgpack.packb([good] * (protocol.BATCH_ENTRIES + 1)), "schema"),
        ("agent/3/position", msgpack.packb([good, {**good, "id": 8}]), "wrong_sender"),
    ]


def test_malformed_payloads_are_counted_and_change_nothing(
    tmp_path: Path, gaussian_local: RunResult
) -> None:
    """Garbage sent into a running swarm is dropped and counted; the run is unchanged."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    injector: list[Bus] = []
    sent: dict[str, int] = {}

    def inject(rec) -> None:  # runs on the simulator's thread, between steps
        if rec.k not in (3, 20):
            return
        if not injector:
            injector.append(Bus(make_config("client", connect=[endpoint])))
        for suffix, payload, reason in _malformed(rec.k + 1):
            injector[0].put(protocol.key("default", suffix), payload)
            sent[reason] = sent.get(reason, 0) + 1
        # a bad pose for robot 2: only its agent sees it, and counts it
        injector[0].put(protocol.key("default", "robot/2/pose"), b"\xff\xfe")

    try:
        net = run_zenoh(
            SimConfig(load_scenario("paper-gaussian-20")),
            Launch(tmp_path, port=port, on_step=inject),
        )
    finally:
        for bus in injector:
            bus.close()
    assert net.stale == 0, "an agent went on with old data: a lost or late message"
    _same_trajectory(net, gaussian_local)
    assert net.converged and net.missed == 0 and net.exact
    # DROP congestion control may shed part of a burst; every kind must still be counted
    for reason in sent:
        assert net.dropped.get(reason, 0) >= 1, (reason, net.dropped)
    assert net.dropped.get("agents", 0) >= 1  # agents counted what they decoded


def _start_run(out: Path, *extra: str) -> tuple[subprocess.Popen[str], list[int]]:
    """`drhcc run paper-gaussian-20` in its own session, and its agents' pids."""
    proc = start_run("paper-gaussian-20", "--out", str(out), *extra)
    return proc, agent_pids(proc)


def test_no_process_left_after_a_normal_run(tmp_path: Path) -> None:
    """After `drhcc run` ends, every agent process it started is gone."""
    proc, pids = _start_run(tmp_path, "--duration", "0.2")
    try:
        assert proc.wait(timeout=180) == 0
        assert len(pids) == 20
        assert all(pid_gone(pid, 10.0) for pid in pids)
    finally:
        reap(proc)


def test_ctrl_c_stops_everything(tmp_path: Path) -> None:
    """SIGINT to the run's process group (Ctrl-C) ends the run and all its agents."""
    proc, pids = _start_run(tmp_path)
    try:
        wait_for_progress(proc)
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(timeout=60)
        assert all(pid_gone(pid, 15.0) for pid in pids)
    finally:
        reap(proc)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_an_agent_still_waiting_for_its_router_obeys_a_signal(sig: signal.Signals) -> None:
    """An agent started before its router waits for it without end, and still leaves at
    once, cleanly, on SIGTERM or Ctrl-C. The listener here is a bare TCP socket that
    speaks no Zenoh: its accept shows the agent is past start-up and connecting."""
    with socket.create_server(("127.0.0.1", 0)) as listener:
        port = listener.getsockname()[1]
        listener.settimeout(60)
        proc = subprocess.Popen(
            [sys.executable, "-m", "agents.node", "--ids", "0"]
            + ["--connect", f"tcp/127.0.0.1:{port}"],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            conn, _ = listener.accept()
            conn.close()
            proc.send_signal(sig)
            assert proc.wait(timeout=15) == 0, proc.stderr.read() if proc.stderr else ""
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait(timeout=30)


def test_sigkilled_simulator_leaves_a_replayable_recording(
    tmp_path: Path, gaussian_local: RunResult
) -> None:
    """SIGKILL mid-run: the agents keep their robots for their grace (the simulator might
    come back), then leave by themselves, each with one line, and the truncated MCAP
    replays a prefix of the trajectory, equal to the in-process run's."""
    grace = 2.0  # [s]
    proc, pids = _start_run(tmp_path, "--sim-grace", str(grace))
    try:
        # 30 updates done: the first 10 were written 20 networked steps ago, far more
        # than the recorder's flush interval (0.1 s), so they are on disk
        wait_for_progress(proc, t=0.3)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        # the sim's token vanishes within its lease (1 s), then the grace runs out
        assert all(pid_gone(pid, grace + 15.0) for pid in pids)
    finally:
        reap(proc)
    logs = sorted((tmp_path / "logs").glob("agent-*.log"))
    assert len(logs) == len(pids)
    for log in logs:
        lines = log.read_text().splitlines()
        assert len(lines) == 1 and f"has been gone for {grace:g} s" in lines[0], lines
    replayed, info = load_recording(tmp_path / "run.mcap")
    assert not info.complete
    assert len(replayed.steps) >= 10
    for step in replayed.steps:
        assert np.array_equal(step.positions, gaussian_local.steps[step.k].positions)


@pytest.mark.parametrize(
    ("args", "says"), [(("--ids", "5-2"), "--ids"), (("--id", "1", "--lease", "50"), "--lease")]
)
def test_agent_refuses_bad_options_with_exit_2(args: tuple[str, ...], says: str) -> None:
    """`drhcc agent --ids 5-2`, or a lease too short to be safe, is refused before
    connecting."""
    out = subprocess.run(
        [sys.executable, "-m", "agents.node", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert out.returncode == 2 and says in out.stderr


def test_parse_ids_ranges() -> None:
    """0-2,5 means robots 0, 1, 2 and 5."""
    from agents.node.args import parse_ids

    assert parse_ids("0-2,5") == [0, 1, 2, 5]
    with pytest.raises(ValueError, match="--ids"):
        parse_ids("a-b")


def test_the_staleness_limit_travels_with_the_scenario_and_rules_the_agents() -> None:
    """--stale-limit reaches every agent in the scenario message; with a limit of L a
    neighbour's data is used for L steps after its last message and then dropped (and
    not waited for); a scenario message with a negative limit is refused."""
    from agents.hearing.heard import Heard
    from agents.hearing.setup import setup_from_message
    from sim.node.simulator import scenario_message

    sc = load_scenario("paper-uniform-20")
    raw = scenario_message(sc, "default", 0.3, stale_limit=5)
    setup = setup_from_message(protocol.decode("scenario", raw))
    assert setup.stale_limit == 5
    for limit in (0, 1, 5):
        w = Heard(stale_limit=limit)
        w.remember(w.latest_pos, 7, 10, np.array([0.5, 0.5]))
        used = [k for k in range(10, 20) if w.recent(w.latest_pos, 7, k) is not None]
        assert used == list(range(10, 11 + limit))
        waited = [k for k in range(10, 20) if not w.written_off(w.latest_pos, 7, k, 0)]
        assert waited == used
    bad = msgpack.unpackb(raw)
    bad["stale_limit"] = -1
    with pytest.raises(protocol.ProtocolError, match="stale_limit"):
        setup_from_message(protocol.decode("scenario", msgpack.packb(bad)))


BLIND_FROM, BLIND_UNTIL = 0.05, 0.1  # [s] robot 5 hears no position in this window


def test_a_run_made_inexact_on_purpose_says_so(tmp_path: Path) -> None:
    """Every position sent to robot 5 is dropped for a while: it waits for them until the
    step closes, then goes on with old data. The run says it was not exact, with the
    counts that decided it, and so do its replay and inspect; the updates before the
    fault were exact, each of them."""
    plan = tmp_path / "blind-5.toml"
    plan.write_text(
        f'[[events]]\nt = {BLIND_FROM}\nkind = "drop"\nrate = 1.0\nuntil = {BLIND_UNTIL}\n'
        'keys = "agent/*/position"\nto = [5]\n'
    )
    out = tmp_path / "out"
    run = subprocess.run(
        [sys.executable, "-m", "sim.cli", "run", "paper-uniform-20", "--duration", "0.2"]
        + ["--faults", str(plan), "--out", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["exact"] is False
    assert summary["stale_waits"] >= 1 and summary["inexact_centroids"] >= 1
    blind = round((BLIND_UNTIL - BLIND_FROM) / 0.01)  # updates in the window
    assert 1 <= summary["inexact_steps"] <= blind + 1, summary["inexact_steps"]
    warning = [line for line in run.stderr.splitlines() if "not exact" in line]
    assert len(warning) == 1 and f"{summary['inexact_steps']} of " in warning[0], warning
    rows = [line.split("  ", 1) for line in run.stdout.splitlines() if "  " in line]
    table = {key.strip(): value.strip() for key, value in rows}
    assert table["exact"] == "False" and int(table["stale waits"]) >= 1, table
    replayed, _ = load_recording(out / "run.mcap")
    assert not replayed.exact and replayed.inexact_steps == summary["inexact_steps"]
    assert replayed.inexact == summary["inexact_centroids"]
    before = [s for s in replayed.steps if s.t < BLIND_FROM - 1e-9]
    assert before and all(s.exact for s in before)
    assert all(s.exact for s in replayed.steps if s.t > BLIND_UNTIL + 0.05)  # it recovers
    shown = subprocess.run(
        [sys.executable, "-m", "sim.cli", "inspect", str(out / "run.mcap")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert f"exact       no: {summary['inexact_steps']} of" in shown.stdout, shown.stdout
