"""A stranger on the router: what the simulator and the agents check against what they
know (agents/net/trust.py, sim/world/truth.py), and degenerate geometry without warnings."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from agents.control.params import ControllerParams
from agents.geometry.density import density_from_table
from agents.geometry.tessellation import tessellate
from agents.geometry.tiles import TileGrid
from agents.geometry.voronoi import all_cell_metrics, all_cells, cell_metrics, voronoi_cell
from agents.hearing.heard import Heard
from agents.hearing.receive import Receiver, decode_pending
from agents.hearing.setup import setup_from_message
from agents.machine.robot import Robots
from agents.net import protocol, trust
from agents.net.bus import Bus, Event, make_config
from sim.launch.launcher import STOP_GRACE, free_port, make_simulator
from sim.node.config import SimConfig
from sim.node.simulator import open_recorder, scenario_message, stop_message
from sim.record.outputs import write_report
from sim.record.recording import read_messages
from sim.record.replay import load_recording
from sim.world.local import run_local
from sim.world.lockstep import Lockstep
from sim.world.scenario import load_scenario
from sim.world.truth import Truth
from tests.problems import unit_square
from tests.processes import pid_gone, start_run

SCENARIO, DURATION = "triangle-uniform-10", "0.15"
SWARM = "default"
STRANGER = 99  # an id no world has


# -- (1) a real swarm with a stranger on its router ------------------------------------------


class Stranger:
    """A client of the swarm's router that forges well-formed messages, as anyone who
    reaches the router can: for every step it hears of (``sim/world``), and right after
    every genuine position and centroid of a victim (so that its lie reaches the agents
    while they still cut their cells). ``sent``: what it published, by the reason it must
    be dropped for."""

    def __init__(self, endpoint: str) -> None:
        self.bus = Bus(make_config("client", connect=[endpoint]))
        prefix = protocol.key(SWARM)
        for key in ("sim/world", "sim/control", "agent/*/tile/**", "agent/*/process/**"):
            self.bus.subscribe(f"{prefix}/{key}", remote_only=True)
        raw = self.bus.fetch(f"{prefix}/sim/scenario", 60.0)
        assert raw is not None, "no scenario served"
        scenario = protocol.decode("scenario", raw)
        self.grid = TileGrid.from_dict(scenario["tiles"])
        self.params = ControllerParams.from_mapping(scenario["params"])
        self.victims = set(scenario["ids"][::3])
        self.sent: dict[str, int] = {}
        self.token: Any = None

    def put(self, reason: str, key: str, payload: bytes) -> None:
        self.bus.put(key, payload)
        self.sent[reason] = self.sent.get(reason, 0) + 1

    def far(self, tile: int) -> list[float]:
        """A point 1 km off S, in another tile than ``tile`` (S's box's corner tiles)."""
        return [1e3, 1e3] if tile != self.grid.index([1e3, 1e3]) else [-1e3, 1e3]

    def forge(self, k: int, ids: list[int], tiles: list[int]) -> None:
        """Forgeries of step k, each published under the victim's own tile (so the agents
        that hear the victim hear them too), and the forged controls."""
        t, horizon = k * self.params.h_c, self.params.horizon
        for rid, tile in zip(ids, tiles, strict=True):
            if rid not in self.victims:
                continue
            far, xy = self.far(tile), self.grid.split(tile)
            self.put(
                "wrong_step",
                protocol.tile_key(SWARM, rid, xy, "position"),
                protocol.encode("position", k + 5, t, id=rid, p=far),
            )
            self.put(
                "not_member",
                protocol.tile_key(SWARM, STRANGER, xy, "position"),
                protocol.encode("position", k, t, id=STRANGER, p=far),
            )
            plan = {"u": [[10 * self.params.u_max, 0.0]] * horizon, "fallback": False}
            self.put(
                "infeasible_plan",
                protocol.key(SWARM, "agent", rid, "plan"),
                protocol.encode(
                    "plan", k, t, id=rid, **plan, cost=0.0, status="ok", dropped=0, compute=0.0
                ),
            )
        control = protocol.key(SWARM, "sim", "control")
        if k == 2:  # a simulator's token that comes and goes must not end the agents
            self.token = self.bus.token(protocol.key(SWARM, "alive", "sim", "1-2-stranger"))
            forged = msgpack.packb({"v": 1, "k": 0, "t": 0.0, "cmd": "stop"})
            self.put("forged_control", control, forged)  # the measured one
        if k == 4:
            self.bus.undeclare(self.token)
            self.put("forged_control", control, stop_message("1-2-stranger", k, t))

    def echo(self, key: str, payload: bytes) -> None:
        """A victim's genuine position or centroid: the same, 1 km off, right after it,
        under the same key (a position's tile, a centroid's process)."""
        kind, key_id = protocol.parse_key(SWARM, key) or ("", None)
        if key_id is None or kind not in ("position", "centroid"):
            return
        process = protocol.key_process(key)  # a centroid's, else a position's tile
        xy = (0, 0) if process is not None else (int(key.split("/")[-3]), int(key.split("/")[-2]))
        for msg in protocol.decode_batch(kind, payload, key_id):  # a process's batch
            rid = msg["id"]
            if rid not in self.victims:
                continue
            k, t = msg.pop("k"), msg.pop("t")
            del msg["v"]
            tile = self.grid.index(msg["p"] if kind == "position" else msg["c"])
            lie = {"p": self.far(tile)} if kind == "position" else {"c": self.far(tile)}
            reason = "wrong_position" if kind == "position" else "wrong_centroid"
            lie_key = (
                protocol.tile_key(SWARM, rid, xy, kind)
                if process is None
                else protocol.process_key(SWARM, rid, process)
            )
            self.put(reason, lie_key, protocol.encode(kind, k, t, **{**msg, **lie}))

    def run(self) -> float:
        """Forge until the simulator's own stop; returns when that came (monotonic [s])."""
        import time

        while (ev := self.bus.next_event(120.0)) is not None:
            if ev.key.endswith("/sim/world"):
                world = protocol.decode("world", ev.payload)
                self.forge(world["k"], world["ids"], world["tiles"])
            elif ev.key.endswith("/sim/control"):  # the simulator's (its own come back
                # to nobody but others): its stop ends the run, a close only a step
                if protocol.decode("control", ev.payload)["cmd"] == "stop":
                    return time.monotonic()
            else:
                self.echo(ev.key, ev.payload)
        raise AssertionError("the run never said stop")


def test_a_stranger_changes_nothing_and_is_counted(tmp_path: Path) -> None:
    """A stranger publishes, for every step, positions 1 km off, positions of a future
    step, positions of a robot that is not in the world, centroids 1 km off claimed exact
    and plans beyond the input box; two forged stops and a simulator token that comes and
    goes. The run ends with summary.json, finite metrics, every forgery counted under its
    reason, the trajectory of the in-process run to the bit (the agents drop what
    contradicts their world, the simulator what contradicts the truth) and no robot
    leaving before the simulator's own stop, on which every agent leaves at once."""
    import time

    port = free_port()
    proc = start_run(
        *(SCENARIO, "--out", str(tmp_path), "--port", str(port)),
        *("--duration", DURATION, "--max-processes", "2"),
    )
    stranger = None
    try:
        assert proc.stderr is not None
        line = proc.stderr.readline()
        assert "agent processes, pids" in line, line
        pids = [int(p) for p in line.split("pids")[1].split()]
        stranger = Stranger(f"tcp/127.0.0.1:{port}")
        stopped = stranger.run()
        assert all(pid_gone(pid, STOP_GRACE - 2.0) for pid in pids), "an agent ignored the stop"
        assert time.monotonic() - stopped < STOP_GRACE
        out, err = proc.communicate(timeout=120)
        assert proc.returncode == 0, err
    finally:
        if stranger is not None:
            stranger.bus.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    summary = json.loads((tmp_path / "summary.json").read_text())
    kinds = {"wrong_step", "not_member", "wrong_position", "wrong_centroid", "infeasible_plan"}
    kinds.add("forged_control")
    assert set(stranger.sent) == kinds and kinds <= set(trust.REASONS)  # every kind forged
    for reason in stranger.sent:
        assert summary["dropped"].get(reason, 0) >= 1, (reason, summary["dropped"])
    assert summary["dropped"].get("agents", 0) >= 1  # they dropped what reached them
    assert summary["removed"] == [] and summary["missed"] == 0 and summary["exact"] is True
    assert all(math.isfinite(x) for x in summary["residual"] + summary["J"])
    assert all(h is None or math.isfinite(h) for h in summary["H_star"])
    alone = run_local(load_scenario(SCENARIO, duration=float(DURATION)))
    replayed, info = load_recording(tmp_path / "run.mcap")
    assert info.complete and len(replayed.steps) == len(alone.steps)
    differ = [
        net.k
        for net, local in zip(replayed.steps, alone.steps, strict=True)
        if not np.array_equal(net.positions, local.positions)
    ]
    assert differ == [], f"the stranger changed steps {differ}"


# -- (2) the checks, one by one ---------------------------------------------------------------


def _truth() -> tuple[Truth, Any]:
    """The truth of a 6-robot uniform square at step 3 (steps 0-3 posed, cells cut)."""
    sc = load_scenario("paper-uniform-20")
    truth = Truth.of(sc, stale_limit=2)
    ids = list(range(6))
    positions = np.random.default_rng(1).uniform(0.1, 0.9, (6, 2))
    for k in range(4):
        truth.pose(k, ids, positions)
    cells = tessellate(sc.region, ids, positions)
    truth.cut(cells)
    return truth, sc


def _reason(call: Any, *args: Any) -> str:
    with pytest.raises(protocol.ProtocolError) as err:
        call(*args)
    return err.value.reason


def test_positions_are_checked_against_the_truth() -> None:
    truth, _ = _truth()
    p = np.array(truth.true_position(2, 3))
    good = {"k": 3, "p": p.tolist()}
    truth.vet_position(2, good)
    truth.vet_position(2, {**good, "k": 1})  # late, as the staleness rule allows
    assert _reason(truth.vet_position, 2, {**good, "p": (p + 1e-6).tolist()}) == "wrong_position"
    assert _reason(truth.vet_position, 2, {**good, "k": 4}) == "wrong_step"  # not posed yet
    assert _reason(truth.vet_position, 2, {**good, "k": 0}) == "wrong_step"  # too old
    assert _reason(truth.vet_position, STRANGER, good) == "not_member"
    carried = {**good, "u": [[0.0, 0.0]] * 10, "uk": 2}
    truth.vet_position(2, carried)
    assert _reason(truth.vet_position, 2, {**carried, "uk": 3}) == "wrong_step"
    assert _reason(truth.vet_position, 2, {**carried, "u": [[0.0, 0.0]] * 9}) == "infeasible_plan"


def test_centroids_stand_for_the_truth_only_when_consistent() -> None:
    truth, sc = _truth()
    assert truth.cells is not None
    row = 4
    cell = truth.cells.exact(row)
    met = cell_metrics(cell, sc.density)
    genuine = {
        "k": 3,
        "c": met.centroid.tolist(),
        "neighbours": list(cell.neighbours),
        "mass": met.mass,
        "cost": met.cost,
        "exact": True,
    }
    assert truth.vet_centroid(row, genuine) is True
    assert truth.vet_centroid(row, {**genuine, "exact": False}) is False  # plausible, not used
    assert truth.vet_centroid(row, {**genuine, "k": 2}) is False  # late: not this step's
    other = truth.cells.exact(0)
    lies = [
        {"c": [1000.0, 1000.0]},  # outside S
        {"c": cell_metrics(other, sc.density).centroid.tolist()},  # in S, not in its cell
        {"c": truth.true_position(row, 3), "neighbours": [0]},  # not the sim's neighbours
        {"mass": -1.0},
        {"mass": 2.0 * truth.total_mass},
        {"cost": -1e-3},
        {"cost": 1e300},
    ]
    for lie in lies:
        assert _reason(truth.vet_centroid, row, {**genuine, **lie}) == "wrong_centroid", lie
    assert _reason(truth.vet_centroid, STRANGER, genuine) == "not_member"
    assert _reason(truth.vet_centroid, row, {**genuine, "k": 9}) == "wrong_step"


def test_plans_must_be_feasible() -> None:
    truth, sc = _truth()
    u_max, horizon = sc.params.u_max, sc.params.horizon
    plan = {"k": 3, "u": [[u_max, -u_max]] * horizon, "cost": 1.0}
    truth.vet_plan(1, plan)
    truth.vet_plan(1, {**plan, "cost": None})
    bad: list[dict[str, Any]] = [
        {"u": [[u_max * 1.01, 0.0]] * horizon},
        {"u": [[0.0, 0.0]] * (horizon + 1)},
        {"cost": -1.0},
        {"cost": 1e301},
    ]
    for change in bad:
        assert _reason(truth.vet_plan, 1, {**plan, **change}) == "infeasible_plan", change
    assert _reason(truth.vet_plan, 1, {**plan, "k": 5}) == "wrong_step"
    lqr = ControllerParams(kind="lqr", u_max=u_max, dt=0.01)
    assert trust.input_bound(lqr, sc.region) == pytest.approx(sc.region.diameter / 0.01)


@pytest.mark.parametrize("kind", ["drhcc", "lqr", "lloyd"])
def test_with_bodies_every_accepted_plan_is_within_u_max(kind: str) -> None:
    """With bodies the simulator and the agents take no plan beyond u_max, whatever the
    controller (an lqr plan up to diam(S) / dt would break the bodies' margin): one just
    above it is dropped as infeasible_plan, one at it is taken."""
    truth, sc = _truth()
    params = replace(sc.params, kind=kind, radius=0.01, safety="bvc")
    truth.bound = trust.input_bound(params, sc.region)
    u_max, horizon = params.u_max, params.horizon
    plan = {"k": 3, "u": [[u_max, -u_max]] * horizon, "cost": 1.0}
    truth.vet_plan(1, plan)
    fast = {**plan, "u": [[u_max * 1.001, 0.0]] * horizon}
    assert _reason(truth.vet_plan, 1, fast) == "infeasible_plan"


def test_a_control_counts_only_from_the_simulator_joined() -> None:
    sim = "41-7-host"
    ok = {"k": 10, "cmd": "stop", "sim": sim}
    check = trust.check_control
    check(ok, sim, {sim}, newest=10, stale_limit=3)
    check({**ok, "k": 11}, sim, {sim}, newest=10, stale_limit=3)  # interrupted before posing
    check({**ok, "k": 50}, sim, {sim}, newest=-1, stale_limit=3)  # before any step heard
    forged = [
        ({"k": 10, "cmd": "stop"}, sim, {sim}, 10),  # the measured forgery: no sim at all
        ({**ok, "sim": "1-2-stranger"}, sim, {sim, "1-2-stranger"}, 10),  # not the scenario's
        (ok, sim, set(), 10),  # its token never seen
        (ok, None, {sim}, 10),  # a scenario that named no simulator
        ({**ok, "k": 12}, sim, {sim}, 10),  # from the future
        ({**ok, "k": 6}, sim, {sim}, 10),  # older than the staleness rule
    ]
    for msg, named, seen, newest in forged:
        assert _reason(check, msg, named, seen, newest, 3) == "forged_control", msg


class _Agent:
    """The receiving half of an agent process, offline (no bus: it needs none): its
    receiver, the tables it writes and the robots' phases it tells."""

    def __init__(self, sim: str | None) -> None:
        sc = load_scenario("paper-uniform-20")
        raw = scenario_message(sc, SWARM, 2.0, sim=sim)
        self.setup = setup_from_message(protocol.decode("scenario", raw))
        self.heard = Heard(stale_limit=self.setup.stale_limit)
        robots = Robots(self.setup, self.heard, [0], SWARM, "0-1-test")
        self.receiver = Receiver(SWARM, self.setup, self.heard, [0], robots, lambda _: None)

    def handle(self, ev: Event) -> None:
        self.receiver.handle(ev)


def _agent(sim: str | None = None) -> _Agent:
    """An agent of robot 0 of paper-uniform-20, offline, that joined simulator ``sim``."""
    return _Agent(sim)


def _sample(agent: _Agent, key: str, payload: bytes) -> None:
    agent.handle(Event("put", protocol.key(SWARM, *key.split("/")), payload, 0))


def test_an_agent_drops_what_contradicts_its_world() -> None:
    """Positions and centroids are checked against the step's sim/world: its step, its
    members and their tiles; a centroid must be a point of S."""
    agent = _agent()
    grid, w = agent.setup.grid, agent.heard
    starts = agent.setup.positions

    def position(rid: int, k: int, p: Any) -> None:
        key = f"agent/{rid}/tile/{grid.xy(p)[0]}/{grid.xy(p)[1]}/position"
        _sample(agent, key, protocol.encode("position", k, 0.0, id=rid, p=list(p)))

    ids = agent.setup.ids
    _sample(
        agent, "sim/world", protocol.encode("world", 0, 0.0, ids=ids, tiles=grid.indices(starts))
    )
    position(3, 0, starts[3])
    assert np.array_equal(w.positions[0][3], starts[3])  # genuine: taken
    far = [1000.0, 1000.0] if grid.index([1e3, 1e3]) != grid.index(starts[4]) else [-1e3, 1e3]
    position(4, 0, far)
    position(5, 1, starts[5])  # no world of step 1 yet
    position(STRANGER, 0, starts[6])
    assert 4 not in w.positions[0] and 5 not in w.positions.get(1, {})
    assert dict(w.dropped) == {"wrong_position": 1, "wrong_step": 1, "not_member": 1}
    far_c = protocol.encode(
        "centroid", 0, 0.0, id=3, c=far, neighbours=[], mass=1.0, cost=0.0, exact=True
    )
    tx, ty = grid.xy(starts[3])
    _sample(agent, f"agent/3/tile/{tx}/{ty}/centroid", far_c)
    decode_pending(w, agent.setup, 3)
    assert w.dropped["wrong_centroid"] == 1 and 3 not in w.centroids.get(0, {})


def test_an_agent_obeys_only_its_simulator() -> None:
    """Only the scenario's simulator, once its token was seen, stops the agent, and only
    its token's loss counts."""
    sim = "41-7-host"
    agent = _agent(sim)
    w = agent.heard

    def token(nonce: str, kind: str) -> None:
        agent.handle(Event(kind, protocol.key(SWARM, "alive", "sim", nonce), b"", 0))

    control = "sim/control"
    _sample(agent, control, msgpack.packb({"v": 1, "k": 0, "t": 0.0, "cmd": "stop"}))
    _sample(agent, control, stop_message(sim, 0, 0.0))  # its token not seen yet
    token("1-2-stranger", "alive")
    token("1-2-stranger", "gone")
    assert w.sim_gone_since is None  # a stranger's token does not count
    _sample(agent, control, stop_message("1-2-stranger", 0, 0.0))
    assert w.dropped["forged_control"] == 3 and not w.stop
    token(sim, "alive")
    _sample(agent, control, stop_message(sim, 0, 0.0))
    assert w.stop
    token(sim, "gone")
    assert w.sim_gone_since is not None  # its own token's loss does


# -- degenerate geometry: no warning, no nan ---------------------------------------------------


@pytest.mark.filterwarnings("error")
def test_flat_and_massless_cells_and_coincident_robots_have_finite_metrics() -> None:
    """A flat cell (a robot whose bisector is S's edge: two robots at one point on the
    boundary, or one outside S) takes its generator as centroid; a cell where the density
    vanished its area centroid; robots at one point split their cell by id."""
    region = unit_square()
    uniform = density_from_table({"kind": "uniform"})
    flat = voronoi_cell(region, 0, [1.5, 0.5], [1], np.array([[0.5, 0.5]]))
    assert len(flat.vertices) >= 3
    met = cell_metrics(flat, uniform)
    assert met.massless and np.array_equal(met.centroid, [1.5, 0.5]) and met.cost == 0.0
    on_edge = np.array([[1.0, 0.5], [1.0, 0.5], [0.3, 0.3]])
    cells = all_cells(region, [0, 1, 2], on_edge)
    mets = all_cell_metrics(cells, uniform)
    assert mets[1].massless and np.array_equal(mets[1].centroid, [1.0, 0.5])  # the right one
    assert not mets[0].massless and mets[0].mass > 0
    assert sum(m.mass for m in mets) == pytest.approx(1.0)
    assert [c.neighbours for c in tessellate(region, [0, 1, 2], on_edge)] == [
        c.neighbours for c in cells
    ]
    inside = np.array([[0.4, 0.4], [0.4, 0.4], [0.4, 0.4], [0.8, 0.2]])
    for m in all_cell_metrics(all_cells(region, range(4), inside), uniform):
        assert np.all(np.isfinite(m.centroid)) and math.isfinite(m.cost)
    vanishing = density_from_table({"kind": "gaussian", "center": [0.0, 0.0], "k": 1e5})
    far = cell_metrics(voronoi_cell(region, 0, [0.9, 0.9], [1], np.array([[0.1, 0.1]])), vanishing)
    assert far.massless and np.allclose(far.centroid, [2 / 3, 2 / 3]) and far.cost == 0.0


def test_an_empty_world_is_not_converged() -> None:
    """Nothing covered is not covered: a run whose robots all left ends unconverged."""
    lock = Lockstep(load_scenario("paper-uniform-20", duration=0.05))
    empty = np.zeros((0, 2))
    rec = lock.measure(5, 0.05, [], empty, [], empty, [])
    assert rec.residual == 0.0
    assert lock.is_last(rec) and not lock.converged  # the last update, k = max_updates


# -- a step that raises -----------------------------------------------------------------------


@pytest.mark.parametrize("fails_at", [0, 3])
def test_a_step_that_raises_ends_the_run_with_every_output(tmp_path: Path, fails_at: int) -> None:
    """The error becomes a world event; the result holds the updates before it (or, when
    the very first fails, the world as it was), summary.json is written and run.mcap is
    complete."""
    sc = load_scenario(SCENARIO, duration=0.1)
    config = SimConfig(sc, "lonely", step_timeout=0.05)

    def boom(_sim: Any, t: float) -> None:
        if round(t / sc.params.h_c) == fails_at:
            raise RuntimeError("the hook broke")

    with Bus(make_config("peer")) as bus, open_recorder(tmp_path / "run.mcap", sc, "lonely") as rec:
        sim = make_simulator(bus, config, rec)
        sim.before_step = boom  # no agent: every robot holds still
        sim.members.alive.update(sc.ids)  # as if their tokens were there
        result = sim.run()
    assert len(result.steps) == max(fails_at, 1) and not result.converged
    texts = [text for _, text in result.events]
    assert texts == [f"step {fails_at} failed: RuntimeError: the hook broke"]
    write_report(result, tmp_path)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["events"][0]["text"] == texts[0]
    msgs, complete = read_messages(tmp_path / "run.mcap")
    assert complete
    assert any(m.topic.endswith("world/events") for m in msgs)
    assert any(m.topic.endswith("sim/control") for m in msgs)  # the agents were told
