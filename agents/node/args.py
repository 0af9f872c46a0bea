"""Argument types shared by the command lines (``drhcc agent`` and ``drhcc run / sim``):
each checks one option's value and says what is wrong in the words argparse prints
(exit code 2); and the one syntax of robot id lists (``--ids 0-4,7``)."""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence

from agents.net.bus import MAX_LEASE_MS, MIN_LEASE_MS


def positive_seconds(text: str) -> float:
    """A duration [s]: finite and > 0."""
    value = float(text)
    if not 0 < value < math.inf:
        raise argparse.ArgumentTypeError("must be a positive number of seconds")
    return value


def lease_ms(text: str) -> int:
    """A Zenoh lease [ms] in [MIN_LEASE_MS, MAX_LEASE_MS]: below, a busy machine gives
    false alarms."""
    value = int(text)
    if not MIN_LEASE_MS <= value <= MAX_LEASE_MS:
        raise argparse.ArgumentTypeError(f"must be in [{MIN_LEASE_MS}, {MAX_LEASE_MS}] ms")
    return value


def stale_limit(text: str) -> int:
    """The staleness rule [steps]: in [0, 1000]."""
    value = int(text)
    if not 0 <= value <= 1000:
        raise argparse.ArgumentTypeError("must be in [0, 1000] steps")
    return value


def parse_ids(text: str) -> list[int]:
    """``"3"``, ``"0-9"`` or ``"0-4,7,9-10"`` -> sorted unique ids."""
    out: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        lo, sep, hi = part.partition("-")
        try:
            a = int(lo)
            b = int(hi) if sep else a
        except ValueError as err:
            raise ValueError(f"--ids: {part!r} is not an id or a range like 0-9") from err
        if a < 0 or b < a:
            raise ValueError(f"--ids: {part!r} must be non-negative and increasing")
        out.update(range(a, b + 1))
    if not out:
        raise ValueError("--ids: no robot ids given")
    return sorted(out)


def format_ids(ids: Sequence[int], sep: str = ",") -> str:
    """Sorted unique ids with runs folded, ``0-4,7,9-10``: what ``parse_ids`` reads."""
    runs: list[list[int]] = []
    for i in sorted(set(ids)):
        if runs and i == runs[-1][1] + 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    return sep.join(str(a) if a == b else f"{a}-{b}" for a, b in runs)
