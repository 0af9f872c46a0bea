"""Robots on their own clocks: the real-time robot machine, without I/O.

Each hosted robot has a timer with its control period ``h_c = m dt`` of sim time, that
is ``h_c / speed`` of wall time, started at a seeded random phase of the period once its
first pose came. On each tick it plans from the newest data it has and waits for nobody:

1. its newest pose p_i(t_i), stamped with the sim time t_i = k_i dt it was sensed at;
2. every robot the newest roster puts in its view whose position is at most
   ``age_limit`` old: that position p_j(t_j) moved on along the plan j announced with it
   (C3): ``p_j(t) = p_j(t_j) + dt sum_{s < a} u_j[s]``, a = (t - t_j) / dt
   (``predicted``);
3. it plans for t_i + dt, the earliest its plan can act (``LEAD``): from its position
   moved on by the input it applies now, its neighbours predicted to then, its cell
   (B2), its centroid (B3), and the controller step (B5-B7) with its neighbours' newest
   centroids and their plans as of then (``as_of``);
4. it publishes its plan stamped with k_i (the input under way first, then the new
   plan), its position with that plan riding on it and its centroid (under its
   process's key).

The robots it takes into account are those the newest roster puts in the tiles of its
view (as in lockstep). Before its first plan a robot waits, holding still and publishing
its position, until it has heard each of them once (at most the horizon): one that
planned before hearing its neighbours would take all of S for its cell. A tick that
comes while the robot has no new pose (the simulator is behind) or that has passed by a
whole period before the robot could take it (the process was busy) is skipped and
counted (``overruns``). Data older than the horizon h_p = N dt is not used:
a neighbour's announced plan predicts it only that far (``age_limit``).

The same controller and the same vetting as in lockstep (``agents.hearing.receive``); the
agent process (``agents.node.agent``) drives this machine as it drives the lockstep one.
"""

from __future__ import annotations

import random
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agents.arrays import FloatArray
from agents.control.controllers import Controller, RobotView, make_controller
from agents.control.problem import rollout, shift_and_pad
from agents.control.tube import (
    Announcement,
    TubeGuard,
    TubeRows,
    nesting_half_widths,
    tube_rows,
    within_box,
)
from agents.geometry.voronoi import cell_metrics, voronoi_cell
from agents.hearing.heard import Heard
from agents.hearing.receive import checked_plan, decode_pending
from agents.hearing.setup import SwarmSetup
from agents.hearing.sources import NeighbourSets
from agents.machine.hooks import LinkHook
from agents.machine.outbox import Outbox, Want
from agents.machine.outgoing import FAULT_LOG_LIMIT
from agents.machine.robot import first_view
from agents.net import protocol

#: [ticks] a plan acts from this many ticks after its pose at the earliest: the simulator
#: publishes the pose of tick k, and takes the plans that came at its next tick
LEAD = 1


def input_at(plan: FloatArray | None, k_plan: int, k: int) -> FloatArray:
    """The input [m/s] a plan stamped k_plan gives over the tick [t_k, t_k + dt): u_j,
    j = k - k_plan, zero past the horizon, before the plan's start, or without a plan
    (the simulator's rule, and the robot's own idea of what it is doing now)."""
    j = k - k_plan
    if plan is not None and 0 <= j < len(plan):
        return np.asarray(plan[j], dtype=float)
    return np.zeros(2)


def predicted(p: FloatArray, plan: FloatArray | None, steps: int, dt: float) -> FloatArray:
    """C3: where a robot at p [m] is ``steps`` dt [s] later along its plan (N,2) [m/s]
    (zero input past the horizon): p + dt sum_{s < steps} u[s]; p itself for no plan or
    a step count <= 0."""
    if plan is None or steps <= 0:
        return p
    return p + dt * np.asarray(plan[:steps]).sum(axis=0)


def as_of(plan: FloatArray | None, age: int, m: int) -> FloatArray | None:
    """A plan made ``age`` dt steps ago, as the controller takes a previous plan: made m
    steps before now (it shifts it by m itself). Shifted by age - m, zero-padded at the
    end; a younger plan (age < m) is shifted back, its first input repeated at the front
    (the controller drops those m inputs) and its last m - age inputs cut (they do not
    fit the horizon: the estimate holds still there)."""
    if plan is None:
        return None
    u = np.asarray(plan, dtype=float)
    shift = age - m
    if shift == 0:
        return u
    out = np.zeros_like(u)
    if shift > 0:
        if shift < len(u):
            out[: len(u) - shift] = u[shift:]
        return out
    out[-shift:] = u[: len(u) + shift]
    out[:-shift] = u[0]
    return out


def phase_of(rid: int) -> float:
    """Robot rid's timer phase, a fraction of its period in [0, 1), seeded by its id (the
    same in every run, different between robots)."""
    return random.Random(f"drhcc-phase-{rid}").random()


@dataclass
class TimedRobot:
    """One hosted robot on its own timer."""

    id: int
    controller: Controller
    view: float  # [m] it hears the tiles within this distance
    next: float | None = None  # [s] monotonic time of its next tick (None: no pose yet)
    k: int = -1  # the sensing tick of the pose it planned from last
    position: FloatArray = field(default_factory=lambda: np.zeros(2))
    own_plan: FloatArray | None = None
    k_plan: int = -1
    first: int = -1  # the sensing tick of its first pose taken (-1: none yet)
    ticks: int = 0  # ticks due so far
    overruns: int = 0  # of those, skipped


class TimedRobots:
    """The robots ``ids`` of one process on their own timers (the module docstring). The
    ``agents.hearing.receive.Listener`` calls are no-ops: nobody waits."""

    def __init__(
        self, setup: SwarmSetup, heard: Heard, ids: Sequence[int], swarm: str, process: str
    ) -> None:
        """``process``: the ``<pid>-<nonce>-<host>`` of the process's tokens, which names
        the key of its robots' centroids (``Outbox``)."""
        self.setup = setup
        self.heard = heard
        self.outbox = Outbox(swarm, setup.grid, process)
        #: whose centroids the process hears (``agents.hearing.sources``)
        self.neighbour_sets = NeighbourSets(ids)
        self.wants: list[Want] = []
        self.link: LinkHook | None = None
        self.robots: dict[int, TimedRobot] = {}
        for rid in ids:
            view, want = first_view(setup, rid)
            if want is not None:
                self.wants.append(want)
            self.robots[rid] = TimedRobot(rid, make_controller(setup.params, setup.region), view)

    @property
    def period(self) -> float:
        """[s] of wall time between two ticks of a robot: h_c / speed."""
        return self.setup.params.h_c / self.setup.speed

    @property
    def age_limit(self) -> int:
        """[dt steps] the oldest data a robot uses: its horizon N."""
        return self.setup.params.horizon

    def round(self, now: float) -> bool:
        """Tick every robot whose tick is due at monotonic time ``now`` [s]; a robot
        whose first pose came starts its timer at its phase. Never due again at once."""
        for robot in self.robots.values():
            pose = self.heard.poses.get(robot.id)
            if pose is None:
                continue
            if robot.next is None:
                robot.next = now + phase_of(robot.id) * self.period
            if now < robot.next:
                continue
            late = int((now - robot.next) // self.period)  # whole periods it passed by
            robot.ticks += 1 + late
            robot.overruns += late
            robot.next += (1 + late) * self.period
            if pose[0] <= robot.k:  # no new pose since the last tick: nothing to plan
                robot.overruns += 1
                continue
            try:
                self._tick(robot, pose[0], pose[1])
            except (ArithmeticError, ValueError) as err:  # absurd numbers that came
                self.heard.dropped.drop("compute_error")
                print(f"drhcc agent: robot {robot.id}, tick {pose[0]}: {err!r}", file=sys.stderr)
        return False

    def deadlines(self) -> list[float]:
        """[s] monotonic times of the robots' next ticks."""
        return [r.next for r in self.robots.values() if r.next is not None]

    def lowest_step(self) -> int:
        """The oldest sensing tick whose data a hosted robot may still use (-1 before
        any): the process forgets what is older."""
        return min(r.k for r in self.robots.values()) - self.age_limit

    # -- what came (agents.hearing.receive.Listener): nobody waits ----------------------------

    def heard_of(self, rid: int) -> None:
        self.heard.arrivals[rid] += 1

    def wake(self, rid: int) -> None:
        pass

    def wake_all(self) -> None:
        pass

    def position_came(self, rid: int, k: int) -> None:
        pass

    def token_gone(self, rid: int) -> None:
        pass

    # -- one tick ------------------------------------------------------------------------

    def _expected(self, robot: TimedRobot, k: int, position: FloatArray) -> list[int] | None:
        """The robots the newest roster at tick k puts in the tiles of the robot's view
        around ``position``, whose tokens are not gone (as in lockstep: the robots it
        must hear); None before any roster came (its pose may overtake it)."""
        roster = self.heard.roster_at(k)
        if roster is None:
            return None
        tiles = self.setup.grid.within(position, robot.view)
        return [j for j in roster.in_tiles(tiles) if j != robot.id and j not in self.heard.gone]

    def _others(self, expected: list[int], k: int) -> dict[int, tuple[int, FloatArray]]:
        """Of the ``expected`` robots, those with a position at most ``age_limit`` dt old
        at tick k: id -> (tick of that position, its position moved on to tick k along
        the plan that came with it)."""
        w, dt = self.heard, self.setup.params.dt
        out = {}
        for j in expected:
            entry = w.latest_pos.get(j)
            if entry is None or k - entry[0] > self.age_limit:
                continue
            k_j, p_j = entry
            plan = checked_plan(w, self.setup, j, k_j) if k_j in w.plans.get(j, {}) else None
            out[j] = (k_j, predicted(p_j, plan, k - k_j, dt))
        return out

    def _warming_up(self, robot: TimedRobot, k: int, expected: list[int]) -> bool:
        """Before its first plan a robot waits to have heard every robot it expects at
        least once, for at most ``age_limit`` dt from its first pose: a robot that plans
        before it has heard its neighbours takes all of S for its cell. Meanwhile it
        holds still and publishes its position, so that the others hear it too."""
        if robot.own_plan is not None:
            return False
        if robot.first < 0:
            robot.first = k
        unheard = [j for j in expected if j not in self.heard.latest_pos]
        return bool(unheard) and k - robot.first < self.age_limit

    def _tick(self, robot: TimedRobot, k: int, position: FloatArray) -> None:
        """Plan from the pose of sensing tick k (the module docstring, 1-4)."""
        setup, w, m = self.setup, self.heard, self.setup.params.update_every
        t0 = time.perf_counter()
        expected = self._expected(robot, k, position)
        if expected is None:  # no roster yet: the robot does not know whom to hear
            robot.overruns += 1
            return
        if self._warming_up(robot, k, expected):
            robot.k, robot.position = k, position
            w.remember(w.latest_pos, robot.id, k, position)
            msg = protocol.message(
                "position", k, k * setup.params.dt, id=robot.id, p=position.tolist()
            )
            self.outbox.in_tile("position", position, msg)
            return
        # the plan acts from the next tick at the earliest (the simulator applies u_j,
        # j = k' - k): it is made for then, from where the robot will be by then
        u_now = input_at(robot.own_plan, robot.k_plan, k)
        at = k + LEAD
        ahead = position + setup.params.dt * u_now  # C1 over the tick under way
        others = self._others(expected, at)
        ids = list(others)
        pts = np.array([others[j][1] for j in ids]).reshape(-1, 2)
        cell = voronoi_cell(setup.region, robot.id, ahead, ids, pts)
        met = cell_metrics(cell, setup.density)
        t_cell = time.perf_counter()
        nbrs, ages = [], []
        for j in cell.neighbours:
            decode_pending(w, setup, j)
            cen = w.latest_cen.get(j)
            if cen is None or k - cen[0] > self.age_limit:
                continue
            k_j, p_j = others[j]
            plan = checked_plan(w, setup, j, k_j) if k_j in w.plans.get(j, {}) else None
            nbrs.append(RobotView(j, p_j, cen[1], as_of(plan, at - k_j, m)))
            ages.append((k - k_j) * setup.params.dt)
        own_prev = as_of(robot.own_plan, at - robot.k_plan, m)
        guard = self._tube_guard(robot, k, ahead)
        own = RobotView(robot.id, ahead, met.centroid, own_prev)
        res = robot.controller.step(own, nbrs, guard)
        if self.link is not None and (extra := self.link.extra_compute(robot.id, k)) > 0:
            time.sleep(extra)  # the injected "slow" fault: this tick takes longer
        compute = time.perf_counter() - t_cell
        # stamped with the pose's tick: the tick under way's input, then the new plan
        plan = np.vstack([u_now, res.plan[:-LEAD]])
        robot.k, robot.position, robot.own_plan, robot.k_plan = k, position, plan, k
        robot.view = setup.view_at_least(cell.reach + setup.view_margin)
        self.wants.append(Want(robot.id, setup.grid.within(position, robot.view), True))
        t = k * setup.params.dt
        u = plan.tolist()
        w.plans.setdefault(robot.id, {})[k] = plan
        w.remember(w.latest_pos, robot.id, k, position)
        w.remember(w.latest_cen, robot.id, k, met.centroid)
        self.neighbour_sets.record(robot.id, cell.neighbours)
        self.outbox.in_tile(
            "position",
            position,
            protocol.message("position", k, t, id=robot.id, p=position.tolist(), u=u, uk=k),
        )
        centroid = protocol.message(
            "centroid",
            k,
            t,
            id=robot.id,
            c=met.centroid.tolist(),
            neighbours=list(cell.neighbours),
            mass=met.mass,
            cost=met.cost,
            exact=False,
        )
        self.outbox.centroid(centroid)
        self.outbox.plan(self._plan_message(robot, res, u, t, ages, compute, t_cell - t0))

    def _tube_guard(
        self,
        robot: TimedRobot,
        k: int,
        ahead: FloatArray,
    ) -> TubeGuard | None:
        """With bodies, what the plan from the pose of tick k keeps to
        (``agents.control.tube``): 2 r from the announcements of every robot the newest
        roster puts in its view (gone tokens or not) and from the tiles of those it has
        no fresh announcement of, its positions nested in its own last announcement
        (made at ``robot.k``; none before the first), else it follows its previous plan
        (its inputs from tick k + 1 on, exactly as the world will apply them). With no
        roster of the last N ticks it cannot know who is near, and follows."""
        setup, w = self.setup, self.heard
        params = setup.params
        if not params.buffered:
            return None
        n, dt, rho = params.horizon, params.dt, setup.tick_move
        # the previous plan's inputs from tick k + 1 on, as the world will apply them
        previous = shift_and_pad(robot.own_plan, k + 1 - robot.k_plan, n)
        reference = rollout(ahead, previous, dt)  # ticks k + 2 .. k + N + 1
        announced, squares = [], []
        roster = w.roster_at(k)
        if roster is None or k - roster.k > self.age_limit:  # who may be near is not known
            unknown = TubeRows(np.zeros((n, 0, 2)), np.zeros((n, 0)), False)
            return TubeGuard(unknown, reference, reference, previous, "the roster is too old")
        tiles = setup.grid.within(ahead, robot.view)
        for j in (j for j in roster.in_tiles(tiles) if j != robot.id):  # gone ones too
            entry = w.latest_pos.get(j)
            if entry is not None and k - entry[0] <= self.age_limit:
                k_j, p_j = entry
                plan = checked_plan(w, setup, j, k_j) if k_j in w.plans.get(j, {}) else None
                path = rollout(p_j, plan, dt) if plan is not None else np.zeros((0, 2))
                far = np.hypot(*(p_j - ahead)) - rho * (k + n - k_j + n)
                if far <= 2.0 * params.radius:
                    announced.append(Announcement(k_j, p_j, path))
            else:
                lo, hi = setup.grid.square(roster.tiles[roster.order[j]])
                squares.append((lo, hi, roster.k))
        rows = tube_rows(
            ahead, reference, k, announced, squares, params.radius, (dt, rho, params.replan_accel)
        )
        half = np.full((n, 2), np.inf)
        if robot.k >= 0:  # nested in what it announced at robot.k (its plan, or held)
            ticks = np.arange(k + 2, k + n + 1, dtype=float)
            half[: n - 1] = nesting_half_widths(ticks, robot.k, k, dt, params.replan_accel)[:, None]
        return TubeGuard(
            within_box(rows, reference, half), reference - half, reference + half, previous
        )

    def _plan_message(
        self,
        robot: TimedRobot,
        res: Any,
        u: list[list[float]],
        t: float,
        ages: list[float],
        compute: float,
        cell: float,
    ) -> dict[str, Any]:
        """The plan of robot's tick for the simulator: stamped with its pose's tick, with
        the ages [s] of the neighbours' data it used and its timer's counts."""
        w = self.heard
        link = self.link
        return protocol.message(
            "plan",
            robot.k,
            t,
            id=robot.id,
            u=u,
            fallback=res.fallback,
            cost=res.cost,
            status=res.status[:64],
            dropped=w.dropped.total(),
            **(
                {"faults": dict(link.decisions), "fault_log": link.take_log(FAULT_LOG_LIMIT)}
                if link is not None
                else {}
            ),
            compute=compute,
            timings={"cell": cell, **res.timings},
            rx=w.rx / len(self.robots),
            rx_bytes=w.rx_bytes / len(self.robots),
            ages=ages,
            ticks=robot.ticks,
            overruns=robot.overruns,
        )
