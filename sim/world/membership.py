"""Who is in the world: robots in it, absent (removed, may return), pending (expected to
join), paused, departed, and why each changed.

The simulator feeds it the liveliness tokens (``alive/<id>/<pid>-<nonce>-<host>``) and
the process faults it sends; once per update ``update(t)`` applies them. A robot whose
token vanished leaves the world at that update (``departed`` if it said goodbye, else
``lost``), unless it is still waited for to rejoin (``vanished``: its token may come back
from a link's reconnect, ``agents.net.liveness``); a returning or expected robot joins
when its token is back (``returned``, ``added``) and, for robots with a body, its
position is at least 2 r from every robot in the world (until then it waits, an update
at a time). The true positions [m] of the robots in the world live here too, since they
move with the robots between the sets.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agents.arrays import FloatArray
from agents.net import trust


@dataclass(frozen=True)
class Change:
    """One robot joining or leaving at sim time t [s]; kind is ``added`` or ``removed``."""

    kind: str
    id: int
    t: float
    cause: str  # lost | departed | added | returned

    def as_dict(self) -> dict[str, Any]:
        return {"id": self.id, "t": self.t, "cause": self.cause}

    @property
    def text(self) -> str:
        verb = "removed" if self.kind == "removed" else "joined"
        return f"robot {self.id} {verb} ({self.cause})"


@dataclass
class Membership:
    """The world's robots and their true positions [m]; see the module docstring."""

    world: dict[int, FloatArray] = field(default_factory=dict)  # id -> true position [m]
    alive: set[int] = field(default_factory=set)  # robots whose token is alive
    absent: dict[int, FloatArray] = field(default_factory=dict)  # removed, may return
    pending: dict[int, FloatArray] = field(default_factory=dict)  # expected to join
    departed: set[int] = field(default_factory=set)  # said goodbye before leaving
    returning: set[int] = field(default_factory=set)  # resumed, not back yet
    paused: set[int] = field(default_factory=set)  # sent SIGSTOP, not SIGCONT yet
    ended: set[int] = field(default_factory=set)  # sent SIGKILL or SIGTERM
    #: robots whose token vanished while their process may still run, with the monotonic
    #: time [s] until which they are waited for to rejoin (``agents.net.liveness``)
    vanished: dict[int, float] = field(default_factory=dict)
    token_holders: dict[int, tuple[int, str]] = field(default_factory=dict)  # (pid, host)
    holders: trust.TokenHolders = field(default_factory=trust.TokenHolders)
    extra_ids: tuple[int, ...] = ()  # robots that may join later (served to agents)
    removed: list[dict[str, Any]] = field(default_factory=list)  # {id, t [s], cause}
    added: list[dict[str, Any]] = field(default_factory=list)  # {id, t [s], cause}
    #: [m] the robots' body radius: a robot joins (or returns) only at an update where its
    #: position is at least 2 r + ``clearance`` from every robot in the world (else it
    #: waits for one)
    radius: float = 0.0
    #: [m] in real time, N rho: the robots' plans, made before they heard of the newcomer,
    #: may carry them that far towards it before they plan around it
    clearance: float = 0.0

    @classmethod
    def starting(
        cls,
        ids: Iterable[int],
        positions: Iterable[Any],
        extra_ids: tuple[int, ...] = (),
        radius: float = 0.0,
        clearance: float = 0.0,
    ) -> Membership:
        """The scenario's robots (of ``radius`` [m]) at their start positions [m]; a
        robot joins ``clearance`` [m] beyond 2 r from the others."""
        world = {rid: np.array(p, dtype=float) for rid, p in zip(ids, positions, strict=True)}
        return cls(world=world, extra_ids=extra_ids, radius=radius, clearance=clearance)

    def _free(self, position: FloatArray) -> bool:
        """Whether a body at ``position`` [m] overlaps no robot in the world."""
        if self.radius <= 0 or not self.world:
            return True
        others = np.array(list(self.world.values()))
        gap = 2.0 * self.radius + self.clearance
        return bool(np.min(np.linalg.norm(others - position, axis=1)) >= gap)

    # -- tokens ----------------------------------------------------------------------------

    def token_alive(self, rid: int, holder: str) -> None:
        """robot rid's token appeared; ``holder`` is ``<pid>-<nonce>-<host>``.
        ProtocolError (``not_member``, ``wrong_token``) for a token of a robot this
        swarm does not know, or a second holder's (``TokenHolders``): it changes
        nothing."""
        if rid not in self.world and rid not in self.absent and rid not in self.pending:
            raise trust.refuse(trust.NOT_MEMBER, f"a token of robot {rid}")
        self.holders.alive(rid, holder)
        self.alive.add(rid)
        self.vanished.pop(rid, None)
        pid, _, rest = holder.partition("-")
        host = rest.partition("-")[2]
        if pid.isdigit():
            self.token_holders[rid] = (int(pid), host)

    def token_gone(self, rid: int, holder: str, until: float | None = None) -> None:
        """robot rid's token with holder vanished (another holder's changes nothing).
        ``until`` [s] monotonic: it is waited for to rejoin until then (None: its process
        is known dead). A robot paused, killed or terminated by a fault, or that said
        goodbye, is not."""
        if self.holders.gone(rid, holder):
            self.alive.discard(rid)
            signalled = rid in self.paused or rid in self.ended
            if until is not None and not signalled and rid not in self.departed:
                self.vanished[rid] = until

    def rejoining(self, now: float) -> set[int]:
        """The robots whose token vanished and that are still waited for to rejoin at
        monotonic time ``now`` [s]; those waited for long enough are given up."""
        for rid in [r for r, until in self.vanished.items() if until <= now]:
            del self.vanished[rid]
        return set(self.vanished)

    def said_bye(self, rid: int, holder: str) -> None:
        """robot rid leaves on purpose: its removal is ``departed`` and it never returns.
        ProtocolError(wrong_token) unless holder holds its token."""
        self.holders.check_bye(rid, holder)
        self.departed.add(rid)

    # -- faults ------------------------------------------------------------------------

    def expect_robot(self, rid: int, position: FloatArray) -> None:
        """A robot that will join (``add``): it enters the world at ``position`` [m] once
        its token appears."""
        self.pending[rid] = np.asarray(position, dtype=float)
        if rid not in self.extra_ids:
            self.extra_ids = (*self.extra_ids, rid)

    def expect_return(self, rid: int) -> None:
        """A resumed robot: the run does not stop before it is back in the world."""
        if rid not in self.world:
            self.returning.add(rid)

    def note_signal(self, kind: str, robots: Iterable[int]) -> None:
        """A process fault sent to robots (plan or runtime): track who is paused, and do
        not end the run before a resumed robot is back."""
        for rid in robots:
            if kind == "pause":
                self.paused.add(rid)
            elif kind == "resume":
                self.paused.discard(rid)
                self.expect_return(rid)
            else:
                self.paused.discard(rid)
                self.ended.add(rid)

    # -- the update ----------------------------------------------------------------------

    def update(self, t: float, keep: Iterable[int] = ()) -> list[Change]:
        """Apply the tokens at sim time t [s]: who left, who joined (removals first).
        Robots in ``keep`` stay in the world without a token (an outage of the
        simulator's own, after which their tokens come back)."""
        changes: list[Change] = []
        kept = set(keep)
        for rid in list(self.world):
            if rid not in self.alive and rid not in kept:
                cause = "departed" if rid in self.departed else "lost"
                self.absent[rid] = self.world.pop(rid)
                changes.append(Change("removed", rid, t, cause))
        for rid in sorted(self.alive):
            if rid in self.world:
                continue
            if rid in self.pending:
                if not self._free(self.pending[rid]):
                    continue  # its spot is taken: it joins once it is free
                self.world[rid] = self.pending.pop(rid)
                cause = "added"
            elif rid in self.absent and rid not in self.departed:
                if not self._free(self.absent[rid]):
                    continue
                self.world[rid] = self.absent.pop(rid)
                self.returning.discard(rid)
                cause = "returned"
            else:
                continue
            changes.append(Change("added", rid, t, cause))
        for change in changes:
            (self.removed if change.kind == "removed" else self.added).append(change.as_dict())
        return changes

    def ids(self) -> list[int]:
        """The robots in the world, in world order (the rows of a step)."""
        return list(self.world)

    def positions(self) -> FloatArray:
        """(n,2) true positions [m] of the robots in the world, in world order."""
        return np.array([self.world[r] for r in self.world]).reshape(-1, 2)

    def move(self, ids: list[int], positions: FloatArray) -> None:
        """The integrated positions [m] of robots ``ids`` (rows of ``positions``)."""
        for i, rid in enumerate(ids):
            self.world[rid] = positions[i]

    def ever(self, scenario_ids: Iterable[int]) -> list[int]:
        """Every robot id this swarm has known (taken ids: an add picks a new one)."""
        return sorted({*scenario_ids, *self.extra_ids, *self.world, *self.absent, *self.pending})

    @property
    def waiting_for_someone(self) -> bool:
        """A robot is expected (added, or resumed) and not back yet: do not stop."""
        return bool(self.pending or self.returning)

    def is_here(self, rid: int) -> bool:
        """rid runs now: its token is alive, or it is paused (a frozen one may have lost
        its token), and it has not said goodbye."""
        return (
            rid in self.token_holders
            and rid not in self.departed
            and (rid in self.paused or rid in self.alive)
        )

    def by_process(self, ids: list[int]) -> list[list[tuple[int, int]]]:
        """The world's robots as (row, id) grouped by the process holding their tokens,
        in world order; a robot whose token is not alive is a group of its own. Its
        group's poses go in one sample to ``robot/<first id>/pose`` (the process hears
        the pose keys of all its robots)."""
        groups: dict[str, list[tuple[int, int]]] = {}
        alone = []
        holder = self.holders.holder
        for row, rid in enumerate(ids):
            h = holder.get(rid)
            if h is None:
                alone.append([(row, rid)])
            else:
                groups.setdefault(h, []).append((row, rid))
        return [*groups.values(), *alone]
