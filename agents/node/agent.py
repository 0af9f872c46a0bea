"""An agent process: one or more robots, each running the paper's Table I over Zenoh.

Per update k, for each hosted robot (lockstep with the simulator):
1. the simulator's ``sim/world`` says who is in the world and in which tile, and
   ``robot/<id>/pose`` gives p_i(t_k);
2. the robot publishes its position under its tile (B1) and waits for the positions of
   the robots in the tiles it hears (``agents.node.view``: those within its last cell's
   reach plus a margin; deadline: the scenario's step timeout);
3. cell and centroid (B2, B3), published with the neighbour set under its tile (B4). A
   cell whose reach goes past the tiles heard is not trusted: the robot widens its view
   (subscribes, asks for the new tiles' latest samples) and cuts again. It then waits
   for its neighbours' centroids and their plans of step k-1;
4. the controller step (B5-B7, the same code as the in-process runner) and
   ``agent/<id>/plan`` (C1-C3): the simulator applies it, neighbours estimate from it.

A robot whose message misses the deadline is used with its last known data (a plan is
shifted by its age); payloads that fail ``agents.node.protocol.decode``, or contradict
the step's world (``agents.node.trust``), are dropped and counted, and the count travels
in every plan. The process holds one liveliness token per robot, exits on its
simulator's ``stop`` (the one the scenario names, no one else's) or when that
simulator's token disappears, and closes its session in ``finally`` on SIGINT / SIGTERM.
"""

from __future__ import annotations

import heapq
import math
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from functools import partial
from typing import Any, Protocol

import numpy as np

from agents.arrays import FloatArray
from agents.controllers import Controller, RobotView, make_controller
from agents.density import Density, DensityError, density_from_table
from agents.node import protocol, trust
from agents.node.bus import (
    Bus,
    Event,
)
from agents.node.view import Members, TileView
from agents.params import ControllerParams, ParamsError
from agents.region import ConvexRegion, RegionError
from agents.tiles import TileGrid
from agents.values import integer, positive
from agents.voronoi import Cell, CellMetrics, all_cell_metrics, cell_metrics, voronoi_cell

STARTUP_TIMEOUT = 120.0  # [s] to find the simulator
PLAN_MEMORY = 8  # plans kept per robot (a neighbour's plan may be a few steps old)
#: staleness rule: a neighbour whose message for this step has not come when the step
#: closes is used with its last one (position, centroid, plan shifted by its age) while
#: that is at most this many steps old, and dropped from the step after that; nor is it
#: waited for any more, until a message of it arrives again (a robot whose traffic is all
#: lost must not cost everyone a wait per step)
STALE_LIMIT = 3
#: link-fault decisions per plan message at most (the rest ride on the next ones)
FAULT_LOG_LIMIT = 1000
#: [s] how long the simulator's token may be missing (an outage of the simulator, the
#: router or the link to it) before the agent gives its robots up and exits
SIM_GRACE = 30.0
#: a robot hears the tiles within its cell's reach plus this many times the farthest any
#: robot moves in one update, sqrt(2) u_max m dt [m] (it and its neighbours move, and the
#: reach with them); a cell that still reaches farther widens the view mid-step
VIEW_MARGIN_MOVES = 5.0
#: [tile sides] the view of a robot whose first cell is not known (one added at run time)
FIRST_VIEW_TILES = 3.0
IDLE_WAIT = 0.5  # [s] an idle agent looks at least this often whether its simulator is lost
#: while a link fault may lose samples, each of a step's waits (the world, positions,
#: centroids) also ends after a third of the step timeout, the deadline the user chose
#: for a lossy swarm, so that a robot that waited out all three still meets it
LOSSY_WAITS = 3


class LinkHook(Protocol):
    """Link and compute faults acting in this process (built by ``faults.link``)."""

    decisions: dict[str, int]
    log: list[list[Any]]

    def filter(self, ev: Event, swarm: str) -> list[tuple[float, Event]]: ...

    def lossy(self, k: int) -> bool: ...

    def extra_compute(self, rid: int, k: int) -> float: ...

    def take_log(self, limit: int) -> list[list[Any]]: ...


LinkFactory = Callable[[dict[str, Any], Sequence[int], float], LinkHook]


class Stop(Exception):
    """Raised by the signal handlers and the stop command to leave the main loop."""


@dataclass
class World:
    """What the network told this process: per-step tables and the latest plans."""

    members: dict[int, Members] = field(default_factory=dict)  # k -> sim/world of step k
    positions: dict[int, dict[int, FloatArray]] = field(default_factory=dict)  # k -> id -> p
    centroids: dict[int, dict[int, FloatArray]] = field(default_factory=dict)
    #: id -> k -> u (N,2) [m/s]; a plan that rode on a position stays the list it came
    #: as until a hosted robot uses it (``AgentProcess._checked_plan``)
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
    #: robot -> how many times anything of it came (a sample entry, its token gone): a
    #: robot waiting on others looks again only once one of theirs has changed
    heard: Counter[int] = field(default_factory=Counter)
    latest_pos: dict[int, tuple[int, FloatArray]] = field(default_factory=dict)  # id->(k, p)
    latest_cen: dict[int, tuple[int, FloatArray]] = field(default_factory=dict)  # id->(k, c)
    stale_limit: int = STALE_LIMIT  # [steps] the staleness rule's limit, from the sim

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

    def members_at(self, k: int) -> Members | None:
        """The world of step k, else the newest one before it (None: none yet)."""
        if k in self.members:
            return self.members[k]
        earlier = [s for s in self.members if s < k]
        return self.members[max(earlier)] if earlier else None

    def forget_before(self, k: int) -> None:
        """Drop step tables older than k, and plans older than needed for staleness."""
        for old in sorted(self.members)[:-1]:
            if old < k:
                del self.members[old]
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


@dataclass
class Robot:
    """One hosted robot's state machine: waiting for its pose, positions, centroids."""

    id: int
    controller: Controller
    phase: str = "pose"  # pose -> positions -> cut -> centroids
    k: int = -1
    t: float = 0.0
    position: FloatArray = field(default_factory=lambda: np.zeros(2))
    view: float = math.inf  # [m] it hears the tiles within this distance
    expected: list[int] = field(default_factory=list)  # robots in those tiles, world order
    prev_expected: list[int] = field(default_factory=list)
    in_view: dict[int, int] = field(default_factory=dict)  # id -> step it came into view
    awaiting: set[int] = field(default_factory=set)  # expected, not heard yet this step
    exact_view: bool = True  # the world of this step was heard (not an older one)
    pose_seen: int = -1  # a pose whose world has not come yet
    #: [s] monotonic: while a link fault may lose what it waits for, a wait ends then too
    #: (the user's short deadline: a third of the step timeout), else never (inf)
    deadline: float = math.inf
    centroid: FloatArray = field(default_factory=lambda: np.zeros(2))
    neighbours: tuple[int, ...] = ()
    own_plan: FloatArray | None = None
    k_plan: int = -1  # the step own_plan was made at
    t_phase: float = 0.0
    timings: dict[str, float] = field(default_factory=dict)
    stale: int = 0  # waits the step's close ended: the step went on with older data
    #: the neighbours it waits for in the centroids phase, as World.heard counted them,
    #: and how many closes had come when it began to (World.closes)
    waiting: dict[int, int] = field(default_factory=dict)
    closes_seen: int = 0
    #: in the cut phase: its cell of this step, and whether it is exact (its centroid
    #: may stand for the true one); its metrics come with the others' of the round
    cell: Cell | None = None
    cell_exact: bool = False

    def to_pose(self) -> None:
        """The robot leaves its step (done, given up or failed): it waits for its next
        pose, with no cell, no wait and no deadline."""
        self.phase, self.cell, self.waiting, self.deadline = "pose", None, {}, math.inf


def parse_ids(text: str) -> list[int]:
    """``"3"``, ``"0-9"`` or ``"0-4,7,9-10"`` -> sorted unique ids."""
    out: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        lo, sep, hi = part.partition("-")
        try:
            a = int(lo)
            b = int(hi) if sep else a
        except ValueError as err:
            raise ValueError(f"--ids: {part!r} is not an id or a range like 0-9") from err
        if a < 0 or b < a:
            raise ValueError(f"--ids: {part!r} must be non-negative and increasing")
        out.update(range(a, b + 1))
    if not out:
        raise ValueError("--ids: no robot ids given")
    return sorted(out)


def format_ids(ids: Sequence[int], sep: str = ",") -> str:
    """Sorted unique ids with runs folded, ``0-4,7,9-10``: what ``parse_ids`` reads."""
    runs: list[list[int]] = []
    for i in sorted(set(ids)):
        if runs and i == runs[-1][1] + 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    return sep.join(str(a) if a == b else f"{a}-{b}" for a, b in runs)


@dataclass(frozen=True)
class SwarmSetup:
    """What an agent needs from the simulator's scenario message."""

    region: ConvexRegion
    density: Density
    params: ControllerParams
    ids: list[int]
    step_timeout: float  # [s]
    stale_limit: int = STALE_LIMIT  # [steps]
    grid: TileGrid = TileGrid(0.0, 0.0, 1.0, 1, 1)
    positions: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))  # starts [m]
    #: the simulator, as the nonce of its token alive/sim/<sim> (None: the scenario named
    #: none; then any simulator's token counts and no control does)
    sim: str | None = None

    @property
    def input_bound(self) -> float:
        """[m/s] the largest input a neighbour's plan may hold (agents.node.trust)."""
        return trust.input_bound(self.params, self.region)

    @property
    def step_move(self) -> float:
        """[m] the farthest a robot moves in one update: sqrt(2) u_max m dt (input box)."""
        p = self.params
        return math.sqrt(2.0) * p.u_max * p.update_every * p.dt

    @property
    def view_margin(self) -> float:
        """[m] added to a cell's reach: VIEW_MARGIN_MOVES step moves."""
        return VIEW_MARGIN_MOVES * self.step_move


def setup_from_message(msg: dict[str, Any]) -> SwarmSetup:
    """Build region, density and params from a decoded ``sim/scenario`` message; every
    value is checked by the rules of its own kind (ControllerParams.from_mapping for the
    params), a broken one raises ProtocolError("schema") naming the key."""
    try:
        region = ConvexRegion.from_vertices(msg["region"])
        density = density_from_table(msg["density"])
        params = ControllerParams.from_mapping(msg["params"], "params.")
        step_timeout = positive(msg["step_timeout"], "step_timeout", ParamsError)
        stale_limit = integer(msg.get("stale_limit", STALE_LIMIT), "stale_limit", ParamsError)
        if stale_limit < 0:
            raise ParamsError(f"stale_limit: must be >= 0 steps, got {stale_limit}")
        grid = TileGrid.from_dict(msg["tiles"])
    except (RegionError, DensityError, ParamsError, ValueError) as err:
        raise protocol.ProtocolError("schema", str(err)) from err
    positions = np.array(msg["positions"], dtype=float).reshape(-1, 2)
    if len(positions) > len(msg["ids"]):
        raise protocol.ProtocolError("schema", "more start positions than robot ids")
    return SwarmSetup(
        region,
        density,
        params,
        list(msg["ids"]),
        step_timeout,
        stale_limit,
        grid,
        positions,
        msg.get("sim"),
    )


class AgentProcess:
    """Hosts robots ``ids`` of swarm ``swarm`` on one Zenoh session."""

    def __init__(
        self,
        bus: Bus,
        swarm: str,
        ids: Sequence[int],
        setup: SwarmSetup,
        link: LinkHook | None = None,
        link_factory: LinkFactory | None = None,
        sim_grace: float = SIM_GRACE,
    ) -> None:
        """``sim_grace`` [s]: how long the simulator's token may be missing before the
        process gives its robots up (an outage of the simulator, router or link)."""
        self.bus = bus
        self.sim_grace = sim_grace
        self.link = link
        self.link_factory = link_factory
        self._held: list[tuple[float, int, Event]] = []  # delayed samples (due, seq, ev)
        self._seq = 0
        self.swarm = swarm
        self.setup = setup
        self.world = World(stale_limit=setup.stale_limit)
        self.robots = {rid: Robot(rid, make_controller(setup.params, setup.region)) for rid in ids}
        self.view = TileView(bus, swarm, setup.grid)
        #: the latest sample each hosted robot published per kind: (robot, kind) ->
        #: (tile, key, payload), read by zenoh's thread to answer other processes' gets
        self.latest: dict[tuple[int, str], tuple[tuple[int, int], str, bytes]] = {}
        #: the messages of this round, by (kind, tile or None), sent by ``_flush``
        self.outbox: dict[tuple[str, tuple[int, int] | None], list[dict[str, Any]]] = {}
        self._pruned_at = -1  # the last step whose old tables were dropped
        #: hosted robots to advance in the next round: those something came for since
        #: (``_heard_of``, a pose, a world, a close) and those that moved in the last one
        self._due: set[int] = set(self.robots)
        #: robot -> the hosted robots waiting for something of it (``_wait_on``)
        self._waiters: dict[int, set[int]] = {}
        self.rx = 0  # samples received, all kinds
        self.rx_bytes = 0
        self._first_views()
        bus.answer(protocol.key(swarm, "agent", "*", "tile", "**"), self._answer)

    def _first_views(self) -> None:
        """Each robot's view at step 0 from the scenario's start positions: the tiles
        within its first cell's reach plus the margin, subscribed to before its token is
        declared (so before the first step). A robot not among the starts (added at run
        time) hears FIRST_VIEW_TILES tiles around it until its first cell is cut."""
        setup = self.setup
        starts = dict(zip(setup.ids, setup.positions, strict=False))
        for rid, robot in self.robots.items():
            if rid not in starts:
                robot.view = FIRST_VIEW_TILES * setup.grid.side
                continue
            others = [j for j in starts if j != rid]
            pts = np.array([starts[j] for j in others]).reshape(-1, 2)
            cell = voronoi_cell(setup.region, rid, starts[rid], others, pts)
            robot.view = cell.reach + setup.view_margin
            self.view.want(rid, setup.grid.within(starts[rid], robot.view))

    def _answer(self, selector: str) -> list[tuple[str, bytes]]:
        """Another process asks for a tile: this process's latest samples that lie in it
        (runs on zenoh's thread: reads only). Every process is asked for every tile a
        view gains, so the usual selector, a tile's (``protocol.tile_selector``), is
        looked up by its tile."""
        tile = protocol.selector_tile(self.swarm, selector)
        if tile is not None:
            return [(key, data) for t, key, data in list(self.latest.values()) if t == tile]
        return [
            (key, data)
            for _, key, data in list(self.latest.values())
            if protocol.key_matches(selector, key)
        ]

    # -- receiving -----------------------------------------------------------------------

    def handle(self, ev: Event) -> None:
        """Store one event in the world tables (drop and count anything malformed)."""
        if ev.kind in ("alive", "gone"):
            parts = ev.key.split("/")
            if len(parts) >= 5 and parts[3] == "sim":
                self._sim_token(parts[4], ev.kind)
            elif len(parts) >= 5 and parts[3].isdigit():
                token_id, holder = int(parts[3]), parts[4]
                if ev.kind == "alive":
                    try:
                        self.world.holders.alive(token_id, holder)
                    except protocol.ProtocolError as err:
                        self.world.dropped.drop(err.reason)
                        return
                    self.world.gone.discard(token_id)
                elif self.world.holders.gone(token_id, holder):
                    self.world.gone.add(token_id)  # nobody waits for it any more
                    for robot in self.robots.values():
                        robot.awaiting.discard(token_id)
                    self._heard_of(token_id)
            return
        if ev.kind != "put":
            return
        try:
            parsed = protocol.parse_key(self.swarm, ev.key)
            if parsed is None:
                return
            kind, rid = parsed
            if kind in protocol.BATCHED and rid is not None:
                entries = protocol.unpack_batch(ev.payload, rid)
                for entry in entries:
                    try:
                        self._entry(kind, rid, entry)
                    except protocol.ProtocolError as err:
                        self.world.dropped.drop(err.reason)
            elif kind == "world":
                m = self._from_sim("world", ev.payload)
                self.world.members[m["k"]] = Members.of(m["k"], m["ids"], m["tiles"])
                self.world.told(m["k"])
                self._due.update(self.robots)
            elif kind == "control":
                m = protocol.decode("control", ev.payload)
                w = self.world
                trust.check_control(m, self.setup.sim, w.sim_seen, w.newest, w.stale_limit)
                if m["cmd"] == "stop":
                    w.stop = True
                elif m["cmd"] == "close":
                    if "due" not in m:
                        w.closed = max(w.closed, m["k"])
                    elif m["k"] >= w.closed_part[0]:
                        w.closed_part = (m["k"], frozenset(m["due"]))
                    w.closes += 1
                    self._due.update(self.robots)
            elif kind == "faults":
                self._new_link_table(self._from_sim("faults", ev.payload)["faults"])
        except protocol.ProtocolError as err:
            self.world.dropped.drop(err.reason)

    def _entry(self, kind: str, key_id: int, entry: Any) -> None:
        """One message of a sample on robot key_id's key (the sample's one message or an
        entry of its batch, not yet checked): stored in the world tables. A pose is for
        a robot hosted here (the simulator batches the poses of one process; others are
        not this process's and are passed over); another robot's entries must come from
        key_id's process (``wrong_sender``)."""
        if kind == "pose":
            if not isinstance(entry, dict):
                raise protocol.ProtocolError("schema", "a pose that is not a map")
            if entry.get("id") in self.robots:
                m = self._sim_says("pose", protocol.check("pose", entry))
                p = np.array(m["p"])
                trust.check_pose(p, self.setup.region)
                self.world.poses[m["id"]] = (m["k"], p)
                self.world.told(m["k"])
                self._due.add(m["id"])
            return
        rid = entry.get("id") if isinstance(entry, dict) else None
        if type(rid) is not int or rid < 0:
            raise protocol.ProtocolError("schema", f"a {kind} without a robot id")
        self.world.holders.check_batch(key_id, rid)
        self._heard_of(rid)
        if kind in ("centroid", "plan"):
            # checked only when a hosted robot needs it (most are not neighbours)
            self.world.raw.setdefault(rid, []).append((kind, entry))
            return
        m = protocol.check("position", entry)
        p = np.array(m["p"])
        self._vet_position(m, p)
        self.world.positions.setdefault(m["k"], {})[rid] = p
        self.world.remember(self.world.latest_pos, rid, m["k"], p)
        for robot in self.robots.values():
            if robot.k == m["k"]:
                robot.awaiting.discard(rid)
        if "u" in m:  # checked once a hosted robot uses it (_checked_plan)
            self.world.plans.setdefault(rid, {})[m["uk"]] = m["u"]

    def _from_sim(self, kind: str, raw: bytes) -> dict[str, Any]:
        """A decoded world or link-fault table, checked by ``_sim_says``."""
        return self._sim_says(kind, protocol.decode(kind, raw))

    def _sim_says(self, kind: str, m: dict[str, Any]) -> dict[str, Any]:
        """A pose, world or link-fault table, ``not_the_sim`` unless it names the
        simulator of the scenario (blind forgery only, as for controls)."""
        if self.setup.sim is not None and m.get("sim") != self.setup.sim:
            raise trust.refuse(trust.NOT_THE_SIM, f"a {kind} from {m.get('sim')!r}")
        return m

    def _sim_token(self, nonce: str, kind: str) -> None:
        """The simulator's token ``alive/sim/<nonce>`` came (``alive``) or went. Only the
        token of the simulator the scenario names counts: a stranger's token that comes
        and goes must not end the agent. A cut link makes every remote token vanish and
        come back on reconnect: only a simulator gone for SIM_GRACE ends the agent."""
        if self.setup.sim is not None and nonce != self.setup.sim:
            return
        if kind == "alive":
            self.world.sim_seen.add(nonce)
        self.world.sim_gone_since = time.monotonic() if kind == "gone" else None

    def _world_of(self, rid: int, k: int) -> Members | None:
        """The world of step k, for a sample robot rid sent at step k: ``wrong_step`` if
        that world has not come (the simulator publishes a step's world before its poses,
        and a robot's samples of the step follow its pose, so through the router the
        world arrives first), ``not_member`` if rid is not in it; None for a step whose
        world is forgotten already (a late sample, not checked against it)."""
        if k > max(self.world.members, default=-1):
            raise trust.refuse(trust.WRONG_STEP, f"robot {rid}'s step {k} has no world yet")
        members = self.world.members.get(k)
        if members is not None and rid not in members.order:
            raise trust.refuse(trust.NOT_MEMBER, f"robot {rid} is not in the world of step {k}")
        return members

    def _vet_position(self, m: dict[str, Any], p: FloatArray) -> None:
        """A decoded position p [m] checked against what this agent knows (its world's
        step, members and tiles: ``wrong_step``, ``not_member``, ``wrong_position``),
        and the step of the plan it carries; the plan itself is checked when it is used
        (``_checked_plan``)."""
        rid, k = m["id"], m["k"]
        trust.check_pose(p, self.setup.region)
        members = self._world_of(rid, k)
        if members is not None and members.tiles[members.order[rid]] != self.setup.grid.index(p):
            raise trust.refuse(trust.WRONG_POSITION, f"robot {rid} is not in that tile")
        if "uk" in m and m["uk"] >= k:
            raise trust.refuse(trust.WRONG_STEP, f"a plan of step {m['uk']} sent at step {k}")

    def _new_link_table(self, table: dict[str, Any]) -> None:
        """The simulator changed the link faults (injected at runtime): rebuild the hook,
        keeping its counts and unreported decisions."""
        if self.link_factory is None:
            self.world.dropped.drop("no_fault_support")  # a plain agents.node.agent process
            return
        try:
            link = self.link_factory(table, list(self.robots), self.setup.params.h_c)
        except ValueError as err:  # the plan's own validation (FaultPlanError)
            raise protocol.ProtocolError("schema", f"faults table: {err}") from err
        if self.link is not None:
            link.decisions.update(self.link.decisions)
            link.log[:0] = self.link.log
        self.link = link

    def _decode_pending(self, rid: int) -> None:
        """Decode robot rid's queued centroid and plan payloads into the tables."""
        pending = self.world.raw.pop(rid, None)
        if not pending:
            return
        for kind, entry in pending:
            try:
                m = protocol.check(kind, entry)
                self._world_of(rid, m["k"])
                if kind == "centroid":
                    c = np.array(m["c"])
                    own = self.world.positions.get(m["k"], {}).get(rid)
                    trust.check_centroid_point(c, self.setup.region, own)
                    self.world.centroids.setdefault(m["k"], {})[rid] = c
                    self.world.remember(self.world.latest_cen, rid, m["k"], c)
                else:
                    trust.check_plan(
                        m["u"], self.setup.params.horizon, self.setup.input_bound, m["cost"]
                    )
                    self.world.plans.setdefault(rid, {})[m["k"]] = np.array(m["u"], dtype=float)
            except protocol.ProtocolError as err:
                self.world.dropped.drop(err.reason)

    # -- the step ----------------------------------------------------------------------

    def _publish(self, kind: str, rid: int, k: int, t: float, **fields: Any) -> None:
        """A robot's message (a plan), sent with the others' of this round (``_flush``)."""
        msg = protocol.message(kind, k, t, id=rid, **fields)
        self.outbox.setdefault((kind, None), []).append(msg)

    def _publish_in_tile(self, kind: str, robot: Robot, **fields: Any) -> None:
        """A position or centroid, under the tile of the robot's position, sent with the
        others' of this round in that tile (``_flush``); kept as the latest of its kind
        (for gets) before it goes out."""
        tile = self.setup.grid.xy(robot.position)
        msg = protocol.message(kind, robot.k, robot.t, id=robot.id, **fields)
        key = protocol.tile_key(self.swarm, robot.id, tile, kind)
        self.latest[(robot.id, kind)] = (tile, key, protocol.pack(msg))
        self.outbox.setdefault((kind, tile), []).append(msg)

    def _flush(self) -> None:
        """Send what the hosted robots published in this round: one sample per kind and
        tile for all of them (``protocol.batches``), under the first one's key."""
        for (kind, tile), msgs in self.outbox.items():
            for first, payload in protocol.batches(msgs):
                if tile is None:
                    key = protocol.key(self.swarm, "agent", first, kind)
                else:
                    key = protocol.tile_key(self.swarm, first, tile, kind)
                self.bus.put(key, payload)
        self.outbox.clear()

    def _look(self, robot: Robot, members: Members) -> None:
        """Hear the tiles within the robot's view (subscribing to new ones and asking for
        their latest samples) and expect the world's robots in them."""
        tiles = self.setup.grid.within(robot.position, robot.view)
        new = self.view.want(robot.id, tiles)
        if new:
            self.view.ask(new)  # the replies come as samples, like the subscriptions'
        expected = [j for j in members.in_tiles(tiles) if j != robot.id]
        robot.in_view = {j: robot.in_view.get(j, robot.k) for j in expected}
        robot.expected = expected
        w = self.world
        have = w.positions.get(robot.k, {})
        robot.awaiting = {
            j
            for j in expected
            if j not in have
            and j not in w.gone
            and not w.written_off(w.latest_pos, j, robot.k, robot.in_view[j])
        }

    def _enter(self, robot: Robot, phase: str, now: float) -> None:
        """The robot starts waiting in ``phase`` at monotonic time ``now`` [s]: until what
        it waits for has come, or the step is over (``World.over``), or, while a link
        fault may lose it (``LinkHook.lossy``), a third of the step timeout has passed."""
        robot.phase, robot.t_phase = phase, now
        robot.waiting = {}
        robot.deadline = self._deadline(robot.k, now)

    def _deadline(self, k: int, now: float) -> float:
        """[s] monotonic end of a wait begun at ``now`` in step k: the user's short
        deadline (``LOSSY_WAITS`` per step timeout) while this process's links may lose
        samples, else none: lockstep waits for liveness."""
        if self.link is not None and self.link.lossy(k):
            return now + self.setup.step_timeout / LOSSY_WAITS
        return math.inf

    def advance(self, robot: Robot, now: float) -> bool:
        """Move one robot through as many phases as its data allows; True if it moved.

        Lockstep waits for liveness, not for speed: a robot waits for what it expects
        from robots whose tokens are alive until it has come or the step is over
        (``World.over``: the simulator closed it, having heard nothing new for its step
        timeout, or moved on), or, while a link fault may lose it, its deadline passed
        (``_deadline``). A robot still in a step the simulator has moved on from gives
        that step up (the simulator held it still) and takes the new one."""
        moved = False
        w = self.world
        if robot.phase != "pose" and w.newest > robot.k:  # its plan is missed already
            robot.to_pose()
        if robot.phase == "pose":
            pose = w.poses.get(robot.id)
            if pose is None or pose[0] <= robot.k:
                return False
            k = pose[0]
            members = w.members.get(k)
            if members is None:  # the world of step k is published just before its poses
                if robot.pose_seen != k:
                    robot.pose_seen, robot.deadline = k, self._deadline(k, now)
                if not w.over(k, positions=True) and now < robot.deadline:
                    return False
                robot.deadline = math.inf
                members = w.members_at(k)  # lost: the newest world before it
            robot.exact_view = members is not None and members.k == k
            robot.k, robot.position = k, pose[1]
            robot.t = robot.k * self.setup.params.h_c
            robot.prev_expected = robot.expected
            self._look(robot, members or Members.of(k, [], []))
            w.positions.setdefault(robot.k, {})[robot.id] = robot.position
            w.remember(w.latest_pos, robot.id, robot.k, robot.position)
            self._heard_of(robot.id)  # for the robots hosted here too
            plan: dict[str, Any] = {}
            if robot.own_plan is not None:
                plan = {"u": robot.own_plan.tolist(), "uk": robot.k_plan}
            self._publish_in_tile("position", robot, p=robot.position.tolist(), **plan)
            self._enter(robot, "positions", now)
            moved = True
        if robot.phase == "positions":
            missing = robot.awaiting  # emptied as their positions come (handle)
            over = w.over(robot.k, positions=True) or now >= robot.deadline
            if missing and not over:
                self._wait_on(robot, missing)
                return moved
            t0 = time.perf_counter()
            known = {j: w.recent(w.latest_pos, j, robot.k) for j in robot.expected}
            others = [j for j, p in known.items() if p is not None]
            pts = np.array([known[j] for j in others]).reshape(-1, 2)
            cell = voronoi_cell(self.setup.region, robot.id, robot.position, others, pts)
            certified = cell.reach <= robot.view
            if not certified and not over:
                # the cell may depend on robots in tiles not heard: widen, ask, cut again
                robot.view = cell.reach + self.setup.view_margin
                members = w.members_at(robot.k)
                self._look(robot, members or Members.of(robot.k, [], []))
                return True
            robot.stale += bool(missing)
            robot.timings = {
                "wait_positions": now - robot.t_phase,
                "cell": time.perf_counter() - t0,
            }
            robot.cell = cell
            complete = not missing and len(others) == len(robot.expected)
            robot.cell_exact = robot.exact_view and certified and complete
            robot.phase = "cut"  # its centroid comes in _measure, with the others' cut now
            return True
        if robot.phase == "centroids":
            over = w.over(robot.k) or now >= robot.deadline
            if (
                robot.waiting
                and not over
                and robot.closes_seen == w.closes
                and not self._heard_anew(robot.waiting)
            ):
                self._wait_on(robot, robot.waiting)
                return moved
            for j in robot.neighbours:
                self._decode_pending(j)
            cens = w.centroids.get(robot.k, {})
            waiting = [
                j
                for j in robot.neighbours
                if j not in cens
                and j not in w.gone
                and not w.written_off(w.latest_cen, j, robot.k, robot.in_view[j])
            ]
            # a plan of step k-1 rides on the position of step k: once that came without
            # one, the neighbour has none (it missed step k-1), and nobody waits for it
            have = w.positions.get(robot.k, {})
            waiting += [
                j
                for j in robot.neighbours
                if j in robot.prev_expected
                and j not in w.gone
                and j not in have
                and robot.k > 0
                and (robot.k - 1) not in w.plans.get(j, {})
            ]
            waiting = [j for j in waiting if not w.released(robot.k, j)]
            if waiting and not over:
                robot.waiting = {j: w.heard[j] for j in waiting}
                robot.closes_seen = w.closes
                self._wait_on(robot, robot.waiting)
                return moved
            robot.stale += bool(waiting)
            self._solve(robot, now)
            robot.to_pose()
            moved = True
        return moved

    def _measure(self, now: float) -> None:
        """The centroids of the robots whose cells were cut in this round, their moments
        integrated in one batch (``all_cell_metrics``: each robot's numbers, to the bit,
        as ``cell_metrics`` gives them alone), published; they go on to wait for their
        neighbours' centroids. A batch that fails on absurd numbers is done robot by
        robot, and each robot's centroid is taken under ``_safely``, so that only the
        robot whose cell or centroid fails gives up its step."""
        cut = [r for r in self.robots.values() if r.phase == "cut"]
        if not cut:
            return
        self._due.update(r.id for r in cut)  # on to the centroids phase (or given up)
        t0 = time.perf_counter()
        cells = []
        for robot in cut:
            assert robot.cell is not None  # set with the cut phase, cleared on leaving it
            cells.append(robot.cell)
        try:
            metrics = all_cell_metrics(cells, self.setup.density)
        except (ArithmeticError, ValueError):
            for robot in cut:
                self._safely(robot, partial(self._centroid_alone, robot, now))
            return
        share = (time.perf_counter() - t0) / len(cut)
        for robot, met in zip(cut, metrics, strict=True):
            self._safely(robot, partial(self._centroid, robot, met, share, now))

    def _centroid_alone(self, robot: Robot, now: float) -> bool:
        """``_centroid`` from the robot's cell's metrics computed for it alone."""
        assert robot.cell is not None
        t0 = time.perf_counter()
        met = cell_metrics(robot.cell, self.setup.density)
        return self._centroid(robot, met, time.perf_counter() - t0, now)

    def _centroid(self, robot: Robot, met: CellMetrics, spent: float, now: float) -> bool:
        """Robot's centroid of this step from its cell's metrics (``spent`` [s]: its share
        of computing them): kept, published, and the robot waits for its neighbours'
        (True: it moved on)."""
        w, cell = self.world, robot.cell
        assert cell is not None
        robot.timings["centroid"] = spent
        robot.centroid, robot.neighbours = met.centroid, cell.neighbours
        w.centroids.setdefault(robot.k, {})[robot.id] = robot.centroid
        w.remember(w.latest_cen, robot.id, robot.k, robot.centroid)
        self._heard_of(robot.id)
        self._publish_in_tile(
            "centroid",
            robot,
            c=robot.centroid.tolist(),
            neighbours=list(cell.neighbours),
            mass=met.mass,
            cost=met.cost,
            exact=robot.cell_exact,
        )
        robot.view = cell.reach + self.setup.view_margin  # for the next step
        robot.cell = None
        self._enter(robot, "centroids", now)
        return True

    def _heard_of(self, rid: int) -> None:
        """Something of robot rid came (a sample's entry, its token gone, or a message
        of a robot hosted here): counted in ``World.heard``, and the hosted robots that
        wait for something of rid are due to be advanced."""
        self.world.heard[rid] += 1
        waiters = self._waiters.pop(rid, None)
        if waiters:
            self._due |= waiters

    def _wait_on(self, robot: Robot, ids: Iterable[int]) -> None:
        """The robot waits for something of these robots: it is due again once anything
        of one of them comes (``_heard_of``), a world or a close comes, or at the latest
        after IDLE_WAIT with nothing at all."""
        for j in ids:
            self._waiters.setdefault(j, set()).add(robot.id)

    def _heard_anew(self, waiting: dict[int, int]) -> bool:
        """Whether anything came of a robot since ``waiting`` counted it (World.heard)."""
        heard = self.world.heard
        return any(heard[j] != seen for j, seen in waiting.items())

    def _checked_plan(self, j: int, k_plan: int) -> FloatArray | None:
        """Robot j's plan of step k_plan (N,2) [m/s], checked the first time it is used
        (one that rode on a position comes as it arrived); one that fails is dropped,
        counted, and forgotten."""
        u = self.world.plans[j][k_plan]
        if isinstance(u, np.ndarray):
            return u
        try:
            pts = protocol.points(u, "u")
            trust.check_plan(pts, self.setup.params.horizon, self.setup.input_bound)
        except protocol.ProtocolError as err:
            self.world.dropped.drop(err.reason)
            del self.world.plans[j][k_plan]
            return None
        checked = np.array(pts, dtype=float)
        self.world.plans[j][k_plan] = checked
        return checked

    def _neighbour_plan(self, j: int, k: int) -> FloatArray | None:
        """j's plan as if made at k-1: an older one is shifted by its extra age."""
        while True:  # a plan that fails its check is forgotten: then the one before it
            k_plan = self.world.latest_plan_before(j, k)
            if k_plan is None:
                return None
            u = self._checked_plan(j, k_plan)
            if u is not None:
                break
        if k - 1 - k_plan > self.world.stale_limit:
            return None
        extra = (k - 1 - k_plan) * self.setup.params.update_every
        if extra <= 0:
            return u
        out = np.zeros_like(u)
        if extra < len(u):
            out[: len(u) - extra] = u[extra:]
        return out

    def _solve(self, robot: Robot, now: float) -> None:
        w = self.world
        own = RobotView(robot.id, robot.position, robot.centroid, robot.own_plan)
        nbrs = []
        for j in robot.neighbours:  # the staleness rule: recent data or none
            p = w.recent(w.latest_pos, j, robot.k)
            c = w.recent(w.latest_cen, j, robot.k)
            if p is not None and c is not None:
                nbrs.append(RobotView(j, p, c, self._neighbour_plan(j, robot.k)))
        t0 = time.perf_counter()
        res = robot.controller.step(own, nbrs)
        if self.link is not None and (extra := self.link.extra_compute(robot.id, robot.k)) > 0:
            time.sleep(extra)  # the injected "slow" fault: this step takes longer
        compute = time.perf_counter() - t0
        robot.own_plan, robot.k_plan = res.plan, robot.k
        # the next step's tiles, declared before the plan: the simulator steps on only
        # once it has every plan, so they are heard before anyone publishes in them. They
        # cover the view from wherever the robot is next (one step move away): a tile
        # first wanted at the next pose would be asked for with a get, which a busy
        # process may not answer in time
        reach = robot.view + self.setup.step_move
        self.view.want(robot.id, self.setup.grid.within(robot.position, reach))
        timings = {**robot.timings, "wait_centroids": now - robot.t_phase, **res.timings}
        w.plans.setdefault(robot.id, {})[robot.k] = res.plan
        self._heard_of(robot.id)
        self._publish(
            "plan",
            robot.id,
            robot.k,
            robot.t,
            u=res.plan.tolist(),
            fallback=res.fallback,
            cost=res.cost,
            status=res.status[:64],
            dropped=w.dropped.total(),
            stale=robot.stale,
            **(
                {
                    "faults": dict(self.link.decisions),
                    "fault_log": self.link.take_log(FAULT_LOG_LIMIT),
                }
                if self.link is not None
                else {}
            ),
            compute=compute,
            timings=timings,
            rx=self.rx / len(self.robots),
            rx_bytes=self.rx_bytes / len(self.robots),
        )

    def _sim_lost(self) -> bool:
        """The simulator's token has been missing for longer than ``sim_grace`` [s]."""
        since = self.world.sim_gone_since
        return since is not None and time.monotonic() - since > self.sim_grace

    def _receive(self, ev: Event) -> None:
        """One incoming sample, through the link faults if any (a held one comes later)."""
        if ev.kind == "put":
            self.rx += 1
            self.rx_bytes += len(ev.payload)
        if self.link is None:
            self.handle(ev)
            return
        now = time.monotonic()
        for delay, out in self.link.filter(ev, self.swarm):
            if delay <= 0:
                self.handle(out)
            else:
                self._seq += 1
                heapq.heappush(self._held, (now + delay, self._seq, out))

    def _release_held(self, now: float) -> None:
        while self._held and self._held[0][0] <= now:
            self.handle(heapq.heappop(self._held)[2])

    def _advance_safely(self, robot: Robot, now: float) -> bool:
        """``advance`` under ``_safely``."""
        return self._safely(robot, partial(self.advance, robot, now))

    def _safely(self, robot: Robot, action: Callable[[], bool]) -> bool:
        """``action()`` for robot, and a step whose arithmetic fails on what arrived
        (numbers that are finite but absurd) is given up: counted as ``compute_error``,
        the robot waits for its next pose, and the simulator holds it still for this
        one."""
        try:
            return action()
        except (ArithmeticError, ValueError) as err:
            self.world.dropped.drop("compute_error")
            print(f"drhcc agent: robot {robot.id}, step {robot.k}: {err!r}", file=sys.stderr)
            robot.to_pose()
            return False

    def run(self) -> None:
        """Drain events and advance robots until the simulator says stop or vanishes."""
        while not (self.world.stop or self._sim_lost()):
            now = time.monotonic()
            self._release_held(now)
            due, self._due = self._due, set()
            for robot in self.robots.values():  # in the hosts' order, as always
                if robot.id in due and self._advance_safely(robot, now):
                    self._due.add(robot.id)  # it may move on further in the next round
            self._measure(now)
            self._flush()
            if self._due:
                continue
            # nothing to do until something arrives, a held sample or a lossy wait is due;
            # wake up at least every IDLE_WAIT to see whether the simulator is lost
            wakes = [IDLE_WAIT + now, *(r.deadline for r in self.robots.values())]
            wakes += [self._held[0][0]] if self._held else []
            ev = self.bus.next_event(max(min(wakes) - now, 0.0))
            if ev is None:  # a quiet spell or a deadline: every robot looks again
                self._due.update(self.robots)
            else:
                self._receive(ev)
                # drain whatever else already arrived before stepping again
                while (ev := self.bus.next_event(0)) is not None:
                    self._receive(ev)
            ks = [r.k for r in self.robots.values()]
            if ks and min(ks) > self._pruned_at:
                self._pruned_at = min(ks)
                self.world.forget_before(min(ks) - 1)
                self.view.prune()


if __name__ == "__main__":  # python -m agents.node.agent, the same as drhcc agent
    from agents.node.cli import main

    sys.exit(main())
