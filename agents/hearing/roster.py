"""A step's roster: who is in the swarm and in which tile, as the simulator says it."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

from agents.net import protocol


@dataclass(frozen=True)
class Roster:
    """Who is in the swarm at one step, from that step's ``sim/world`` message: the
    robots (in the simulator's order) and the tile of each one's position."""

    k: int
    ids: list[int]
    tiles: list[int]
    order: dict[int, int] = field(default_factory=dict)  # id -> index in ids
    by_tile: dict[int, list[int]] = field(default_factory=dict)  # tile -> ids, in order

    @classmethod
    def of(cls, k: int, ids: Sequence[int], tiles: Sequence[int]) -> Roster:
        if len(ids) != len(tiles):
            raise protocol.ProtocolError("schema", "world: ids and tiles differ in length")
        by_tile: dict[int, list[int]] = {}
        for rid, tile in zip(ids, tiles, strict=True):
            by_tile.setdefault(tile, []).append(rid)
        return cls(k, list(ids), list(tiles), {rid: n for n, rid in enumerate(ids)}, by_tile)

    def in_tiles(self, tiles: Iterable[int]) -> list[int]:
        """The roster's robots in these tiles, in its order."""
        found = [rid for t in tiles for rid in self.by_tile.get(t, ())]
        return sorted(found, key=self.order.__getitem__)
