"""The live view: a running swarm's Foxglove channels over Foxglove's WebSocket protocol,
received by a real WebSocket client (subprotocol ``foxglove.sdk.v1``)."""

from __future__ import annotations

import base64
import json
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.records import Schema
from mcap_protobuf.decoder import DecoderFactory
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from sim.launch.launcher import free_port
from sim.record.foxglove import foxglove_channels
from sim.record.live import LiveView, parse_address
from sim.record.recording import read_messages
from tests.processes import ROOT, drhcc, reap, start_run

SWARM = "live"
SUBPROTOCOL = "foxglove.sdk.v1"
WANT_SCENES = 3
WATCH_S = 300.0
"""How long a test watches at most, from the live view's address to the last message it
waits for [s]: the swarm's test takes about 15 s on an idle machine, but on 2 cores
shared with two CPU hogs and other swarms one ``drhcc faults`` took 30 to over 100 s."""


class Client:
    """A Foxglove WebSocket client: subscribes to every channel it is told of (unless
    ``subscribe`` is false), one subscribe op per channel, a log channel's first, and
    decodes protobuf frames with the schema the server advertised."""

    def __init__(self, url: str, *, subscribe: bool = True) -> None:
        self._connection = connect(url, subprotocols=[SUBPROTOCOL], open_timeout=10)  # type: ignore[list-item]
        self.ws = self._connection.__enter__()
        self.subscribe = subscribe
        self.channels: dict[int, dict[str, Any]] = {}  # subscription id -> channel
        self.advertised: set[str] = set()  # topics
        self.subscribed: dict[str, int] = {}  # topic -> place of its subscribe op (0, 1, ..)
        self.decoders: dict[int, Any] = {}
        self.ops: list[str] = []
        self.statuses: list[dict[str, Any]] = []

    def next(self, until: float) -> tuple[str, int, Any, bytes] | None:
        """The next message frame, waiting until the monotonic time ``until`` at most
        (TimeoutError): (topic, log time [ns], decoded, payload); None for a text op
        (kept in ``ops``, a status in ``statuses``; an advertise is subscribed to at
        once)."""
        frame = self.ws.recv(timeout=max(0.0, until - time.monotonic()))
        if isinstance(frame, str):
            op = json.loads(frame)
            self.ops.append(op["op"])
            if op["op"] == "status":
                self.statuses.append(op)
            if op["op"] == "advertise":
                log_first = sorted(op["channels"], key=lambda ch: not ch["topic"].endswith("/log"))
                for ch in log_first:
                    self.advertised.add(ch["topic"])
                    if not self.subscribe:
                        continue
                    sid = len(self.channels) + 1
                    self.channels[sid] = ch
                    self.subscribed[ch["topic"]] = len(self.subscribed)
                    sub = {"id": sid, "channelId": ch["id"]}
                    self.ws.send(json.dumps({"op": "subscribe", "subscriptions": [sub]}))
            return None
        opcode, sid, log_time = frame[0], *struct.unpack_from("<IQ", frame, 1)
        assert opcode == 1  # message data
        payload = bytes(frame[13:])
        ch = self.channels[sid]
        if ch["encoding"] == "json":
            return ch["topic"], log_time, json.loads(payload), payload
        if sid not in self.decoders:
            schema = Schema(
                id=sid,
                name=ch["schemaName"],
                encoding=ch["schemaEncoding"],
                data=base64.b64decode(ch["schema"]),
            )
            self.decoders[sid] = DecoderFactory().decoder_for("protobuf", schema)
        return ch["topic"], log_time, self.decoders[sid](payload), payload

    def in_force(self, topic: str, came: str) -> bool:
        """Whether a message on ``came`` shows that the subscription to ``topic`` is in
        force: the server handles a client's ops in order, so every subscription sent
        before the one a message came on is."""
        return topic in self.subscribed and self.subscribed[came] > self.subscribed[topic]

    def close(self) -> None:
        self._connection.__exit__(None, None, None)


def connect_once_advertised(url: str, topics: set[str], until: float) -> Client:
    """A client that connects once every topic of ``topics`` has a channel (seen by a
    first client of its own, which subscribes to nothing): its subscriptions are all
    accepted. One connected before a channel is made can have its subscription to that
    channel refused (sim/record/live.py's docstring)."""
    probe = Client(url, subscribe=False)
    try:
        while not topics <= probe.advertised:
            try:
                probe.next(until)
            except (TimeoutError, ConnectionClosed) as err:
                raise AssertionError(
                    f"channels {sorted(topics - probe.advertised)} were never advertised "
                    f"({type(err).__name__}; ops {probe.ops})"
                ) from None
    finally:
        probe.close()
    return Client(url)


def test_a_running_swarm_is_seen_live(tmp_path: Path) -> None:
    """A held 10-robot run with --live: the client gets serverInfo, the advertised
    channels, SceneUpdates whose robots stand at the positions the recording has for
    that update (the frames' bytes are the recorded messages'), the density, which is
    written once before any client comes (sent again with every scene update), and the
    log entry of a fault injected from another terminal while it watches.

    The client connects once all four channels are made (a first client waits for
    them), so the server accepts all its subscriptions; the fault is injected once a
    message has come on a channel subscribed after the log channel (the server handles
    a client's ops in order), so its entry is logged to a subscribed client. All of it
    within WATCH_S, or the test says what was missing."""
    out = tmp_path / "out"
    port = free_port()
    run = start_run(
        *("triangle-uniform-10", "--hold", "--duration", "60", "--live", "127.0.0.1:0"),
        *("--port", str(port), "--swarm", SWARM, "--out", str(out)),
    )
    scenes: list[tuple[int, Any, bytes]] = []
    topics: set[str] = set()
    logs: list[str] = []
    fault: subprocess.Popen[str] | None = None  # drhcc faults, run beside the client
    try:
        assert run.stderr is not None
        line = run.stderr.readline()
        assert "live view at ws://127.0.0.1:" in line, line
        until = time.monotonic() + WATCH_S
        every = {f"drhcc/{SWARM}/foxglove/{t}" for t in ("scene", "log", "metrics", "density")}
        client = connect_once_advertised(line.split("live view at ")[1].split()[0], every, until)
        log_topic = f"drhcc/{SWARM}/foxglove/log"
        want = every - {log_topic}

        def missing(err: Exception) -> AssertionError:
            injected = "not requested" if fault is None else f"requested (exit {fault.poll()})"
            return AssertionError(
                f"{type(err).__name__} ({err}) within {WATCH_S:.0f} s: {len(scenes)} of "
                f"{WANT_SCENES} scenes, no message on {sorted(every - topics)}, fault "
                f"{injected}, logs {logs}, statuses {client.statuses}, ops {client.ops}"
            )

        while len(scenes) < WANT_SCENES or not want <= topics or not any("drop" in t for t in logs):
            try:
                got = client.next(until)
            except (TimeoutError, ConnectionClosed) as err:
                raise missing(err) from None
            if got is None:
                continue
            topic, log_time, decoded, payload = got
            topics.add(topic)
            if topic.endswith("/scene"):
                scenes.append((log_time, decoded, payload))
            elif topic == log_topic:
                logs.append(decoded.message)
            if fault is None and client.in_force(log_topic, came=topic):
                # not waited for here: the client goes on reading (a client that stops
                # reading is closed by the keepalive, 20 s without a pong)
                fault = subprocess.Popen(
                    [sys.executable, "-m", "sim.cli", "faults", "drop", "--rate", "0.01"]
                    + ["--for", "0.1", "--swarm", SWARM, "--connect", f"tcp/127.0.0.1:{port}"],
                    cwd=ROOT,
                    stdout=subprocess.PIPE,
                    stderr=subprocess.PIPE,
                    text=True,
                )
        assert fault is not None  # its entry came
        try:
            _, fault_stderr = fault.communicate(timeout=max(1.0, until - time.monotonic()))
        except subprocess.TimeoutExpired as err:
            raise missing(err) from None
        assert fault.returncode == 0, fault_stderr
        client.close()
        run.send_signal(signal.SIGINT)  # a held run: ends at the next step
        _, stderr = run.communicate(timeout=120)
        assert run.returncode == 0, stderr[-2000:]
    finally:
        if fault is not None and fault.poll() is None:
            fault.kill()
            fault.wait(timeout=30)
        reap(run)
    assert client.ops[0] == "serverInfo" and "advertise" in client.ops
    assert not client.statuses, client.statuses  # no subscription refused
    for suffix in ("scene", "log", "metrics", "density"):
        assert f"drhcc/{SWARM}/foxglove/{suffix}" in topics
    messages, complete = read_messages(out / "run.mcap")
    assert complete
    channels = {m.topic: (m.encoding, m.schema) for m in messages if "/foxglove/" in m.topic}
    assert channels == foxglove_channels(SWARM)  # as the view made them before their messages
    recorded = {m.log_time_ns: m for m in messages if m.topic.endswith("/foxglove/scene")}
    positions = {
        m.publish_time_ns: m.decode()["positions"]
        for m in messages
        if m.topic == f"drhcc/{SWARM}/world/positions"
    }
    for log_time, scene, payload in scenes:
        assert recorded[log_time].data == payload  # the live frame is the recorded message
        robots = [e for e in scene.entities if e.id.startswith("robot/")]
        live = np.array(
            [[e.spheres[0].pose.position.x, e.spheres[0].pose.position.y] for e in robots]
        )
        truth = np.array(positions[recorded[log_time].publish_time_ns])
        # all 10 robots, but for one whose token lapsed on a starved machine: gone from
        # that update's positions and scene alike
        assert 0 < len(live) <= 10 and live.shape == truth.shape and np.array_equal(live, truth)


def test_a_recording_is_served_live(tmp_path: Path) -> None:
    """drhcc replay FILE --live serves the recording's Foxglove channels: the scenes a
    client receives are the recorded ones, in order."""
    made = drhcc("run", "paper-lqr-3-near", "--transport", "local", "--out", str(tmp_path))
    assert made.returncode == 0, made.stderr
    replay = subprocess.Popen(
        [sys.executable, "-m", "sim.cli", "replay", str(tmp_path / "run.mcap")]
        + ["--live", "127.0.0.1:0", "--speed", "0.5"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert replay.stderr is not None
        line = replay.stderr.readline()
        until = time.monotonic() + WATCH_S
        scene = "drhcc/local/foxglove/scene"
        client = connect_once_advertised(line.split("live view at ")[1].split()[0], {scene}, until)
        frames = []
        while len(frames) < 2:
            got = client.next(until)
            if got is not None and got[0] == scene:
                frames.append(got[3])
        client.close()
    finally:
        replay.kill()
        replay.wait(timeout=30)
    messages, _ = read_messages(tmp_path / "run.mcap")
    channels = {m.topic: (m.encoding, m.schema) for m in messages if "/foxglove/" in m.topic}
    assert channels.items() <= foxglove_channels("local").items()  # as a view makes them
    recorded = [m.data for m in messages if m.topic.endswith("/foxglove/scene")]
    start = recorded.index(frames[0])  # the client may come in after the first
    assert frames == recorded[start : start + 2]


def test_a_swarm_s_channels_come_with_its_first_message() -> None:
    """The view makes all of a swarm's Foxglove channels with the first message of any
    of them (the recorder writes the density as it opens): a client that connects after
    it is advertised them all as it connects, before the server reads its subscribe."""
    channels = foxglove_channels(SWARM)
    density = f"drhcc/{SWARM}/foxglove/density"
    with LiveView("127.0.0.1", 0) as view:
        encoding, schema = channels[density]
        view.log(density, encoding, schema, b"", 0)
        client = Client(view.url, subscribe=False)
        until = time.monotonic() + WATCH_S
        while "advertise" not in client.ops:
            client.next(until)
        client.close()
    assert client.ops[:2] == ["serverInfo", "advertise"] and client.advertised == set(channels)


@pytest.mark.parametrize(
    ("text", "want"),
    [("8765", ("127.0.0.1", 8765)), ("0.0.0.0:0", ("0.0.0.0", 0)), ("[::1]:9", ("::1", 9))],
)
def test_live_addresses(text: str, want: tuple[str, int]) -> None:
    assert parse_address(text) == want


@pytest.mark.parametrize("text", ["x", "1:70000", "host:", ":-1"])
def test_bad_live_addresses_exit_2(text: str) -> None:
    with pytest.raises(ValueError, match="--live"):
        parse_address(text)
    out = drhcc("run", "paper-lqr-3-near", "--live", text, timeout=60)
    assert out.returncode == 2 and "--live" in out.stderr


def test_live_needs_a_networked_run() -> None:
    out = drhcc("run", "paper-lqr-3-near", "--live", "0", "--transport", "local", timeout=60)
    assert out.returncode == 2 and "--transport zenoh" in out.stderr
