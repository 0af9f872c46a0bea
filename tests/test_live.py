"""The live view: a running swarm's Foxglove channels over Foxglove's WebSocket protocol,
received by a real WebSocket client (subprotocol ``foxglove.sdk.v1``)."""

from __future__ import annotations

import base64
import json
import os
import signal
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.records import Schema
from mcap_protobuf.decoder import DecoderFactory
from websockets.sync.client import connect

from sim.launcher import free_port
from sim.record.live import parse_address
from sim.record.recording import read_messages
from tests.processes import ROOT, drhcc, start_run

SWARM = "live"
SUBPROTOCOL = "foxglove.sdk.v1"
WANT_SCENES = 3


class Client:
    """A Foxglove WebSocket client: subscribes to every channel it is told of and
    decodes protobuf frames with the schema the server advertised."""

    def __init__(self, url: str) -> None:
        self._connection = connect(url, subprotocols=[SUBPROTOCOL], open_timeout=10)  # type: ignore[list-item]
        self.ws = self._connection.__enter__()
        self.channels: dict[int, dict[str, Any]] = {}  # subscription id -> channel
        self.decoders: dict[int, Any] = {}
        self.ops: list[str] = []

    def next(self) -> tuple[str, int, Any, bytes] | None:
        """The next message frame: (topic, log time [ns], decoded, payload); None for a
        text op (kept in ``ops``; an advertise is subscribed to at once)."""
        frame = self.ws.recv(timeout=30)
        if isinstance(frame, str):
            op = json.loads(frame)
            self.ops.append(op["op"])

            if op["op"] == "advertise":
                subs = []
                for ch in op["channels"]:
                    sid = len(self.channels) + 1
                    self.channels[sid] = ch
                    subs.append({"id": sid, "channelId": ch["id"]})
                self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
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

    def close(self) -> None:
        self._connection.__exit__(None, None, None)


def test_a_running_swarm_is_seen_live(tmp_path: Path) -> None:
    """A held 10-robot run with --live: the client gets serverInfo, the advertised
    channels, SceneUpdates whose robots stand at the positions the recording has for
    that update (the frames' bytes are the recorded messages'), the density, which
    is written once before any client comes (sent again on subscription), and the log
    entry of a fault injected from another terminal while it watches.

    The fault is injected once the client has subscribed to the log channel: the
    tokens' entries at start-up may all be logged before a client's subscription
    reaches the server (a channel is advertised on its first message), so only an
    entry made after that is sure to come."""
    out = tmp_path / "out"
    port = free_port()
    run = start_run(
        *("triangle-uniform-10", "--hold", "--duration", "60", "--live", "127.0.0.1:0"),
        *("--port", str(port), "--swarm", SWARM, "--out", str(out)),
    )
    scenes: list[tuple[int, Any, bytes]] = []
    topics: set[str] = set()
    logs: list[str] = []
    injected = False
    try:
        assert run.stderr is not None
        line = run.stderr.readline()
        assert "live view at ws://127.0.0.1:" in line, line
        client = Client(line.split("live view at ")[1].split()[0])
        log_topic = f"drhcc/{SWARM}/foxglove/log"
        want = {f"drhcc/{SWARM}/foxglove/{t}" for t in ("scene", "metrics", "density")}
        while len(scenes) < WANT_SCENES or not want <= topics or not any("drop" in t for t in logs):
            if not injected and any(c["topic"] == log_topic for c in client.channels.values()):
                fault = drhcc(
                    *("faults", "drop", "--rate", "0.01", "--for", "0.1"),
                    *("--swarm", SWARM, "--connect", f"tcp/127.0.0.1:{port}"),
                )
                assert fault.returncode == 0, fault.stderr
                injected = True
            got = client.next()
            if got is None:
                continue
            topic, log_time, decoded, payload = got
            topics.add(topic)
            if topic.endswith("/scene"):
                scenes.append((log_time, decoded, payload))
            elif topic == log_topic:
                logs.append(decoded.message)
        client.close()
        run.send_signal(signal.SIGINT)  # a held run: ends at the next step
        _, stderr = run.communicate(timeout=120)
        assert run.returncode == 0, stderr[-2000:]
    finally:
        if run.poll() is None:
            os.killpg(run.pid, signal.SIGKILL)
            run.wait(timeout=30)
    assert client.ops[0] == "serverInfo" and "advertise" in client.ops
    for suffix in ("scene", "log", "metrics", "density"):
        assert f"drhcc/{SWARM}/foxglove/{suffix}" in topics
    messages, complete = read_messages(out / "run.mcap")
    assert complete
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
        assert live.shape == (10, 2) and np.array_equal(live, truth)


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
        client = Client(line.split("live view at ")[1].split()[0])
        frames = []
        while len(frames) < 2:
            got = client.next()
            if got is not None and got[0].endswith("/scene"):
                frames.append(got[3])
        client.close()
    finally:
        replay.kill()
        replay.wait(timeout=30)
    messages, _ = read_messages(tmp_path / "run.mcap")
    recorded = [m.data for m in messages if m.topic.endswith("/foxglove/scene")]
    start = recorded.index(frames[0])  # the client may come in after the first
    assert frames == recorded[start : start + 2]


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
