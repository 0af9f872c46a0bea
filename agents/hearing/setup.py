"""What an agent learns from the simulator's ``sim/scenario`` message: its swarm's setup."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agents.arrays import FloatArray
from agents.control.params import ControllerParams, ParamsError
from agents.geometry.density import Density, DensityError, density_from_table
from agents.geometry.region import ConvexRegion, RegionError
from agents.geometry.tiles import TileGrid
from agents.hearing.heard import STALE_LIMIT
from agents.net import protocol, trust
from agents.values import integer, positive

#: a robot hears the tiles within its cell's reach plus this many times the farthest any
#: robot moves in one update, sqrt(2) u_max m dt [m] (it and its neighbours move, and the
#: reach with them); a cell that still reaches farther widens the view mid-step
VIEW_MARGIN_MOVES = 5.0
#: how a swarm's time runs: the simulator waits for every plan (lockstep), or runs on the
#: wall clock while every robot plans on its own timer (realtime)
CLOCKS = ("lockstep", "realtime")


def step_time(params: ControllerParams, realtime: bool) -> float:
    """[s] of sim time per step k of the simulator's messages: h_c in lockstep (one
    update), dt in real time (one sensing tick)."""
    return params.dt if realtime else params.h_c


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
    #: "lockstep", or "realtime": the simulator runs on the wall clock at ``speed`` sim
    #: seconds per wall second and every robot plans on its own timer
    clock: str = "lockstep"
    speed: float = 1.0

    @property
    def realtime(self) -> bool:
        return self.clock == "realtime"

    @property
    def tick(self) -> float:
        """[s] of sim time per step k of the simulator's messages (``step_time``)."""
        return step_time(self.params, self.realtime)

    @property
    def input_bound(self) -> float:
        """[m/s] the largest input a neighbour's plan may hold (agents.net.trust)."""
        return trust.input_bound(self.params, self.region)

    @property
    def step_move(self) -> float:
        """[m] the farthest a robot moves in one update: sqrt(2) u_max m dt (input box)."""
        p = self.params
        return math.sqrt(2.0) * p.u_max * p.update_every * p.dt

    @property
    def tick_move(self) -> float:
        """[m] rho, the farthest a robot moves in one step of dt (``trust.step_reach``)."""
        return trust.step_reach(self.params, self.region)

    @property
    def contact_reach(self) -> float:
        """[m] with bodies, the farthest apart two robots may be and still come within
        2 r of each other while the rows a robot plans with must keep them apart. In
        lockstep 2 r + 2 step_move, before the next update (each moves at most
        step_move). In real time 2 r + 3 N rho: a plan covers N ticks, the other robot's
        tile or announcement may be N ticks old, and each moves rho a tick. Every
        robot's view reaches this far (0 without bodies' safety)."""
        p = self.params
        if not p.buffered:
            return 0.0
        if self.realtime:
            return 2.0 * p.radius + 3.0 * p.horizon * self.tick_move
        return 2.0 * p.radius + 2.0 * self.step_move

    @property
    def view_margin(self) -> float:
        """[m] added to a cell's reach: VIEW_MARGIN_MOVES step moves."""
        return VIEW_MARGIN_MOVES * self.step_move

    def view_at_least(self, view: float) -> float:
        """[m] a robot's view: ``view`` [m], and with bodies at least ``contact_reach``
        (the rows of agents.machine.robot.guard_of need every robot that near)."""
        return max(view, self.contact_reach)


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
        clock = msg.get("clock", "lockstep")
        if clock not in CLOCKS:
            raise ParamsError(f"clock: must be one of {', '.join(CLOCKS)}, got {clock!r}")
        speed = positive(msg.get("speed", 1.0), "speed", ParamsError)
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
        clock,
        speed,
    )
