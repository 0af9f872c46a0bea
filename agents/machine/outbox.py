"""What the hosted robots of one process want and send, gathered per round: the tiles a
robot hears from now on (``Want``) and the samples of the round (``Outbox``), which the
agent process sends together and answers other processes' gets from."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from agents.arrays import FloatArray
from agents.geometry.tiles import TileGrid
from agents.net import protocol

Tile = tuple[int, int]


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
    one's key; centroids under the process's own key (``protocol.process_key``), which
    the processes hosting their neighbours hear. The latest sample of each robot and
    kind is kept to answer other processes' gets for a tile or for this process's
    centroids."""

    def __init__(self, swarm: str, grid: TileGrid, process: str) -> None:
        """``process``: the ``<pid>-<nonce>-<host>`` of this process's tokens."""
        self.swarm = swarm
        self.grid = grid
        self.process = process
        #: the messages of this round, by (kind, tile or None)
        self.messages: dict[tuple[str, Tile | None], list[dict[str, Any]]] = {}
        #: (robot, kind) -> (tile or None, key, payload), read by zenoh's thread (``answer``)
        self.latest: dict[tuple[int, str], tuple[Tile | None, str, bytes]] = {}
        self.last_plans: dict[int, dict[str, Any]] = {}  # robot -> its latest plan

    def plan(self, msg: dict[str, Any]) -> None:
        """A robot's plan, under no tile."""
        self.last_plans[msg["id"]] = msg
        self.messages.setdefault(("plan", None), []).append(msg)

    def centroid(self, msg: dict[str, Any]) -> None:
        """A robot's centroid, under the process's key (kept alone, to answer a get)."""
        key = protocol.process_key(self.swarm, msg["id"], self.process)
        self.latest[(msg["id"], "centroid")] = (None, key, protocol.pack(msg))
        self.messages.setdefault(("centroid", None), []).append(msg)

    def in_tile(self, kind: str, position: FloatArray, msg: dict[str, Any]) -> None:
        """A position, under the tile of the robot's position [m]."""
        tile = self.grid.xy(position)
        key = protocol.tile_key(self.swarm, msg["id"], tile, kind)
        self.latest[(msg["id"], kind)] = (tile, key, protocol.pack(msg))
        self.messages.setdefault((kind, tile), []).append(msg)

    def drain(self) -> Iterator[tuple[str, bytes]]:
        """The round's samples (key, payload), once."""
        for (kind, tile), msgs in self.messages.items():
            for first, payload in protocol.batches(msgs):
                if kind == "centroid":
                    key = protocol.process_key(self.swarm, first, self.process)
                elif tile is None:
                    key = protocol.key(self.swarm, "agent", first, kind)
                else:
                    key = protocol.tile_key(self.swarm, first, tile, kind)
                yield key, payload
        self.messages.clear()

    def latest_samples(self) -> list[tuple[str, bytes]]:
        """Every robot's latest position, centroid and plan, one sample each (key,
        payload): what goes out again after a reconnect."""
        plans = [
            (protocol.key(self.swarm, "agent", rid, "plan"), protocol.pack(msg))
            for rid, msg in self.last_plans.items()
        ]
        return [(key, data) for _, key, data in list(self.latest.values())] + plans

    def answer(self, selector: str) -> list[tuple[str, bytes]]:
        """Another process asks for a tile, or for this process's centroids: the latest
        samples that match (runs on zenoh's thread: reads only). Every process is asked
        for every tile a view gains, so the usual selector, a tile's
        (``protocol.tile_selector``), is looked up by its tile."""
        tile = protocol.selector_tile(self.swarm, selector)
        if tile is not None:
            return [(key, data) for t, key, data in list(self.latest.values()) if t == tile]
        return [
            (key, data)
            for _, key, data in list(self.latest.values())
            if protocol.key_matches(selector, key)
        ]
