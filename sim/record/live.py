"""A live view: the recording's Foxglove channels served while they are written.

``drhcc run/sim --live [HOST:]PORT`` hands a ``LiveView`` to the recorder, which sends
every message of its Foxglove channels (the scene, the density, the log, the metrics;
``sim.record.foxglove``) to it as well as to ``run.mcap``. The view is Foxglove's own
WebSocket server (foxglove-sdk, subprotocol ``foxglove.sdk.v1``): open Foxglove, "Open
connection", Foxglove WebSocket, ``ws://HOST:PORT``. ``drhcc replay FILE --live``
serves a recording the same way, paced by its log times (``serve_recording``).
The server listens on 127.0.0.1 unless told otherwise.

What a client gets: every message logged on a channel after the server accepted the
client's subscription to it (the SDK queues up to 1024 messages a client and drops the
oldest beyond that), and the density again with every scene update. The server accepts
every subscription to a channel that existed when the client connected (foxglove-sdk
0.30 advertises those before it reads anything from the client). It can refuse one to a
channel made while the client is connected (a status "Unknown channel ID"; the client
then goes without that channel for the run): the SDK queues the channel's advertisement
before it files the channel for the client, and on a loaded machine the client's
subscription is read in between often enough. So ``drhcc run/sim --live`` makes all
of its swarm's channels (``sim.record.foxglove.foxglove_channels``) before the server
starts, a view made without a swarm makes a swarm's channels with the first message of
any of them, and ``serve_recording`` all of a recording's before its first message: a
client that connects after that is served every channel.
"""

from __future__ import annotations

import time
from pathlib import Path

import foxglove

from sim.record.foxglove import foxglove_channels, swarm_of
from sim.record.recording import read_messages

DEFAULT_HOST = "127.0.0.1"
#: topics written once per run (the density): sent again with every scene update, for
#: the clients that came later
LATCHED = ("/foxglove/density",)
SCENE = "/foxglove/scene"
DEFAULT_PORT = 8765


def parse_address(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` -> (host, port); ValueError naming the problem."""
    host, sep, port = text.rpartition(":")
    host = host.strip("[]") if sep else DEFAULT_HOST
    try:
        number = int(port)
    except ValueError:
        raise ValueError(
            f"--live {text!r}: expected [HOST:]PORT, e.g. 8765 or 0.0.0.0:8765"
        ) from None
    if not 0 <= number <= 65535 or not host:
        raise ValueError(f"--live {text!r}: a port is 0..65535 (0: any free one)")
    return host, number


class LiveView:
    """Foxglove's WebSocket server with one channel per recorded Foxglove topic: a
    swarm's channels all made with the first message of any of them, any other topic's
    with its first message (the module's docstring says why). Close it (or use
    ``with``) to stop the server."""

    def __init__(
        self,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        name: str = "drhcc",
        swarm: str | None = None,
    ):
        """``swarm``: the swarm whose channels to make now, before the server starts, so
        that every client, however early it connects, is served all of them."""
        self._context = foxglove.Context()  # its own: two views never share channels
        self._channels: dict[str, foxglove.Channel] = {}
        self._latched: dict[str, tuple[bytes, int]] = {}  # topic -> its last message
        if swarm is not None:
            for topic, (encoding, schema) in foxglove_channels(swarm).items():
                self.declare(topic, encoding, schema)
        self.server = foxglove.start_server(name=name, host=host, port=port, context=self._context)
        self.host = host

    @property
    def port(self) -> int:
        return int(self.server.port)

    @property
    def url(self) -> str:
        """The address a Foxglove client opens."""
        return f"ws://{self.host}:{self.port}"

    def log(
        self,
        topic: str,
        encoding: str,
        schema: tuple[str, str, bytes],
        data: bytes,
        log_time_ns: int,
    ) -> None:
        """One already-encoded message on topic, as the recorder writes it. The last
        message of a LATCHED topic goes out again with every scene update, so that a
        client that comes late has it within one scene period."""
        if topic.endswith(LATCHED):
            self._latched[topic] = (data, log_time_ns)
        elif topic.endswith(SCENE):
            for name, (latched, at) in self._latched.items():
                self._channels[name].log(latched, log_time=at)
        channel = self._channels.get(topic)
        if channel is None:
            channel = self.declare(topic, encoding, schema)
            swarm = swarm_of(topic)
            if swarm is not None:  # and the swarm's other channels (the module's docstring)
                for other, (other_encoding, other_schema) in foxglove_channels(swarm).items():
                    self.declare(other, other_encoding, other_schema)
        channel.log(data, log_time=log_time_ns)

    def declare(
        self, topic: str, encoding: str, schema: tuple[str, str, bytes]
    ) -> foxglove.Channel:
        """Make topic's channel now, if not made yet, advertised to every client (before a
        message on it; a client that connects later is sure to be served it)."""
        channel = self._channels.get(topic)
        if channel is None:
            name, schema_encoding, schema_data = schema
            channel = foxglove.Channel(
                topic,
                message_encoding=encoding,
                schema=foxglove.Schema(name=name, encoding=schema_encoding, data=schema_data),
                context=self._context,
            )
            self._channels[topic] = channel
        return channel

    def close(self) -> None:
        for channel in self._channels.values():
            channel.close()
        self._channels.clear()
        self.server.stop()

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def serve_recording(path: Path, view: LiveView, speed: float = 1.0) -> int:
    """Send a recording's Foxglove channels to view, message i at
    ``(log_time_i - log_time_0) / speed`` [s] after the first; returns how many."""
    if not (speed > 0 and speed < float("inf")):
        raise ValueError(f"speed must be finite and > 0, got {speed}")
    messages, _ = read_messages(Path(path))
    shown = [m for m in messages if m.schema is not None and "/foxglove/" in m.topic]
    if not shown:
        return 0
    for m in shown:  # every channel before the first message (the module's docstring)
        assert m.schema is not None
        view.declare(m.topic, m.encoding, m.schema)
    start, t0 = time.monotonic(), shown[0].log_time_ns
    for m in shown:
        wait = start + (m.log_time_ns - t0) / 1e9 / speed - time.monotonic()
        if wait > 0:
            time.sleep(wait)  # pacing: hold each message until its time
        assert m.schema is not None
        view.log(m.topic, m.encoding, m.schema, m.data, m.log_time_ns)
    return len(shown)
