"""Tests of sim.record.recording: round trip, a writer killed with SIGKILL, cut files."""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from sim.record.recording import RecordedMessage, Recorder, read_messages, read_metadata
from tests.processes import ROOT, project_env

LOG_SCHEMA = {
    "type": "object",
    "properties": {"message": {"type": "string"}, "level": {"type": "integer"}},
}


def write_sample(path: Path, n: int = 300, chunk_size: int = 1024) -> list[dict[str, int]]:
    """A complete file of ``n`` msgpack messages on two topics; returns the payloads."""
    payloads = [{"k": i, "id": i % 3} for i in range(n)]
    with Recorder(path, metadata={"scenario": {"name": "sample"}}, chunk_size=chunk_size) as rec:
        for i, payload in enumerate(payloads):
            topic = "drhcc/s/robot/a/pose" if i % 2 else "drhcc/s/robot/b/pose"
            rec.write(topic, payload, log_time_ns=1000 * i, publish_time_ns=10 * i)
    return payloads


def test_round_trip(tmp_path: Path) -> None:
    """msgpack, raw and JSON messages and metadata read back equal; the file is complete."""
    path = tmp_path / "run.mcap"
    pose = {"v": 1, "k": 3, "t": 0.25, "id": 7, "p": [1.5, -2.0], 5: b"\x00\x01"}
    log = {"message": "robot 7 lost", "level": 3}
    with Recorder(path, metadata={"scenario": {"name": "paper", "n": "20"}}) as rec:
        rec.write("drhcc/s/robot/7/pose", pose, log_time_ns=100, publish_time_ns=250_000_000)
        rec.write(
            "metrics",
            {"J": np.float64(2.5), "c": np.array([1.0, 2.0])},
            log_time_ns=200,
            publish_time_ns=250_000_000,
        )
        rec.write_raw("drhcc/s/agent/7/plan", b"\x81\xa1a\x01", log_time_ns=300, publish_time_ns=0)
        rec.write_json(
            "/log",
            log,
            schema_name="foxglove.Log",
            schema=LOG_SCHEMA,
            log_time_ns=400,
            publish_time_ns=0,
        )
        rec.write_json(
            "/log",
            log,
            schema_name="foxglove.Log",
            schema=LOG_SCHEMA,
            log_time_ns=500,
            publish_time_ns=1,
        )
        rec.add_metadata("summary", {"steps": "1"})
        assert rec.message_count == 5
    assert rec.closed and rec.flushed_message_count == 5

    messages, complete = read_messages(path)
    assert complete
    assert [m.topic for m in messages] == [
        "drhcc/s/robot/7/pose",
        "metrics",
        "drhcc/s/agent/7/plan",
        "/log",
        "/log",
    ]
    assert [m.encoding for m in messages] == ["msgpack", "msgpack", "msgpack", "json", "json"]
    assert messages[0].decode() == pose
    assert messages[0].log_time_ns == 100 and messages[0].publish_time_ns == 250_000_000
    assert messages[1].decode() == {"J": 2.5, "c": [1.0, 2.0]}
    assert messages[2].data == b"\x81\xa1a\x01" and messages[2].decode() == {"a": 1}
    assert messages[3].decode() == log and messages[4].publish_time_ns == 1
    assert read_metadata(path) == {
        "scenario": {"name": "paper", "n": "20"},
        "summary": {"steps": "1"},
    }


def test_complete_file_is_in_log_time_order(tmp_path: Path) -> None:
    """A complete file is read in log-time order, even if written out of order."""
    path = tmp_path / "order.mcap"
    with Recorder(path) as rec:
        for t in (30, 10, 20):
            rec.write("a", {"t": t}, log_time_ns=t, publish_time_ns=0)
    messages, complete = read_messages(path)
    assert complete
    assert [m.log_time_ns for m in messages] == [10, 20, 30]


def test_refuses_type_change_and_use_after_close(tmp_path: Path) -> None:
    """A topic keeps its encoding and schema; a schema name keeps its definition."""
    rec = Recorder(tmp_path / "x.mcap")
    rec.write("a", {"x": 1}, log_time_ns=0, publish_time_ns=0)
    with pytest.raises(ValueError, match="topic 'a'"):
        rec.write_json("a", {}, schema_name="s", schema={}, log_time_ns=0, publish_time_ns=0)
    with pytest.raises(ValueError, match="topic 'a'"):
        rec.write_raw("a", b"{}", log_time_ns=0, publish_time_ns=0, encoding="json")
    rec.write_json(
        "b", {}, schema_name="s", schema={"type": "object"}, log_time_ns=0, publish_time_ns=0
    )
    with pytest.raises(ValueError, match="schema 's'"):
        rec.write_json(
            "c", {}, schema_name="s", schema={"type": "array"}, log_time_ns=0, publish_time_ns=0
        )
    with pytest.raises(ValueError, match="log_time_ns"):
        rec.write("a", {}, log_time_ns=-1, publish_time_ns=0)
    with pytest.raises(TypeError, match="keys and values must be str"):
        rec.add_metadata("m", {"n": 3})  # type: ignore[dict-item]
    rec.close()
    rec.close()  # finishes exactly once
    with pytest.raises(ValueError, match="closed"):
        rec.write("a", {"x": 1}, log_time_ns=0, publish_time_ns=0)
    messages, complete = read_messages(tmp_path / "x.mcap")
    assert complete and len(messages) == 2


def test_not_an_mcap_file(tmp_path: Path) -> None:
    """A file that is not MCAP is refused with a message, not read as empty."""
    path = tmp_path / "notes.mcap"
    path.write_bytes(b"hello, world")
    with pytest.raises(ValueError, match="not an MCAP file"):
        read_messages(path)
    with pytest.raises(ValueError, match="not an MCAP file"):
        read_metadata(path)


@pytest.mark.parametrize("fraction", [0.0, 0.001, 0.01, 0.2, 0.5, 0.77, 0.999])
def test_cut_file_reads_a_prefix(tmp_path: Path, fraction: float) -> None:
    """A file cut at any byte reads without raising and yields a prefix of the messages."""
    full_path = tmp_path / "full.mcap"
    write_sample(full_path)
    full, complete = read_messages(full_path)
    assert complete and len(full) == 300
    data = full_path.read_bytes()
    cut = tmp_path / "cut.mcap"
    offset = int(fraction * len(data))
    cut.write_bytes(data[:offset])

    messages, complete = read_messages(cut)
    assert not complete
    assert messages == full[: len(messages)]
    metadata = read_metadata(cut)
    assert metadata in ({}, {"scenario": {"name": "sample"}})
    if offset > len(data) // 2:
        assert len(messages) > 100
        assert metadata == {"scenario": {"name": "sample"}}


def test_damaged_chunk_keeps_messages_before_it(tmp_path: Path) -> None:
    """Garbage in the middle stops the scan there; earlier chunks survive."""
    path = tmp_path / "bad.mcap"
    write_sample(path)
    full, _ = read_messages(path)
    data = bytearray(path.read_bytes())
    # 2 KiB is longer than one chunk plus its message index, so a chunk is hit (a byte in
    # a message index alone would go unnoticed: readers do not use it).
    middle = len(data) // 2
    data[middle : middle + 2048] = bytes(2048)
    path.write_bytes(bytes(data))
    messages, complete = read_messages(path)
    assert not complete
    assert 0 < len(messages) < len(full)
    assert messages == full[: len(messages)]


CHILD = """
import sys
from pathlib import Path
from sim.record.recording import Recorder

rec = Recorder(Path(sys.argv[1]), metadata={"scenario": {"name": "crash"}}, flush_interval=0.1)
reported = -1
i = 0
while True:
    rec.write("drhcc/s/robot/%d/pose" % (i % 5), {"i": i, "p": [0.5 * i, 1.0]},
              log_time_ns=i, publish_time_ns=i)
    i += 1
    if rec.flushed_message_count != reported:
        reported = rec.flushed_message_count
        print("flushed", reported, flush=True)
"""


def _lines(stream: object, out: queue.Queue[str | None]) -> None:
    for line in stream:  # type: ignore[attr-defined]
        out.put(line)
    out.put(None)


def test_sigkilled_writer_loses_only_the_last_flush(tmp_path: Path) -> None:
    """A writer killed with SIGKILL leaves a file that still yields every flushed message."""
    path = tmp_path / "crash.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
        env=project_env(),
        start_new_session=True,
    )
    lines: queue.Queue[str | None] = queue.Queue()
    threading.Thread(target=_lines, args=(proc.stdout, lines), daemon=True).start()
    flushed: list[int] = []
    try:
        # Wait (bounded) for several periodic flushes with messages in them.
        while len(flushed) < 6:
            try:
                line = lines.get(timeout=30.0)
            except queue.Empty:
                pytest.fail("the writer reported no flush within 30 s")
            if line is None:
                pytest.fail(f"the writer exited early: {proc.stderr.read() if proc.stderr else ''}")
            word, count = line.split()
            assert word == "flushed"
            if int(count) > 0:
                flushed.append(int(count))
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30.0)
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()
    assert proc.returncode == -signal.SIGKILL

    messages, complete = read_messages(path)
    assert not complete
    # Every count the child printed had already reached the OS when it was printed; the
    # last one read is at most one flush interval (0.1 s) older than the kill.
    assert len(messages) >= flushed[-1]
    assert [m.decode()["i"] for m in messages] == list(range(len(messages)))
    assert read_metadata(path) == {"scenario": {"name": "crash"}}


def test_recorded_message_decode_unknown_encoding() -> None:
    """An encoding the reader does not know is reported, the bytes stay available."""
    message = RecordedMessage("t", 0, 0, "cbor", b"\xa0")
    with pytest.raises(ValueError, match="cbor"):
        message.decode()
