"""MCAP recording: a thin chunked writer and a reader that survives a crashed writer.

This is the only module of the project that imports ``mcap`` (docs/architecture.md,
"Recording"; docs/reliability.md, "Failure modes the code relies on").

Writing: :class:`Recorder` keeps one channel per topic, registered on first use.
Messages are msgpack maps (``message_encoding = "msgpack"``, no schema), already-encoded
bytes recorded verbatim, JSON with a ``jsonschema`` schema, or protobuf bytes with a
``protobuf`` schema (a FileDescriptorSet; the Foxglove channels, sim/record/foxglove.py).
Times are integers in [ns]: log time = when the sample was received / recorded,
publish time = sim time. Every ``flush_interval`` [s] the open chunk is closed and the
file is flushed to the OS, so a writer killed with SIGKILL loses only what it received
in the last ``flush_interval`` (plus the time to the next write, see
:meth:`Recorder.flush`).

Reading: :func:`read_messages` uses the index of a complete file and, if the file has
no footer (writer killed) or anything in it fails, falls back to a linear scan that
keeps every message up to the first damaged record. :func:`read_metadata` does the
same for metadata records.

Decoding (:meth:`RecordedMessage.decode`) trusts the file: it is for our own
recordings. Payloads taken from the network must go through the hardened decoder of
the protocol module (docs/reliability.md, "Failure modes the code relies on").
"""

from __future__ import annotations

import importlib.util
import json
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Protocol

import msgpack
import numpy as np
from mcap.reader import NonSeekingReader, SeekingReader
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

__all__ = [
    "MSGPACK",
    "JSON",
    "PROTOBUF",
    "Recorder",
    "RecordedMessage",
    "json_schema_data",
    "read_messages",
    "read_metadata",
]

_log = logging.getLogger(__name__)

MSGPACK = "msgpack"
"""Message encoding of msgpack channels (MCAP well-known encoding)."""
JSON = "json"
"""Message encoding of JSON channels (MCAP well-known encoding)."""
PROTOBUF = "protobuf"
"""Message and schema encoding of protobuf channels (MCAP well-known encoding)."""

_MAGIC = b"\x89MCAP0\r\n"
# Footer record: opcode (1) + length (8) + summary_start (8) + summary_offset_start (8)
# + summary_crc (4). A complete file ends with footer + magic.
_FOOTER_SIZE = 1 + 8 + 8 + 8 + 4
_FOOTER_OPCODE = 0x02
_U64 = 2**64
_U32 = 2**32


def _compression() -> CompressionType:
    """The best chunk compression whose package is installed: zstd, else lz4, else none."""
    if importlib.util.find_spec("zstandard") is not None:
        return CompressionType.ZSTD
    if importlib.util.find_spec("lz4") is not None:
        return CompressionType.LZ4
    return CompressionType.NONE


def _to_builtin(obj: Any) -> Any:
    """Encoder fallback: numpy scalars and arrays become Python numbers and lists."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode object of type {type(obj).__name__}")


def _check_time(name: str, value: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise TypeError(f"{name} must be an integer number of [ns], got {type(value).__name__}")
    if not 0 <= int(value) < _U64:
        raise ValueError(f"{name} must be in [0, 2**64) [ns], got {value}")


def json_schema_data(schema: dict[str, Any]) -> bytes:
    """A JSON Schema's bytes as a ``jsonschema`` channel records them (and hands them to a
    live view): compact, keys sorted."""
    return json.dumps(schema, sort_keys=True, separators=(",", ":")).encode()


@dataclass(frozen=True)
class _ChannelInfo:
    id: int
    encoding: str
    schema_name: str  # "" for no schema


class LiveSink(Protocol):
    """What a recorder's Foxglove channels are also sent to as they are written."""

    def log(
        self,
        topic: str,
        encoding: str,
        schema: tuple[str, str, bytes],
        data: bytes,
        log_time_ns: int,
    ) -> None: ...


class Recorder:
    """Writes one MCAP file: chunked, compressed, flushed every ``flush_interval``.

    A context manager that finishes the file exactly once (on ``close`` or leaving the
    ``with`` block, also when the block raises). Safe to call from several threads
    (for example subscriber callbacks): every public method holds one lock.

    :param path: file to create (overwritten if it exists).
    :param metadata: ``{name: {key: value}}`` metadata records written right at the
        start of the file, so a truncated file still has them (e.g. the scenario).
    :param chunk_size: a chunk is closed once it holds more than this many bytes [B]
        (before compression).
    :param flush_interval: at most this long [s] between flushes to the OS, checked on
        every write; ``0`` flushes after every message (about 4x the file size).
    """

    def __init__(
        self,
        path: Path,
        *,
        metadata: dict[str, dict[str, str]] | None = None,
        chunk_size: int = 64 * 1024,
        flush_interval: float = 0.1,
    ) -> None:
        if chunk_size <= 0:
            raise ValueError(f"chunk_size must be > 0 [B], got {chunk_size}")
        if not flush_interval >= 0.0:  # also refuses NaN
            raise ValueError(f"flush_interval must be >= 0 [s], got {flush_interval}")
        self._path = Path(path)
        self._flush_interval = float(flush_interval)
        self._lock = threading.RLock()
        self._channels: dict[str, _ChannelInfo] = {}
        self._schemas: dict[str, tuple[int, bytes]] = {}  # name -> (id, encoding\0schema)
        self._sequence: dict[int, int] = {}
        self._message_count = 0
        self._flushed_count = 0
        self._closed = False
        #: where the Foxglove channels (JSON and protobuf) also go as they are written: a
        #: live view (``sim.record.live.LiveView``), or None
        self.live: LiveSink | None = None
        self._file: IO[bytes] = self._path.open("wb")
        try:
            self._writer = Writer(self._file, chunk_size=chunk_size, compression=_compression())
            self._writer.start(profile="", library=f"drhcc; {LIBRARY_IDENTIFIER}")
            for name, data in (metadata or {}).items():
                self.add_metadata(name, data)
            self.flush()
        except BaseException:
            self._closed = True
            self._file.close()
            raise
        self._last_flush = time.monotonic()

    # -- properties ---------------------------------------------------------------

    @property
    def path(self) -> Path:
        """The file being written."""
        return self._path

    @property
    def closed(self) -> bool:
        """True once the file is finished (or failed to finish)."""
        return self._closed

    @property
    def message_count(self) -> int:
        """Messages written so far."""
        return self._message_count

    @property
    def flushed_message_count(self) -> int:
        """Messages handed to the OS at the last flush: these survive a SIGKILL."""
        return self._flushed_count

    # -- writing ------------------------------------------------------------------

    def write(
        self, topic: str, payload: dict[Any, Any], *, log_time_ns: int, publish_time_ns: int
    ) -> None:
        """Record ``payload`` msgpack-encoded on ``topic`` (numpy values become lists).

        :param log_time_ns: receive / record time [ns].
        :param publish_time_ns: sim time [ns].
        """
        data = msgpack.packb(payload, use_bin_type=True, default=_to_builtin)
        self.write_raw(
            topic, data, log_time_ns=log_time_ns, publish_time_ns=publish_time_ns, encoding=MSGPACK
        )

    def write_raw(
        self,
        topic: str,
        data: bytes,
        *,
        log_time_ns: int,
        publish_time_ns: int,
        encoding: str = MSGPACK,
    ) -> None:
        """Record already-encoded bytes verbatim (e.g. a sample as received).

        :param encoding: the channel's message encoding; fixed by the first message on
            ``topic``, a different one later raises ``ValueError``.
        :param log_time_ns: receive / record time [ns].
        :param publish_time_ns: sim time [ns].
        """
        with self._lock:
            channel = self._channel(topic, encoding, "")
            self._add(channel, bytes(data), log_time_ns, publish_time_ns)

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
        """Record ``payload`` as JSON on a channel with a ``jsonschema`` schema.

        :param schema_name: e.g. ``"foxglove.SceneUpdate"``; registered once, a different
            ``schema`` under the same name later raises ``ValueError``.
        :param schema: the JSON Schema, as a dict.
        :param log_time_ns: receive / record time [ns].
        :param publish_time_ns: sim time [ns].
        """
        # NaN / inf are not JSON; refuse them here rather than write a file Foxglove rejects.
        data = json.dumps(
            payload, separators=(",", ":"), allow_nan=False, default=_to_builtin
        ).encode()
        blob = json_schema_data(schema)
        with self._lock:
            self._known_channel(topic, JSON, schema_name)  # refuse before registering
            self._schema(schema_name, "jsonschema", blob)
            channel = self._channel(topic, JSON, schema_name)
            self._add(channel, data, log_time_ns, publish_time_ns)
            if self.live is not None:
                self.live.log(topic, JSON, (schema_name, "jsonschema", blob), data, log_time_ns)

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
        """Record protobuf bytes on a channel with a ``protobuf`` schema.

        :param data: the encoded message (e.g. a ``foxglove.messages`` type's ``encode()``).
        :param schema_name: the message's full name, e.g. ``"foxglove.SceneUpdate"``;
            registered once, different ``schema_data`` under the same name later raises
            ``ValueError``.
        :param schema_data: the serialized FileDescriptorSet of the message type.
        :param log_time_ns: receive / record time [ns].
        :param publish_time_ns: sim time [ns].
        """
        with self._lock:
            self._known_channel(topic, PROTOBUF, schema_name)  # refuse before registering
            self._schema(schema_name, PROTOBUF, bytes(schema_data))
            channel = self._channel(topic, PROTOBUF, schema_name)
            self._add(channel, bytes(data), log_time_ns, publish_time_ns)
            if self.live is not None:
                schema = (schema_name, PROTOBUF, bytes(schema_data))
                self.live.log(topic, PROTOBUF, schema, bytes(data), log_time_ns)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Write a metadata record ``name -> {key: value}`` (strings only) and flush.

        Metadata meant to survive a crash (the scenario, versions) must be added right
        after construction, or passed as ``metadata=`` to the constructor.
        """
        if not isinstance(name, str):
            raise TypeError(f"metadata name must be a str, got {type(name).__name__}")
        for key, value in data.items():
            if not isinstance(key, str) or not isinstance(value, str):
                raise TypeError(
                    f"metadata {name!r}: keys and values must be str, got "
                    f"{key!r}: {type(value).__name__}; convert with str() or json.dumps()"
                )
        with self._lock:
            self._check_open()
            self._writer.add_metadata(name, dict(data))
            self.flush()

    def flush(self) -> None:
        """Close the open chunk and push every byte written so far to the OS.

        Called automatically by a write once ``flush_interval`` has passed since the
        last flush; there is no timer, so a caller that may stop writing for long
        should call this itself. Does not ``fsync``: data survives a killed process,
        not a power cut.
        """
        with self._lock:
            self._check_open()
            writer_flush = getattr(self._writer, "flush", None)
            if writer_flush is not None:
                # mcap >= 1.6: public; finalises the chunk in progress and flushes the stream.
                writer_flush()
            else:
                # Older mcap: the chunk lives in memory until it exceeds chunk_size; end it
                # through the private (name-mangled) Writer.__finalize_chunk.
                self._writer._Writer__finalize_chunk()  # type: ignore[attr-defined]
                self._file.flush()
            self._flushed_count = self._message_count
            self._last_flush = time.monotonic()

    def close(self) -> None:
        """Write the summary and footer and close the file; later calls do nothing."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.finish()
                self._file.flush()
                self._flushed_count = self._message_count
            finally:
                self._file.close()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -- internals ----------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"recorder for {self._path} is closed")

    def _schema(self, name: str, encoding: str, blob: bytes) -> int:
        known = self._schemas.get(name)
        if known is not None:
            if known[1] != encoding.encode() + b"\0" + blob:
                raise ValueError(
                    f"schema {name!r} is already registered with a different definition; "
                    "use a new schema_name for a changed schema"
                )
            return known[0]
        self._check_open()
        schema_id = self._writer.register_schema(name=name, encoding=encoding, data=blob)
        self._schemas[name] = (schema_id, encoding.encode() + b"\0" + blob)
        return schema_id

    def _known_channel(self, topic: str, encoding: str, schema_name: str) -> _ChannelInfo | None:
        """The channel of ``topic`` if registered; ``ValueError`` if its type differs."""
        known = self._channels.get(topic)
        if known is not None and (known.encoding, known.schema_name) != (encoding, schema_name):
            raise ValueError(
                f"topic {topic!r} is recorded as encoding={known.encoding!r} "
                f"schema={known.schema_name!r}; cannot write encoding={encoding!r} "
                f"schema={schema_name!r} on it (use another topic)"
            )
        return known

    def _channel(self, topic: str, encoding: str, schema_name: str) -> _ChannelInfo:
        known = self._known_channel(topic, encoding, schema_name)
        if known is not None:
            return known
        self._check_open()
        schema_id = self._schemas[schema_name][0] if schema_name else 0
        channel_id = self._writer.register_channel(
            topic=topic, message_encoding=encoding, schema_id=schema_id
        )
        info = _ChannelInfo(channel_id, encoding, schema_name)
        self._channels[topic] = info
        return info

    def _add(
        self, channel: _ChannelInfo, data: bytes, log_time_ns: int, publish_time_ns: int
    ) -> None:
        self._check_open()
        _check_time("log_time_ns", log_time_ns)
        _check_time("publish_time_ns", publish_time_ns)
        sequence = self._sequence.get(channel.id, 0)
        self._sequence[channel.id] = (sequence + 1) % _U32
        self._writer.add_message(
            channel_id=channel.id,
            log_time=int(log_time_ns),
            data=data,
            publish_time=int(publish_time_ns),
            sequence=sequence,
        )
        self._message_count += 1
        if time.monotonic() - self._last_flush >= self._flush_interval:
            self.flush()


# -- reading ------------------------------------------------------------------------


@dataclass(frozen=True)
class RecordedMessage:
    """One recorded message.

    :param topic: channel topic.
    :param log_time_ns: receive / record time [ns].
    :param publish_time_ns: sim time [ns].
    :param encoding: channel message encoding (``"msgpack"``, ``"json"``, ...).
    :param data: the payload bytes as recorded.
    :param schema: the channel's schema (name, encoding, data), if it has one.
    """

    topic: str
    log_time_ns: int
    publish_time_ns: int
    encoding: str
    data: bytes
    #: (name, encoding, data) of the channel's schema; None for a schemaless channel
    schema: tuple[str, str, bytes] | None = None

    def decode(self) -> Any:
        """The payload as Python objects (msgpack maps may have non-str keys)."""
        if self.encoding == MSGPACK:
            return msgpack.unpackb(self.data, raw=False, strict_map_key=False)
        if self.encoding == JSON:
            return json.loads(self.data)
        raise ValueError(
            f"topic {self.topic!r}: cannot decode encoding {self.encoding!r} "
            f"(known: {MSGPACK!r}, {JSON!r}); use .data"
        )


def _recorded(schema: Schema | None, channel: Channel, message: Message) -> RecordedMessage:
    return RecordedMessage(
        topic=channel.topic,
        log_time_ns=message.log_time,
        publish_time_ns=message.publish_time,
        encoding=channel.message_encoding,
        data=bytes(message.data),
        schema=(schema.name, schema.encoding, bytes(schema.data)) if schema else None,
    )


def _check_magic(f: IO[bytes], path: Path) -> None:
    """Raise ``ValueError`` unless the file starts like an MCAP file (a cut magic is ok)."""
    head = f.read(len(_MAGIC))
    f.seek(0)
    if head != _MAGIC[: len(head)]:
        raise ValueError(f"{path} is not an MCAP file (starts with {head!r})")


def _has_footer(f: IO[bytes], size: int) -> bool:
    """True if the file ends with a footer record and the closing magic."""
    if size < 2 * len(_MAGIC) + _FOOTER_SIZE:
        return False
    f.seek(size - len(_MAGIC) - _FOOTER_SIZE)
    tail = f.read(_FOOTER_SIZE + len(_MAGIC))
    f.seek(0)
    return tail[0] == _FOOTER_OPCODE and tail[-len(_MAGIC) :] == _MAGIC


def read_messages(path: Path) -> tuple[list[RecordedMessage], bool]:
    """All messages of a recording, and whether the file was complete.

    A complete file (summary and footer present, every chunk intact) is read through
    its index in log-time order and returns ``complete=True``. Otherwise (writer
    killed, file cut, a damaged chunk) the file is scanned linearly and every message
    before the first unreadable record is returned in file order, ``complete=False``.

    Raises ``ValueError`` if the file is not MCAP at all, ``OSError`` if unreadable.
    """
    path = Path(path)
    size = path.stat().st_size
    # No record can be longer than the file: bounds what a corrupt length can allocate.
    limit = max(size, 1)
    with path.open("rb") as f:
        _check_magic(f, path)
        if _has_footer(f, size):
            try:
                reader = SeekingReader(f, validate_crcs=True, record_size_limit=limit)
                messages = [
                    _recorded(schema, channel, message)
                    for schema, channel, message in reader.iter_messages(log_time_order=True)
                ]
                # A zeroed chunk reads as an empty chunk without error; the statistics
                # record says how many messages there should be.
                summary = reader.get_summary()
                stats = summary.statistics if summary is not None else None
                if stats is None or stats.message_count == len(messages):
                    return messages, True
                _log.warning(
                    "%s: index promises %d messages, chunks hold %d; scanning linearly",
                    path,
                    stats.message_count,
                    len(messages),
                )
            except Exception as exc:  # mcap, zstd, lz4 and struct all raise their own types
                _log.warning("%s: index unreadable (%s); scanning linearly", path, exc)
            f.seek(0)
        messages = []
        try:
            scan = NonSeekingReader(f, validate_crcs=True, record_size_limit=limit)
            for schema, channel, message in scan.iter_messages(log_time_order=False):
                messages.append(_recorded(schema, channel, message))
        except Exception as exc:  # the truncation point: keep what came before it
            _log.info("%s: truncated after %d messages (%r)", path, len(messages), exc)
        return messages, False


def read_metadata(path: Path) -> dict[str, dict[str, str]]:
    """Metadata records ``{name: {key: value}}``, best effort, also from a truncated file.

    A name written twice keeps its last value. Raises ``ValueError`` if the file is not
    MCAP at all.
    """
    path = Path(path)
    size = path.stat().st_size
    limit = max(size, 1)
    out: dict[str, dict[str, str]] = {}
    with path.open("rb") as f:
        _check_magic(f, path)
        if _has_footer(f, size):
            try:
                for record in SeekingReader(f, record_size_limit=limit).iter_metadata():
                    out[record.name] = dict(record.metadata)
                return out
            except Exception as exc:
                _log.warning("%s: metadata index unreadable (%s); scanning linearly", path, exc)
                out.clear()
            f.seek(0)
        try:
            # emit_chunks: step over chunks without decompressing them.
            for rec in StreamReader(f, emit_chunks=True, record_size_limit=limit).records:
                if isinstance(rec, Metadata):
                    out[rec.name] = dict(rec.metadata)
        except Exception as exc:
            _log.info("%s: metadata scan stopped (%r)", path, exc)
    return out
