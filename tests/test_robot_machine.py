"""The robots' phases without I/O (agents/node/robot.py): fed the samples an agent
process would receive, through its real receiver, and the time, they publish what the
in-process runner computes, to the bit, and never touch a bus."""

from __future__ import annotations

from typing import Any

import numpy as np

from agents.controllers import RobotView, make_controller
from agents.node import protocol
from agents.node.bus import Event
from agents.node.heard import Heard
from agents.node.receive import Receiver
from agents.node.robot import Robots
from agents.node.setup import setup_from_message
from sim.local import measure
from sim.scenario import load_scenario
from sim.simulator import scenario_message

SWARM = "default"
HOSTED = [0, 1, 2]  # one process hosting three robots: alone in the world


def _put(receiver: Receiver, key: tuple[Any, ...], payload: bytes) -> None:
    receiver.handle(Event("put", protocol.key(SWARM, *key), payload, 0))


def _sent(robots: Robots, receiver: Receiver) -> dict[str, list[dict[str, Any]]]:
    """The outbox's samples of one round, decoded, by kind. Those published in a tile
    come back to the process, as Zenoh delivers a session's own samples to its own
    subscribers (a robot's view holds its own tile); plans are subscribed to by nobody."""
    out: dict[str, list[dict[str, Any]]] = {}
    for key, payload in robots.outbox.drain():
        kind = key.rsplit("/", 1)[1]
        first = int(key.split("/")[3])
        out.setdefault(kind, []).extend(protocol.unpack_batch(payload, first))
        if "/tile/" in key:
            receiver.handle(Event("put", key, payload, 0))
    return out


def test_the_phases_publish_the_in_process_plans_from_what_came_alone() -> None:
    """Step 0 of three robots alone in the world, hosted by one process: the roster and
    their poses go in, through the receiver, and so do the samples the process hears of
    its own; their positions, centroids and plans come out of the outbox,
    each plan the very one the controller makes on the in-process cells and centroids;
    and the robots wanted tiles (subscriptions are the process's to make)."""
    sc = load_scenario("paper-uniform-20")
    setup = setup_from_message(protocol.decode("scenario", scenario_message(sc, SWARM, 2.0)))
    heard = Heard(stale_limit=setup.stale_limit)
    robots = Robots(setup, heard, HOSTED, SWARM)
    receiver = Receiver(SWARM, setup, heard, HOSTED, robots, lambda _: None)
    assert {w.rid for w in robots.wants} == set(HOSTED)  # the first views, before step 0
    robots.wants.clear()
    positions = np.asarray(sc.positions, dtype=float)[HOSTED]
    tiles = setup.grid.indices(positions)
    _put(receiver, ("sim", "world"), protocol.encode("world", 0, 0.0, ids=HOSTED, tiles=tiles))
    poses = [
        protocol.message("pose", 0, 0.0, id=rid, p=p.tolist())
        for rid, p in zip(HOSTED, positions, strict=True)
    ]
    for first, payload in protocol.batches(poses):
        _put(receiver, ("robot", first, "pose"), payload)

    sent: dict[str, list[dict[str, Any]]] = {}
    for _ in range(10):  # rounds, until nothing is due
        busy = robots.round(now=0.0)
        for kind, msgs in _sent(robots, receiver).items():
            sent.setdefault(kind, []).extend(msgs)
        if not busy:
            break
    assert sorted(m["id"] for m in sent["position"]) == HOSTED
    assert sorted(m["id"] for m in sent["centroid"]) == HOSTED
    assert sorted(m["id"] for m in sent["plan"]) == HOSTED

    cells, metrics = measure(sc, HOSTED, positions)
    views = [
        RobotView(rid, positions[i], metrics[i].centroid, None) for i, rid in enumerate(HOSTED)
    ]
    for msg in sent["centroid"]:
        i = HOSTED.index(msg["id"])
        assert np.array_equal(msg["c"], metrics[i].centroid) and msg["exact"]
        assert tuple(msg["neighbours"]) == cells[i].neighbours
    for msg in sent["plan"]:
        i = HOSTED.index(msg["id"])
        nbrs = [views[HOSTED.index(j)] for j in cells[i].neighbours]
        expected = make_controller(sc.params, sc.region).step(views[i], nbrs)
        assert np.array_equal(np.array(msg["u"]), expected.plan)
    assert {w.rid for w in robots.wants} == set(HOSTED)  # their next steps' tiles
    assert dict(heard.dropped) == {}
