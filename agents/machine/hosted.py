"""One hosted robot's state in the lockstep phases of Table I (``agents.machine.robot``):
where it is in its step, what it expects and waits for, its cell, centroid and plan."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from agents.arrays import FloatArray
from agents.control.controllers import Controller
from agents.geometry.voronoi import Cell


@dataclass
class Robot:
    """One hosted robot's state machine: waiting for its pose, positions, centroids."""

    id: int
    controller: Controller
    phase: str = "pose"  # pose -> positions -> cut -> centroids
    k: int = -1
    t: float = 0.0
    position: FloatArray = field(default_factory=lambda: np.zeros(2))
    view: float = math.inf  # [m] it hears the tiles within this distance
    expected: list[int] = field(default_factory=list)  # robots in those tiles, roster order
    prev_expected: list[int] = field(default_factory=list)
    in_view: dict[int, int] = field(default_factory=dict)  # id -> step it came into view
    awaiting: set[int] = field(default_factory=set)  # expected, not heard yet this step
    exact_view: bool = True  # the roster of this step was heard (not an older one)
    pose_seen: int = -1  # a pose whose roster has not come yet
    #: [s] monotonic: while a link fault may lose what it waits for, a wait ends then too
    #: (the user's short deadline: a third of the step timeout), else never (inf)
    deadline: float = math.inf
    centroid: FloatArray = field(default_factory=lambda: np.zeros(2))
    neighbours: tuple[int, ...] = ()
    #: id -> step it became a neighbour: its centroids are heard from then on only
    #: (``agents.hearing.sources``), so a wait for one counts from then
    neighbour_since: dict[int, int] = field(default_factory=dict)
    own_plan: FloatArray | None = None
    k_plan: int = -1  # the step own_plan was made at
    t_phase: float = 0.0
    timings: dict[str, float] = field(default_factory=dict)
    stale: int = 0  # waits the step's close ended: the step went on with older data
    #: the neighbours it waits for in the centroids phase, as Heard.arrivals counted them,
    #: and how many closes had come when it began to (Heard.closes)
    waiting: dict[int, int] = field(default_factory=dict)
    closes_seen: int = 0
    #: in the cut phase: its cell of this step, and whether it is exact (its centroid
    #: may stand for the true one); its metrics come with the others' of the round
    cell: Cell | None = None
    cell_exact: bool = False
    #: the positions of this step its cell was cut from, by robot (its bodies' rows are
    #: built from these alone: ``agents.machine.robot.guard_of``)
    fresh: dict[int, FloatArray] = field(default_factory=dict)

    def to_pose(self) -> None:
        """The robot leaves its step (done, given up or failed): it waits for its next
        pose, with no cell, no wait and no deadline."""
        self.phase, self.cell, self.waiting, self.deadline = "pose", None, {}, math.inf
