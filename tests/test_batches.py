"""A process's robots in one payload (protocol.batches, unpack_batch; docs/architecture.md,
"Batches"): what a batch may hold, and that only a robot's own process may batch it."""

from __future__ import annotations

import msgpack
import pytest

from agents.net import protocol, trust


def _position(rid: int, k: int = 3) -> dict:
    return protocol.message("position", k, 0.03, id=rid, p=[0.25, 0.5])


def test_batches_split_and_come_back_in_order() -> None:
    """A lone message goes as a map; more go as batches of at most BATCH_ENTRIES, each
    under its first robot, and decode to the same messages in the same order."""
    msgs = [_position(rid) for rid in range(protocol.BATCH_ENTRIES + 3)]
    out = protocol.batches(msgs)
    assert [first for first, _ in out] == [0, protocol.BATCH_ENTRIES]
    back = [m for first, raw in out for m in protocol.decode_batch("position", raw, first)]
    assert back == msgs
    ((first, raw),) = protocol.batches(msgs[:1])
    assert first == 0 and isinstance(msgpack.unpackb(raw), dict)


@pytest.mark.parametrize(
    ("entries", "reason", "says"),
    [
        ([_position(7), _position(6)], "id_mismatch", "key says 6"),
        ([_position(6), _position(6)], "schema", "twice"),
        (
            [_position(6)] + [_position(r) for r in range(8, 8 + protocol.BATCH_ENTRIES)],
            "schema",
            f"a batch of {protocol.BATCH_ENTRIES + 1}",
        ),  # fmt: skip
        ([], "schema", "a batch of 0"),
    ],
)
def test_a_malformed_batch_is_refused_whole(entries: list, reason: str, says: str) -> None:
    with pytest.raises(protocol.ProtocolError) as err:
        protocol.unpack_batch(msgpack.packb(entries), 6)
    assert err.value.reason == reason and says in str(err.value)


def test_only_the_key_robots_process_may_batch_a_robot() -> None:
    """An entry of another process's robot is wrong_sender, also once that token is
    gone; one of the same process passes, and so does a robot whose token has not come
    yet (tokens and a first batch race each other), and the key robot itself."""
    holders = trust.TokenHolders()
    holders.alive(1, "10-a-host")
    holders.alive(2, "10-a-host")
    holders.alive(3, "11-b-host")
    for key_id, rid in ((1, 2), (5, 5), (1, 4), (5, 1)):
        holders.check_batch(key_id, rid)
    holders.gone(3, "11-b-host")
    for key_id, rid in ((1, 3), (3, 2)):
        with pytest.raises(protocol.ProtocolError) as err:
            holders.check_batch(key_id, rid)
        assert err.value.reason == trust.WRONG_SENDER
