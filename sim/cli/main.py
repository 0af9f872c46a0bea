"""The ``drhcc`` command line.

    drhcc run SCENARIO [--controller K] [--transport zenoh|local] [--out DIR] [--duration S]
    drhcc sim SCENARIO [--listen EP | --connect EP] [--swarm NAME]
    drhcc agent --id I | --ids 0-9 [--connect EP] [--swarm NAME]
    drhcc scenarios
    drhcc bench core [--quick]

Bad input (an unknown scenario, a scenario file that does not validate) is refused
before anything runs: one line on stderr naming the problem, exit code 2.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from agents.control.params import CONTROLLERS, SAFETY
from agents.errors import DrhccError
from agents.machine.heard import STALE_LIMIT
from agents.net.bus import DEFAULT_ENDPOINT, LEASE_MS, MIN_LEASE_MS
from agents.node.args import lease_ms, positive_seconds, stale_limit
from faults.plan import EVENT_KINDS
from sim.world.scenario import ScenarioError, bundled_scenarios, load_scenario

if TYPE_CHECKING:
    from agents.net.bus import Bus
    from agents.net.tls import SecureDir
    from faults.plan import FaultPlan
    from sim.record.live import LiveView
    from sim.world.records import RunResult
    from sim.world.scenario import Scenario

EXIT_USAGE = 2


class UsageError(DrhccError):
    """A command-line option that is wrong: one line, exit code 2."""

    exit_code = EXIT_USAGE


def _secure(args: argparse.Namespace) -> SecureDir | None:
    """The --secure directory, read and checked (a SecureDirError exits 2)."""
    from agents.net.tls import SecureDir

    return SecureDir.load(args.secure) if getattr(args, "secure", None) else None


def _warn_if_open(listen: list[str]) -> None:
    """One line when an insecure router listens beyond loopback."""
    for ep in listen:
        host = ep.partition("/")[2].rpartition(":")[0].strip("[]")
        if host not in ("127.0.0.1", "localhost", "::1") and not host.startswith("127."):
            print(
                f"drhcc sim: warning: {ep} is not loopback and the swarm is not --secure: "
                f"anyone who reaches the port can steer the swarm (make keys with drhcc keys)",
                file=sys.stderr,
            )
            return


def _live(args: argparse.Namespace, name: str) -> LiveView | None:
    """The --live view, started and announced on stderr (a bad address exits 2)."""
    if not getattr(args, "live", None):
        return None
    from sim.record.live import LiveView, parse_address

    try:
        host, port = parse_address(args.live)
    except ValueError as err:
        raise UsageError(str(err)) from err
    try:
        view = LiveView(host, port, swarm=getattr(args, "swarm", None))
    except Exception as err:  # the SDK's own error: the port is taken, say
        raise UsageError(f"--live {args.live}: cannot serve there ({err})") from err
    print(
        f"{name}: live view at {view.url} (Foxglove: Open connection, Foxglove WebSocket)",
        file=sys.stderr,
        flush=True,
    )
    return view


def _cmd_keys(args: argparse.Namespace) -> int:
    from agents.node.args import parse_ids
    from sim.launch.keys import DEFAULT_ROUTER_NAMES, make_keys

    try:
        robots = parse_ids(args.robots)
    except ValueError as err:
        print(f"drhcc keys: --robots: {err}", file=sys.stderr)
        return EXIT_USAGE
    root = Path(args.dir)
    made = make_keys(root, robots, args.hosts or (), args.router_name or DEFAULT_ROUTER_NAMES)
    for ident in made:
        what = f"robots {','.join(map(str, ident.robots))}" if ident.robots else ident.role
        print(f"{ident.name:<12} {what}")
    print(
        f"keys in {root}/: give each host ca.pem, identities.json and its identity's folder; "
        f"keep ca.key off the robots"
    )
    return 0


def _cmd_scenarios(_: argparse.Namespace) -> int:
    items = bundled_scenarios()
    width = max(len(name) for name, _ in items)
    for name, desc in items:
        print(f"{name:<{width}}  {desc}")
    return 0


def _write_run(
    result: RunResult, out_dir: Path, name: str, *, with_mcap: bool, scene_hz: float = math.inf
) -> int:
    """Summary and figures; the recording too unless a networked recorder wrote it. The
    exit code: 1 for a run that failed (one line says why), else 0; a run that was not
    exact ends with one warning line."""
    from sim.record.outputs import summary_dict, write_outputs, write_report

    if with_mcap:
        paths = write_outputs(result, out_dir, scene_hz=scene_hz)
    else:
        paths = {**write_report(result, out_dir), "mcap": out_dir / "run.mcap"}
    _print_summary(summary_dict(result), name)
    print(f"outputs in {out_dir}/: " + ", ".join(sorted(p.name for p in paths.values())))
    if result.failure is not None:
        print(f"{name}: {result.failure}", file=sys.stderr)
        return 1
    return 0


def _print_summary(summary: dict[str, Any], name: str) -> None:
    """The summary table, and the warning line of a run that was not exact."""
    from sim.record.outputs import exactness_warning, summary_table

    print(summary_table(summary))
    warning = exactness_warning(summary)
    if warning is not None:
        print(f"{name}: {warning}", file=sys.stderr)


def _fault_plan(args: argparse.Namespace, scenario: Scenario) -> FaultPlan | None:
    """The --faults plan, or the scenario's own [faults] table; checked against the
    scenario before anything starts (a FaultPlanError exits 2)."""
    from faults.plan import FaultPlanError, check_against, load_plan, plan_from_scenario_table

    plan = (
        load_plan(args.faults)
        if args.faults
        else plan_from_scenario_table(scenario.table, scenario.source)
    )
    if plan is None:
        return None
    check_against(
        plan,
        ids=scenario.ids,
        duration=scenario.duration,
        region_contains=lambda p: bool(scenario.region.contains(np.array([p]))[0]),
    )
    if args.transport == "local":
        raise FaultPlanError("--faults needs real processes: use --transport zenoh")
    return plan


def _cmd_faults(args: argparse.Namespace) -> int:
    from faults.plan import bundled_plans
    from faults.process import SIGNALS
    from faults.remote import RemoteError, request, signal_holders, spawn_agent

    if args.action == "plans":
        items = bundled_plans()
        width = max(len(name) for name, _ in items)
        for name, desc in items:
            print(f"{name:<{width}}  {desc}")
        return 0
    name = f"drhcc faults {args.action}"
    try:
        entry = _fault_entry(args)
    except ValueError as err:
        print(f"{name}: {err}", file=sys.stderr)
        return EXIT_USAGE
    connect = args.connect or [DEFAULT_ENDPOINT]
    secure = _secure(args)
    try:
        reply = request(
            args.swarm, connect, entry, after=args.after or 0.0, span=args.span, secure=secure
        )
        stamped = reply["event"]
        if args.action in SIGNALS:
            for rid, pid in signal_holders(args.action, reply.get("pids", {})):
                print(f"{args.action}: robot {rid} (pid {pid}) at t = {stamped['t']:g} s")
        elif args.action == "add":
            rid = int(stamped["id"])
            log = Path(args.log) if args.log else None
            pid = spawn_agent(rid, connect, args.swarm, log, secure)
            x, y = stamped["position"]
            print(f"add: robot {rid} at ({x:.4g}, {y:.4g}), agent pid {pid}")
        else:
            print(f"{reply['text']} (swarm {args.swarm!r})")
    except RemoteError as err:
        print(f"{name}: {err}", file=sys.stderr)
        return err.exit_code
    return 0


def _fault_entry(args: argparse.Namespace) -> dict[str, Any]:
    """The plan entry (no time) that ``drhcc faults ACTION ...`` asks for; ValueError
    names a missing or misplaced option."""
    from agents.node.args import parse_ids
    from faults.plan import MESSAGE_KINDS, SIGNAL_KINDS, WINDOW_KINDS, required_keys

    kind = args.action
    entry: dict[str, Any] = {"kind": kind}
    needs = {k: required_keys(k)[0] for k in WINDOW_KINDS}  # the option each must have
    if kind in SIGNAL_KINDS:
        if not args.robots:
            raise ValueError(f"name the robots, e.g. drhcc faults {kind} 3 7 --swarm NAME")
        entry["robots"] = list(args.robots)
    elif kind in ("add", "partition", "heal") and args.robots:
        raise ValueError(f"{kind} takes no robot ids (add: --id N; partition: --groups)")
    if args.to and kind not in MESSAGE_KINDS:
        raise ValueError(f"{kind} takes no --to (only {', '.join(MESSAGE_KINDS)})")
    if kind not in needs and (args.span is not None or args.after):
        raise ValueError(f"{kind} takes effect now and has no window (--for/--after)")
    if kind == "add":
        if args.id is not None:
            entry["id"] = args.id
        if args.position is not None:
            try:
                x, y = (float(v) for v in args.position.split(","))
            except ValueError as err:
                raise ValueError(f"--position: expected X,Y [m], got {args.position!r}") from err
            entry["position"] = [x, y]
    elif kind == "partition":
        if not args.groups or len(args.groups) < 2:
            raise ValueError("give two groups or more, e.g. --groups 0-9 10-19")
        entry["groups"] = [parse_ids(g) for g in args.groups]
    elif kind in needs:
        value = getattr(args, needs[kind])
        if value is None:
            raise ValueError(f"--{needs[kind]} is required for {kind}")
        entry[needs[kind]] = value
        if kind == "delay" and args.jitter is not None:
            entry["jitter"] = args.jitter
        if kind != "slow" and args.keys:
            entry["keys"] = args.keys
        if args.robots:
            entry["robots"] = list(args.robots)
        if args.to:
            entry["to"] = parse_ids(args.to)
    return entry


def _step_timeout(args: argparse.Namespace, plan: FaultPlan | None) -> float:
    from sim.node.config import step_timeout_for

    return step_timeout_for(args.step_timeout, bool(plan and plan.loses()), args.hold)


class ClockError(DrhccError, ValueError):
    """--realtime / --speed that cannot run."""


def _clock(args: argparse.Namespace, transport: str = "zenoh") -> tuple[str, float]:
    """(clock, speed) from --realtime and --speed [sim s / wall s], checked."""
    from agents.values import positive

    if args.speed is not None and not args.realtime:
        raise ClockError("--speed: only with --realtime (lockstep has no wall clock)")
    if not args.realtime:
        return "lockstep", 1.0
    if transport == "local":
        raise ClockError(
            "--realtime needs --transport zenoh: every robot plans on its own timer in its "
            "own process (a local run is lockstep)"
        )
    speed = 1.0 if args.speed is None else positive(args.speed, "--speed", ClockError)
    return "realtime", speed


def _sim_grace(args: argparse.Namespace) -> float:
    from agents.node.agent import SIM_GRACE

    return SIM_GRACE if args.sim_grace is None else float(args.sim_grace)


def _announce_router(swarm: str, endpoint: str) -> None:
    print(
        f"drhcc run: swarm {swarm!r} on router {endpoint} "
        f"(from another terminal: drhcc faults kill ID --swarm {swarm} --connect {endpoint})",
        file=sys.stderr,
        flush=True,
    )


def _announce_agents(pids: list[int]) -> None:
    print(
        f"drhcc run: started {len(pids)} agent processes, pids {' '.join(map(str, pids))}",
        file=sys.stderr,
        flush=True,
    )


def _cmd_run(args: argparse.Namespace) -> int:
    from sim.cli.progress import Progress
    from sim.record.outputs import default_out_dir

    scenario = load_scenario(
        args.scenario, controller=args.controller, duration=args.duration, safety=args.safety
    )
    plan = _fault_plan(args, scenario)
    scene_hz = _scene_hz(args)
    out_dir = Path(args.out) if args.out else default_out_dir(scenario.name)
    secure = _secure(args)
    if args.live and args.transport == "local":
        print(
            "drhcc run: --live needs --transport zenoh (a local run is recorded at its end: "
            "serve it with drhcc replay FILE --live)",
            file=sys.stderr,
        )
        return EXIT_USAGE
    if secure is not None and args.transport == "local":
        print(
            "drhcc run: --secure needs --transport zenoh (a local run has no links)",
            file=sys.stderr,
        )
        return EXIT_USAGE
    live = _live(args, "drhcc run")
    _clock(args, args.transport)  # checked before anything starts
    progress = Progress(scenario.duration)
    try:
        if args.transport == "local":
            from sim.world.local import run_local

            result = run_local(scenario, on_step=lambda r: progress.update(r.t, r.residual))
        else:
            if scenario.params.kind == "crhcc":
                raise ScenarioError(
                    "controller.kind: crhcc is centralised and has no agents; "
                    "use --transport local or another controller"
                )
            from sim.launch.launcher import Launch, run_zenoh
            from sim.node.config import STARTUP_TIMEOUT, SimConfig

            finish = _finish_on_ctrl_c() if args.hold else None
            clock, speed = _clock(args)
            result = run_zenoh(
                SimConfig(
                    scenario,
                    step_timeout=_step_timeout(args, plan),
                    swarm=args.swarm,
                    hold=args.hold,
                    lease=args.lease / 1000,
                    stale_limit=args.stale_limit,
                    sim_grace=_sim_grace(args),
                    scene_hz=scene_hz,
                    clock=clock,
                    speed=speed,
                ),
                Launch(
                    out_dir,
                    port=args.port,
                    max_processes=args.max_processes,
                    on_step=lambda r: progress.update(r.t, r.residual),
                    on_started=_announce_agents,
                    faults=plan,
                    finish=finish,
                    on_router=partial(_announce_router, args.swarm),
                    startup_timeout=args.startup_timeout or STARTUP_TIMEOUT,
                    secure=secure,
                    live=live,
                ),
            )
    finally:
        progress.close()
        if live is not None:
            live.close()
    return _write_run(
        result, out_dir, "drhcc run", with_mcap=args.transport == "local", scene_hz=scene_hz
    )


def _sim_bus(args: argparse.Namespace, secure: SecureDir | None) -> Bus:
    """``drhcc sim``'s session: a client of ``--connect`` (it waits for that router,
    still obeying signals), else a router listening on ``--listen``."""
    from agents.net.bus import Bus, make_config, open_client
    from agents.net.tls import SIM
    from sim.launch.access import access_control

    if args.connect:
        return open_client(args.connect, lease_ms=args.lease, secure=secure, identity=SIM)
    listen = args.listen or [DEFAULT_ENDPOINT]
    if secure is None:
        _warn_if_open(listen)
    access = access_control(secure) if secure is not None else None
    config = make_config(
        "router",
        listen=listen,
        lease_ms=args.lease,
        secure=secure,
        identity=SIM,
        access=access,
    )
    return Bus(config)


def _cmd_sim(args: argparse.Namespace) -> int:
    from sim.cli.progress import Progress
    from sim.launch.launcher import make_simulator
    from sim.node.config import STARTUP_TIMEOUT, SimConfig
    from sim.node.simulator import open_recorder
    from sim.record.outputs import default_out_dir

    scenario = load_scenario(
        args.scenario, controller=args.controller, duration=args.duration, safety=args.safety
    )
    scene_hz = _scene_hz(args)
    out_dir = Path(args.out) if args.out else default_out_dir(scenario.name)
    secure = _secure(args)
    clock, speed = _clock(args)
    progress = Progress(scenario.duration)
    sim_config = SimConfig(
        scenario,
        args.swarm,
        step_timeout=_step_timeout(args, None),
        stale_limit=args.stale_limit,
        sim_grace=_sim_grace(args),
        lease=args.lease / 1000,
        hold=args.hold,
        scene_hz=scene_hz,
        clock=clock,
        speed=speed,
    )
    live = _live(args, "drhcc sim")
    with (
        _sim_bus(args, secure) as bus,
        open_recorder(out_dir / "run.mcap", scenario, args.swarm, live) as rec,
    ):
        sim = make_simulator(
            bus, sim_config, rec, on_step=lambda r: progress.update(r.t, r.residual)
        )
        if args.hold:  # as drhcc run --hold: Ctrl-C ends it at the next step
            sim.finish = _finish_on_ctrl_c("drhcc sim")
        sim.start()
        print(
            f"drhcc sim: swarm {args.swarm!r}, waiting for robots {list(scenario.ids)}",
            file=sys.stderr,
            flush=True,
        )
        try:
            sim.wait_for_robots(args.startup_timeout or STARTUP_TIMEOUT)
            result = sim.run()
        finally:
            progress.close()
            if live is not None:
                live.close()
    return _write_run(result, out_dir, "drhcc sim", with_mcap=False)


def _cmd_replay(args: argparse.Namespace) -> int:
    from sim.record.replay import load_recording, replay, republish

    path = Path(args.file)
    if not path.is_file():
        print(f"drhcc replay: {path} does not exist (give a run.mcap file)", file=sys.stderr)
        return EXIT_USAGE
    if args.movie:  # a bad --movie, --fps or --frames exits 2 before anything is done
        from sim.record.movie import check_movie

        check_movie(args.movie, args.fps, args.frames)
    if args.live:
        from sim.record.live import serve_recording

        if not (args.speed > 0 and args.speed < float("inf")):
            print("drhcc replay: --speed must be a positive number", file=sys.stderr)
            return EXIT_USAGE
        view = _live(args, "drhcc replay")
        assert view is not None
        try:
            sent = serve_recording(path, view, args.speed)
        finally:
            view.close()
        print(f"served {sent} Foxglove messages")
        return 0
    if args.republish:
        if not (args.speed > 0 and args.speed < float("inf")):
            print("drhcc replay: --speed must be a positive number", file=sys.stderr)
            return EXIT_USAGE
        sent = republish(path, args.connect or [DEFAULT_ENDPOINT], args.speed, _secure(args))
        print(f"republished {sent} samples")
        return 0
    out_dir = Path(args.out) if args.out else path.parent / "replay"
    try:
        paths = replay(path, out_dir)
        result, info = load_recording(path)
    except ValueError as err:
        print(f"drhcc replay: {err}", file=sys.stderr)
        return EXIT_USAGE
    from sim.record.outputs import summary_dict

    _print_summary(summary_dict(result), "drhcc replay")
    if not info.complete:
        print(f"(the file is truncated: {info.updates} complete updates recovered)")
    print(f"outputs in {out_dir}/: " + ", ".join(sorted(p.name for p in paths.values())))
    if args.movie:
        from sim.record.movie import write_movie

        movie = write_movie(result, args.movie, fps=args.fps, max_frames=args.frames)
        print(f"movie in {movie.path} ({len(movie.steps)} frames at {args.fps} frames/s)")
    return 0


def _cmd_inspect(args: argparse.Namespace) -> int:
    from sim.record.replay import inspect_text

    path = Path(args.file)
    if not path.is_file():
        print(f"drhcc inspect: {path} does not exist (give a run.mcap file)", file=sys.stderr)
        return EXIT_USAGE
    try:
        print(inspect_text(path))
    except ValueError as err:
        print(f"drhcc inspect: {err}", file=sys.stderr)
        return EXIT_USAGE
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from sim.bench.core import bench_core
    from sim.bench.net import bench_net

    if args.suite == "core":
        bench_core(quick=args.quick)
    elif args.suite == "soak":
        from sim.bench.faults import bench_soak

        print("## Fault-free soak, paper-uniform-20 over Zenoh (20 agent processes)\n")
        print(bench_soak(args.minutes), flush=True)
    elif args.suite == "live":
        from sim.bench.live import bench_live

        print("## The live view's cost over Zenoh (loopback, this machine)\n")
        print(bench_live(quick=args.quick), flush=True)
    elif args.suite == "bodies":
        from sim.bench.bodies import bench_bodies

        print("## Bodies: the buffered Voronoi cells' cost and effect (this machine)\n")
        print(bench_bodies(quick=args.quick), flush=True)
    elif args.suite == "realtime":
        from sim.bench.realtime import bench_realtime

        print("## Real time: robots on their own clocks, against lockstep (this machine)\n")
        print(bench_realtime(quick=args.quick), flush=True)
    elif args.suite == "faults":
        from sim.bench.faults import bench_faults

        print("## Faults on paper-uniform-20 over Zenoh (20 agent processes)\n")
        print(bench_faults(quick=args.quick), flush=True)
    else:
        print("## Networked lockstep over Zenoh (loopback, this machine)\n")
        print(bench_net(quick=args.quick), flush=True)
    return 0


def _net_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--lease",
        type=lease_ms,
        default=LEASE_MS,
        help=f"Zenoh lease [ms] of every session: a freeze or cut link is noticed after it "
        f"(default {LEASE_MS}, at least {MIN_LEASE_MS})",
    )
    p.add_argument(
        "--stale-limit",
        type=stale_limit,
        default=STALE_LIMIT,
        help="staleness rule [steps]: a neighbour whose data is older is dropped from a "
        f"robot's step and no longer waited for (default {STALE_LIMIT})",
    )
    p.add_argument(
        "--startup-timeout",
        type=positive_seconds,
        default=None,
        help="how long to wait for every robot's agent [s] (default 120)",
    )
    p.add_argument(
        "--step-timeout",
        type=positive_seconds,
        default=None,
        help="[s] a step that goes this long without news from any robot is closed: the "
        "agents go on with what they have, and a robot whose plan is still missing "
        "holds still (default 2, or 0.3 with link faults or --hold, where waiting out "
        "losses is normal)",
    )
    p.add_argument(
        "--sim-grace",
        type=positive_seconds,
        default=None,
        help="[s] an outage of the simulator, router or a link that the swarm outlives: "
        "agents keep their robots that long, an emptied world waits that long for its "
        "robots to come back, and so does a simulator that was frozen (default 30)",
    )


def _scene_option(p: argparse.ArgumentParser) -> None:
    from sim.record.outputs import SCENE_HZ

    p.add_argument(
        "--scene-hz",
        metavar="HZ",
        help="rate [1/s of sim time] of the recording's Foxglove scene and world/cells "
        f"(default {SCENE_HZ:g}; 0: only the first and last update; inf: every update); "
        "the other world channels are recorded every update",
    )


def _scene_hz(args: argparse.Namespace) -> float:
    """--scene-hz checked (a SceneRateError exits 2), or the default."""
    from sim.record.outputs import SCENE_HZ, check_scene_hz

    return SCENE_HZ if args.scene_hz is None else check_scene_hz(args.scene_hz)


def _hold_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--hold",
        action="store_true",
        help="keep stepping after convergence until the duration ends, so that faults "
        "can be injected from another terminal (drhcc faults ... --swarm NAME)",
    )


def _clock_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--realtime",
        action="store_true",
        help="run on the wall clock: the simulator integrates in real time and every "
        "robot plans on its own timer, waiting for nobody (default: lockstep)",
    )
    parser.add_argument(
        "--speed",
        type=float,
        metavar="X",
        help="with --realtime: sim seconds per wall second (default 1; 0.25 runs at a "
        "quarter of wall-clock speed, for swarms the machine cannot keep up with)",
    )


def _live_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--live",
        metavar="[HOST:]PORT",
        help="serve the Foxglove channels live on Foxglove's WebSocket protocol (host "
        "127.0.0.1 unless given; port 0: any free one)",
    )


def _secure_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--secure",
        metavar="DIR",
        help="mutual TLS and the router's access control, with the keys of DIR "
        "(drhcc keys DIR --robots ...); endpoints become tls/",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="drhcc",
        description="Distributed receding-horizon coverage control for robot swarms.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    _add_run(sub)
    _add_sim(sub)
    _add_agent(sub)
    _add_keys(sub)
    _add_scenarios(sub)
    _add_faults(sub)
    _add_replay(sub)
    _add_inspect(sub)
    _add_bench(sub)
    _add_compare(sub)
    return parser


def _add_run(sub: Any) -> None:
    """``drhcc run``'s options."""
    run = sub.add_parser("run", help="run a scenario and write summary, recording, figures")
    run.add_argument(
        "scenario", help="a bundled scenario name (see `drhcc scenarios`) or a TOML path"
    )
    run.add_argument("--controller", choices=CONTROLLERS, help="override the scenario's controller")
    run.add_argument(
        "--safety", choices=SAFETY, help="override controller.safety: bvc keeps bodies apart"
    )
    run.add_argument(
        "--transport",
        default="zenoh",
        choices=("local", "zenoh"),
        help="zenoh: a process per robot over an embedded router (default); "
        "local: every robot in this process",
    )
    run.add_argument("--out", help="output folder (default recordings/<scenario>-<UTC stamp>/)")
    run.add_argument("--duration", type=float, help="override the scenario's duration [s]")
    run.add_argument("--faults", help="a fault plan: a bundled name (drhcc faults plans) or a path")
    _net_options(run)
    run.add_argument("--port", type=int, help="router port on 127.0.0.1 (default: a free one)")
    run.add_argument("--swarm", default="default", help="swarm name (key prefix)")
    _secure_option(run)
    _live_option(run)
    _hold_option(run)
    _scene_option(run)
    _clock_option(run)
    run.add_argument(
        "--max-processes",
        type=int,
        default=20,
        help="agent processes at most; above, robots share host processes",
    )
    run.set_defaults(func=_cmd_run)


def _add_sim(sub: Any) -> None:
    """``drhcc sim``'s options."""
    sim = sub.add_parser("sim", help="the simulator process (and router) for agents elsewhere")
    sim.add_argument("scenario", help="a bundled scenario name or a TOML path")
    sim.add_argument("--listen", action="append", help="router endpoint, e.g. tcp/0.0.0.0:7447")
    sim.add_argument("--connect", action="append", help="use an existing router instead")
    sim.add_argument("--swarm", default="default", help="swarm name (key prefix)")
    sim.add_argument("--controller", choices=CONTROLLERS, help="override the controller")
    sim.add_argument("--safety", choices=SAFETY, help="override controller.safety")
    sim.add_argument("--out", help="output folder")
    sim.add_argument("--duration", type=float, help="override the duration [s]")
    _secure_option(sim)
    _live_option(sim)
    _net_options(sim)
    _hold_option(sim)
    _scene_option(sim)
    _clock_option(sim)
    sim.set_defaults(func=_cmd_sim)


def _add_agent(sub: Any) -> None:
    """``drhcc agent``'s options."""
    agent = sub.add_parser("agent", help="one or more robots as an agent process", add_help=False)
    agent.add_argument(
        "agent_args",
        nargs=argparse.REMAINDER,
        help="--id I | --ids 0-9, --connect EP, --swarm NAME (see --help)",
    )
    # main() hands `drhcc agent ...` to the agent's own parser before this one runs


def _add_keys(sub: Any) -> None:
    """``drhcc keys``'s options."""
    keys = sub.add_parser(
        "keys",
        help="a certificate authority and certificates for a secure swarm (--secure DIR)",
        description="Make DIR: a certificate authority, the simulator's and router's "
        "certificate, an operator certificate (drhcc faults), and one certificate per robot "
        "or, with --hosts, per agent host. The router allows each identity to speak only "
        "for its own robots.",
    )
    keys.add_argument("dir", help="a new directory for the keys")
    keys.add_argument("--robots", required=True, help="the robots' ids, e.g. 0-19 or 0-4,7")
    keys.add_argument(
        "--hosts",
        nargs="+",
        help="one identity per agent host: NAME=IDS speaks for IDS; a bare NAME takes a "
        "share of the robots no host names (default: one identity per robot)",
    )
    keys.add_argument(
        "--router-name",
        action="append",
        help="a DNS name or IP address agents dial the router by (repeat; default "
        "localhost and 127.0.0.1): clients check the router's certificate against it",
    )
    keys.set_defaults(func=_cmd_keys)


def _add_scenarios(sub: Any) -> None:
    """``drhcc scenarios``'s options."""
    scen = sub.add_parser("scenarios", help="list the bundled scenarios")
    scen.set_defaults(func=_cmd_scenarios)


def _add_faults(sub: Any) -> None:
    """``drhcc faults``'s options."""
    flt = sub.add_parser(
        "faults",
        help="fault plans; faults against a running swarm",
        description="List the bundled plans, or inject one fault into a running swarm. The "
        "swarm's simulator stamps it with a sim time, checks and records it. kill, "
        "terminate, pause and resume signal the robots' agent processes (run them on the "
        "agents' host); add starts the new robot's agent here; link faults (drop, delay, "
        "duplicate, reorder, corrupt, partition, heal, slow) reach every agent.",
    )
    flt.add_argument("action", choices=("plans", *EVENT_KINDS), help="what to do")
    flt.add_argument(
        "robots",
        nargs="*",
        type=int,
        help="robot ids: the targets (kill ... resume, slow) or the senders whose "
        "traffic is hit (link faults; none: all)",
    )
    flt.add_argument("--swarm", default="default", help="swarm name")
    flt.add_argument("--connect", action="append", help="router endpoint")
    _secure_option(flt)
    flt.add_argument("--rate", type=float, help="drop/duplicate/reorder/corrupt probability")
    flt.add_argument("--mean", type=float, help="delay: mean [s]")
    flt.add_argument("--jitter", type=float, help="delay: +- jitter [s]")
    flt.add_argument("--extra", type=float, help="slow: extra time per step [s]")
    flt.add_argument("--keys", help="link faults: key pattern under drhcc/<swarm>/ (agent/**)")
    flt.add_argument("--to", help="link faults: only traffic received by these robots, e.g. 5,6")
    flt.add_argument(
        "--for", dest="span", type=float, help="link faults: window length [s] of sim time"
    )
    flt.add_argument(
        "--after", type=float, help="link faults: start this long [s] after the next step"
    )
    flt.add_argument("--groups", nargs="+", help="partition: the groups, e.g. 0-9 10-19")
    flt.add_argument("--id", type=int, help="add: the new robot's id (default: the next free)")
    flt.add_argument("--position", help="add: X,Y [m] (default: a random free position)")
    flt.add_argument("--log", help="add: append the new agent's stderr to this file")
    flt.set_defaults(func=_cmd_faults)


def _add_replay(sub: Any) -> None:
    """``drhcc replay``'s options."""
    rep = sub.add_parser("replay", help="rebuild a run (summary, figures) from its recording")
    rep.add_argument("file", help="a run.mcap (a truncated one works too)")
    rep.add_argument("--out", help="output folder (default: replay/ next to the file)")
    rep.add_argument(
        "--republish", action="store_true", help="publish the recorded samples on Zenoh again"
    )
    rep.add_argument("--speed", type=float, default=1.0, help="republish speed factor")
    rep.add_argument("--connect", action="append", help="router endpoint for --republish")
    from sim.record.movie import FPS, MAX_FRAMES

    rep.add_argument(
        "--movie",
        metavar="FILE",
        help="also draw the run frame by frame into FILE: .gif, or .mp4 with ffmpeg on PATH",
    )
    rep.add_argument(
        "--fps", type=int, default=FPS, help=f"movie frames per second [1/s] (default {FPS})"
    )
    rep.add_argument(
        "--frames",
        type=int,
        default=MAX_FRAMES,
        help=f"movie: at most this many frames, updates evenly spaced (default {MAX_FRAMES})",
    )
    _secure_option(rep)
    _live_option(rep)
    rep.set_defaults(func=_cmd_replay)


def _add_inspect(sub: Any) -> None:
    """``drhcc inspect``'s options."""
    ins = sub.add_parser("inspect", help="channels, counts, robots, time span of a recording")
    ins.add_argument("file", help="a run.mcap")
    ins.set_defaults(func=_cmd_inspect)


def _add_bench(sub: Any) -> None:
    """``drhcc bench``'s options."""
    bench = sub.add_parser("bench", help="performance tables")
    bench.add_argument(
        "suite",
        choices=("core", "net", "faults", "soak", "live", "bodies", "realtime"),
        help="core: step split, swarm step, convergence; net: the Zenoh swarm; "
        "bodies: the buffered Voronoi cells; realtime: robots on their own clocks",
    )
    bench.add_argument("--quick", action="store_true", help="fewer repetitions")
    bench.add_argument("--minutes", type=float, default=10.0, help="soak length [min]")
    bench.set_defaults(func=_cmd_bench)


def _add_compare(sub: Any) -> None:
    """``drhcc compare``'s options."""
    cmp = sub.add_parser("compare", help="several controllers on one scenario, side by side")
    cmp.add_argument("scenario", help="a bundled scenario name or a TOML path")
    cmp.add_argument(
        "--controllers",
        default="drhcc,lqr,lloyd",
        help=f"comma-separated, of {', '.join(CONTROLLERS)} (default drhcc,lqr,lloyd)",
    )
    cmp.add_argument("--out", help="output folder (default recordings/<scenario>-compare-<stamp>/)")
    cmp.add_argument(
        "--transport",
        choices=("local", "zenoh"),
        default="local",
        help="local: every robot in this process (default); zenoh: a process per robot",
    )
    cmp.add_argument("--duration", type=float, help="override the scenario's duration [s]")
    cmp.set_defaults(func=_cmd_compare)


def _cmd_compare(args: argparse.Namespace) -> int:
    from sim.launch.compare import compare
    from sim.record.outputs import default_out_dir

    kinds = [k.strip() for k in args.controllers.split(",") if k.strip()]
    unknown = [k for k in kinds if k not in CONTROLLERS]
    if not kinds or unknown:
        raise UsageError(
            f"--controllers: unknown {', '.join(unknown) or 'none given'} "
            f"(use some of {', '.join(CONTROLLERS)}, comma-separated)"
        )
    if args.transport == "zenoh" and "crhcc" in kinds:
        raise UsageError("--controllers: crhcc is centralised and has no agents; use local")
    scenarios = [load_scenario(args.scenario, controller=k, duration=args.duration) for k in kinds]
    out = Path(args.out) if args.out else default_out_dir(f"{scenarios[0].name}-compare")

    def run(sc: Scenario) -> RunResult:
        if args.transport == "local":
            from sim.world.local import run_local

            return run_local(sc)
        from sim.launch.launcher import Launch, run_zenoh
        from sim.node.config import SimConfig

        return run_zenoh(SimConfig(sc), Launch(out / sc.params.kind))

    rows = compare(scenarios, run, out)
    print((out / "compare.md").read_text(), end="")
    print(f"drhcc compare: {len(rows)} runs; compare.md, compare.json, compare.png in {out}")
    return 0


def _finish_on_ctrl_c(name: str = "drhcc run") -> threading.Event:
    """For a held run: the first Ctrl-C ends it at the next step, with every output
    written; a second one aborts as usual."""
    finish = threading.Event()

    def handler(_signum: int, _frame: object) -> None:
        if finish.is_set():
            raise KeyboardInterrupt("SIGINT")
        finish.set()
        print(
            f"\n{name}: finishing at the next step (Ctrl-C again to abort)",
            file=sys.stderr,
            flush=True,
        )

    signal.signal(signal.SIGINT, handler)
    return finish


def _terminate(signum: int, _frame: object) -> None:
    """SIGTERM unwinds like Ctrl-C, so every ``finally`` (agents, recorder) runs."""
    raise KeyboardInterrupt(signal.Signals(signum).name)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script; returns the exit code."""
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["agent"]:  # its own parser: argparse's REMAINDER drops a leading --id
        from agents.node.cli import main as agent_main
        from faults.agent import link_factory

        return agent_main(argv[1:], link_factory=link_factory)
    args = build_parser().parse_args(argv)
    if args.command != "agent":  # the agent installs its own handlers
        signal.signal(signal.SIGTERM, _terminate)
    try:
        return int(args.func(args))
    except DrhccError as err:  # bad input (exit 2) or a run that failed (exit 1)
        print(f"drhcc: {err}", file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt:
        print("drhcc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
