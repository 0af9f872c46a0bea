"""The simulator's recording, off its step's path: a writer thread does the writing.

The simulator hears every sample of the swarm and records each one, then each update's
world channels and, at the scene's rate, the Foxglove scene. Encoded and written on the
simulator's thread, that took a third of a 20-robot step's period and half of a
100-robot one's (``drhcc bench net``, "sim record"), most of it waiting for a core that
the agents had. ``BackgroundRecorder`` takes the same calls as ``Recorder`` and hands
each to one writer thread, in order, so the file holds the same messages in the same
order with the same times as one written in place: a recording replays as before.

Crash-safe as the recorder is: the writer flushes to the OS at least every
``flush_interval`` while it writes (``Recorder``), and once it has had nothing to write for
that long, so a SIGKILL loses what was handed to it in the last ``flush_interval`` and
what it had not written yet (it keeps up: the writing is a few ms of CPU per step).
``close`` writes everything handed to it, then finishes the file; an error of the
writer's (a schema a channel refuses) is raised by the next call, and by ``close`` after
the file is finished.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from typing import Any

from sim.record.recording import MSGPACK, LiveSink, Recorder

_STOP = None  # the writer's last item
_Call = tuple[Callable[..., None], tuple[Any, ...], dict[str, Any]]


class BackgroundRecorder:
    """A ``Recorder`` written by a thread of its own (see the module docstring)."""

    def __init__(self, recorder: Recorder, flush_interval: float = 0.1) -> None:
        """``flush_interval`` [s]: the writer flushes once it has had nothing to write for
        this long (the recorder's own, by default)."""
        self._recorder = recorder
        self._idle = flush_interval
        self._queue: queue.SimpleQueue[_Call | None] = queue.SimpleQueue()
        self._error: BaseException | None = None
        self._closed = False
        self._writer = threading.Thread(target=self._write_all, name="recorder", daemon=True)
        self._writer.start()

    # -- what Recorder offers -------------------------------------------------------

    @property
    def live(self) -> LiveSink | None:
        """Where the Foxglove channels also go (``Recorder.live``), from the writer."""
        return self._recorder.live

    @live.setter
    def live(self, sink: LiveSink | None) -> None:
        self._recorder.live = sink

    def write(
        self, topic: str, payload: dict[Any, Any], *, log_time_ns: int, publish_time_ns: int
    ) -> None:
        """``Recorder.write``, by the writer (``payload`` must not change afterwards)."""
        times = {"log_time_ns": log_time_ns, "publish_time_ns": publish_time_ns}
        self._hand(self._recorder.write, topic, payload, **times)

    def write_raw(
        self,
        topic: str,
        data: bytes,
        *,
        log_time_ns: int,
        publish_time_ns: int,
        encoding: str = MSGPACK,
    ) -> None:
        """``Recorder.write_raw``, by the writer."""
        times = {"log_time_ns": log_time_ns, "publish_time_ns": publish_time_ns}
        self._hand(self._recorder.write_raw, topic, bytes(data), encoding=encoding, **times)

    def write_json(
        self,
        topic: str,
        payload: dict[str, Any],
        *,
        schema_name: str,
        schema: dict[str, Any],
        log_time_ns: int,
        publish_time_ns: int,
    ) -> None:
        """``Recorder.write_json``, by the writer (``payload`` must not change afterwards)."""
        times = {"log_time_ns": log_time_ns, "publish_time_ns": publish_time_ns}
        call = self._recorder.write_json
        self._hand(call, topic, payload, schema_name=schema_name, schema=schema, **times)

    def write_protobuf(
        self,
        topic: str,
        data: bytes,
        *,
        schema_name: str,
        schema_data: bytes,
        log_time_ns: int,
        publish_time_ns: int,
    ) -> None:
        """``Recorder.write_protobuf``, by the writer."""
        times = {"log_time_ns": log_time_ns, "publish_time_ns": publish_time_ns}
        call = self._recorder.write_protobuf
        self._hand(call, topic, data, schema_name=schema_name, schema_data=schema_data, **times)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """``Recorder.add_metadata``, by the writer."""
        self._hand(self._recorder.add_metadata, name, dict(data))

    def flush(self) -> None:
        """Flush to the OS once the writer has written everything handed to it so far."""
        self._hand(self._recorder.flush)

    def close(self) -> None:
        """Write everything handed over, finish the file (once); then raise the writer's
        error if it had one."""
        if not self._closed:
            self._closed = True
            self._queue.put(_STOP)
            self._writer.join()
            self._recorder.close()
        if self._error is not None:
            error, self._error = self._error, None
            raise error

    def __enter__(self) -> BackgroundRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the writer -----------------------------------------------------------------

    def _hand(self, call: Callable[..., None], *args: Any, **kwargs: Any) -> None:
        """Queue one call for the writer; raise its error first if it had one."""
        if self._error is not None:
            error, self._error = self._error, None
            raise error
        if self._closed:
            raise ValueError(f"{self._recorder.path}: the recording is closed")
        self._queue.put((call, args, kwargs))

    def _write_all(self) -> None:
        """The writer thread: every call in order, and a flush after a quiet
        ``flush_interval``, until ``close``. After an error it writes nothing more
        (``close`` raises it)."""
        while True:
            try:
                item = self._queue.get(timeout=self._idle)
            except queue.Empty:
                if self._error is None and not self._recorder.closed:
                    self._flush_caught_up()
                item = self._queue.get()
            if item is _STOP:
                return
            if self._error is not None:
                continue
            call, args, kwargs = item
            try:
                call(*args, **kwargs)
            except BaseException as err:  # noqa: BLE001 - raised on the caller's thread
                self._error = err

    def _flush_caught_up(self) -> None:
        """Nothing to write for a while: push what was written to the OS."""
        if self._recorder.message_count > self._recorder.flushed_message_count:
            try:
                self._recorder.flush()
            except BaseException as err:  # noqa: BLE001 - raised on the caller's thread
                self._error = err
