"""Whose centroids an agent process hears: the processes that host its robots' neighbours.

A robot uses the centroids of its Voronoi neighbours only (docs/algorithm.md, section
4.1: ``C_j`` for ``j`` in ``N_i``), while it needs the positions of every robot within its
cell's reach. So positions go by tile (``agents.hearing.view``) and centroids by process:
each process publishes the centroids of the robots it hosts under its own key
(``protocol.process_key``, named by its tokens' ``<pid>-<nonce>-<host>``), and a process
subscribes to the keys of the processes whose tokens hold its robots' neighbours
(``ProcessView``). A process it subscribes to anew is asked (a Zenoh ``get``) for its
latest centroids, as a tile is: the subscription is declared before the get, on the same
session, so a centroid published before the router had it comes in the reply, and one
published after it by the subscription. Its own robots' centroids it has in memory.

``NeighbourSets`` holds the hosted robots' neighbour sets; the robot machines record them,
the process reads it when it or the tokens changed.
"""

from __future__ import annotations

from collections.abc import Iterable

from agents.net import protocol
from agents.net.bus import Bus

#: a process nobody needed for this many steps is undeclared (as tiles are: a neighbour
#: that comes and goes would otherwise cost a subscription and a get every step)
IDLE_STEPS = 20
#: [s] a get for a process's centroids is answered within this long (the replies come
#: as samples do)
QUERY_TIMEOUT = 10.0


class NeighbourSets:
    """The Voronoi neighbours of each hosted robot, as its last cell gave them."""

    def __init__(self, hosted: Iterable[int]) -> None:
        self.hosted = frozenset(hosted)
        self.of: dict[int, tuple[int, ...]] = {}
        #: a neighbour set changed since the process last read them (``others``)
        self.changed = False

    def record(self, rid: int, neighbours: tuple[int, ...]) -> None:
        """Hosted robot rid's neighbours from its latest cell."""
        if self.of.get(rid) != neighbours:
            self.of[rid] = neighbours
            self.changed = True

    def others(self) -> set[int]:
        """The neighbours of every hosted robot that are hosted elsewhere; read."""
        self.changed = False
        return {j for nbrs in self.of.values() for j in nbrs if j not in self.hosted}


class ProcessView:
    """The centroid subscriptions of one agent process: one per process that hosts a
    neighbour of one of its robots (see the module docstring)."""

    def __init__(self, bus: Bus, swarm: str, own: str) -> None:
        """``own``: this process's ``<pid>-<nonce>-<host>``, never subscribed to."""
        self.bus = bus
        self.swarm = swarm
        self.own = own
        self.subscribed: dict[str, object] = {}  # process -> subscriber
        self.needed: set[str] = set()
        self.idle: dict[str, int] = {}  # process -> steps nobody needed it

    def want(self, processes: Iterable[str]) -> None:
        """These processes host the neighbours now: subscribe to the new ones and ask
        them for their latest centroids (the replies join the bus's events)."""
        self.needed = set(processes) - {self.own}
        new = sorted(p for p in self.needed if p not in self.subscribed)
        for p in new:
            selector = protocol.process_selector(self.swarm, p)
            self.subscribed[p] = self.bus.subscribe(selector, remote_only=True)
        for p in self.needed:
            self.idle.pop(p, None)
        if new:
            selectors = [protocol.process_selector(self.swarm, p) for p in new]
            self.bus.ask(selectors, QUERY_TIMEOUT, remote_only=True)

    def ask_all(self) -> None:
        """Ask every process subscribed to for its latest centroids (after a reconnect)."""
        if self.subscribed:
            selectors = [protocol.process_selector(self.swarm, p) for p in self.subscribed]
            self.bus.ask(selectors, QUERY_TIMEOUT, remote_only=True)

    def prune(self) -> None:
        """One step passed: undeclare the processes nobody needed for IDLE_STEPS steps."""
        for p in list(self.subscribed):
            if p in self.needed:
                continue
            self.idle[p] = self.idle.get(p, 0) + 1
            if self.idle[p] > IDLE_STEPS:
                self.bus.undeclare(self.subscribed.pop(p))
                del self.idle[p]
