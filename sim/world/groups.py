"""What each group of a split swarm does (the ``partition`` fault).

While the swarm is split, a robot hears only its own group, so each group runs the
algorithm as if it were the whole swarm: it drifts towards a centroidal Voronoi
configuration *of its own robots* over all of S. ``group_course`` measures exactly
that on a recorded run: per group and step, the group's own residual
max_i ||p_i - C_i|| and cost J = sum_i J_i, with the cells V_i cut from the group's
positions alone (docs/algorithm.md section 3 applied to the group).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from agents.geometry.voronoi import all_cells, cell_metrics
from sim.world.lockstep import residual_of
from sim.world.records import RunResult


@dataclass(frozen=True)
class GroupCourse:
    """One group's own residual [m] and cost J over the steps at times ``t`` [s]."""

    robots: tuple[int, ...]
    t: tuple[float, ...]
    residual: tuple[float, ...]
    J: tuple[float, ...]


def group_course(
    result: RunResult, groups: Sequence[Sequence[int]], t0: float, t1: float
) -> list[GroupCourse]:
    """Each group's own residual and J at every recorded step with t0 <= t < t1 [s]."""
    sc = result.scenario
    out = []
    for group in groups:
        members = set(group)
        ts, residuals, costs = [], [], []
        for step in result.steps:
            if not t0 <= step.t < t1:
                continue
            ids = result.step_ids(step)
            rows = [i for i, rid in enumerate(ids) if rid in members]
            if not rows:
                continue
            positions = step.positions[rows]
            cells = all_cells(sc.region, [ids[i] for i in rows], positions)
            metrics = [cell_metrics(c, sc.density) for c in cells]
            centroids = np.array([m.centroid for m in metrics])
            ts.append(step.t)
            residuals.append(residual_of(positions, centroids))
            costs.append(float(sum(m.cost for m in metrics)))
        out.append(GroupCourse(tuple(group), tuple(ts), tuple(residuals), tuple(costs)))
    return out
