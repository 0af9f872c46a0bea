"""``drhcc run --transport zenoh``: embedded router + simulator here, agents as processes.

The simulator's session is the Zenoh router (``tcp/127.0.0.1:<free port>``); agents are
spawned (never forked: docs/reliability.md) as ``python -m faults.agent`` clients of it.
Up to ``max_processes`` robots get a process each; a larger swarm is split into that many
host processes of robots that start near each other (``--ids``), since each Python
process with the numeric stack and zenoh costs about 76 MB. Every child is stopped by
PID on the way out: the ``stop`` message first, then SIGTERM, then SIGKILL.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.arrays import FloatArray
from agents.net.bus import AGENT_RUNTIME, LEASE_MS, Bus, make_config
from agents.net.tls import SIM, SecureDir, SecureDirError
from agents.net.trust import step_reach
from agents.node.agent import SIM_GRACE
from faults.link import plan_to_table
from faults.plan import SIGNAL_KINDS, FaultPlan
from faults.process import ProcessInjector, join_position
from sim.launch.access import access_control
from sim.launch.startup import agent_failures
from sim.node.config import STARTUP_TIMEOUT, SimConfig
from sim.node.injection import handle_request
from sim.node.simulator import Simulator, open_recorder
from sim.record.recording import LiveSink, Recorder
from sim.world.membership import Membership
from sim.world.records import RunResult, StepRecord

MAX_PROCESSES = 20
STOP_GRACE = 5.0  # [s] for agents to leave on their own after "stop"


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def agent_groups(
    ids: Sequence[int], positions: FloatArray, max_processes: int = MAX_PROCESSES
) -> list[list[int]]:
    """Robots per agent process: one each up to max_processes, else balanced groups of
    robots that start near each other (consecutive along a Z-order curve of the start
    positions [m]), so that a process hears few tiles beyond its own robots'."""
    ids = list(ids)
    n_proc = min(len(ids), max(1, max_processes))
    if n_proc < len(ids):
        ids = [ids[i] for i in np.argsort(_z_order(positions), kind="stable")]
    size, extra = divmod(len(ids), n_proc)
    groups, start = [], 0
    for p in range(n_proc):
        end = start + size + (1 if p < extra else 0)
        groups.append(sorted(ids[start:end]))
        start = end
    return groups


def _z_order(positions: FloatArray, bits: int = 16) -> NDArray[np.uint64]:
    """Morton code of each point (n,2): the bits of its cell in a 2^bits grid over the
    points' bounding box, interleaved."""
    pts = np.asarray(positions, dtype=float).reshape(-1, 2)
    lo, span = pts.min(axis=0), np.ptp(pts, axis=0)
    cells = ((pts - lo) / np.where(span > 0, span, 1.0) * (2**bits - 1)).astype(np.uint64)
    code = np.zeros(len(pts), dtype=np.uint64)
    for b in range(bits):
        for axis in (0, 1):
            bit = (cells[:, axis] >> np.uint64(b)) & np.uint64(1)
            code |= bit << np.uint64(2 * b + axis)
    return code


def spawn_agents(
    groups: Sequence[Sequence[int]],
    endpoint: str,
    swarm: str,
    log_dir: Path | None = None,
    module: str = "faults.agent",
    lease_ms: int = LEASE_MS,
    secure: SecureDir | None = None,
    sim_grace: float = SIM_GRACE,
) -> list[subprocess.Popen[bytes]]:
    """Start one agent process per group (spawned). Each is its own process group, so a
    Ctrl-C at the terminal reaches only this process, which then stops them: a held run
    can finish its last step with every robot still there. ``secure``: each connects
    with mutual TLS as the identity that speaks for its robots; ``sim_grace`` [s]: the
    outage of the simulator each outlives."""
    procs = []
    env = {"ZENOH_RUNTIME": AGENT_RUNTIME, **os.environ, "PYTHONUNBUFFERED": "1"}
    for group in groups:
        cmd = [
            sys.executable,
            "-m",
            module,
            "--ids",
            ",".join(map(str, group)),
            "--connect",
            endpoint,
            "--swarm",
            swarm,
            "--lease",
            str(lease_ms),
            "--sim-grace",
            repr(sim_grace),
        ]
        if secure is not None:
            cmd += ["--secure", str(secure.root)]
        err: Any = subprocess.DEVNULL
        if log_dir is not None:
            log_dir.mkdir(parents=True, exist_ok=True)
            err = open(log_dir / f"agent-{group[0]}.log", "wb")  # noqa: SIM115
        procs.append(
            subprocess.Popen(
                cmd,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=err,
                env=env,
                process_group=0,
            )
        )
    return procs


def secure_groups(secure: SecureDir, ids: Sequence[int]) -> list[list[int]]:
    """Robots per agent process of a secure run: one process per identity of the secure
    directory (its robots in this world); raises SecureDirError for a robot none
    speaks for."""
    groups = [sorted(set(i.robots) & set(ids)) for i in secure.agents()]
    covered = {r for g in groups for r in g}
    missing = [r for r in ids if r not in covered]
    if missing:
        raise SecureDirError(
            f"no identity in {secure.root} speaks for robots {missing}: make keys with "
            f"--robots covering the scenario's ids"
        )
    return [g for g in groups if g]


def stop_processes(procs: Sequence[subprocess.Popen[bytes]], grace: float = STOP_GRACE) -> None:
    """Wait for each child to leave, then SIGTERM, then SIGKILL; reap them all. A paused
    (SIGSTOP) child is continued first, so that it can see the stop and leave."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGCONT)
    deadline = time.monotonic() + grace
    for p in procs:
        try:
            p.wait(timeout=max(deadline - time.monotonic(), 0.01))
        except subprocess.TimeoutExpired:
            pass
    for sig in (signal.SIGTERM, signal.SIGKILL):
        alive = [p for p in procs if p.poll() is None]
        for p in alive:
            p.send_signal(sig)
        for p in alive:
            try:
                p.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                pass


def make_simulator(
    bus: Bus,
    config: SimConfig,
    recorder: Recorder | None,
    *,
    extra_ids: tuple[int, ...] = (),
    on_step: Callable[[StepRecord], None] | None = None,
) -> Simulator:
    """A simulator of the scenario's robots at their starts, with runtime fault requests
    answered (``sim.node.injection``); ``extra_ids`` may join later (planned adds)."""
    sc = config.scenario
    params = sc.params
    clearance = 0.0
    if config.realtime and params.buffered:  # N rho: the robots' plans made before it came
        clearance = params.horizon * step_reach(params, sc.region)
    members = Membership.starting(sc.ids, sc.positions, extra_ids, params.radius, clearance)
    return Simulator(bus, config, recorder, members, on_step=on_step, on_request=handle_request)


@dataclass(frozen=True)
class Launch:
    """How ``run_zenoh`` starts one swarm on this machine, and what it tells its caller
    (the world's own rules are its ``SimConfig``'s)."""

    out_dir: Path  # the recording goes to out_dir/run.mcap, the agents' stderr to logs/
    faults: FaultPlan | None = None  # with a plan, every robot has a process of its own
    port: int | None = None  # the router's port on 127.0.0.1 (None: a free one)
    max_processes: int = MAX_PROCESSES  # agent processes without a plan
    startup_timeout: float = STARTUP_TIMEOUT  # [s] for every robot's agent to come up
    secure: SecureDir | None = None  # mutual TLS and access control with these keys
    live: LiveSink | None = None  # where the Foxglove channels also go (a live view)
    on_step: Callable[[StepRecord], None] | None = None  # after every update
    on_started: Callable[[list[int]], None] | None = None  # the agents' pids
    on_router: Callable[[str], None] | None = None  # the router's endpoint
    finish: threading.Event | None = None  # set from outside: end at the next step


def run_zenoh(config: SimConfig, launch: Launch) -> RunResult:
    """The whole networked job on this machine; the recording goes to out_dir/run.mcap
    (the Foxglove scene and the cells at ``scene_hz`` [1/s of sim time]).

    With a fault plan every robot gets a process of its own (a signal hits one robot),
    and the plan's process events fire between steps at their sim times. ``secure``:
    every link is mutual TLS, the router enforces the directory's access control
    (``sim.launch.access``), and there is one agent process per identity. ``live``: where the
    recording's Foxglove channels also go (``sim.record.live.LiveView``).
    """
    scenario, swarm, faults, secure = config.scenario, config.swarm, launch.faults, launch.secure
    if faults is not None:  # the plan's seed draws its random choices (an added robot's start)
        config = replace(config, seed=faults.seed)
    lease_ms = round(config.lease * 1000)
    out_dir = launch.out_dir
    groups = agent_groups(
        scenario.ids, scenario.positions, len(scenario.ids) if faults else launch.max_processes
    )
    if secure is not None and faults is None:
        groups = secure_groups(secure, scenario.ids)
    endpoint = f"{'tls' if secure else 'tcp'}/127.0.0.1:{launch.port or free_port()}"
    procs: list[subprocess.Popen[bytes]] = []
    bus = _router(endpoint, lease_ms, secure)
    recorder = None
    sim: Simulator | None = None
    injector: ProcessInjector | None = None
    log_dir = out_dir / "logs"
    try:
        recorder = open_recorder(out_dir / "run.mcap", scenario, swarm, launch.live)
        sim = _launched_simulator(bus, config, recorder, launch)
        sim.start()
        spawn = partial(
            spawn_agents,
            endpoint=endpoint,
            swarm=swarm,
            log_dir=log_dir,
            lease_ms=lease_ms,
            secure=secure,
            sim_grace=config.sim_grace,
        )
        procs += spawn(groups)
        if launch.on_started:
            launch.on_started([p.pid for p in procs])
        if launch.on_router:
            launch.on_router(endpoint)
        if faults is not None:
            injector = _planned_faults(sim, faults, groups, procs, spawn, launch.startup_timeout)
        sim.wait_for_robots(
            launch.startup_timeout,
            failed=agent_failures(groups, procs, log_dir, lambda: sim.alive),
        )
        return sim.run()
    finally:
        if injector is not None:
            injector.resume_all()
        try:  # interrupted: tell the agents, so they leave at once (stop_processes waits)
            if sim is not None:  # agents obey the simulator's own stop only
                bus.put(f"drhcc/{swarm}/sim/control", sim.stop_payload())
        except Exception:  # noqa: BLE001 - the session may be gone already
            pass
        stop_processes(procs)
        if recorder is not None:
            recorder.close()
        bus.close()


def _router(endpoint: str, lease_ms: int, secure: SecureDir | None) -> Bus:
    """The simulator's session, the swarm's Zenoh router, listening on ``endpoint``
    (``secure``: mutual TLS, and the directory's access control)."""
    return Bus(
        make_config(
            "router",
            listen=[endpoint],
            lease_ms=lease_ms,
            secure=secure,
            identity=SIM,
            access=access_control(secure) if secure else None,
        )
    )


def _launched_simulator(
    bus: Bus, config: SimConfig, recorder: Recorder, launch: Launch
) -> Simulator:
    """The simulator of a launch: a plan's added robots may join, its link faults are
    served from the start, and ``launch.finish`` (set from outside, a signal handler)
    ends it at the next step."""
    faults = launch.faults
    added = tuple(int(e.params["id"]) for e in faults.events if e.kind == "add") if faults else ()
    link = plan_to_table(faults) if faults and faults.link_events() else None
    sim = make_simulator(bus, config, recorder, extra_ids=added, on_step=launch.on_step)
    sim.links.table = link
    if launch.finish is not None:
        sim.finish = launch.finish
    return sim


def _planned_faults(
    sim: Simulator,
    faults: FaultPlan,
    groups: Sequence[Sequence[int]],
    procs: list[subprocess.Popen[bytes]],
    spawn: Callable[[Sequence[Sequence[int]]], list[subprocess.Popen[bytes]]],
    startup_timeout: float,
) -> ProcessInjector:
    """The plan's process events, fired by the simulator's before-step hook at their sim
    times (``_inject``) on the agents of ``groups`` (started, one robot each, as
    ``procs``); an added robot's agent is started by ``spawn`` and joins ``procs``. The
    run does not stop on convergence before the plan's last fault."""

    def spawn_one(rid: int) -> int:
        proc = spawn([[rid]])[0]
        procs.append(proc)
        return proc.pid

    injector = ProcessInjector(
        faults.process_events(),
        {g[0]: p.pid for g, p in zip(groups, procs, strict=True)},
        spawn_one,
    )
    sim.before_step = partial(_inject, injector, faults.seed, startup_timeout)
    sim.last_fault_time = max((e.until or e.t for e in faults.events), default=None)
    return injector


def _inject(
    injector: ProcessInjector, seed: int, startup_timeout: float, sim: Simulator, t: float
) -> None:
    """The simulator's before-step hook: fire what is due, record it, and wait for the
    added robots' agents to come up (at most ``startup_timeout`` [s])."""
    added: list[int] = []
    for event in injector.due(t):
        if event.kind == "add":
            rid = int(event.params["id"])
            added.append(rid)
            pos = event.params.get("position")
            if pos is None:
                others = list(sim.members.world.values())
                radius = sim.scenario.params.radius
                pos = join_position(sim.scenario.region, others, seed, rid, radius)
            sim.members.expect_robot(rid, np.asarray(pos, dtype=float))
        if event.kind in SIGNAL_KINDS:
            sim.members.note_signal(event.kind, event.robots)
        sim.record_event(t, injector.fire(event))
    if added and not sim.config.realtime:  # on the wall clock nobody waits
        sim.wait_for_added(t, added, startup_timeout)
