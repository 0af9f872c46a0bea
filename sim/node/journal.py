"""What the simulator process writes down: every raw sample, the world events, each update.

Into the run's MCAP file (``sim.record.recording.Recorder``; none: nothing is written,
the events are still kept for the result):

- every sample seen on ``drhcc/<swarm>/**`` and every one the simulator sends, verbatim
  (log time = receive or send time, publish time = the sim time of the current step),
  timed, since recording is not the simulator's own work;
- the liveliness tokens that come and go, as log lines;
- world events (faults, departures, arrivals, neighbour changes, errors) as log lines
  and on ``world/events``; the markers among them also go on the time plots;
- every update on the ``world/*`` channels the in-process runner writes too, and the
  Foxglove scene at the scene's rate.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from agents.geometry.voronoi import Cell
from agents.net import protocol
from sim.record.foxglove import write_foxglove, write_log, write_metrics
from sim.record.outputs import SCHEMA_VERSION, body_size, scene_due, step_messages
from sim.record.recording import Recorder
from sim.world.records import StepRecord
from sim.world.scenario import Scenario

#: the log level of a world event by its kind (foxglove.Log: 2 INFO, 3 WARNING, 4 ERROR)
LEVELS = {"fault": 3, "error": 4}


@dataclass
class Journal:
    """The recording of one swarm's run (see the module docstring)."""

    recorder: Recorder | None
    scenario: Scenario
    swarm: str
    scene_hz: float  # [1/s of sim time] the scene and world/cells (first, last always)
    #: [s] sim time per step k: h_c in lockstep (an update), dt in real time (a tick);
    #: None: h_c
    step_time: float | None = None
    events: list[tuple[float, str]] = field(default_factory=list)  # (t [s], text) markers
    #: robot -> its neighbours at the last update (a change is a world event)
    neighbour_sets: dict[int, tuple[int, ...]] = field(default_factory=dict)
    #: [s] wall and thread CPU time spent recording raw samples, summed
    raw_time: float = 0.0
    raw_cpu: float = 0.0

    @property
    def prefix(self) -> str:
        return protocol.key(self.swarm)

    @property
    def tick(self) -> float:
        """[s] sim time per step k (``step_time``, else h_c)."""
        return self.scenario.params.h_c if self.step_time is None else self.step_time

    def sim_time_ns(self, k: int) -> int:
        """[ns] the sim time t_k = k tick of step k."""
        return int(round(k * self.tick * 1e9))

    def raw(self, key: str, payload: bytes, log_time_ns: int, k: int) -> None:
        """One sample verbatim, during update k; its wall and CPU time add to
        ``raw_time`` and ``raw_cpu`` [s]."""
        if self.recorder is None:
            return
        t0, cpu0 = time.perf_counter(), time.thread_time()
        self.recorder.write_raw(
            key, payload, log_time_ns=log_time_ns, publish_time_ns=self.sim_time_ns(k)
        )
        self.raw_cpu += time.thread_time() - cpu0
        self.raw_time += time.perf_counter() - t0

    def token(self, kind: str, key: str, log_time_ns: int, k: int) -> None:
        """A liveliness token came (``alive``) or went (``gone``) during update k."""
        if self.recorder is None:
            return
        write_log(
            self.recorder,
            self.swarm,
            k * self.tick,
            f"{kind} {key}",
            log_time_ns=log_time_ns,
            publish_time_ns=self.sim_time_ns(k),
        )

    def event(self, t: float, text: str, marker: bool = True, **fields: Any) -> None:
        """A world event at sim time t [s] (foxglove.Log and world/events); markers
        (faults, departures, arrivals) also go on the time plots."""
        if marker:
            self.events.append((t, text))
        if self.recorder is None:
            return
        t_ns = int(round(t * 1e9))
        write_log(
            self.recorder,
            self.swarm,
            t,
            text,
            level=LEVELS.get(fields.get("kind", ""), 2),
            log_time_ns=time.time_ns(),
            publish_time_ns=t_ns,
        )
        self.recorder.write(
            f"{self.prefix}/world/events",
            {"v": SCHEMA_VERSION, "t": t, "text": text, "marker": marker, **fields},
            log_time_ns=time.time_ns(),
            publish_time_ns=t_ns,
        )

    def clock(self, t: float, clock: str, fields: dict[str, Any]) -> None:
        """How the run's time ran, once at its end (t [s]): ``world/clock`` with the
        clock ("lockstep" or "realtime") and what a real-time run measured of its
        robots' clocks (the summary's fields), which a replay reads back."""
        if self.recorder is None:
            return
        self.recorder.write(
            f"{self.prefix}/world/clock",
            {"v": SCHEMA_VERSION, "t": t, "clock": clock, **fields},
            log_time_ns=time.time_ns(),
            publish_time_ns=int(round(t * 1e9)),
        )

    def neighbours(self, t: float, cells: Sequence[Cell]) -> None:
        """A world event at t [s] for every robot whose neighbour set changed since the
        last update (not a marker)."""
        previous = self.neighbour_sets
        for cell in cells:
            if previous.get(cell.owner) != cell.neighbours:
                if cell.owner in previous:
                    self.event(
                        t,
                        f"robot {cell.owner} neighbours {list(cell.neighbours)}",
                        False,
                        kind="neighbours",
                        id=cell.owner,
                        neighbours=list(cell.neighbours),
                    )
                previous[cell.owner] = cell.neighbours

    def update(self, rec: StepRecord, dropped: dict[str, int]) -> None:
        """Update ``rec`` on world/* (its metrics with what was missed, dropped, stale
        and inexact), and the cells and the Foxglove scene at the scene's rate (the
        first and the final update always)."""
        if self.recorder is None:
            return
        t_ns = int(round(rec.t * 1e9))
        scene = scene_due(rec.k, self.tick, self.scene_hz, final=rec.plans is None)
        for kind, payload in step_messages(rec, rec.ids, cells=scene).items():
            if kind == "metrics":
                payload = {
                    **payload,
                    "missed": rec.missed,
                    "dropped": dropped,
                    "stale": rec.stale,
                    "inexact": rec.inexact,
                }
            self.recorder.write(
                f"{self.prefix}/world/{kind}",
                payload,
                log_time_ns=time.time_ns(),
                publish_time_ns=t_ns,
            )
        write_metrics(self.recorder, rec, self.swarm, log_time_ns=time.time_ns())
        if scene:
            write_foxglove(
                self.recorder,
                rec,
                rec.ids,
                self.swarm,
                region=self.scenario.region.vertices,
                robot_size=body_size(self.scenario.params.radius),
                dt=self.scenario.params.dt,
                log_time_ns=time.time_ns(),
            )
