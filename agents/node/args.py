"""Argument types shared by the command lines (``drhcc agent`` and ``drhcc run / sim``):
each checks one option's value and says what is wrong in the words argparse prints
(exit code 2)."""

from __future__ import annotations

import argparse
import math

from agents.node.bus import MAX_LEASE_MS, MIN_LEASE_MS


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
