"""The robots' phases: the paper's Table I for each hosted robot, without I/O.

Per update k each robot goes ``pose -> positions -> cut -> centroids -> pose``:
1. its pose p_i(t_k) and the step's roster have come: it publishes its position under
   its tile (B1), with its plan of step k-1 riding on it, and wants the tiles within its
   last cell's reach plus a margin (``agents.hearing.view``);
2. once the positions of the robots in those tiles have come, or the step is over, it
   cuts its cell (B2); a cell whose reach goes past the tiles heard is not trusted: the
   robot widens its view (and asks for the new tiles' latest samples) and cuts again;
3. the cells cut in one round are integrated in one batch (B3): each centroid is
   published with the neighbour set under the robot's tile (B4);
4. once its neighbours' centroids and their plans of step k-1 have come, the
   controller step (B5-B7, the same code as the in-process runner) and its plan (C1-C3).

The phases read what came (``agents.hearing.heard.Heard``, written by
``agents.hearing.receive``) and the monotonic time they are given; they write what to send
into an ``Outbox`` and which tiles each robot wants into ``Robots.wants``. The agent
process (``agents.node.agent``) sends and subscribes: nothing here calls the bus.

A robot's state is ``agents.machine.hosted.Robot``; whom it waits for, until when, and
when it is looked at again, ``agents.machine.waits``; the messages it publishes,
``agents.machine.outgoing``.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Sequence
from functools import partial

import numpy as np

from agents.control.bodies import Guard, buffered_rows, guard, held
from agents.control.controllers import RobotView, make_controller
from agents.geometry.voronoi import CellMetrics, all_cell_metrics, cell_metrics, voronoi_cell
from agents.hearing.heard import Heard
from agents.hearing.receive import decode_pending, neighbour_plan
from agents.hearing.roster import Roster
from agents.hearing.setup import SwarmSetup
from agents.hearing.sources import NeighbourSets
from agents.machine.hooks import LinkHook
from agents.machine.hosted import Robot
from agents.machine.outbox import Outbox, Want
from agents.machine.outgoing import centroid_message, plan_message, position_message
from agents.machine.waits import Wakeups, centroids_awaited, positions_awaited, wait_deadline

#: [tile sides] the view of a robot whose first cell is not known (one added at run time)
FIRST_VIEW_TILES = 3.0


def first_view(setup: SwarmSetup, rid: int) -> tuple[float, Want | None]:
    """Robot rid's view [m] at step 0 from the scenario's start positions, and the tiles
    it wants: those within its first cell's reach plus the margin. A robot not among the
    starts (added at run time) hears FIRST_VIEW_TILES tiles around it until its first
    cell is cut (no tiles wanted before: it has no position yet)."""
    starts = dict(zip(setup.ids, setup.positions, strict=False))
    if rid not in starts:
        return setup.view_at_least(FIRST_VIEW_TILES * setup.grid.side), None
    others = [j for j in starts if j != rid]
    pts = np.array([starts[j] for j in others]).reshape(-1, 2)
    cell = voronoi_cell(setup.region, rid, starts[rid], others, pts)
    view = setup.view_at_least(cell.reach + setup.view_margin)
    return view, Want(rid, setup.grid.within(starts[rid], view), False)


def guard_of(setup: SwarmSetup, heard: Heard, robot: Robot) -> Guard | None:
    """With bodies: the rows the robot keeps every predicted position to at this
    update (docs/algorithm.md, "Bodies over the network"), from what its cell was cut
    from (``Robot.fresh``), not from what came since. Every robot of its view cut in
    with its position of this step: its buffered cell among its neighbours, whether
    or not their centroids came. Else the buffered rows of every robot it cut in with
    its position of this step, and the rows that keep it ``2 r + step_move`` from the
    tiles of the rest, which the step's roster gives (``agents.control.bodies.guard``); it
    holds still without that roster, or when it is nearer one of those tiles."""
    if not setup.params.buffered:
        return None
    roster = heard.rosters.get(robot.k) if robot.exact_view else None
    if roster is None:  # a robot it does not know of may be near
        return held("the step's roster did not come")
    radius, fresh = setup.params.radius, robot.fresh
    unheard = [j for j in robot.expected if j not in fresh]
    if not unheard:
        near = np.array([fresh[j] for j in robot.neighbours]).reshape(-1, 2)
        return Guard(buffered_rows(robot.position, near, radius))
    squares = [setup.grid.square(roster.tiles[roster.order[j]]) for j in unheard]
    cut_in = np.array(list(fresh.values())).reshape(-1, 2)
    return guard(robot.position, cut_in, squares, radius, setup.step_move)


class Robots:
    """The phases of the robots ``ids`` hosted by one process (see the module
    docstring): fed what came (the ``agents.hearing.receive.Listener`` calls), advanced one
    round at a time (``round``)."""

    def __init__(
        self, setup: SwarmSetup, heard: Heard, ids: Sequence[int], swarm: str, process: str
    ) -> None:
        """``process``: its tokens' ``<pid>-<nonce>-<host>``, its centroids' key (``Outbox``)."""
        self.setup = setup
        self.heard = heard
        self.robots = {rid: Robot(rid, make_controller(setup.params, setup.region)) for rid in ids}
        self.outbox = Outbox(swarm, setup.grid, process)
        #: whose centroids the process hears (``agents.hearing.sources``)
        self.neighbour_sets = NeighbourSets(ids)
        #: the tiles each robot wants, in the order they were wanted: the process
        #: subscribes to them (and asks) before it sends the round's outbox
        self.wants: list[Want] = []
        #: link and compute faults acting in this process (set by the process)
        self.link: LinkHook | None = None
        #: the hosted robots the next round advances
        self.wakeups = Wakeups(heard, self.robots)
        for rid, robot in self.robots.items():  # wanted before the tokens are declared
            robot.view, want = first_view(setup, rid)
            if want is not None:
                self.wants.append(want)

    def round(self, now: float) -> bool:
        """Advance every due robot as far as its data allows at monotonic time ``now``
        [s] (in the hosts' order, as always), then cut the centroids of those whose cells
        were cut; True if a robot is due again at once (it may move on further)."""
        due = self.wakeups.take()
        for robot in self.robots.values():
            if robot.id in due and self._safely(robot, partial(self.advance, robot, now)):
                self.wakeups.wake(robot.id)
        self._measure(now)
        return bool(self.wakeups.due)

    def deadlines(self) -> list[float]:
        """[s] monotonic ends of the robots' waits (inf: none)."""
        return [r.deadline for r in self.robots.values()]

    def lowest_step(self) -> int:
        """The oldest step a hosted robot is in (-1 before any)."""
        return min(r.k for r in self.robots.values())

    # -- what came (agents.hearing.receive.Listener) ------------------------------------------

    def wake(self, rid: int) -> None:
        """Hosted robot rid is due (its pose came)."""
        self.wakeups.wake(rid)

    def wake_all(self) -> None:
        """Every hosted robot is due (a roster or a close came, or a quiet spell)."""
        self.wakeups.wake_all()

    def position_came(self, rid: int, k: int) -> None:
        """Robot rid's position of step k came: nobody in step k awaits it any more."""
        for robot in self.robots.values():
            if robot.k == k:
                robot.awaiting.discard(rid)

    def token_gone(self, rid: int) -> None:
        """Robot rid's token vanished: nobody waits for it."""
        for robot in self.robots.values():
            robot.awaiting.discard(rid)
        self.heard_of(rid)

    # -- the phases ------------------------------------------------------------------------

    def _look(self, robot: Robot, roster: Roster) -> None:
        """Hear the tiles within the robot's view (the process subscribes to new ones and
        asks for their latest samples) and expect the roster's robots in them."""
        tiles = self.setup.grid.within(robot.position, robot.view)
        self.wants.append(Want(robot.id, tiles, ask=True))  # replies come as samples do
        expected = [j for j in roster.in_tiles(tiles) if j != robot.id]
        robot.in_view = {j: robot.in_view.get(j, robot.k) for j in expected}
        robot.expected = expected
        robot.awaiting = positions_awaited(self.heard, robot)

    def _enter(self, robot: Robot, phase: str, now: float) -> None:
        """The robot starts waiting in ``phase`` at monotonic time ``now`` [s]: until what
        it waits for has come, or the step is over (``Heard.over``), or, while a link
        fault may lose it (``LinkHook.lossy``), a third of the step timeout has passed."""
        robot.phase, robot.t_phase = phase, now
        robot.waiting = {}
        robot.deadline = wait_deadline(self.link, robot.k, now, self.setup.step_timeout)

    def advance(self, robot: Robot, now: float) -> bool:
        """Move one robot through as many phases as its data allows; True if it moved.

        Lockstep waits for liveness, not for speed: a robot waits for what it expects
        from robots whose tokens are alive until it has come or the step is over
        (``Heard.over``: the simulator closed it, having heard nothing new for its step
        timeout, or moved on), or, while a link fault may lose it, its deadline passed
        (``wait_deadline``). A robot still in a step the simulator has moved on from gives
        that step up (the simulator held it still) and takes the new one."""
        if robot.phase != "pose" and self.heard.newest > robot.k:  # its plan is missed
            robot.to_pose()
        moved = robot.phase == "pose" and self._take_pose(robot, now)
        if robot.phase == "positions":
            return self._cut(robot, now) or moved
        if robot.phase == "centroids":
            return self._plan(robot, now) or moved
        return moved

    def _take_pose(self, robot: Robot, now: float) -> bool:
        """B1: a new pose and its step's roster (or, once the step is over without it,
        the newest roster before it): the robot publishes its position with its last
        plan riding on it, and waits for the positions in its view (True: it did)."""
        w = self.heard
        pose = w.poses.get(robot.id)
        if pose is None or pose[0] <= robot.k:
            return False
        k = pose[0]
        roster = w.rosters.get(k)
        if roster is None:  # the roster of step k is published just before its poses
            if robot.pose_seen != k:
                robot.pose_seen = k
                robot.deadline = wait_deadline(self.link, k, now, self.setup.step_timeout)
            if not w.over(k, positions=True) and now < robot.deadline:
                return False
            robot.deadline = math.inf
            roster = w.roster_at(k)  # lost: the newest roster before it
        robot.exact_view = roster is not None and roster.k == k
        robot.k, robot.position = k, pose[1]
        robot.t = robot.k * self.setup.params.h_c
        robot.prev_expected = robot.expected
        self._look(robot, roster or Roster.of(k, [], []))
        w.positions.setdefault(robot.k, {})[robot.id] = robot.position
        w.remember(w.latest_pos, robot.id, robot.k, robot.position)
        self.position_came(robot.id, robot.k)  # hosted robots hear it here alone (view.py)
        self.heard_of(robot.id)
        self.outbox.in_tile("position", robot.position, position_message(robot))
        self._enter(robot, "positions", now)
        return True

    def _cut(self, robot: Robot, now: float) -> bool:
        """B2: once the positions in its view came (or the step is over), the robot's
        cell; a cell that reaches past the view widens it first (True: it moved on)."""
        w = self.heard
        missing = robot.awaiting  # emptied as their positions come (handle)
        over = w.over(robot.k, positions=True) or now >= robot.deadline
        if missing and not over:
            self.wakeups.wait_on(robot.id, missing)
            return False
        t0 = time.perf_counter()
        have = w.positions.get(robot.k, {})
        robot.fresh = {j: have[j] for j in robot.expected if j in have}
        known = {
            j: have[j] if j in have else w.recent(w.latest_pos, j, robot.k) for j in robot.expected
        }
        others = [j for j, p in known.items() if p is not None]
        pts = np.array([known[j] for j in others]).reshape(-1, 2)
        cell = voronoi_cell(self.setup.region, robot.id, robot.position, others, pts)
        certified = cell.reach <= robot.view
        if not certified and not over:
            # the cell may depend on robots in tiles not heard: widen, ask, cut again
            robot.view = self.setup.view_at_least(cell.reach + self.setup.view_margin)
            roster = w.roster_at(robot.k)
            self._look(robot, roster or Roster.of(robot.k, [], []))
            return True
        robot.stale += bool(missing)
        robot.timings = {
            "wait_positions": now - robot.t_phase,
            "cell": time.perf_counter() - t0,
        }
        robot.cell = cell
        complete = not missing and len(others) == len(robot.expected)
        robot.cell_exact = robot.exact_view and certified and complete
        robot.phase = "cut"  # its centroid comes in _measure, with the others' cut now
        return True

    def _plan(self, robot: Robot, now: float) -> bool:
        """B4-B7: once its neighbours' centroids and their plans of step k-1 came (or the
        step is over), the controller step and the plan (True: it moved on)."""
        w = self.heard
        over = w.over(robot.k) or now >= robot.deadline
        if (
            robot.waiting
            and not over
            and robot.closes_seen == w.closes
            and not self.wakeups.heard_anew(robot.waiting)
        ):
            self.wakeups.wait_on(robot.id, robot.waiting)
            return False
        for j in robot.neighbours:
            decode_pending(w, self.setup, j)
        waiting = centroids_awaited(w, robot)
        if waiting and not over:
            robot.waiting = {j: w.arrivals[j] for j in waiting}
            robot.closes_seen = w.closes
            self.wakeups.wait_on(robot.id, robot.waiting)
            return False
        robot.stale += bool(waiting)
        self._solve(robot, now)
        robot.to_pose()
        return True

    def _measure(self, now: float) -> None:
        """The centroids of the robots whose cells were cut in this round, their moments
        integrated in one batch (``all_cell_metrics``: each robot's numbers, to the bit,
        as ``cell_metrics`` gives them alone), published; they go on to wait for their
        neighbours' centroids. A batch that fails on absurd numbers is done robot by
        robot, and each robot's centroid is taken under ``_safely``, so that only the
        robot whose cell or centroid fails gives up its step."""
        cut = [r for r in self.robots.values() if r.phase == "cut"]
        if not cut:
            return
        self.wakeups.wake(*(r.id for r in cut))  # on to the centroids phase (or given up)
        t0 = time.perf_counter()
        cells = []
        for robot in cut:
            assert robot.cell is not None  # set with the cut phase, cleared on leaving it
            cells.append(robot.cell)
        try:
            metrics = all_cell_metrics(cells, self.setup.density)
        except (ArithmeticError, ValueError):
            for robot in cut:
                self._safely(robot, partial(self._centroid_alone, robot, now))
            return
        share = (time.perf_counter() - t0) / len(cut)
        for robot, met in zip(cut, metrics, strict=True):
            self._safely(robot, partial(self._centroid, robot, met, share, now))

    def _centroid_alone(self, robot: Robot, now: float) -> bool:
        """``_centroid`` from the robot's cell's metrics computed for it alone."""
        assert robot.cell is not None
        t0 = time.perf_counter()
        met = cell_metrics(robot.cell, self.setup.density)
        return self._centroid(robot, met, time.perf_counter() - t0, now)

    def _centroid(self, robot: Robot, met: CellMetrics, spent: float, now: float) -> bool:
        """Robot's centroid of this step from its cell's metrics (``spent`` [s]: its share
        of computing them): kept, published, and the robot waits for its neighbours'
        (True: it moved on)."""
        w, cell = self.heard, robot.cell
        assert cell is not None
        robot.timings["centroid"] = spent
        robot.centroid, robot.neighbours = met.centroid, cell.neighbours
        since = robot.neighbour_since
        robot.neighbour_since = {j: since.get(j, robot.k) for j in cell.neighbours}
        w.centroids.setdefault(robot.k, {})[robot.id] = robot.centroid
        w.remember(w.latest_cen, robot.id, robot.k, robot.centroid)
        self.heard_of(robot.id)
        self.neighbour_sets.record(robot.id, cell.neighbours)
        self.outbox.centroid(centroid_message(robot, met))
        robot.view = self.setup.view_at_least(cell.reach + self.setup.view_margin)  # next step
        robot.cell = None
        self._enter(robot, "centroids", now)
        return True

    def heard_of(self, rid: int) -> None:
        """Something of robot rid came: counted, and the robots waiting for it are due
        (``Wakeups.heard_of``)."""
        self.wakeups.heard_of(rid)

    def _solve(self, robot: Robot, now: float) -> None:
        """B5-B7 and C1-C3: the controller step from the robot's own view and its
        neighbours' recent data, its bodies' rows (``guard_of``); the next step's tiles
        are wanted, then the plan is kept and published."""
        w = self.heard
        own = RobotView(robot.id, robot.position, robot.centroid, robot.own_plan)
        nbrs = []
        for j in robot.neighbours:  # the staleness rule: recent data or none
            p = w.recent(w.latest_pos, j, robot.k)
            c = w.recent(w.latest_cen, j, robot.k)
            if p is not None and c is not None:
                nbrs.append(RobotView(j, p, c, neighbour_plan(w, self.setup, j, robot.k)))
        t0 = time.perf_counter()
        res = robot.controller.step(own, nbrs, guard_of(self.setup, w, robot))
        if self.link is not None and (extra := self.link.extra_compute(robot.id, robot.k)) > 0:
            time.sleep(extra)  # the injected "slow" fault: this step takes longer
        compute = time.perf_counter() - t0
        robot.own_plan, robot.k_plan = res.plan, robot.k
        # the next step's tiles, declared before the plan: the simulator steps on only
        # once it has every plan, so they are heard before anyone publishes in them. They
        # cover the view from wherever the robot is next (one step move away): a tile
        # first wanted at the next pose would be asked for with a get, which a busy
        # process may not answer in time
        reach = robot.view + self.setup.step_move
        self.wants.append(Want(robot.id, self.setup.grid.within(robot.position, reach), False))
        timings = {**robot.timings, "wait_centroids": now - robot.t_phase, **res.timings}
        w.plans.setdefault(robot.id, {})[robot.k] = res.plan
        self.heard_of(robot.id)
        hosted = len(self.robots)
        self.outbox.plan(plan_message(robot, res, w, self.link, hosted, compute, timings))

    def _safely(self, robot: Robot, action: Callable[[], bool]) -> bool:
        """``action()`` for robot, and a step whose arithmetic fails on what arrived
        (numbers that are finite but absurd) is given up: counted as ``compute_error``,
        the robot waits for its next pose, and the simulator holds it still for this
        one."""
        try:
            return action()
        except (ArithmeticError, ValueError) as err:
            self.heard.dropped.drop("compute_error")
            print(f"drhcc agent: robot {robot.id}, step {robot.k}: {err!r}", file=sys.stderr)
            robot.to_pose()
            return False
