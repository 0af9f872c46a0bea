"""Real time without I/O. The robot machine (agents/machine/timed.py): TimedRobots fed
through its real receiver the samples an agent process would receive (the simulator's
rosters and poses, other robots' positions with their plans riding on them, their
centroids) and the monotonic times of its rounds; what it publishes is read from its
outbox. The simulator's clock (sim/node/realtime.py): RealtimeClock over a world of the
simulator's real parts (membership, inbox, truth, journal without a recorder), whose
only stand-in is the wire: the samples the test sends reach the inbox before the tick
they are scheduled for. Nothing here touches a bus or sleeps: the times are chosen."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import numpy as np

from agents.control.controllers import RobotView, make_controller
from agents.control.tube import tube_radius
from agents.geometry.voronoi import Cell, cell_metrics, voronoi_cell
from agents.hearing.heard import Heard
from agents.hearing.receive import Receiver
from agents.hearing.setup import SwarmSetup, setup_from_message
from agents.machine.timed import TimedRobots, phase_of
from agents.net import protocol
from agents.net.bus import Event
from sim.node.config import SimConfig
from sim.node.inbox import Inbox
from sim.node.journal import Journal
from sim.node.realtime import RealtimeClock
from sim.node.simulator import scenario_message
from sim.node.waits import Waits
from sim.world.lockstep import Lockstep
from sim.world.membership import Membership
from sim.world.records import StepRecord
from sim.world.scenario import Scenario, scenario_from_table
from sim.world.truth import Truth

SWARM = "default"
T0 = 1000.0  # [s] monotonic time of the first round
DT = 0.01  # [s] of sim time per sensing tick
HORIZON = 10  # N ticks

A, B = 2, 3  # two robots whose seeded phases (phase_of) are 0.42 and 0.29 of a period
#: two robots drawn to (0.45, 0.5), without bodies, on the wall clock at speed 1: a
#: robot's period is h_c = dt of wall time
TABLE: dict[str, Any] = {
    "region": {"box": [0.0, 0.0, 1.0, 1.0]},
    "density": {"kind": "gaussian", "center": [0.45, 0.5], "std": 0.1},
    "robots": {"ids": [A, B], "positions": [[0.3, 0.4], [0.6, 0.55]]},
    "controller": {"kind": "drhcc", "xi": 10.0, "u_max": 1.0},
    "timing": {"dt": DT, "horizon": HORIZON, "update_every": 1, "duration": 1.0},
}


def _no_faults(table: dict[str, Any]) -> None:
    """No link faults are sent to these processes."""
    raise AssertionError(f"a sim/faults table came: {table}")


class Process:
    """An agent process without I/O in real time hosting ``hosted``: its TimedRobots and
    the receiver that vets what comes into their Heard."""

    def __init__(self, table: dict[str, Any], hosted: list[int], speed: float = 1.0) -> None:
        sc = scenario_from_table(table, "timed.toml")
        message = scenario_message(sc, SWARM, 2.0, clock=("realtime", speed))
        self.setup: SwarmSetup = setup_from_message(protocol.decode("scenario", message))
        assert self.setup.realtime
        self.heard = Heard(stale_limit=self.setup.stale_limit)
        self.robots = TimedRobots(self.setup, self.heard, hosted, SWARM, f"{hosted[0]}-1-test")
        self.receiver = Receiver(SWARM, self.setup, self.heard, hosted, self.robots, _no_faults)

    def _put(self, key: str, payload: bytes) -> None:
        self.receiver.handle(Event("put", key, payload, 0))

    def world(self, k: int, where: dict[int, np.ndarray]) -> None:
        """The simulator's roster of tick k: the robots ``where`` and their tiles."""
        tiles = [self.setup.grid.index(p) for p in where.values()]
        payload = protocol.encode("world", k, k * DT, ids=list(where), tiles=tiles)
        self._put(protocol.key(SWARM, "sim", "world"), payload)

    def pose(self, k: int, rid: int, p: np.ndarray) -> None:
        """The simulator's pose of hosted robot rid at tick k."""
        msg = protocol.message("pose", k, k * DT, id=rid, p=np.asarray(p).tolist())
        for first, payload in protocol.batches([msg]):
            self._put(protocol.key(SWARM, "robot", first, "pose"), payload)

    def tick(self, k: int, where: dict[int, np.ndarray], hosted: list[int]) -> None:
        """Tick k as the simulator publishes it: its roster, then the hosted poses."""
        self.world(k, where)
        for rid in hosted:
            self.pose(k, rid, where[rid])

    def published(self, kind: str, k: int, rid: int, at: np.ndarray, **fields: Any) -> None:
        """Robot rid's ``kind`` (position or centroid) of tick k: a position under the
        tile of ``at``, its position [m], a centroid under its process's key."""
        msg = protocol.message(kind, k, k * DT, id=rid, **fields)
        tile = self.setup.grid.xy(at)
        for first, payload in protocol.batches([msg]):
            if kind == "centroid":  # under its process's key
                self._put(protocol.process_key(SWARM, first, f"{first}-1-test"), payload)
            else:
                self._put(protocol.tile_key(SWARM, first, tile, kind), payload)

    def announce(self, k: int, rid: int, p: np.ndarray, plan: np.ndarray | None) -> None:
        """Robot rid's position of tick k, with the plan it made then riding on it."""
        ride = {} if plan is None else {"u": plan.tolist(), "uk": k}
        self.published("position", k, rid, p, p=np.asarray(p).tolist(), **ride)

    def round(self, now: float) -> dict[str, list[dict[str, Any]]]:
        """One round at monotonic time ``now`` [s]: what it published, by kind."""
        assert self.robots.round(now) is False  # nobody is due again at once
        assert dict(self.heard.dropped) == {}  # everything fed here is well-formed
        out: dict[str, list[dict[str, Any]]] = {}
        for key, payload in self.robots.outbox.drain():
            kind, first = key.rsplit("/", 1)[1], int(key.split("/")[3])
            out.setdefault(kind, []).extend(protocol.unpack_batch(payload, first))
        return out

    def next_tick(self, rid: int) -> float:
        """[s] monotonic time of robot rid's next tick."""
        t = self.robots.robots[rid].next
        assert t is not None
        return t

    @property
    def period(self) -> float:
        return self.robots.period


START = {A: np.array([0.3, 0.4]), B: np.array([0.6, 0.55])}


def _plan(out: dict[str, list[dict[str, Any]]], rid: int) -> dict[str, Any] | None:
    found = [m for m in out.get("plan", []) if m["id"] == rid]
    assert len(found) <= 1
    return found[0] if found else None


def test_a_robot_with_no_pose_never_plans_and_the_first_tick_comes_at_its_phase() -> None:
    """Two hosted robots; the simulator's poses are of robot A only. Robot B never
    ticks, publishes nothing and has no timer. Robot A's timer starts at the round its
    first pose came in, its first tick at its seeded phase of the period h_c / speed
    later: nothing before it, its plan at it."""
    proc = Process(TABLE, [A, B], speed=0.5)
    assert proc.period == DT / 0.5
    alone = {A: START[A]}
    proc.world(0, alone)
    out = proc.round(T0)  # no pose yet: nothing, no timer
    assert out == {} and proc.robots.deadlines() == []
    proc.pose(0, A, START[A])
    first = T0 + 0.25 * proc.period  # the pose's round
    due = first + phase_of(A) * proc.period
    assert 0.1 < phase_of(A) < 0.9  # so that the tick is not at the pose's round
    assert proc.round(first) == {}
    assert proc.robots.deadlines() == [due]
    assert proc.round(due - 1e-6 * proc.period) == {}
    out = proc.round(due)
    plan = _plan(out, A)
    assert plan is not None and plan["k"] == 0 and plan["ticks"] == 1
    for later in range(1, 6):
        proc.tick(later, alone, [A])
        out = proc.round(proc.next_tick(A))
        assert _plan(out, A) is not None
        assert all(m["id"] == A for msgs in out.values() for m in msgs), out
    assert proc.robots.robots[B].next is None and proc.robots.robots[B].ticks == 0


def test_a_tick_without_a_new_pose_or_passed_by_is_an_overrun() -> None:
    """Robot A alone. A tick that finds no pose newer than the one it planned from
    publishes nothing and counts one overrun; a tick taken 2.5 periods late (the
    process was busy) counts the two whole periods it passed by as overruns too, and
    the timer goes on from the next tick after it. The counts ride on the plans."""
    proc = Process(TABLE, [A])
    alone = {A: START[A]}
    proc.tick(0, alone, [A])
    proc.round(T0)
    plan = _plan(proc.round(proc.next_tick(A)), A)
    assert plan is not None and (plan["ticks"], plan["overruns"]) == (1, 0)
    assert proc.round(proc.next_tick(A)) == {}  # the simulator is behind: no pose 1
    proc.tick(1, alone, [A])
    late = proc.next_tick(A) + 2.5 * proc.period
    plan = _plan(proc.round(late), A)
    assert plan is not None and plan["k"] == 1
    assert (plan["ticks"], plan["overruns"]) == (2 + 3, 1 + 2)
    assert late < proc.next_tick(A) <= late + proc.period


def test_before_its_first_plan_a_robot_holds_until_it_has_heard_its_view() -> None:
    """Robots A and B in the roster, A hosted. Until A has heard B's position it does
    not plan: at each tick it publishes its position (the pose, no plan riding on it)
    and no plan, so the simulator holds it still. Hearing B, it plans at its next tick;
    never hearing B, it plans once the horizon N has passed since its first pose."""
    both = dict(START)
    for hears_at in (3, None):
        proc = Process(TABLE, [A])
        proc.tick(0, both, [A])
        proc.round(T0)
        planned = None
        for k in range(HORIZON + 1):
            if k > 0:
                proc.tick(k, both, [A])
            if k == hears_at:
                proc.announce(k, B, START[B], None)
            out = proc.round(proc.next_tick(A))
            if _plan(out, A) is not None:
                planned = k
                break
            (pos,) = out["position"]
            assert pos["k"] == k and pos["p"] == START[A].tolist() and "u" not in pos
            assert "centroid" not in out
        assert planned == (HORIZON if hears_at is None else hears_at)


def _as_made_before(u: np.ndarray, k_plan: int, at: int, m: int) -> np.ndarray:
    """A plan (N,2) stamped k_plan (u[j]: the input over tick k_plan + j) as the
    controller takes a previous plan at tick ``at``: made m ticks before, so that its
    inputs from m on are those over the ticks at, at + 1, ... (zero past the plan)."""
    out = np.zeros_like(u)
    for i in range(len(u) - m):
        if at - k_plan + i < len(u):
            out[m + i] = u[at - k_plan + i]
    return out


def _cell_centroid(
    setup: SwarmSetup, rid: int, p: np.ndarray, others: dict[int, np.ndarray]
) -> tuple[Cell, np.ndarray]:
    """Robot rid's cell at p [m] among ``others`` (id -> position [m]) and its centroid."""
    ids = list(others)
    pts = np.array([others[j] for j in ids]).reshape(-1, 2)
    cell = voronoi_cell(setup.region, rid, p, ids, pts)
    return cell, cell_metrics(cell, setup.density).centroid


def test_a_plan_is_stamped_with_its_pose_and_made_from_the_neighbours_predicted() -> None:
    """Robot B announced at tick 0 its position and its plan, and its centroid. Robot
    A's plans from its poses of ticks 3 and 5 are stamped 3 and 5; the first starts
    with zero input (nothing under way), the second with the input the first gives over
    tick 5 (input_at), and rides on its position. Each is made for the tick after its
    pose: from A's position moved on by the input under way, with B predicted along its
    plan to then, p_B + dt sum_{s < a} u_B[s]: A's cell and centroid are those, to the
    bit (not those of B where it announced itself), and its plan is the controller's
    on those views, B's plan as of then."""
    rng = np.random.default_rng(7)
    u_b = rng.uniform(-1.0, 1.0, (HORIZON, 2))
    c_b = np.array([0.62, 0.52])
    proc = Process(TABLE, [A])
    setup, both = proc.setup, dict(START)
    proc.world(0, both)
    proc.announce(0, B, START[B], u_b)
    fields = {"c": c_b.tolist(), "neighbours": [A], "mass": 0.1, "cost": 0.0, "exact": False}
    proc.published("centroid", 0, B, START[B], **fields)
    twin = make_controller(setup.params, setup.region)  # A's controller, stepped alike
    m = setup.params.update_every
    previous: dict[str, Any] | None = None
    for k in (3, 5):
        p_a = START[A] + 0.001 * k  # where the simulator says A is
        where = {A: p_a, B: START[B]}
        proc.tick(k, where, [A])
        if previous is None:
            proc.round(T0)
        out = proc.round(proc.next_tick(A))
        plan = _plan(out, A)
        assert plan is not None and plan["k"] == k
        u = np.array(plan["u"])
        u_now = np.zeros(2) if previous is None else np.array(previous["u"])[k - previous["k"]]
        assert np.array_equal(u[0], u_now)
        ahead = p_a + DT * u_now
        b_then = START[B] + DT * u_b[: k + 1].sum(axis=0)  # predicted to tick k + 1
        cell, centroid = _cell_centroid(setup, A, ahead, {B: b_then})
        (cen,) = out["centroid"]
        assert cen["k"] == k and cen["neighbours"] == [B] == list(cell.neighbours)
        assert np.array_equal(cen["c"], centroid)
        assert not np.allclose(_cell_centroid(setup, A, ahead, {B: START[B]})[1], centroid)
        own_prev = None
        if previous is not None:
            own_prev = _as_made_before(np.array(previous["u"]), previous["k"], k + 1, m)
        expected = twin.step(
            RobotView(A, ahead, centroid, own_prev),
            [RobotView(B, b_then, c_b, _as_made_before(u_b, 0, k + 1, m))],
        )
        assert np.array_equal(u[1:], expected.plan[:-1])
        (pos,) = out["position"]
        assert pos["p"] == p_a.tolist() and pos["uk"] == k and pos["u"] == plan["u"]
        assert plan["ages"] == [k * DT]
        previous = plan


def test_data_older_than_the_horizon_is_not_used() -> None:
    """Robot B was heard once, at tick 0 (position and centroid), and stays in the
    roster. A plan made for tick N (pose N - 1) still cuts A's cell with B, whose data
    is N ticks old; the plan for tick N + 1 no longer does: A's cell is all of S, B is
    no neighbour and no age of B's data rides on the plan."""
    proc = Process(TABLE, [A])
    setup, both = proc.setup, dict(START)
    proc.world(0, both)
    proc.announce(0, B, START[B], None)
    fields = {"c": START[B].tolist(), "neighbours": [A], "mass": 0.1, "cost": 0.0, "exact": False}
    proc.published("centroid", 0, B, START[B], **fields)
    proc.tick(HORIZON - 1, both, [A])
    proc.round(T0)
    out = proc.round(proc.next_tick(A))
    plan = _plan(out, A)
    (cen,) = out["centroid"]
    assert plan is not None and plan["ages"] == [(HORIZON - 1) * DT] and cen["neighbours"] == [B]
    proc.tick(HORIZON, both, [A])
    out = proc.round(proc.next_tick(A))
    plan = _plan(out, A)
    assert plan is not None and plan["k"] == HORIZON and plan["ages"] == []
    (cen,) = out["centroid"]
    ahead = START[A] + DT * np.array(plan["u"][0])
    _, centroid = _cell_centroid(setup, A, ahead, {})
    assert cen["neighbours"] == [] and np.array_equal(cen["c"], centroid)


RADIUS = 0.03  # [m]
#: robots A and B of 3 cm, 7.5 cm apart, both drawn to the point between them; bodies
#: kept apart by the tube rows in real time
BODIES: dict[str, Any] = {
    "region": {"box": [0.0, 0.0, 1.0, 1.0]},
    "density": {"kind": "gaussian", "center": [0.5375, 0.5], "std": 0.02},
    "robots": {"ids": [A, B], "radius": RADIUS, "positions": [[0.5, 0.5], [0.575, 0.5]]},
    "controller": {"kind": "drhcc", "xi": 10.0, "u_max": 1.0, "safety": "bvc"},
    "timing": {"dt": DT, "horizon": HORIZON, "update_every": 1, "duration": 1.0},
}


def _path(p: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The positions (N,2) [m] at ticks k + 1 .. k + N of a robot at p at tick k
    under the inputs u (N,2) [m/s] over ticks k .. k + N - 1."""
    return np.asarray(p) + DT * np.cumsum(np.asarray(u), axis=0)


def test_with_bodies_a_plan_keeps_2r_from_the_tube_of_what_a_neighbour_announced() -> None:
    """Robot B announced at tick 0 its position and a slow plan upwards; robot A, drawn
    towards B, plans from its pose of tick 1. A new plan (no fallback), whose position
    at every tick s = 3 .. N + 1 (those after the input under way, over tick 1) is
    2 r plus B's tube radius eps(s - 0) from B's announced position at s, or 2 r plus
    the farthest B can have moved since, rho s, from where B announced itself: the rows
    of agents/control/tube.py. They bind: A comes within a millimetre of that."""
    proc = Process(BODIES, [A])
    setup = proc.setup
    assert setup.params.buffered
    p_a, p_b = np.array([0.5, 0.5]), np.array([0.575, 0.5])
    u_b = np.tile([0.0, 0.3], (HORIZON, 1))
    both = {A: p_a, B: p_b}
    proc.world(0, both)
    proc.announce(0, B, p_b, u_b)
    proc.tick(1, both, [A])
    proc.round(T0)
    plan = _plan(proc.round(proc.next_tick(A)), A)
    assert plan is not None
    assert not plan["fallback"], plan["status"]
    x_a = _path(p_a, np.array(plan["u"]))  # ticks 2 .. N + 1
    x_b = _path(p_b, u_b)  # ticks 1 .. N, held after
    rho, accel = setup.tick_move, setup.params.replan_accel
    slack = []
    for s in range(3, HORIZON + 2):  # the ticks with rows (tick 2 is the input under way)
        x = x_a[s - 2]
        tube = np.hypot(*(x - x_b[min(s, HORIZON) - 1])) - 2 * RADIUS - tube_radius(s, DT, accel)
        reach = np.hypot(*(x - p_b)) - 2 * RADIUS - rho * s
        slack.append(max(tube, reach))
    assert min(slack) >= -1e-12, slack
    assert min(slack) < 1e-3  # within a millimetre: the rows bind (A is drawn nearer)


def test_with_bodies_a_robot_too_near_a_tube_follows_its_previous_plan() -> None:
    """Robot A, alone in the roster, plans at tick 0 towards the density's peak. At tick
    2 robot B is in the roster and announces itself 6.5 cm from A (clear of A now), but
    where A will be at tick 3 with the input under way it is nearer than 2 r to B: A
    cannot certify a new plan, and follows the one it announced (a fallback, status
    "follow"): its plan of tick 2 gives over each tick the input its plan of tick 0
    gave."""
    proc = Process(BODIES, [A])
    p_a = np.array([0.5, 0.5])
    proc.tick(0, {A: p_a}, [A])
    proc.round(T0)
    first = _plan(proc.round(proc.next_tick(A)), A)
    assert first is not None and first["status"].startswith("PIQP")
    u0 = np.array(first["u"])
    assert u0[2, 0] > 0.5 * proc.setup.params.u_max  # it heads for B's side at speed
    p_a2 = p_a + DT * u0[1]  # held over tick 0, its plan's u_1 over tick 1
    p_b = p_a2 + np.array([0.065, 0.0])
    assert np.hypot(*(p_a2 + DT * u0[2] - p_b)) < 2 * RADIUS
    both = {A: p_a2, B: p_b}
    proc.world(2, both)
    proc.announce(2, B, p_b, None)
    proc.pose(2, A, p_a2)
    plan = _plan(proc.round(proc.next_tick(A)), A)
    assert plan is not None and plan["k"] == 2
    assert plan["fallback"] and plan["status"].startswith("follow"), plan["status"]
    followed = np.zeros_like(u0)
    followed[: HORIZON - 2] = u0[2:]
    assert np.array_equal(np.array(plan["u"]), followed)


# -- the simulator's clock (sim/node/realtime.py) --------------------------------------


class Wire(Waits):
    """The simulator's side of the network, in memory: the clock pumps events before
    each of its ticks (its one use of ``Waits``), and then the samples scheduled for
    that tick reach the real inbox. No bus: nothing comes but what the test sends."""

    def __init__(self, inbox: Inbox) -> None:
        self.inbox = inbox
        self.schedule: dict[int, list[Event]] = {}  # tick -> what arrives before it
        self.pumped = 0  # ticks pumped for so far

    def pump(self, until: float, done: Callable[[], bool]) -> None:
        for ev in self.schedule.pop(self.pumped, []):
            self.inbox.handle(ev)
        self.pumped += 1


class MemoryWorld:
    """A networked world in one process (``sim.node.realtime.TickedWorld``), of the
    simulator's real parts: its membership (tokens say who is in the world), inbox
    (every plan vetted against the truth, kept in arrival order), truth and journal
    (no recorder); the poses it publishes are kept by tick, the records too."""

    def __init__(self, config: SimConfig) -> None:
        sc = config.scenario
        self._scenario = sc
        self._members = Membership.starting(sc.ids, sc.positions)
        self.truth = Truth.of(sc, config.truth_limit, realtime=True)
        self._journal = Journal(None, sc, config.swarm, config.scene_hz, config.step_time)
        self._inbox = Inbox(config.swarm, self._journal, self._members, self.truth)
        self._inbox.keep_plans = True
        self.wire = Wire(self._inbox)
        self._finish = threading.Event()
        self.poses: dict[int, dict[int, np.ndarray]] = {}  # tick -> id -> p
        self.records: list[StepRecord] = []

    @property
    def scenario(self) -> Scenario:
        return self._scenario

    @property
    def members(self) -> Membership:
        return self._members

    @property
    def inbox(self) -> Inbox:
        return self._inbox

    @property
    def journal(self) -> Journal:
        return self._journal

    @property
    def waits(self) -> Waits:
        return self.wire

    @property
    def finish(self) -> threading.Event:
        return self._finish

    def begin(self, k: int) -> None:
        self._inbox.k = k

    def world_at(self, t: float) -> bool:
        self._members.update(t)
        return not self._members.world

    def publish_poses(self, k: int, t: float, ids: list[int], positions: np.ndarray) -> None:
        self.truth.pose(k, ids, positions)
        self.poses[k] = {rid: np.array(p) for rid, p in zip(ids, positions, strict=True)}

    def settled(self, t: float) -> bool:
        return True

    def ended(self, k: int) -> bool:
        return False

    def recorded(self, rec: StepRecord) -> None:
        self._journal.update(rec, self._inbox.traffic.dropped_counts())
        self.records.append(rec)


def _plan_sample(rid: int, k: int, u: np.ndarray) -> Event:
    """Robot rid's plan stamped k (its pose's tick) as its agent publishes it."""
    msg = protocol.message(
        "plan",
        k,
        k * DT,
        id=rid,
        u=u.tolist(),
        fallback=False,
        cost=None,
        status="test",
        dropped=0,
        compute=0.0,
        ages=[],
        ticks=k + 1,
        overruns=0,
    )
    return Event("put", protocol.key(SWARM, "agent", rid, "plan"), protocol.pack(msg), 0)


def test_the_clock_applies_each_robot_s_newest_plan_by_its_stamp() -> None:
    """15 ticks of robots A and B on the simulator's clock, whose plans come over an
    in-memory wire. A's plan stamped 0 comes in time for tick 1; its plans stamped 4
    and then 3 come only before tick 6. Over each tick k A moves by the input of its
    newest plan by stamp, u_{k - k_plan}: the plan of 0 over ticks 1-5, the one of 4
    (not the one of 3, which came later) over ticks 6-13, none past that one's horizon
    (tick 14), none before its first (tick 0). B's only plan, stamped 1, comes when its
    horizon is past: B holds still throughout. Two plans applied, the one of 4 two ticks
    after its pose; three late, every plan taken after the tick after its pose, applied
    or not (the one of 4, the one of 3 it overtook, B's): their robots' neighbours heard
    plans the world did not move them along; 2 + 15 held robot-ticks."""
    table = {**TABLE, "timing": {**TABLE["timing"], "duration": 0.15}}
    config = SimConfig(scenario_from_table(table, "clock.toml"), SWARM, clock="realtime")
    world = MemoryWorld(config)
    rng = np.random.default_rng(3)
    plans = {k: rng.uniform(-1.0, 1.0, (HORIZON, 2)) for k in (0, 3, 4)}
    alive = [
        Event("alive", protocol.key(SWARM, "alive", rid, f"{rid}-1-h"), b"", 0) for rid in (A, B)
    ]
    world.wire.schedule = {
        0: alive,
        1: [_plan_sample(A, 0, plans[0])],
        6: [_plan_sample(A, 4, plans[4]), _plan_sample(A, 3, plans[3])],
        12: [_plan_sample(B, 1, rng.uniform(-1.0, 1.0, (HORIZON, 2)))],
    }
    clock = RealtimeClock(world, speed=1.0)
    clock.run(Lockstep(config.scenario))
    assert dict(world.inbox.traffic.dropped) == {}  # every plan was vetted and taken
    assert [rec.k for rec in world.records] == list(range(16))
    for rec in world.records[:-1]:
        k = rec.k
        k_plan = 0 if 1 <= k <= 5 else 4 if 6 <= k <= 13 else None
        u_a = np.zeros(2) if k_plan is None else plans[k_plan][k - k_plan]
        assert rec.plans is not None
        assert np.array_equal(rec.plans[rec.ids.index(A), 0], u_a), k
        assert not rec.plans[rec.ids.index(B)].any(), k
        assert np.array_equal(world.poses[k + 1][A], world.poses[k][A] + DT * u_a), k
        assert np.array_equal(world.poses[k + 1][B], world.poses[k][B])
    stats = clock.stats
    assert stats.plans == {A: 2} and stats.latencies == [1, 2] and stats.late_plans == 3
    assert stats.held == 2 + 15 and stats.in_world == {A: 15, B: 15}
