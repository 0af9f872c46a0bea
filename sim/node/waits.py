"""The simulator's waits, on the networked clock: for events, for a step's plans, and
through outages.

Lockstep waits for liveness, not for speed. A step ends when every robot that can answer
(its token alive, not paused) has sent its centroid and plan, or when it has gone the
step timeout without news, closed in the order its data flows (``Waits.collect``). The
simulator's own freezes are watched (``sim.node.freeze``): after one, robots whose links ran
out meanwhile are waited for (``outlive``), and an emptied world waits for a robot that
may come back (``await_return``). Events are handled by the inbox (``sim.node.inbox``).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from agents.errors import DrhccError
from agents.net.bus import Bus
from agents.node.args import format_ids
from sim.node.config import SimConfig
from sim.node.freeze import FreezeWatch, Outage
from sim.node.inbox import Inbox
from sim.node.journal import Journal
from sim.world.membership import Membership

#: publish the close of step k at t [s]: in part (the robots whose centroids are due) or
#: for good (None)
Close = Callable[[int, float, list[int] | None], None]


class StartupError(DrhccError, RuntimeError):
    """Not every robot of the scenario showed up in time, or their agents failed."""

    exit_code = 1


@dataclass
class Waits:
    """The waits of one swarm's simulator (see the module docstring)."""

    bus: Bus
    config: SimConfig
    inbox: Inbox
    members: Membership
    journal: Journal
    watch: FreezeWatch | None = None  # the simulator's own freezes (from its start)
    outage: Outage | None = None  # the outage after one

    def pump(self, until: float, done: Callable[[], bool]) -> None:
        """Handle events until done() or the monotonic deadline."""
        while not done():
            self.check_freeze()
            remaining = until - time.monotonic()
            if remaining <= 0:
                return
            ev = self.bus.next_event(min(remaining, 0.25))
            if ev is not None:
                self.inbox.handle(ev)

    def collect(self, k: int, t: float, close: Close) -> None:
        """Handle events until every robot in the world that can answer has sent its
        centroid and plan of step k (``step_complete``). Lockstep waits for liveness,
        not for speed: the wait ends early only once the step has gone ``step_timeout``
        [s] without news (``Inbox._news``), which a healthy swarm, however large or slow,
        never does. Then the step is closed (``sim/control`` ``close``) in the order its
        data flows: first in part, naming the robots whose centroids are still to come
        (``_centroids_due``): the agents stop waiting for positions and cut their cells
        from what they have, so those centroids come, and wait for no other centroid;
        after another ``step_timeout`` without news, for good: they stop waiting for
        anything (the staleness rule). The simulator then waits for their plans until
        the step has gone ``step_timeout`` without news once more; a plan still missing
        then is missed (the robot holds still). Events that queued up while the
        simulator did not run (it was busy, or frozen) are handled before the silence is
        judged."""
        self.inbox.last_news = time.monotonic()
        for due in (self.centroids_due, None):  # in part, then for good
            if self.quiet_wait():
                return
            names = None if due is None else due()
            close(k, t, names)
            self.inbox.last_news = time.monotonic()
        self.quiet_wait()

    def centroids_due(self) -> list[int]:
        """The robots of the step that can answer and whose centroid has not come yet:
        blocked, most likely, on a position that was lost."""
        can = self.can_answer()
        inbox = self.inbox
        return sorted(rid for rid in inbox.pending if rid not in inbox.reported and can(rid))

    def can_answer(self) -> Callable[[int], bool]:
        """Whether a robot can answer this step, so is waited for: its token is alive,
        or vanished a moment ago from a process that may still run (a link's reconnect,
        ``agents.net.liveness``), or the simulator is in an outage of its own, after
        which it comes back; and it is not paused by a fault (frozen: its token goes
        once its lease runs out)."""
        # a new set only when there is more than the alive ones (called on every event)
        answering = self.members.alive
        if rejoining := self.members.rejoining(time.monotonic()):
            answering = answering | rejoining
        if self.outage is not None:
            answering = answering | self.outage.robots
        paused = self.members.paused
        return lambda rid: rid in answering and rid not in paused

    def quiet_wait(self) -> bool:
        """Handle events until the step is complete (True) or has gone ``step_timeout``
        [s] without news (False), not counting the time a vanished token is waited for."""
        timeout = self.config.step_timeout
        while not self.step_complete():
            self.check_freeze()
            # a step is not silent while a vanished token may still come back (its return
            # is news: ``Inbox._token_of``); wake when one is given up, too
            rejoin = list(self.members.vanished.values())
            quiet = max([self.inbox.last_news + timeout, *rejoin])
            ev = self.bus.next_event(max(min([quiet, *rejoin]) - time.monotonic(), 0.0))
            if ev is not None:
                self.inbox.handle(ev)
            elif time.monotonic() >= quiet:
                return False
        return True

    def drain(self) -> None:
        """Handle every event already queued, without waiting."""
        while (ev := self.bus.next_event(0)) is not None:
            self.inbox.handle(ev)

    def wait_for_robots(
        self, timeout: float, failed: Callable[[], str | None] | None = None
    ) -> None:
        """Block until every scenario robot's token is alive (event-driven); ``failed``
        (polled) names robots whose agents died before their tokens came: raised at once."""
        want = set(self.config.scenario.ids)
        until = time.monotonic() + timeout
        while not want <= self.members.alive and time.monotonic() < until:
            self.pump(min(until, time.monotonic() + 0.25), lambda: want <= self.members.alive)
            if failed is not None and (why := failed()) is not None:
                raise StartupError(why)
        if not want <= self.members.alive:
            late = sorted(want - self.members.alive)
            raise StartupError(
                f"robots {late} did not come up within {timeout:.0f} s; "
                "start their agents (drhcc agent --id I --connect ...) or raise the timeout"
            )

    def wait_for_added(self, t: float, rids: Iterable[int], timeout: float) -> None:
        """After an ``add`` at sim time t [s]: block (the world does not step meanwhile)
        until the added robots' tokens are alive, at most ``timeout`` [s], so that a robot
        joins at the update of its add however long its process takes to start, as in
        every run of the plan. A robot not up by then joins when its token comes (a world
        event says so)."""
        want = set(rids)
        self.pump(time.monotonic() + timeout, lambda: want <= self.members.alive)
        if late := sorted(want - self.members.alive):
            self.journal.event(
                t,
                f"added robots {format_ids(late)} did not come up within {timeout:.0f} s; "
                "they join when their agents do",
                kind="fault",
            )

    def update_membership(self, t: float) -> None:
        """Apply the tokens (adaptivity): leavers and joiners, each a world event. A robot
        whose token is waited for to rejoin stays, as do an outage's robots."""
        keep = self.members.rejoining(time.monotonic())
        if self.outage is not None:
            keep |= self.outage.robots
        for ch in self.members.update(t, keep):
            self.journal.event(t, ch.text, kind=ch.kind, id=ch.id, cause=ch.cause)

    def step_complete(self) -> bool:
        """Every robot in the world has sent its centroid and plan, or cannot
        (``can_answer``)."""
        can = self.can_answer()
        return not any(can(rid) for rid in self.inbox.pending)

    # -- outages -------------------------------------------------------------------------

    def check_freeze(self) -> None:
        """If this process did not run for half a lease or more (frozen, or starved), the
        links of its robots may have run out meanwhile (the simulator's session is their
        router, or their way to it): an outage starts, during which robots whose tokens
        vanish are still waited for (docs/reliability.md, "Outages"). The step's silence
        is counted from now."""
        if self.watch is None:
            return
        frozen, now = self.watch.take(), time.monotonic()
        if frozen >= self.config.lease / 2:
            self.inbox.last_news = now
            robots = set(self.members.world) - self.members.departed
            if self.outage is not None:
                robots |= self.outage.robots
            self.outage = Outage(robots, now, self.config.lease, self.config.sim_grace)
            if frozen >= self.config.lease:  # the links ran out (a shorter one: a hiccup)
                t = self.inbox.k * self.config.step_time
                self.journal.event(
                    t, f"the simulator did not run for {frozen:.1f} s", kind="outage"
                )
        elif self.outage is not None and self.outage.over(self.members.alive, now):
            self.outage = None

    def outlive(self, t: float, finish: threading.Event) -> None:
        """In an outage of the simulator's own, before the tokens are applied at t [s]:
        wait until every robot of the outage whose token vanished has it back, or the
        grace ran out, so that no robot whose link ran out during the freeze leaves the
        world (while the outage lasts, ``update_membership`` keeps them)."""
        outage = self.outage
        if outage is None or outage.robots <= self.members.alive:
            return
        self.journal.event(
            t,
            f"after the simulator's outage: waiting up to {self.config.sim_grace:g} s for "
            f"robots {format_ids(sorted(outage.robots - self.members.alive))} to come back",
            kind="outage",
        )
        self.pump(outage.until, lambda: finish.is_set() or outage.robots <= self.members.alive)
        self.check_freeze()

    def await_return(self, t: float, finish: threading.Event) -> str | None:
        """The world emptied at t [s]: wait up to ``sim_grace`` [s] for a robot that was
        lost (not departed) or is expected to come. None if the world has robots again,
        else why the run ends (one line, also a world event)."""
        may_come = (set(self.members.absent) - self.members.departed) | set(self.members.pending)
        if may_come:
            self.journal.event(
                t,
                f"the world is empty: waiting up to {self.config.sim_grace:g} s for "
                f"robots {sorted(may_come)} to come back",
                kind="outage",
            )
            until = time.monotonic() + self.config.sim_grace
            self.pump(until, lambda: finish.is_set() or bool(may_come & self.members.alive))
            self.update_membership(t)
        if self.members.world:
            return None
        failure = (
            f"the world emptied at t = {t:g} s: every robot left"
            + (f" and none came back within {self.config.sim_grace:g} s" if may_come else "")
            + " (the run ends here; see the removals in summary.json)"
        )
        self.journal.event(t, failure, kind="error")
        return failure
