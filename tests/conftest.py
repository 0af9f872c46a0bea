"""Fixtures shared by the test modules."""

from __future__ import annotations

import pytest

from sim.world.local import run_local
from sim.world.records import RunResult
from sim.world.scenario import load_scenario


@pytest.fixture(scope="session")
def uniform_run() -> RunResult:
    """paper-uniform-20 for 0.1 s in process (11 updates), run once for the modules that
    record, replay and draw it."""
    return run_local(load_scenario("paper-uniform-20", duration=0.1))
