"""A hosted robot's waits in lockstep: whom it waits for, until when, and when it is
looked at again.

In each step a robot (``agents.machine.robot``) waits for the step's roster after its
pose, for the positions of the robots the roster puts in its view (``positions_awaited``),
then for its neighbours' centroids and their plans of step k-1 (``centroids_awaited``).
Lockstep waits for liveness, not for speed: only for robots whose tokens are alive and
whose data the staleness rule has not written off (``Heard.written_off``); the step's
close ends every wait (``Heard.over``), and so does a lossy link's deadline
(``wait_deadline``). A waiting robot is not advanced again until something of one of the
robots it waits for comes, a roster or a close comes, or a quiet spell passes
(``Wakeups``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable

from agents.hearing.heard import Heard
from agents.machine.hooks import LinkHook
from agents.machine.hosted import Robot

#: while a link fault may lose samples, each of a step's waits (the roster, positions,
#: centroids) also ends after a third of the step timeout, the deadline the user chose
#: for a lossy swarm, so that a robot that waited out all three still meets it
LOSSY_WAITS = 3


def wait_deadline(link: LinkHook | None, k: int, now: float, step_timeout: float) -> float:
    """[s] monotonic end of a wait begun at ``now`` [s] in step k: the user's short
    deadline, ``step_timeout`` [s] / LOSSY_WAITS later, while this process's links may
    lose samples (``LinkHook.lossy``), else none (inf): lockstep waits for liveness."""
    if link is not None and link.lossy(k):
        return now + step_timeout / LOSSY_WAITS
    return math.inf


def positions_awaited(heard: Heard, robot: Robot) -> set[int]:
    """The robots the robot expects in its view (``Robot.expected``) whose positions of
    its step have not come: those whose tokens are alive and that are not written off
    since they came into its view (``Robot.in_view``)."""
    have = heard.positions.get(robot.k, {})
    return {
        j
        for j in robot.expected
        if j not in have
        and j not in heard.gone
        and not heard.written_off(heard.latest_pos, j, robot.k, robot.in_view[j])
    }


def centroids_awaited(heard: Heard, robot: Robot) -> list[int]:
    """The robot's neighbours it still waits for in its step: those whose centroids have
    not come (alive, not written off since they became its neighbours: their centroids
    are heard from then on, ``agents.hearing.sources``), and those whose position of the
    step has not come either and whose plan of step k-1 is not known (a plan of step k-1
    rides on the position of step k: once that came without one, the neighbour has none,
    it missed step k-1, and nobody waits for it). A robot the simulator released from the
    step is not waited for."""
    cens = heard.centroids.get(robot.k, {})
    waiting = [
        j
        for j in robot.neighbours
        if j not in cens
        and j not in heard.gone
        and not heard.written_off(heard.latest_cen, j, robot.k, _heard_since(robot, j))
    ]
    have = heard.positions.get(robot.k, {})
    waiting += [
        j
        for j in robot.neighbours
        if j in robot.prev_expected
        and j not in heard.gone
        and j not in have
        and robot.k > 0
        and (robot.k - 1) not in heard.plans.get(j, {})
    ]
    return [j for j in waiting if not heard.released(robot.k, j)]


class Wakeups:
    """Which of the hosted robots ``ids`` the next round advances: those something came
    for since (``heard_of``, a pose, a roster, a close) and those that moved in the last
    round. A robot waiting for something of other robots (``wait_on``) is due again once
    anything of one of them comes."""

    def __init__(self, heard: Heard, ids: Iterable[int]) -> None:
        self.heard = heard
        self.hosted = tuple(ids)
        #: hosted robots to advance in the next round
        self.due: set[int] = set(self.hosted)
        #: robot -> the hosted robots waiting for something of it (``wait_on``)
        self._waiters: dict[int, set[int]] = {}

    def take(self) -> set[int]:
        """The robots due in this round; from now on none is due until woken."""
        due, self.due = self.due, set()
        return due

    def wake(self, *rids: int) -> None:
        """These hosted robots are due (a pose came, they moved, their cells were cut)."""
        self.due.update(rids)

    def wake_all(self) -> None:
        """Every hosted robot is due (a roster or a close came, or a quiet spell)."""
        self.due.update(self.hosted)

    def heard_of(self, rid: int) -> None:
        """Something of robot rid came (a sample's entry, its token gone, or a message
        of a robot hosted here): counted in ``Heard.arrivals``, and the hosted robots that
        wait for something of rid are due."""
        self.heard.arrivals[rid] += 1
        waiters = self._waiters.pop(rid, None)
        if waiters:
            self.due |= waiters

    def wait_on(self, rid: int, ids: Iterable[int]) -> None:
        """Hosted robot rid waits for something of these robots: it is due again once
        anything of one of them comes (``heard_of``), a roster or a close comes, or at
        the latest after IDLE_WAIT with nothing at all."""
        for j in ids:
            self._waiters.setdefault(j, set()).add(rid)

    def heard_anew(self, waiting: dict[int, int]) -> bool:
        """Whether anything came of a robot since ``waiting`` counted it (Heard.arrivals)."""
        arrivals = self.heard.arrivals
        return any(arrivals[j] != seen for j, seen in waiting.items())


def _heard_since(robot: Robot, j: int) -> int:
    """The step from which the robot hears neighbour j's centroids: since j came into its
    view and became its neighbour."""
    return max(robot.in_view.get(j, robot.k), robot.neighbour_since.get(j, robot.k))
