"""The simulator process: true positions, the lockstep clock, the recording.

Per update k: publish every robot's ``robot/<id>/pose``; collect ``agent/<id>/plan`` for
step k from every robot in the world until all have arrived or the step deadline passes
(a late robot holds still and the miss is recorded); integrate p(t + dt) = p(t) + dt u
for m = update_every steps; compute cells, centroids and the metrics from the true
positions; record. Every sample seen on ``drhcc/<swarm>/**`` goes to the MCAP file as it
arrives (log time = receive time, publish time = the sim time of the current step), next
to the per-update ``world/*`` channels that the in-process runner writes too.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from functools import cached_property, partial
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.errors import DrhccError
from agents.node import protocol
from agents.node.agent import STALE_LIMIT
from agents.node.bus import Bus, Event
from agents.voronoi import Cell, all_cells, cell_metrics
from faults.link import partition_at
from faults.plan import plan_from_table
from sim.injection import handle_request
from sim.local import RunResult, StepRecord, integrate, residual_of
from sim.record.foxglove import LOG_SCHEMA, log_message, write_foxglove
from sim.record.outputs import SCHEMA_VERSION
from sim.record.outputs import _step_messages as step_messages
from sim.record.recording import Recorder
from sim.scenario import Scenario

FloatArray = NDArray[np.float64]
DEFAULT_STEP_TIMEOUT = 2.0  # [s] per wait in lockstep
STARTUP_TIMEOUT = 120.0  # [s] for every scenario robot's token to appear


class StartupError(DrhccError, RuntimeError):
    """Not every robot of the scenario showed up in time, or their agents failed."""

    exit_code = 1


def scenario_message(
    scenario: Scenario,
    swarm: str,
    step_timeout: float,
    extra_ids: tuple[int, ...] = (),
    faults: dict[str, Any] | None = None,
    stale_limit: int = STALE_LIMIT,
) -> bytes:
    """The ``sim/scenario`` payload agents fetch at start."""
    params = asdict(scenario.params)
    return protocol.encode(
        "scenario",
        0,
        0.0,
        swarm=swarm,
        region=scenario.region.vertices.tolist(),
        density=scenario.density_table,
        params=params,
        ids=list(scenario.ids) + [i for i in extra_ids if i not in scenario.ids],
        positions=np.asarray(scenario.positions).tolist(),
        step_timeout=step_timeout,
        stale_limit=stale_limit,
        **({"faults": faults} if faults else {}),
    )


@dataclass
class Simulator:
    """Owns the world of one swarm on an open Bus; ``run()`` steps it to the end."""

    bus: Bus
    scenario: Scenario
    swarm: str
    recorder: Recorder | None
    step_timeout: float = DEFAULT_STEP_TIMEOUT
    on_step: Callable[[StepRecord], None] | None = None
    alive: set[int] = field(default_factory=set)
    dropped: protocol.DropCounter = field(default_factory=protocol.DropCounter)
    agent_dropped: dict[int, int] = field(default_factory=dict)
    agent_stale: dict[int, int] = field(default_factory=dict)  # deadline hits per robot
    plans: dict[int, dict[str, Any]] = field(default_factory=dict)  # step k's plans
    reported: dict[int, dict[str, Any]] = field(default_factory=dict)  # step k's centroids
    k: int = 0
    samples: int = 0
    world: dict[int, FloatArray] = field(default_factory=dict)  # id -> true position [m]
    absent: dict[int, FloatArray] = field(default_factory=dict)  # removed, may return
    pending: dict[int, FloatArray] = field(default_factory=dict)  # expected to join
    departed: set[int] = field(default_factory=set)  # said goodbye before leaving
    returning: set[int] = field(default_factory=set)  # resumed, not back yet
    removed: list[dict[str, Any]] = field(default_factory=list)
    added: list[dict[str, Any]] = field(default_factory=list)
    events: list[tuple[float, str]] = field(default_factory=list)  # (t [s], text)
    before_step: Callable[[Simulator, float], None] | None = None  # fault injection hook
    last_fault_time: float | None = None  # [s] no convergence stop before this
    wall_limit: float | None = None  # [s] of wall time: end the run then (soak tests)
    finish: threading.Event = field(default_factory=threading.Event)  # end at next step
    extra_ids: tuple[int, ...] = ()  # robots that may join later (served to agents)
    link_faults: dict[str, Any] | None = None  # the plan's table, for the agents' links
    agent_link: dict[int, dict[str, int]] = field(default_factory=dict)  # decisions
    token_holders: dict[int, tuple[int, str]] = field(default_factory=dict)  # (pid, host)
    seed: int = 0  # for random choices of runtime faults (an added robot's position)
    hold: bool = False  # run to the end of the duration even once converged
    paused: set[int] = field(default_factory=set)  # sent SIGSTOP, not SIGCONT yet
    stale_limit: int = STALE_LIMIT  # [steps] the agents' staleness rule (served to them)

    @property
    def prefix(self) -> str:
        return protocol.key(self.swarm)

    @cached_property
    def request_key(self) -> str:
        """Where ``drhcc faults`` sends its requests (checked on every sample: built once)."""
        return protocol.key(self.swarm, "fault", "request")

    def start(self) -> None:
        """Subscribe, serve the scenario, declare the sim's token."""
        self.bus.subscribe(f"{self.prefix}/**")
        self.bus.watch_liveliness(f"{self.prefix}/alive/**")
        self.bus.serve(  # built per query: runtime faults change ids and link faults
            f"{self.prefix}/sim/scenario",
            lambda: scenario_message(
                self.scenario,
                self.swarm,
                self.step_timeout,
                self.extra_ids,
                self.link_faults,
                self.stale_limit,
            ),
        )
        self.bus.token(f"{self.prefix}/alive/sim/{self.bus.nonce}")

    # -- events ------------------------------------------------------------------------

    def _sim_time_ns(self) -> int:
        return int(round(self.k * self.scenario.params.h_c * 1e9))

    def handle(self, ev: Event) -> None:
        """Record the sample, then use what the sim needs (plans, tokens)."""
        if ev.kind in ("alive", "gone"):
            parts = ev.key.split("/")
            if len(parts) >= 5 and parts[3] != "sim":
                try:
                    token_id = int(parts[3])
                except ValueError:
                    self.dropped.drop("bad_key")
                    return
                if ev.kind == "alive":
                    self.alive.add(token_id)
                    pid, _, rest = parts[4].partition("-")  # <pid>-<nonce>-<host>
                    host = rest.partition("-")[2]
                    if pid.isdigit():
                        self.token_holders[token_id] = (int(pid), host)
                else:
                    self.alive.discard(token_id)
            if self.recorder is not None:
                t = self.k * self.scenario.params.h_c
                self.recorder.write_json(
                    f"{self.prefix}/foxglove/log",
                    log_message(t, f"{ev.kind} {ev.key}"),
                    schema_name="foxglove.Log",
                    schema=LOG_SCHEMA,
                    log_time_ns=ev.recv_ns,
                    publish_time_ns=self._sim_time_ns(),
                )
            return
        self.samples += 1
        if self.recorder is not None:
            self.recorder.write_raw(
                ev.key,
                ev.payload[: protocol.MAX_PAYLOAD * 4],
                log_time_ns=ev.recv_ns,
                publish_time_ns=self._sim_time_ns(),
            )
        if ev.key == self.request_key:
            handle_request(self, ev.payload)
            return
        try:
            parsed = protocol.parse_key(self.swarm, ev.key)
        except protocol.ProtocolError as err:
            self.dropped.drop(err.reason)
            return
        if parsed is None:
            return
        kind, rid = parsed
        if kind == "bye" and rid is not None:
            try:
                protocol.decode("bye", ev.payload, rid)
                self.departed.add(rid)
            except protocol.ProtocolError as err:
                self.dropped.drop(err.reason)
            return
        if kind != "plan" and rid is not None:
            # validate the rest too, so malformed traffic is counted where it is seen
            try:
                if kind not in protocol.SCHEMAS:
                    raise protocol.ProtocolError("bad_key", ev.key)
                msg = protocol.decode(kind, ev.payload, rid)
            except protocol.ProtocolError as err:
                self.dropped.drop(err.reason)
                return
            if kind == "centroid" and msg["k"] == self.k:
                self.reported[rid] = msg
            return
        if kind == "plan" and rid is not None:
            try:
                msg = protocol.decode("plan", ev.payload, rid)
                if len(msg["u"]) != self.scenario.params.horizon:
                    raise protocol.ProtocolError("schema", "plan length != horizon")
            except protocol.ProtocolError as err:
                self.dropped.drop(err.reason)
                return
            self.agent_dropped[rid] = msg["dropped"]
            self.agent_stale[rid] = msg.get("stale", 0)
            if "faults" in msg:
                self.agent_link[rid] = msg["faults"]
            if msg["k"] == self.k:
                self.plans[rid] = msg

    def _pump(self, until: float, done: Callable[[], bool]) -> None:
        """Handle events until done() or the monotonic deadline."""
        while not done():
            remaining = until - time.monotonic()
            if remaining <= 0:
                return
            ev = self.bus.next_event(remaining)
            if ev is not None:
                self.handle(ev)

    def _drain(self) -> None:
        """Handle every event already queued, without waiting."""
        while (ev := self.bus.next_event(0)) is not None:
            self.handle(ev)

    def wait_for_robots(
        self, timeout: float = STARTUP_TIMEOUT, failed: Callable[[], str | None] | None = None
    ) -> None:
        """Block until every scenario robot's token is alive (event-driven); ``failed``
        (polled) names robots whose agents died before their tokens came: raised at once."""
        want = set(self.scenario.ids)
        until = time.monotonic() + timeout
        while not want <= self.alive and time.monotonic() < until:
            self._pump(min(until, time.monotonic() + 0.25), lambda: want <= self.alive)
            if failed is not None and (why := failed()) is not None:
                raise StartupError(why)
        if not want <= self.alive:
            raise StartupError(
                f"robots {sorted(want - self.alive)} did not come up within {timeout:.0f} s; "
                "start their agents (drhcc agent --id I --connect ...) or raise the timeout"
            )

    # -- the run -----------------------------------------------------------------------

    # -- who is in the world -------------------------------------------------------------

    def expect_robot(self, rid: int, position: FloatArray) -> None:
        """A robot that will join (``add``): it enters the world at ``position`` [m] once
        its token appears."""
        self.pending[rid] = np.asarray(position, dtype=float)

    def _update_membership(self, t: float) -> None:
        """Apply the tokens: a robot whose token vanished leaves the world at this step; a
        returning or expected robot joins (ALGORITHM.md section 7, adaptivity)."""
        for rid in list(self.world):
            if rid not in self.alive:
                cause = "departed" if rid in self.departed else "lost"
                self.absent[rid] = self.world.pop(rid)
                self.removed.append({"id": rid, "t": t, "cause": cause})
                self._event(
                    t, f"robot {rid} removed ({cause})", kind="removed", id=rid, cause=cause
                )
        for rid in sorted(self.alive):
            if rid in self.world:
                continue
            if rid in self.pending:
                self.world[rid] = self.pending.pop(rid)
                cause = "added"
            elif rid in self.absent and rid not in self.departed:
                self.world[rid] = self.absent.pop(rid)
                self.returning.discard(rid)
                cause = "returned"
            else:
                continue
            self.added.append({"id": rid, "t": t, "cause": cause})
            self._event(t, f"robot {rid} joined ({cause})", kind="added", id=rid, cause=cause)

    def set_link_faults(self, table: dict[str, Any]) -> None:
        """A new link-fault table (a runtime fault): the agents get it on ``sim/faults``
        before the next step's poses, late joiners with the scenario."""
        self.link_faults = table
        self.bus.put(
            f"{self.prefix}/sim/faults",
            protocol.encode("faults", self.k, self.k * self.scenario.params.h_c, faults=table),
        )

    def partition_in_force(self, t: float) -> bool:
        """Whether the link-fault table has the swarm split at sim time t [s]."""
        if not self.link_faults:
            return False
        return partition_at(plan_from_table(self.link_faults, "link faults"), t) is not None

    def note_signal(self, kind: str, robots: Iterable[int]) -> None:
        """A process fault sent to robots (plan or runtime): track who is paused, and do
        not end the run before a resumed robot is back."""
        for rid in robots:
            if kind == "pause":
                self.paused.add(rid)
            elif kind == "resume":
                self.paused.discard(rid)
                self.expect_return(rid)
            else:
                self.paused.discard(rid)

    def expect_return(self, rid: int) -> None:
        """A resumed robot: the run does not stop before it is back in the world."""
        if rid not in self.world:
            self.returning.add(rid)

    def record_event(self, t: float, text: str) -> None:
        """A fault or other world event at sim time t [s], in the recording and plots."""
        self._event(t, text, kind="fault")

    def _event(self, t: float, text: str, marker: bool = True, **fields: Any) -> None:
        """A world event in the recording (foxglove.Log and world/events); markers (faults,
        departures, arrivals) also go on the time plots."""
        if marker:
            self.events.append((t, text))
        if self.recorder is None:
            return
        t_ns = int(round(t * 1e9))
        self.recorder.write_json(
            f"{self.prefix}/foxglove/log",
            log_message(t, text),
            schema_name="foxglove.Log",
            schema=LOG_SCHEMA,
            log_time_ns=time.time_ns(),
            publish_time_ns=t_ns,
        )
        self.recorder.write(
            f"{self.prefix}/world/events",
            {"v": SCHEMA_VERSION, "t": t, "text": text, "marker": marker, **fields},
            log_time_ns=time.time_ns(),
            publish_time_ns=t_ns,
        )

    # -- the run -----------------------------------------------------------------------

    def run(self) -> RunResult:
        sc = self.scenario
        params, region = sc.params, sc.region
        self.world = {
            rid: np.array(p, dtype=float) for rid, p in zip(sc.ids, sc.positions, strict=True)
        }
        m = params.update_every
        max_updates = math.ceil(sc.duration / params.h_c - 1e-9)
        tol = sc.residual_tol * region.diameter
        steps: list[StepRecord] = []
        left = fallbacks = 0
        converged = False
        previous_neighbours: dict[int, tuple[int, ...]] = {}
        finish_at: int | None = None  # the step the run ends at, once finish is set
        start = time.perf_counter()
        for k in range(max_updates + 1):
            self.k = k
            t = k * params.h_c
            t0 = time.perf_counter()
            if self.before_step is not None:
                self.before_step(self, t)
            self._drain()  # what came in since the last step, tokens too
            self._update_membership(t)
            ids = list(self.world)
            positions = np.array([self.world[r] for r in ids]).reshape(-1, 2)
            self.plans, self.reported = {}, {}
            # poses first; while the agents work the sim cuts the cells for the record
            for i, rid in enumerate(ids):
                self.bus.put(
                    protocol.key(self.swarm, "robot", rid, "pose"),
                    protocol.encode("pose", k, t, id=rid, p=positions[i].tolist(), ids=ids),
                )
            t_pub = time.perf_counter()
            cells = all_cells(region, ids, positions)
            t_cells = time.perf_counter()
            self._pump(
                time.monotonic() + self.step_timeout,
                partial(self._step_complete, ids),
            )
            t_plans = time.perf_counter()
            centroids, costs_j = self._centroids(cells)
            residual = residual_of(positions, centroids) if ids else 0.0
            rec = StepRecord(
                k=k,
                t=t,
                positions=positions.copy(),
                centroids=centroids,
                cells=[c.vertices for c in cells],
                neighbours=[c.neighbours for c in cells],
                residual=residual,
                J=float(sum(costs_j)),
                timings={"sim_cells": t_cells - t_pub},
                ids=ids,
            )
            for cell in cells:
                if previous_neighbours.get(cell.owner) != cell.neighbours:
                    if cell.owner in previous_neighbours:
                        self._event(
                            t,
                            f"robot {cell.owner} neighbours {list(cell.neighbours)}",
                            False,
                            kind="neighbours",
                            id=cell.owner,
                            neighbours=list(cell.neighbours),
                        )
                    previous_neighbours[cell.owner] = cell.neighbours
            if self.finish.is_set() and finish_at is None:
                finish_at = k + 1  # one more step: it takes in what was noticed until now
            out_of_wall = (finish_at is not None and k >= finish_at) or (
                self.wall_limit is not None and time.perf_counter() - start > self.wall_limit
            )
            if (residual < tol and self.settled(t)) or k == max_updates or out_of_wall:
                converged = residual < tol
                rec.wall = time.perf_counter() - t0
                self._finish_step(rec, ids, [])
                steps.append(rec)
                break
            new_plans = np.zeros((len(ids), params.horizon, 2))
            missed = [rid for rid in ids if rid not in self.plans]
            costs: list[float | None] = []
            for i, rid in enumerate(ids):
                msg = self.plans.get(rid)
                if msg is None:
                    costs.append(None)
                    continue  # holds still: zero input
                new_plans[i] = np.array(msg["u"], dtype=float)
                rec.fallbacks += int(bool(msg["fallback"]))
                cost = msg["cost"]
                costs.append(None if cost is None else float(cost))
                for key, val in msg.get("timings", {}).items():
                    rec.timings[key] = rec.timings.get(key, 0.0) + float(val)
            if costs and all(c is not None for c in costs):
                rec.H_star = float(sum(c for c in costs if c is not None))
            rec.plans = new_plans
            fallbacks += rec.fallbacks
            positions, outside = integrate(region, positions, new_plans, params.dt, m)
            left += outside
            for i, rid in enumerate(ids):
                self.world[rid] = positions[i]
            rec.timings["sim_publish"] = t_pub - t0
            rec.timings["sim_wait_plans"] = t_plans - t_cells
            rec.wall = time.perf_counter() - t0
            self._finish_step(rec, ids, missed)
            steps.append(rec)
        self.bus.put(
            f"{self.prefix}/sim/control",
            protocol.encode("control", self.k, self.k * params.h_c, cmd="stop"),
        )
        final_ids = steps[-1].ids if steps else list(sc.ids)
        return RunResult(
            sc,
            params.kind,
            list(final_ids),
            steps,
            converged,
            time.perf_counter() - start,
            left,
            fallbacks,
            missed=sum(len(s.missed) for s in steps),
            dropped=self.dropped_counts(),
            stale=sum(self.agent_stale.values()),
            link=self.link_decisions(),
            removed=list(self.removed),
            added=list(self.added),
            events=list(self.events),
        )

    def _step_complete(self, ids: list[int]) -> bool:
        """Every robot in the world has sent its centroid and plan, or is gone."""
        return all((r in self.plans and r in self.reported) or r not in self.alive for r in ids)

    def settled(self, t: float) -> bool:
        """No scheduled fault is still to come (a run does not stop before its faults),
        and the run is not held open for faults injected at runtime."""
        if self.hold or self.pending or self.returning:
            return False
        return self.last_fault_time is None or t > self.last_fault_time

    def link_decisions(self) -> dict[str, int]:
        """Link-fault decisions the agents reported (kind -> count, all robots)."""
        total: dict[str, int] = {}
        for counts in self.agent_link.values():
            for kind, n in counts.items():
                total[kind] = total.get(kind, 0) + n
        return dict(sorted(total.items()))

    def dropped_counts(self) -> dict[str, int]:
        """Payloads the sim dropped, by reason, plus ``agents``: what agents reported."""
        dropped = dict(self.dropped)
        agent_total = sum(self.agent_dropped.values())
        if agent_total:
            dropped["agents"] = agent_total
        return dropped

    def _centroids(self, cells: list[Cell]) -> tuple[FloatArray, list[float]]:
        """The true C_i and J_i per robot: as an agent reported them when it cut its cell
        from exact data (the same function on the same cell, so the same numbers);
        computed here where missing or made from partial data."""
        centroids, costs = [], []
        for cell in cells:
            msg = self.reported.get(cell.owner)
            # an agent that missed someone's position (loss, partition) cut another cell
            if (
                msg is not None
                and msg.get("exact") is True
                and tuple(msg["neighbours"]) == cell.neighbours
            ):
                centroids.append(np.array(msg["c"], dtype=float))
                costs.append(float(msg["cost"]))
            else:
                met = cell_metrics(cell, self.scenario.density)
                centroids.append(met.centroid)
                costs.append(met.cost)
        return np.array(centroids).reshape(-1, 2), costs

    def _finish_step(self, rec: StepRecord, ids: list[int], missed: list[int]) -> None:
        rec.missed = missed
        dropped = self.dropped_counts()
        if self.recorder is not None:
            t_ns = int(round(rec.t * 1e9))
            for kind, payload in step_messages(rec, ids).items():
                if kind == "metrics":
                    payload = {**payload, "missed": missed, "dropped": dropped}
                self.recorder.write(
                    f"{self.prefix}/world/{kind}",
                    payload,
                    log_time_ns=time.time_ns(),
                    publish_time_ns=t_ns,
                )
            write_foxglove(
                self.recorder,
                rec,
                ids,
                self.swarm,
                region=self.scenario.region.vertices,
                log_time_ns=time.time_ns(),
            )
        self.bus.put(
            f"{self.prefix}/sim/metrics",
            protocol.encode(
                "metrics",
                rec.k,
                rec.t,
                residual=rec.residual,
                J=rec.J,
                H_star=rec.H_star,
                missed=missed,
                dropped=dropped,
            ),
        )
        if self.on_step:
            self.on_step(rec)


def run_metadata(scenario: Scenario, swarm: str, transport: str) -> dict[str, dict[str, str]]:
    """MCAP metadata records: the scenario and how it ran."""
    return {
        "scenario": {
            "name": scenario.name,
            "source": scenario.source,
            "table": json.dumps(scenario.table, default=str),
        },
        "run": {
            "controller": scenario.params.kind,
            "transport": transport,
            "swarm": swarm,
            "schema_version": str(SCHEMA_VERSION),
        },
    }


def open_recorder(path: Path, scenario: Scenario, swarm: str) -> Recorder:
    path.parent.mkdir(parents=True, exist_ok=True)
    return Recorder(path, metadata=run_metadata(scenario, swarm, "zenoh"))
