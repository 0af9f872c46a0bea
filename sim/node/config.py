"""How the simulator runs one swarm (``SimConfig``): fixed for the whole run, and the
defaults its step timeout comes from."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

from agents.geometry.tiles import TileGrid
from agents.hearing.heard import STALE_LIMIT
from agents.hearing.setup import step_time
from agents.net import protocol
from agents.net.bus import LEASE_MS
from agents.node.agent import SIM_GRACE
from sim.record.outputs import SCENE_HZ
from sim.world.scenario import Scenario

#: [s] how long a step may go without news (no robot's first position, centroid or plan of
#: the step arriving) before the simulator closes it, and then before it gives up the
#: plans still missing (docs/reliability.md, "Lockstep waits for liveness")
DEFAULT_STEP_TIMEOUT = 2.0
LINK_FAULT_STEP_TIMEOUT = 0.3  # [s] where waiting out losses is normal


def step_timeout_for(given: float | None, link_faults: bool, hold: bool) -> float:
    """The step timeout [s] of a run: the one given, else LINK_FAULT_STEP_TIMEOUT when
    link faults that lose samples are planned (``link_faults``: drop, corrupt, partition)
    or may be injected (a held run), else DEFAULT_STEP_TIMEOUT."""
    if given is not None:
        return float(given)
    return LINK_FAULT_STEP_TIMEOUT if link_faults or hold else DEFAULT_STEP_TIMEOUT


STARTUP_TIMEOUT = 120.0  # [s] for every scenario robot's token to appear


def tile_grid(scenario: Scenario) -> TileGrid:
    """The swarm's tiles (served to every agent with the scenario)."""
    return TileGrid.for_swarm(scenario.region, len(scenario.ids))


@dataclass(frozen=True)
class SimConfig:
    """How the simulator runs one swarm: fixed for the whole run."""

    scenario: Scenario
    swarm: str = "default"  # the key prefix drhcc/<swarm>/ of all its traffic
    step_timeout: float = DEFAULT_STEP_TIMEOUT  # [s] of silence before a step closes
    stale_limit: int = STALE_LIMIT  # [steps] the agents' staleness rule (served to them)
    #: [s] an outage the run outlives: an emptied world waits this long for its robots
    #: to come back, and so does the simulator after its own freeze
    sim_grace: float = SIM_GRACE
    lease: float = LEASE_MS / 1000  # [s] the Zenoh lease of every session of the swarm
    hold: bool = False  # run to the end of the duration even once converged
    wall_limit: float | None = None  # [s] of wall time: end the run then (soak tests)
    seed: int = 0  # for random choices of runtime faults (an added robot's position)
    scene_hz: float = SCENE_HZ  # [1/s of sim time] the scene and world/cells (first, last)
    #: "lockstep" (the simulator waits for every plan) or "realtime" (it runs on the
    #: wall clock at ``speed`` sim seconds per wall second; robots plan on their timers)
    clock: str = "lockstep"
    speed: float = 1.0

    @property
    def realtime(self) -> bool:
        return self.clock == "realtime"

    @property
    def step_time(self) -> float:
        """[s] sim time per step k of the simulator's messages (``setup.step_time``)."""
        return step_time(self.scenario.params, self.realtime)

    @property
    def truth_limit(self) -> int:
        """[steps k] how old an agent's message may be and still be checked against the
        truth: the staleness rule's limit in lockstep; in real time, where step k is a
        sensing tick, the oldest data a robot uses (its horizon N) plus the staleness
        limit's updates."""
        p = self.scenario.params
        if self.realtime:
            return p.horizon + self.stale_limit * p.update_every
        return self.stale_limit

    @property
    def prefix(self) -> str:
        return protocol.key(self.swarm)

    @property
    def request_key(self) -> str:
        """Where ``drhcc faults`` sends its requests."""
        return protocol.key(self.swarm, "fault", "request")

    @cached_property
    def grid(self) -> TileGrid:
        return tile_grid(self.scenario)
