"""The robots' phases without I/O (agents/machine/robot.py): fed the samples an agent
process would receive, through its real receiver, and the time, they publish what the
in-process runner computes, to the bit, and never touch a bus."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from agents.control.controllers import RobotView, make_controller
from agents.control.problem import shift_and_pad
from agents.hearing.heard import Heard
from agents.hearing.receive import Receiver
from agents.hearing.setup import SwarmSetup, setup_from_message
from agents.machine.robot import Robots
from agents.net import protocol
from agents.net.bus import Event
from sim.node.simulator import scenario_message
from sim.world.local import measure, run_local
from sim.world.scenario import load_scenario, scenario_from_table

SWARM = "default"


def _process_name(hosted: list[int]) -> str:
    """The ``<pid>-<nonce>-<host>`` of the process hosting ``hosted``, as its tokens'."""
    return f"{hosted[0]}-1-test"


HOSTED = [0, 1, 2]  # one process hosting three robots: alone in the world


def _put(receiver: Receiver, key: tuple[Any, ...], payload: bytes) -> None:
    receiver.handle(Event("put", protocol.key(SWARM, *key), payload, 0))


def _sent(robots: Robots, receiver: Receiver) -> dict[str, list[dict[str, Any]]]:
    """The outbox's samples of one round, decoded, by kind. None comes back to the
    process: its subscriptions hear other sessions only, so its robots know each other's
    positions and centroids from memory alone."""
    out: dict[str, list[dict[str, Any]]] = {}
    for key, payload in robots.outbox.drain():
        kind = key.rsplit("/", 1)[1]
        first = int(key.split("/")[3])
        out.setdefault(kind, []).extend(protocol.unpack_batch(payload, first))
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
    robots = Robots(setup, heard, HOSTED, SWARM, _process_name(HOSTED))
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


SIM = "1-abc-host"  # the simulator's nonce: only its closes are obeyed


def _process(table: dict[str, Any], hosted: list[int]) -> tuple[Robots, Receiver, SwarmSetup]:
    """An agent process without I/O that hosts ``hosted``, with the scenario of ``table``
    from the simulator SIM, whose token it has seen."""
    sc = scenario_from_table(table, "two.toml")
    message = scenario_message(sc, SWARM, 2.0, sim=SIM)
    setup = setup_from_message(protocol.decode("scenario", message))
    heard = Heard(stale_limit=setup.stale_limit)
    robots = Robots(setup, heard, hosted, SWARM, _process_name(hosted))
    receiver = Receiver(SWARM, setup, heard, hosted, robots, lambda _: None)
    receiver.handle(Event("alive", protocol.key(SWARM, "alive", "sim", SIM), b"", 0))
    return robots, receiver, setup


def _step_zero(receiver: Receiver, setup: SwarmSetup, positions: np.ndarray, hosted: int) -> None:
    """The roster of step 0 of robots 0 and 1 at ``positions`` and robot ``hosted``'s pose."""
    world = {"ids": [0, 1], "tiles": setup.grid.indices(positions), "sim": SIM}
    _put(receiver, ("sim", "world"), protocol.encode("world", 0, 0.0, **world))
    pose = protocol.message("pose", 0, 0.0, id=hosted, p=positions[hosted].tolist(), sim=SIM)
    for first, payload in protocol.batches([pose]):
        _put(receiver, ("robot", first, "pose"), payload)


def _plan_in(samples: list[tuple[str, bytes]], rid: int) -> np.ndarray | None:
    """Robot rid's plan (N,2) [m/s] among a process's samples, if it is there."""
    for key, payload in samples:
        if key.endswith("/plan"):
            return np.array(protocol.unpack_batch(payload, rid)[0]["u"])
    return None


def _deliver(receiver: Receiver, samples: list[tuple[str, bytes]], kinds: set[str]) -> None:
    """The samples published in tiles, or under a process's centroid key, whose kind is
    in ``kinds`` reach ``receiver``."""
    for key, payload in samples:
        if ("/tile/" in key or "/process/" in key) and key.rsplit("/", 1)[1] in kinds:
            receiver.handle(Event("put", key, payload, 0))


@pytest.mark.parametrize("missed", ["position", "centroid"])
def test_a_robot_not_heard_in_time_is_kept_apart_from(missed: str) -> None:
    """Two robots of 3 cm, 6.2 cm apart, both drawn to the point between them, each in
    its own process. Robot 1 has robot 0's position and centroid in time; robot 0 misses
    robot 1's ``missed``: its position comes only after robot 0's cut, the step closed in
    part (a healed partition: robot 1 is in no robot 0's cell), or its centroid never
    comes, the step closed for good (robot 1 is a neighbour without a centroid). The
    moves they make in the update keep their centres 2 r apart at every dt step."""
    radius = 0.03
    positions = np.array([[0.5, 0.5], [0.562, 0.5]])
    table = {
        "region": {"box": [0.0, 0.0, 1.0, 1.0]},
        "density": {"kind": "gaussian", "center": [0.531, 0.5], "std": 0.02},
        "robots": {"radius": radius, "positions": positions.tolist()},
    }
    robots_a, receiver_a, setup = _process(table, [0])
    robots_b, receiver_b, _ = _process(table, [1])
    _step_zero(receiver_a, setup, positions, 0)
    _step_zero(receiver_b, setup, positions, 1)
    robots_b.round(now=0.0)  # robot 1's position; it waits for robot 0's
    sent_b = list(robots_b.outbox.drain())
    if missed == "position":  # robot 0 waits for no position now
        close = {"due": [0, 1]}
    else:
        _deliver(receiver_a, sent_b, {"position"})
        close = {}  # nor for any centroid
    _put(
        receiver_a,
        ("sim", "control"),
        protocol.encode("control", 0, 0.0, cmd="close", sim=SIM, **close),
    )
    robots_a.round(now=0.0)  # robot 0: its position, its cell, its centroid
    sent_a = list(robots_a.outbox.drain())
    assert robots_a.robots[0].neighbours == (() if missed == "position" else (1,))
    _deliver(receiver_b, sent_a, {"position", "centroid"})
    while robots_b.round(now=0.0):  # robot 1: its cell with robot 0 in it, its plan
        sent_b += list(robots_b.outbox.drain())
    sent_b += list(robots_b.outbox.drain())
    _deliver(receiver_a, sent_b, {"position"})  # late for robot 0's cut, or already in
    while robots_a.round(now=0.0):
        sent_a += list(robots_a.outbox.drain())
    sent_a += list(robots_a.outbox.drain())
    plan_a, plan_b = _plan_in(sent_a, 0), _plan_in(sent_b, 1)
    assert plan_a is not None and plan_b is not None
    plans = [plan_a, plan_b]
    m, dt = setup.params.update_every, setup.params.dt
    paths = [positions[i] + dt * np.cumsum(plan[:m], axis=0) for i, plan in enumerate(plans)]
    gaps = np.hypot(*(paths[0] - paths[1]).T)
    assert gaps.min() >= 2 * radius * (1 - 1e-9), gaps


#: three robots drawn to (0.8, 0.8) with a compatibility constant small enough that
#: |p - phat|_inf <= delta = h_c^2 kappa = 4 mm binds at step 1
C3_TABLE: dict[str, Any] = {
    "region": {"box": [0.0, 0.0, 1.0, 1.0]},
    "density": {"kind": "gaussian", "center": [0.8, 0.8], "k": 1.0},
    "robots": {"positions": [[0.2, 0.3], [0.5, 0.6], [0.7, 0.2]]},
    "controller": {"kind": "drhcc", "xi": 10.0, "kappa": 10.0, "u_max": 2.0},
    "timing": {"dt": 0.01, "horizon": 10, "update_every": 2, "duration": 0.04},
}


def _networked_step(
    processes: list[tuple[Robots, Receiver]], setup: SwarmSetup, k: int, positions: np.ndarray
) -> dict[int, np.ndarray]:
    """Step k of the robots 0..n-1 at ``positions``, robot i hosted alone by process i:
    the step's roster and each robot's pose go in; what each process publishes in a
    tile reaches every process (its own included), as the router would deliver it to
    the subscribers of that tile; the plans, which go to the simulator alone, come out
    by robot."""
    ids = list(range(len(positions)))
    world = protocol.encode("world", k, 0.0, ids=ids, tiles=setup.grid.indices(positions))
    plans: dict[int, np.ndarray] = {}
    for rid, (_, receiver) in enumerate(processes):
        _put(receiver, ("sim", "world"), world)
        pose = protocol.message("pose", k, 0.0, id=rid, p=positions[rid].tolist())
        for first, payload in protocol.batches([pose]):
            _put(receiver, ("robot", first, "pose"), payload)
    for _ in range(50):  # rounds, until nobody is due and nothing is on its way
        busy, sent = False, []
        for robots, _ in processes:
            busy |= robots.round(now=0.0)
            sent += list(robots.outbox.drain())
        for key, payload in sent:
            if "/tile/" in key or "/process/" in key:
                for _, receiver in processes:
                    receiver.handle(Event("put", key, payload, 0))
            elif key.endswith("/plan"):
                first = int(key.split("/")[3])
                for msg in protocol.unpack_batch(payload, first):
                    plans[msg["id"]] = np.array(msg["u"])
        if not busy and not sent:
            break
    return plans


def test_step_one_plans_with_the_previous_plans_that_came_over_the_network() -> None:
    """Two steps of three robots, each hosted by its own process, whose plans of step 0
    reach the others only riding on their positions of step 1 (C3: a neighbour's
    estimated trajectory is its previous plan shifted and padded; a robot's own previous
    plan bounds its new one, |p - phat|_inf <= delta). Each plan of step 1 is, to the
    bit, the in-process runner's; it keeps the compatibility bound, and it is neither
    the plan made without the neighbours' previous plans nor without its own (so the
    data of step 0 made the difference)."""
    sc = scenario_from_table(C3_TABLE, "c3.toml")
    records: list[Any] = []
    run_local(sc, records.append)
    assert len(records) >= 2 and records[1].k == 1
    setup = setup_from_message(protocol.decode("scenario", scenario_message(sc, SWARM, 2.0)))
    processes = []
    for rid in sc.ids:
        heard = Heard(stale_limit=setup.stale_limit)
        robots = Robots(setup, heard, [rid], SWARM, _process_name([rid]))
        processes.append((robots, Receiver(SWARM, setup, heard, [rid], robots, lambda _: None)))

    for k in (0, 1):
        rec = records[k]
        plans = _networked_step(processes, setup, k, rec.positions)
        assert sorted(plans) == list(sc.ids)
        for i, rid in enumerate(rec.ids):
            assert np.array_equal(plans[rid], rec.plans[i]), (k, rid)

    params, (r0, r1) = sc.params, records[:2]
    m, n, dt = params.update_every, params.horizon, params.dt
    for i, rid in enumerate(r1.ids):
        own_estimate = r1.positions[i] + dt * np.cumsum(shift_and_pad(r0.plans[i], m, n), axis=0)
        path = r1.positions[i] + dt * np.cumsum(r1.plans[i], axis=0)
        gap = np.abs(path - own_estimate).max()
        assert params.delta * 0.99 <= gap <= params.delta * (1 + 1e-6)  # it binds

        def view(row: int, plan: np.ndarray | None) -> RobotView:
            return RobotView(r1.ids[row], r1.positions[row], r1.centroids[row], plan)

        rows = [r1.ids.index(j) for j in r1.neighbours[i]]
        blind = make_controller(params, sc.region).step(
            view(i, r0.plans[i]), [view(row, None) for row in rows]
        )
        amnesiac = make_controller(params, sc.region).step(
            view(i, None), [view(row, r0.plans[row]) for row in rows]
        )
        assert np.abs(blind.plan - r1.plans[i]).max() > 1e-3, rid
        assert np.abs(amnesiac.plan - r1.plans[i]).max() > 1e-3, rid


def test_a_robot_waits_for_a_new_neighbours_centroid_however_long_it_was_in_view() -> None:
    """Centroids are heard only from neighbours' processes (agents/hearing/sources.py):
    robot 1, long in robot 0's view but its neighbour last 20 steps ago, becomes its
    neighbour again at step 30. Robot 0 waits for its centroid of step 30 (its old one
    says nothing of whether the new one will come), and writes it off only once nothing
    came for the staleness limit since it became a neighbour."""
    from agents.machine.hosted import Robot
    from agents.machine.waits import centroids_awaited

    sc = load_scenario("paper-uniform-20")
    heard = Heard(stale_limit=3)
    heard.remember(heard.latest_cen, 1, 10, np.zeros(2))  # heard while a neighbour, then not
    robot = Robot(0, make_controller(sc.params, sc.region), k=30, neighbours=(1,))
    robot.in_view = {1: 0}
    robot.neighbour_since = {1: 30}
    assert centroids_awaited(heard, robot) == [1]
    robot.k = 30 + heard.stale_limit + 1  # still nothing of it since it became one
    assert centroids_awaited(heard, robot) == []
