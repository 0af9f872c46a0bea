"""An agent process: one or more robots, each running the paper's Table I over Zenoh.

A thin loop (``AgentProcess.run``): receive, feed the robots' phases, send.
- **receive**: every sample, through the link faults if any (a held one comes later),
  goes to ``agents.hearing.receive``, which vets it into the tables of what was heard
  (``agents.hearing.heard``) and tells the phases what came;
- **feed**: ``agents.machine.robot.Robots.round`` moves each due robot through as many of
  its phases as its data allows (lockstep with the simulator: its ``sim/world`` says who
  is in which tile, ``robot/<id>/pose`` gives p_i(t_k); positions and centroids come by
  tile, a neighbour's plan rides on its position); in real time
  ``agents.machine.timed.TimedRobots.round`` ticks each robot whose timer is due instead;
- **send**: the tiles the robots want are subscribed to (and asked for) first, then the
  round's messages go out, one sample per kind and tile (``agents.hearing.view``).

A robot whose message misses the deadline is used with its last known data (a plan is
shifted by its age); payloads that fail ``agents.net.protocol.decode``, or contradict
the step's roster (``agents.net.trust``), are dropped and counted, and the count travels
in every plan. The process holds one liveliness token per robot, exits on its
simulator's ``stop`` (the one the scenario names, no one else's) or when that
simulator's token disappears, and closes its session in ``finally`` on SIGINT / SIGTERM
(``agents.node.cli``).
"""

from __future__ import annotations

import heapq
import time
from collections.abc import Sequence
from typing import Any

from agents.hearing.heard import Heard
from agents.hearing.receive import Receiver
from agents.hearing.setup import SwarmSetup
from agents.hearing.sources import ProcessView
from agents.hearing.view import TileView
from agents.machine.hooks import LinkFactory, LinkHook
from agents.machine.robot import Robots
from agents.machine.timed import TimedRobots
from agents.net import protocol
from agents.net.bus import Bus, Event

STARTUP_TIMEOUT = 120.0  # [s] to find the simulator
#: [s] how long the simulator's token may be missing (an outage of the simulator, the
#: router or the link to it) before the agent gives its robots up and exits
SIM_GRACE = 30.0
IDLE_WAIT = 0.5  # [s] an idle agent looks at least this often whether its simulator is lost


class Stop(Exception):
    """Raised by the signal handlers and the stop command to leave the main loop."""


class AgentProcess:
    """Hosts robots ``ids`` of swarm ``swarm`` on one Zenoh session."""

    def __init__(
        self,
        bus: Bus,
        swarm: str,
        ids: Sequence[int],
        setup: SwarmSetup,
        link: LinkHook | None = None,
        link_factory: LinkFactory | None = None,
        sim_grace: float = SIM_GRACE,
        rejoin: float = 0.0,
    ) -> None:
        """``sim_grace`` [s]: how long the simulator's token may be missing before the
        process gives its robots up (an outage of the simulator, router or link);
        ``rejoin`` [s]: how long a vanished token of another process is waited for
        before its robots are given up (``agents.net.liveness``)."""
        self.bus = bus
        self.sim_grace = sim_grace
        self.link = link
        self.link_factory = link_factory
        self._held: list[tuple[float, int, Event]] = []  # delayed samples (due, seq, ev)
        self._seq = 0
        self.setup = setup
        self.heard = Heard(stale_limit=setup.stale_limit, rejoin=rejoin)
        self._reconnects_seen = 0  # the reconnects the lost samples were made up for
        machine = TimedRobots if setup.realtime else Robots  # the clock's robot machine
        self.robots: Robots | TimedRobots = machine(setup, self.heard, ids, swarm, bus.nonce)
        self.robots.link = link
        self.receiver = Receiver(swarm, setup, self.heard, ids, self.robots, self._new_link_table)
        self.view = TileView(bus, swarm, setup.grid)
        self.sources = ProcessView(bus, swarm, bus.nonce)
        self._holders_seen = 0  # the token holders' changes the sources were chosen at
        self._pruned_at = -1  # the last step whose old tables were dropped
        self._subscribe()  # the first views, before the tokens are declared
        answer = self.robots.outbox.answer
        bus.answer(protocol.key(swarm, "agent", "*", "tile", "**"), answer)
        bus.answer(protocol.process_selector(swarm, bus.nonce), answer)

    def _new_link_table(self, table: dict[str, Any]) -> None:
        """The simulator changed the link faults (injected at runtime): rebuild the hook,
        keeping its counts and unreported decisions."""
        if self.link_factory is None:
            self.heard.dropped.drop("no_fault_support")  # a plain agents.node process
            return
        try:
            link = self.link_factory(table, list(self.robots.robots), self.setup.tick)
        except ValueError as err:  # the plan's own validation (FaultPlanError)
            raise protocol.ProtocolError("schema", f"faults table: {err}") from err
        if self.link is not None:
            link.decisions.update(self.link.decisions)
            link.log[:0] = self.link.log
        self.link = self.robots.link = link

    def _sim_lost(self) -> bool:
        """The simulator's token has been missing for longer than ``sim_grace`` [s]."""
        since = self.heard.sim_gone_since
        return since is not None and time.monotonic() - since > self.sim_grace

    def _receive(self, ev: Event) -> None:
        """One incoming sample, through the link faults if any (a held one comes later)."""
        if ev.kind == "put":
            self.heard.rx += 1
            self.heard.rx_bytes += len(ev.payload)
        if self.link is None:
            self.receiver.handle(ev)
            return
        now = time.monotonic()
        for delay, out in self.link.filter(ev, self.receiver.swarm):
            if delay <= 0:
                self.receiver.handle(out)
            else:
                self._seq += 1
                heapq.heappush(self._held, (now + delay, self._seq, out))

    def _release_held(self, now: float) -> None:
        while self._held and self._held[0][0] <= now:
            self.receiver.handle(heapq.heappop(self._held)[2])

    def _subscribe(self) -> None:
        """The tiles the robots wanted, in order: subscribed to, and the new ones of a
        view widened mid-step asked for their latest samples. Then, when a robot's
        neighbours or a token changed, the processes that host the neighbours
        (``agents.hearing.sources``)."""
        for want in self.robots.wants:
            new = self.view.want(want.rid, want.tiles)
            if new and want.ask:
                self.view.ask(new)  # the replies come as samples, like the subscriptions'
        self.robots.wants.clear()
        nbrs, holders = self.robots.neighbour_sets, self.heard.holders
        if nbrs.changed or holders.changes != self._holders_seen:
            self._holders_seen = holders.changes
            alive = holders.holder
            self.sources.want({alive[j] for j in nbrs.others() if j in alive})

    def _send(self) -> None:
        """The round's wants, then its messages (a plan goes out after its robot's next
        tiles are declared: see ``Robots._solve``); after a reconnect, what was lost
        first (``_make_up``)."""
        self._subscribe()
        if self.heard.reconnects != self._reconnects_seen:
            self._reconnects_seen = self.heard.reconnects
            self._make_up()
        for key, payload in self.robots.outbox.drain():
            self.bus.put(key, payload)

    def _make_up(self) -> None:
        """The link reconnected (the simulator's token came back): what was sent to or by
        this process while it was down is lost. Every tile and process heard is asked for
        its latest samples, and this process's latest samples go out again (a receiver
        takes a sample it has already as it was)."""
        self.view.ask(list(self.view.subscribed))
        self.sources.ask_all()
        for key, payload in self.robots.outbox.latest_samples():
            self.bus.put(key, payload)

    def run(self) -> None:
        """Drain events and advance robots until the simulator says stop or vanishes."""
        while not (self.heard.stop or self._sim_lost()):
            now = time.monotonic()
            self._release_held(now)
            self.receiver.give_up_vanished(now)
            busy = self.robots.round(now)
            self._send()
            if busy:
                continue
            # nothing to do until something arrives, a held sample or a lossy wait is due;
            # wake up at least every IDLE_WAIT to see whether the simulator is lost
            wakes = [IDLE_WAIT + now, *self.robots.deadlines(), *self.heard.vanished.values()]
            wakes += [self._held[0][0]] if self._held else []
            ev = self.bus.next_event(max(min(wakes) - now, 0.0))
            if ev is None:  # a quiet spell or a deadline: every robot looks again
                self.robots.wake_all()
            else:
                self._receive(ev)
                # drain whatever else already arrived before stepping again
                while (ev := self.bus.next_event(0)) is not None:
                    self._receive(ev)
            lowest = self.robots.lowest_step()
            if lowest > self._pruned_at:
                self._pruned_at = lowest
                self.heard.forget_before(lowest - 1)
                self.view.prune()
                self.sources.prune()
