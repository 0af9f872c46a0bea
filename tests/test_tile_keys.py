"""Tile keys and selectors (agents.net.protocol): a process answers a get for a tile by
the tile its selector names, so that name must be exactly the tile's keys."""

from __future__ import annotations

from agents.net import protocol

SWARM = "tiles"


def test_a_tile_selector_names_its_tile_and_matches_its_keys() -> None:
    for tile in [(0, 0), (3, 7), (15, 2)]:
        selector = protocol.tile_selector(SWARM, tile)
        assert protocol.selector_tile(SWARM, selector) == tile
        for kind in ("position", "centroid"):
            assert protocol.key_matches(selector, protocol.tile_key(SWARM, 4, tile, kind))
            other = (tile[0] + 1, tile[1])
            assert not protocol.key_matches(selector, protocol.tile_key(SWARM, 4, other, kind))


def test_other_selectors_name_no_tile() -> None:
    for selector in [
        protocol.key(SWARM, "agent", "**"),
        protocol.key(SWARM, "agent", "3", "tile", 1, 2, "*"),  # one robot's, not the tile's
        protocol.key(SWARM, "agent", "*", "tile", "x", 2, "*"),
        protocol.key(SWARM, "agent", "*", "tile", "+1", 2, "*"),  # int() reads it; not ours
        protocol.key(SWARM, "agent", "*", "tile", 1, 2, "position"),
        protocol.key("another", "agent", "*", "tile", 1, 2, "*"),
    ]:
        assert protocol.selector_tile(SWARM, selector) is None, selector
