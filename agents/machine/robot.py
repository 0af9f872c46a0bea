"""The robots' phases: the paper's Table I for each hosted robot, without I/O.

Per update k each robot goes ``pose -> positions -> cut -> centroids -> pose``:
1. its pose p_i(t_k) and the step's roster have come: it publishes its position under
   its tile (B1), with its plan of step k-1 riding on it, and wants the tiles within its
   last cell's reach plus a margin (``agents.machine.view``);
2. once the positions of the robots in those tiles have come, or the step is over, it
   cuts its cell (B2); a cell whose reach goes past the tiles heard is not trusted: the
   robot widens its view (and asks for the new tiles' latest samples) and cuts again;
3. the cells cut in one round are integrated in one batch (B3): each centroid is
   published with the neighbour set under the robot's tile (B4);
4. once its neighbours' centroids and their plans of step k-1 have come, the
   controller step (B5-B7, the same code as the in-process runner) and its plan (C1-C3).

The phases read what came (``agents.machine.heard.Heard``, written by
``agents.machine.receive``) and the monotonic time they are given; they write what to send
into an ``Outbox`` and which tiles each robot wants into ``Robots.wants``. The agent
process (``agents.node.agent``) sends and subscribes: nothing here calls the bus.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import numpy as np

from agents.arrays import FloatArray
from agents.control.bodies import Guard, buffered_rows, guard, held
from agents.control.controllers import Controller, RobotView, make_controller
from agents.geometry.tiles import TileGrid
from agents.geometry.voronoi import Cell, CellMetrics, all_cell_metrics, cell_metrics, voronoi_cell
from agents.machine.heard import Heard
from agents.machine.hooks import LinkHook
from agents.machine.receive import decode_pending, neighbour_plan
from agents.machine.roster import Roster
from agents.machine.setup import SwarmSetup
from agents.net import protocol

#: link-fault decisions per plan message at most (the rest ride on the next ones)
FAULT_LOG_LIMIT = 1000
#: [tile sides] the view of a robot whose first cell is not known (one added at run time)
FIRST_VIEW_TILES = 3.0
#: while a link fault may lose samples, each of a step's waits (the roster, positions,
#: centroids) also ends after a third of the step timeout, the deadline the user chose
#: for a lossy swarm, so that a robot that waited out all three still meets it
LOSSY_WAITS = 3

Tile = tuple[int, int]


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
    #: built from these alone: ``guard_of``)
    fresh: dict[int, FloatArray] = field(default_factory=dict)

    def to_pose(self) -> None:
        """The robot leaves its step (done, given up or failed): it waits for its next
        pose, with no cell, no wait and no deadline."""
        self.phase, self.cell, self.waiting, self.deadline = "pose", None, {}, math.inf


@dataclass(frozen=True)
class Want:
    """Robot ``rid`` hears the tiles ``tiles`` from now on; ``ask``: the new ones among
    them are asked for their latest samples too (a view widened mid-step)."""

    rid: int
    tiles: set[int]
    ask: bool


class Outbox:
    """What the hosted robots published in one round, sent together by the process:
    one sample per kind and tile for all of them (``protocol.batches``), under the first
    one's key. The latest sample of each robot and kind is kept to answer other
    processes' gets for a tile."""

    def __init__(self, swarm: str, grid: TileGrid) -> None:
        self.swarm = swarm
        self.grid = grid
        #: the messages of this round, by (kind, tile or None)
        self.messages: dict[tuple[str, Tile | None], list[dict[str, Any]]] = {}
        #: (robot, kind) -> (tile, key, payload), read by zenoh's thread (``answer``)
        self.latest: dict[tuple[int, str], tuple[Tile, str, bytes]] = {}

    def plan(self, msg: dict[str, Any]) -> None:
        """A robot's plan, under no tile."""
        self.messages.setdefault(("plan", None), []).append(msg)

    def in_tile(self, kind: str, position: FloatArray, msg: dict[str, Any]) -> None:
        """A position or centroid, under the tile of the robot's position [m]."""
        tile = self.grid.xy(position)
        key = protocol.tile_key(self.swarm, msg["id"], tile, kind)
        self.latest[(msg["id"], kind)] = (tile, key, protocol.pack(msg))
        self.messages.setdefault((kind, tile), []).append(msg)

    def drain(self) -> Iterator[tuple[str, bytes]]:
        """The round's samples (key, payload), once."""
        for (kind, tile), msgs in self.messages.items():
            for first, payload in protocol.batches(msgs):
                if tile is None:
                    key = protocol.key(self.swarm, "agent", first, kind)
                else:
                    key = protocol.tile_key(self.swarm, first, tile, kind)
                yield key, payload
        self.messages.clear()

    def answer(self, selector: str) -> list[tuple[str, bytes]]:
        """Another process asks for a tile: the latest samples that lie in it (runs on
        zenoh's thread: reads only). Every process is asked for every tile a view gains,
        so the usual selector, a tile's (``protocol.tile_selector``), is looked up by its
        tile."""
        tile = protocol.selector_tile(self.swarm, selector)
        if tile is not None:
            return [(key, data) for t, key, data in list(self.latest.values()) if t == tile]
        return [
            (key, data)
            for _, key, data in list(self.latest.values())
            if protocol.key_matches(selector, key)
        ]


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
    docstring): fed what came (the ``agents.machine.receive.Listener`` calls), advanced one
    round at a time (``round``)."""

    def __init__(self, setup: SwarmSetup, heard: Heard, ids: Sequence[int], swarm: str) -> None:
        self.setup = setup
        self.heard = heard
        self.robots = {rid: Robot(rid, make_controller(setup.params, setup.region)) for rid in ids}
        self.outbox = Outbox(swarm, setup.grid)
        #: the tiles each robot wants, in the order they were wanted: the process
        #: subscribes to them (and asks) before it sends the round's outbox
        self.wants: list[Want] = []
        #: link and compute faults acting in this process (set by the process)
        self.link: LinkHook | None = None
        #: hosted robots to advance in the next round: those something came for since
        #: (``heard_of``, a pose, a roster, a close) and those that moved in the last one
        self._due: set[int] = set(self.robots)
        #: robot -> the hosted robots waiting for something of it (``_wait_on``)
        self._waiters: dict[int, set[int]] = {}
        self._first_views()

    def _first_views(self) -> None:
        """Each robot's first view (``first_view``), wanted before its token is declared."""
        for rid, robot in self.robots.items():
            robot.view, want = first_view(self.setup, rid)
            if want is not None:
                self.wants.append(want)

    def round(self, now: float) -> bool:
        """Advance every due robot as far as its data allows at monotonic time ``now``
        [s] (in the hosts' order, as always), then cut the centroids of those whose cells
        were cut; True if a robot is due again at once (it may move on further)."""
        due, self._due = self._due, set()
        for robot in self.robots.values():
            if robot.id in due and self._safely(robot, partial(self.advance, robot, now)):
                self._due.add(robot.id)
        self._measure(now)
        return bool(self._due)

    def deadlines(self) -> list[float]:
        """[s] monotonic ends of the robots' waits (inf: none)."""
        return [r.deadline for r in self.robots.values()]

    def lowest_step(self) -> int:
        """The oldest step a hosted robot is in (-1 before any)."""
        return min(r.k for r in self.robots.values())

    # -- what came (agents.machine.receive.Listener) ------------------------------------------

    def wake(self, rid: int) -> None:
        """Hosted robot rid is due (its pose came)."""
        self._due.add(rid)

    def wake_all(self) -> None:
        """Every hosted robot is due (a roster or a close came, or a quiet spell)."""
        self._due.update(self.robots)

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
        w = self.heard
        have = w.positions.get(robot.k, {})
        robot.awaiting = {
            j
            for j in expected
            if j not in have
            and j not in w.gone
            and not w.written_off(w.latest_pos, j, robot.k, robot.in_view[j])
        }

    def _enter(self, robot: Robot, phase: str, now: float) -> None:
        """The robot starts waiting in ``phase`` at monotonic time ``now`` [s]: until what
        it waits for has come, or the step is over (``Heard.over``), or, while a link
        fault may lose it (``LinkHook.lossy``), a third of the step timeout has passed."""
        robot.phase, robot.t_phase = phase, now
        robot.waiting = {}
        robot.deadline = self._deadline(robot.k, now)

    def _deadline(self, k: int, now: float) -> float:
        """[s] monotonic end of a wait begun at ``now`` in step k: the user's short
        deadline (``LOSSY_WAITS`` per step timeout) while this process's links may lose
        samples, else none: lockstep waits for liveness."""
        if self.link is not None and self.link.lossy(k):
            return now + self.setup.step_timeout / LOSSY_WAITS
        return math.inf

    def advance(self, robot: Robot, now: float) -> bool:
        """Move one robot through as many phases as its data allows; True if it moved.

        Lockstep waits for liveness, not for speed: a robot waits for what it expects
        from robots whose tokens are alive until it has come or the step is over
        (``Heard.over``: the simulator closed it, having heard nothing new for its step
        timeout, or moved on), or, while a link fault may lose it, its deadline passed
        (``_deadline``). A robot still in a step the simulator has moved on from gives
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
                robot.pose_seen, robot.deadline = k, self._deadline(k, now)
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
        self.heard_of(robot.id)  # for the robots hosted here too
        plan: dict[str, Any] = {}
        if robot.own_plan is not None:
            plan = {"u": robot.own_plan.tolist(), "uk": robot.k_plan}
        self._publish_in_tile("position", robot, p=robot.position.tolist(), **plan)
        self._enter(robot, "positions", now)
        return True

    def _cut(self, robot: Robot, now: float) -> bool:
        """B2: once the positions in its view came (or the step is over), the robot's
        cell; a cell that reaches past the view widens it first (True: it moved on)."""
        w = self.heard
        missing = robot.awaiting  # emptied as their positions come (handle)
        over = w.over(robot.k, positions=True) or now >= robot.deadline
        if missing and not over:
            self._wait_on(robot, missing)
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
            and not self._heard_anew(robot.waiting)
        ):
            self._wait_on(robot, robot.waiting)
            return False
        for j in robot.neighbours:
            decode_pending(w, self.setup, j)
        cens = w.centroids.get(robot.k, {})
        waiting = [
            j
            for j in robot.neighbours
            if j not in cens
            and j not in w.gone
            and not w.written_off(w.latest_cen, j, robot.k, robot.in_view[j])
        ]
        # a plan of step k-1 rides on the position of step k: once that came without
        # one, the neighbour has none (it missed step k-1), and nobody waits for it
        have = w.positions.get(robot.k, {})
        waiting += [
            j
            for j in robot.neighbours
            if j in robot.prev_expected
            and j not in w.gone
            and j not in have
            and robot.k > 0
            and (robot.k - 1) not in w.plans.get(j, {})
        ]
        waiting = [j for j in waiting if not w.released(robot.k, j)]
        if waiting and not over:
            robot.waiting = {j: w.arrivals[j] for j in waiting}
            robot.closes_seen = w.closes
            self._wait_on(robot, robot.waiting)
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
        self._due.update(r.id for r in cut)  # on to the centroids phase (or given up)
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
        w.centroids.setdefault(robot.k, {})[robot.id] = robot.centroid
        w.remember(w.latest_cen, robot.id, robot.k, robot.centroid)
        self.heard_of(robot.id)
        self._publish_in_tile(
            "centroid",
            robot,
            c=robot.centroid.tolist(),
            neighbours=list(cell.neighbours),
            mass=met.mass,
            cost=met.cost,
            exact=robot.cell_exact,
        )
        robot.view = self.setup.view_at_least(cell.reach + self.setup.view_margin)  # next step
        robot.cell = None
        self._enter(robot, "centroids", now)
        return True

    def _publish_in_tile(self, kind: str, robot: Robot, **fields: Any) -> None:
        """A position or centroid of this round, under the tile of the robot's position."""
        msg = protocol.message(kind, robot.k, robot.t, id=robot.id, **fields)
        self.outbox.in_tile(kind, robot.position, msg)

    def heard_of(self, rid: int) -> None:
        """Something of robot rid came (a sample's entry, its token gone, or a message
        of a robot hosted here): counted in ``Heard.arrivals``, and the hosted robots that
        wait for something of rid are due to be advanced."""
        self.heard.arrivals[rid] += 1
        waiters = self._waiters.pop(rid, None)
        if waiters:
            self._due |= waiters

    def _wait_on(self, robot: Robot, ids: Iterable[int]) -> None:
        """The robot waits for something of these robots: it is due again once anything
        of one of them comes (``heard_of``), a roster or a close comes, or at the latest
        after IDLE_WAIT with nothing at all."""
        for j in ids:
            self._waiters.setdefault(j, set()).add(robot.id)

    def _heard_anew(self, waiting: dict[int, int]) -> bool:
        """Whether anything came of a robot since ``waiting`` counted it (Heard.arrivals)."""
        arrivals = self.heard.arrivals
        return any(arrivals[j] != seen for j, seen in waiting.items())

    def _solve(self, robot: Robot, now: float) -> None:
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
        msg = protocol.message(
            "plan",
            robot.k,
            robot.t,
            id=robot.id,
            u=res.plan.tolist(),
            fallback=res.fallback,
            cost=res.cost,
            status=res.status[:64],
            dropped=w.dropped.total(),
            stale=robot.stale,
            **(
                {
                    "faults": dict(self.link.decisions),
                    "fault_log": self.link.take_log(FAULT_LOG_LIMIT),
                }
                if self.link is not None
                else {}
            ),
            compute=compute,
            timings=timings,
            rx=w.rx / len(self.robots),
            rx_bytes=w.rx_bytes / len(self.robots),
        )
        self.outbox.plan(msg)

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
