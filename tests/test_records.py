"""The run's records: which robots a step's rows are."""

from __future__ import annotations

import dataclasses

import numpy as np

from sim.world.local import run_local
from sim.world.records import StepRecord
from sim.world.scenario import load_scenario


def test_a_step_with_no_robots_has_no_ids() -> None:
    """A world that emptied (every robot lost) is a step of no rows, not of the run's
    robots: the trajectory takes it as such (replay and figures read it)."""
    res = run_local(load_scenario("paper-lqr-3-near", duration=0.05))
    empty = StepRecord(
        k=len(res.steps), t=res.steps[-1].t + 0.01, positions=np.zeros((0, 2)),
        centroids=np.zeros((0, 2)), cells=[], neighbours=[], residual=0.0, J=0.0, ids=[],
    )  # fmt: skip
    emptied = dataclasses.replace(res, steps=[*res.steps, empty])
    assert emptied.step_ids(empty) == []
    assert emptied.step_ids(res.steps[0]) == res.ids  # a local step's rows are the run's
    assert emptied.all_ids == res.ids
    assert emptied.trajectory.shape == (len(res.steps) + 1, len(res.ids), 2)
    assert np.isnan(emptied.trajectory[-1]).all()
