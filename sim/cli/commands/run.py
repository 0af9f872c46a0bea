"""``drhcc run SCENARIO``: a scenario run here, its robots in this process or a process
each over an embedded router; summary, recording and figures written."""

from __future__ import annotations

import argparse
import sys
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from agents.control.params import CONTROLLERS, SAFETY
from sim.cli import options, report
from sim.cli.options import EXIT_USAGE
from sim.world.scenario import ScenarioError, load_scenario

if TYPE_CHECKING:
    from faults.plan import FaultPlan
    from sim.world.scenario import Scenario


def add_parser(sub: Any) -> None:
    """``drhcc run``'s options."""
    parser = sub.add_parser("run", help="run a scenario and write summary, recording, figures")
    parser.add_argument(
        "scenario", help="a bundled scenario name (see `drhcc scenarios`) or a TOML path"
    )
    parser.add_argument(
        "--controller", choices=CONTROLLERS, help="override the scenario's controller"
    )
    parser.add_argument(
        "--safety", choices=SAFETY, help="override controller.safety: bvc keeps bodies apart"
    )
    parser.add_argument(
        "--transport",
        default="zenoh",
        choices=("local", "zenoh"),
        help="zenoh: a process per robot over an embedded router (default); "
        "local: every robot in this process",
    )
    parser.add_argument("--out", help="output folder (default recordings/<scenario>-<UTC stamp>/)")
    parser.add_argument("--duration", type=float, help="override the scenario's duration [s]")
    parser.add_argument(
        "--faults", help="a fault plan: a bundled name (drhcc faults plans) or a path"
    )
    options.net_options(parser)
    parser.add_argument("--port", type=int, help="router port on 127.0.0.1 (default: a free one)")
    parser.add_argument("--swarm", default="default", help="swarm name (key prefix)")
    options.secure_option(parser)
    options.live_option(parser)
    options.hold_option(parser)
    options.scene_option(parser)
    options.clock_option(parser)
    parser.add_argument(
        "--max-processes",
        type=int,
        default=20,
        help="agent processes at most; above, robots share host processes",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """``drhcc run``: the scenario run, its outputs written; the exit code."""
    from sim.cli.progress import Progress
    from sim.record.outputs import default_out_dir

    scenario = load_scenario(
        args.scenario, controller=args.controller, duration=args.duration, safety=args.safety
    )
    plan = _fault_plan(args, scenario)
    scene_hz = options.scene_hz(args)
    out_dir = Path(args.out) if args.out else default_out_dir(scenario.name)
    secure = options.secure_dir(args)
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
    live = options.live_view(args, "drhcc run")
    options.clock(args, args.transport)  # checked before anything starts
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

            finish = options.finish_on_ctrl_c() if args.hold else None
            clock, speed = options.clock(args)
            result = run_zenoh(
                SimConfig(
                    scenario,
                    step_timeout=options.step_timeout(args, plan),
                    swarm=args.swarm,
                    hold=args.hold,
                    lease=args.lease / 1000,
                    stale_limit=args.stale_limit,
                    sim_grace=options.sim_grace(args),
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
    return report.write_run(
        result, out_dir, "drhcc run", with_mcap=args.transport == "local", scene_hz=scene_hz
    )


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
