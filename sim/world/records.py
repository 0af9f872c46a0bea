"""What a run leaves: one record per update and the result of the whole run.

Both runners (``sim.world.local`` in one process, ``sim.node.simulator`` over the network) build the
same records through ``sim.world.lockstep``; the recording, replay, figures and bench read them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from agents.arrays import FloatArray
from sim.world.scenario import Scenario


@dataclass
class RunnerTimings:
    """[s] where the runner's own time went in one update; the robots' phases are
    ``StepRecord.timings``, summed over robots. In one process only ``cells``; in the
    simulator process every field."""

    #: in one process, every robot's cell and centroid (B1-B3); in the simulator, its
    #: own cut of the true cells for the record, while the agents work
    cells: float = 0.0
    #: from the step's start to its poses out: planned faults, the tokens, the world
    publish: float = 0.0
    wait_plans: float = 0.0  # waiting for the agents' centroids and plans
    handle: float = 0.0  # handling samples (the agents' and the tokens), within the wait
    finish: float = 0.0  # the centroids trusted or computed, the dynamics
    #: thread CPU time of the simulator's own phases, recording excluded (its waits
    #: take none; the other processes on its cores take none of it)
    cpu: float = 0.0
    record_raw: float = 0.0  # wall time of the raw samples recorded during the step
    record: float = 0.0  # wall time of recording the update after it
    record_cpu: float = 0.0  # thread CPU time of both recordings

    @property
    def own_wall(self) -> float:
        """[s] the simulator's own phases, wall time, recording excluded."""
        return self.publish + self.cells + self.handle + self.finish - self.record_raw

    @property
    def record_wall(self) -> float:
        """[s] recording the step: its update (after it) and the raw samples (during it)."""
        return self.record + self.record_raw

    def named(self) -> dict[str, float]:
        """Every field as ``sim_<name>``, for a table of phases beside the robots'."""
        return {f"sim_{f.name}": getattr(self, f.name) for f in fields(self)}


@dataclass
class StepRecord:
    """One update: the state at t_k and the plans computed from it."""

    k: int
    t: float  # [s]
    positions: FloatArray  # (n,2) [m]
    centroids: FloatArray  # (n,2) [m]
    cells: list[FloatArray]  # vertices per robot [m]
    neighbours: list[tuple[int, ...]]
    residual: float  # max_i |p_i - C_i| [m]
    J: float  # coverage cost
    H_star: float | None = None  # sum of local optimal costs
    plans: FloatArray | None = None  # (n,N,2) [m/s]
    fallbacks: int = 0
    wall: float = 0.0  # [s] compute time of this update
    timings: dict[str, float] = field(default_factory=dict)  # [s] robots' phases, summed
    runner: RunnerTimings = field(default_factory=RunnerTimings)  # [s] the runner's own
    missed: list[int] = field(default_factory=list)  # robots whose plan missed the deadline
    ids: list[int] = field(default_factory=list)  # robots in the world (rows); [] = the run's
    #: networked runs: the agents' waits that the step's close ended (they went on with
    #: older data), and the robots whose centroid the simulator did not take from their
    #: agent as exact (computed it itself: the agent's was not the true one, or missing)
    stale: int = 0
    inexact: list[int] = field(default_factory=list)
    #: the smallest distance between two robots' centres [m] at t_k and at every dt
    #: sample the update then moves through (inf: fewer than two robots), and the pairs
    #: closer than twice the robots' radius summed over those samples (collisions)
    min_separation: float = math.inf
    collisions: int = 0
    #: robots of radius r whose centroid lies beyond their buffered cell by more than the
    #: stop rule's tolerance: other robots' bodies keep them from it
    blocked: list[int] = field(default_factory=list)

    @property
    def exact(self) -> bool:
        """Every robot of this update planned on exact data, as in one process."""
        return not (self.missed or self.stale or self.inexact)


#: what ``RunResult.exact`` None reads as in the summary table, replay and inspect
NOT_APPLICABLE = "n/a (real time: robots plan on their own clocks, never as in one process)"


@dataclass
class RunResult:
    scenario: Scenario
    controller: str
    ids: list[int]
    steps: list[StepRecord]
    converged: bool
    wall_time: float  # [s]
    left_region: int  # robot-steps (dt steps) outside S
    fallbacks: int
    missed: int = 0  # robot-updates whose plan missed the deadline (networked runs)
    dropped: dict[str, int] = field(default_factory=dict)  # malformed payloads by reason
    stale: int = 0  # agent waits that hit their deadline (networked runs)
    removed: list[dict[str, Any]] = field(default_factory=list)  # {id, t [s], cause}
    added: list[dict[str, Any]] = field(default_factory=list)  # {id, t [s], cause}
    events: list[tuple[float, str]] = field(default_factory=list)  # (t [s], text)
    link: dict[str, int] = field(default_factory=dict)  # link-fault decisions by kind
    #: samples (and bytes) an agent process received per step per hosted robot: median
    #: and max over robots (networked runs)
    received_per_robot_step: dict[str, float] = field(default_factory=dict)
    #: why the run ended before its time, if it failed (the world emptied): one line
    failure: str | None = None
    #: how the swarm's time ran: "lockstep", or "realtime" with what its clocks measured
    #: (``sim.node.realtime.ClockStats.summary``)
    clock: str = "lockstep"
    realtime: dict[str, Any] = field(default_factory=dict)

    @property
    def min_separation(self) -> float:
        """[m] the closest two robots' centres came at any dt sample (inf: never two)."""
        return min((s.min_separation for s in self.steps), default=math.inf)

    @property
    def collisions(self) -> int:
        """Pairs of robots closer than twice their radius, summed over the dt samples."""
        return sum(s.collisions for s in self.steps)

    @property
    def blocked(self) -> list[int]:
        """The robots that other robots' bodies keep from their centroid at the last
        update."""
        return list(self.steps[-1].blocked) if self.steps else []

    @property
    def deadlocked(self) -> bool:
        """The run converged (every robot at the point of its buffered cell nearest its
        centroid) but some robot is ``blocked``: the swarm is at rest short of a centroidal
        Voronoi configuration, held there by its own bodies."""
        return self.converged and bool(self.blocked)

    @property
    def inexact(self) -> int:
        """Robot-updates whose centroid the simulator could not take from the agent."""
        return sum(len(s.inexact) for s in self.steps)

    @property
    def inexact_steps(self) -> int:
        """Updates in which some robot planned on data that was not exact."""
        return sum(not s.exact for s in self.steps)

    @property
    def exact(self) -> bool | None:
        """The run is the in-process run of its scenario: no wait ran out (``stale``), no
        plan was missed, and every centroid the simulator took was the agent's exact one.
        None (not applicable) for a real-time run: its robots plan on their own clocks
        from data of different ages, so it is never the in-process run, and nothing in it
        could be."""
        if self.clock == "realtime":
            return None
        return self.stale == 0 and self.missed == 0 and self.inexact_steps == 0

    def step_ids(self, step: StepRecord) -> list[int]:
        """The robots of one step's rows (they change when robots leave or join); a step
        with no rows has none (the world emptied), not the run's."""
        return step.ids if step.ids or len(step.positions) == 0 else self.ids

    @property
    def all_ids(self) -> list[int]:
        """Every robot that was ever in the world, first appearance first."""
        seen: dict[int, None] = {}
        for s in self.steps:
            seen.update(dict.fromkeys(self.step_ids(s)))
        return list(seen)

    @property
    def trajectory(self) -> FloatArray:
        """(updates, robots, 2) positions [m], one column per robot of ``all_ids``; NaN
        where a robot was not in the world."""
        cols = {rid: n for n, rid in enumerate(self.all_ids)}
        out = np.full((len(self.steps), len(cols), 2), np.nan)
        for i, s in enumerate(self.steps):
            for rid, p in zip(self.step_ids(s), s.positions, strict=True):
                out[i, cols[rid]] = p
        return out


@dataclass
class RxMeter:
    """What agent processes received, from the ``rx`` counters on their plans: samples
    and bytes received so far divided by the robots the process hosts."""

    first: dict[int, tuple[int, float, float]] = field(default_factory=dict)  # k, rx, bytes
    last: dict[int, tuple[int, float, float]] = field(default_factory=dict)

    def note(self, rid: int, k: int, rx: float, rx_bytes: float) -> None:
        self.first.setdefault(rid, (k, rx, rx_bytes))
        if k > self.last.get(rid, (-1, 0.0, 0.0))[0]:
            self.last[rid] = (k, rx, rx_bytes)

    def per_robot_step(self) -> dict[str, float]:
        """Per robot and step: median and max over robots of
        (rx_last - rx_first) / (k_last - k_first), samples and bytes."""
        rates, byte_rates = [], []
        for rid, (k0, rx0, b0) in self.first.items():
            k1, rx1, b1 = self.last[rid]
            if k1 > k0:
                rates.append((rx1 - rx0) / (k1 - k0))
                byte_rates.append((b1 - b0) / (k1 - k0))
        if not rates:
            return {}
        return {
            "median": float(np.median(rates)),
            "max": float(np.max(rates)),
            "bytes_median": float(np.median(byte_rates)),
            "bytes_max": float(np.max(byte_rates)),
        }
