"""What an agent process hears: the tiles it subscribes to, and who it expects in them.

Each hosted robot wants the tiles that meet the disc of radius ``Cell.reach`` plus a
margin around it (``agents.geometry.tiles``); the process subscribes to the union. New tiles are
declared before the robot's plan is published: the simulator starts the next step only
once it has every plan, so every position of that step is published after the
subscription reached the router, and arrives. A tile wanted mid-step (a cell that reaches
past the view) is subscribed to and then asked for: a Zenoh ``get`` answered by the
processes of the robots in that tile, from the latest samples they published there.

Only other processes' samples are heard (``remote_only``): what the process's own robots
publish, the robot machine keeps in memory for the others it hosts (``Heard``), so zenoh's
loopback of a session's own samples would only be decoded and vetted again.

Who is in which tile comes from the simulator's ``sim/world`` message, once per step:
the robots a robot must hear are exactly the world's robots in its tiles.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from agents.geometry.tiles import TileGrid
from agents.net import protocol
from agents.net.bus import Bus

#: a tile nobody wanted for this many steps is undeclared (not at once: robots near a
#: tile's edge would subscribe and unsubscribe every step)
IDLE_STEPS = 20
#: [s] a ``get`` for a tile is answered within this long by every process that heard it
#: (it does not wait: the replies arrive as samples do, as soon as each process answers;
#: a frozen process's robots are waited for only while their tokens are alive)
QUERY_TIMEOUT = 10.0


class TileView:
    """The tile subscriptions of one agent process (see the module docstring)."""

    def __init__(self, bus: Bus, swarm: str, grid: TileGrid) -> None:
        self.bus = bus
        self.swarm = swarm
        self.grid = grid
        self.subscribed: dict[int, Any] = {}  # tile -> subscriber
        self.wanted: dict[int, set[int]] = {}  # hosted robot -> its tiles
        self.idle: dict[int, int] = {}  # tile -> steps nobody wanted it

    def _selector(self, tile: int) -> str:
        return protocol.tile_selector(self.swarm, self.grid.split(tile))

    def want(self, rid: int, tiles: set[int]) -> list[int]:
        """Robot rid needs these tiles: subscribe to the ones not heard yet (returned)."""
        self.wanted[rid] = tiles
        new = [t for t in sorted(tiles) if t not in self.subscribed]
        for t in new:
            self.subscribed[t] = self.bus.subscribe(self._selector(t), remote_only=True)
        for t in tiles:
            self.idle.pop(t, None)
        return new

    def ask(self, tiles: Iterable[int]) -> None:
        """Ask for the latest samples published in these (just subscribed) tiles: the
        replies join the bus's events as samples (``Bus.ask``). A sample published before
        the subscription reached the router comes in a reply, one published after it by
        the subscription: the subscription is declared before the query, on the same
        session, so the router has it by the time any process answers."""
        self.bus.ask([self._selector(t) for t in tiles], QUERY_TIMEOUT, remote_only=True)

    def prune(self) -> None:
        """One step passed: undeclare the tiles nobody has wanted for IDLE_STEPS steps."""
        needed = set().union(*self.wanted.values()) if self.wanted else set()
        for t in list(self.subscribed):
            if t in needed:
                continue
            self.idle[t] = self.idle.get(t, 0) + 1
            if self.idle[t] > IDLE_STEPS:
                self.bus.undeclare(self.subscribed.pop(t))
                del self.idle[t]
