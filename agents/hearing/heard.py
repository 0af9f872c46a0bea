"""What an agent process has heard: the tables its robots' phases read.

The receiver (``agents.hearing.receive``) writes them from the samples that arrive; the
robots' phases (``agents.machine.robot``) read them and add their own robots' messages.
Nothing here does I/O: these are the data and the staleness rule over them.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

from agents.arrays import FloatArray
from agents.hearing.roster import Roster
from agents.net import protocol, trust

PLAN_MEMORY = 8  # plans kept per robot (a neighbour's plan may be a few steps old)
#: staleness rule: a neighbour whose message for this step has not come when the step
#: closes is used with its last one (position, centroid, plan shifted by its age) while
#: that is at most this many steps old, and dropped from the step after that; nor is it
#: waited for any more, until a message of it arrives again (a robot whose traffic is all
#: lost must not cost everyone a wait per step)
STALE_LIMIT = 3


@dataclass
class Heard:
    """What the network told this process: per-step tables, the latest positions,
    centroids and plans, and the simulator's word (its rosters, closes and stop)."""

    rosters: dict[int, Roster] = field(default_factory=dict)  # k -> the roster of step k
    positions: dict[int, dict[int, FloatArray]] = field(default_factory=dict)  # k -> id -> p
    centroids: dict[int, dict[int, FloatArray]] = field(default_factory=dict)
    #: id -> k -> u (N,2) [m/s]; a plan that rode on a position stays the list it came
    #: as until a hosted robot uses it (``Receiver.checked_plan``)
    plans: dict[int, dict[int, FloatArray | list[Any]]] = field(default_factory=dict)
    poses: dict[int, tuple[int, FloatArray]] = field(default_factory=dict)  # id -> (k, p)
    raw: dict[int, list[tuple[str, Any]]] = field(default_factory=dict)  # unchecked
    dropped: protocol.DropCounter = field(default_factory=protocol.DropCounter)
    stop: bool = False
    #: the newest step the simulator has told of (a world or a pose), -1 before any
    newest: int = -1
    #: the newest step the simulator closed for good (``sim/control`` ``close``): nobody
    #: waits for anything of it any more
    closed: int = -1
    #: the newest step closed in part (a ``close`` with ``due``), and its due robots: the
    #: waits for positions end, and those for centroids but the due robots' (to come)
    closed_part: tuple[int, frozenset[int]] = (-1, frozenset())
    closes: int = 0  # how many closes came: a waiting robot looks again after one
    sim_gone_since: float | None = None  # [s] monotonic time the sim's token vanished
    sim_seen: set[str] = field(default_factory=set)  # nonces of the sim tokens seen alive
    holders: trust.TokenHolders = field(default_factory=trust.TokenHolders)
    #: robots whose token vanished (and has not come back): not waited for. A robot of the
    #: world whose token this process has not seen yet is waited for: its token and its
    #: first position race each other on the way here
    gone: set[int] = field(default_factory=set)
    #: robots whose token vanished from a process that may still run, with the monotonic
    #: time [s] until which they are waited for to rejoin (``agents.net.liveness``): they
    #: are gone only then
    vanished: dict[int, float] = field(default_factory=dict)
    rejoin: float = 0.0  # [s] how long a vanished token is waited for (0: not at all)
    #: how many times the simulator's token came back after it vanished: this process's
    #: link reconnected (or the simulator ran again), and what was sent meanwhile is lost
    reconnects: int = 0
    #: robot -> how many times anything of it came (a sample entry, its token gone): a
    #: robot waiting on others looks again only once one of theirs has changed
    arrivals: Counter[int] = field(default_factory=Counter)
    latest_pos: dict[int, tuple[int, FloatArray]] = field(default_factory=dict)  # id->(k, p)
    latest_cen: dict[int, tuple[int, FloatArray]] = field(default_factory=dict)  # id->(k, c)
    stale_limit: int = STALE_LIMIT  # [steps] the staleness rule's limit, from the sim
    rx: int = 0  # samples received, all kinds
    rx_bytes: int = 0  # [bytes] their payloads

    def remember(
        self, table: dict[int, tuple[int, FloatArray]], rid: int, k: int, value: FloatArray
    ) -> None:
        old = table.get(rid)
        if old is None or old[0] <= k:
            table[rid] = (k, value)

    def recent(
        self, table: dict[int, tuple[int, FloatArray]], rid: int, k: int
    ) -> FloatArray | None:
        """rid's value of step k, or its last one if at most ``stale_limit`` steps old."""
        entry = table.get(rid)
        if entry is None or entry[0] > k or k - entry[0] > self.stale_limit:
            return None
        return entry[1]

    def written_off(
        self, table: dict[int, tuple[int, FloatArray]], rid: int, k: int, since: int
    ) -> bool:
        """Whether nothing of rid's in ``table`` is newer than ``stale_limit`` steps before
        k, counting from ``since`` (the step rid came into view): not worth waiting for."""
        entry = table.get(rid)
        last = max(entry[0], since) if entry is not None else since
        return k - last > self.stale_limit

    def told(self, k: int) -> None:
        """The simulator told of step k (a world or a pose)."""
        self.newest = max(self.newest, k)

    def over(self, k: int, positions: bool = False) -> bool:
        """Whether step k is over for the waits of this process (``positions``: for the
        waits for positions and the world, which a close in part ends too): the
        simulator closed it, or told of a later step (it starts one only once it is done
        with the last)."""
        if self.closed >= k or self.newest > k:
            return True
        return positions and self.closed_part[0] >= k

    def released(self, k: int, rid: int) -> bool:
        """Whether a wait for robot rid's centroid (or plan) of step k is over: a close
        in part of step k that does not name rid among the robots still to come."""
        part_k, due = self.closed_part
        return part_k >= k and rid not in due

    def roster_at(self, k: int) -> Roster | None:
        """The roster of step k, else the newest one before it (None: none yet)."""
        if k in self.rosters:
            return self.rosters[k]
        earlier = [s for s in self.rosters if s < k]
        return self.rosters[max(earlier)] if earlier else None

    def forget_before(self, k: int) -> None:
        """Drop step tables older than k, and plans older than needed for staleness."""
        for old in sorted(self.rosters)[:-1]:
            if old < k:
                del self.rosters[old]
        for table in (self.positions, self.centroids):
            for old in [s for s in table if s < k]:
                del table[old]
        for rid in list(self.raw):
            if len(self.raw[rid]) > 2 * PLAN_MEMORY:
                del self.raw[rid][: -2 * PLAN_MEMORY]
        for by_step in self.plans.values():
            if len(by_step) > PLAN_MEMORY:
                for old in sorted(by_step)[:-PLAN_MEMORY]:
                    del by_step[old]

    def latest_plan_before(self, rid: int, k: int) -> int | None:
        """The step of robot rid's newest plan made before step k (None: none)."""
        return max((s for s in self.plans.get(rid, {}) if s < k), default=None)
