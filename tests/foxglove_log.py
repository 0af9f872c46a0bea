"""The text of a recorded ``foxglove.Log`` (protobuf), decoded with the SDK's schema."""

from __future__ import annotations

from functools import cache
from typing import Any

from foxglove.messages import Log
from mcap.records import Schema
from mcap_protobuf.decoder import DecoderFactory


@cache
def _decoder() -> Any:
    sc = Log.get_schema()
    schema = Schema(id=1, name=sc.name, encoding=sc.encoding, data=sc.data)
    return DecoderFactory().decoder_for("protobuf", schema)


def log_text(data: bytes) -> str:
    """The ``message`` of an encoded ``foxglove.Log``."""
    return str(_decoder()(data).message)
