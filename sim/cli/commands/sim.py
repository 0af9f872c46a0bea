"""``drhcc sim SCENARIO``: the simulator process (and router) for agents elsewhere."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from agents.control.params import CONTROLLERS, SAFETY
from agents.net.bus import DEFAULT_ENDPOINT
from sim.cli import options, report
from sim.world.scenario import load_scenario

if TYPE_CHECKING:
    from agents.net.bus import Bus
    from agents.net.tls import SecureDir


def add_parser(sub: Any) -> None:
    """``drhcc sim``'s options."""
    parser = sub.add_parser("sim", help="the simulator process (and router) for agents elsewhere")
    parser.add_argument("scenario", help="a bundled scenario name or a TOML path")
    parser.add_argument("--listen", action="append", help="router endpoint, e.g. tcp/0.0.0.0:7447")
    parser.add_argument("--connect", action="append", help="use an existing router instead")
    parser.add_argument("--swarm", default="default", help="swarm name (key prefix)")
    parser.add_argument("--controller", choices=CONTROLLERS, help="override the controller")
    parser.add_argument("--safety", choices=SAFETY, help="override controller.safety")
    parser.add_argument("--out", help="output folder")
    parser.add_argument("--duration", type=float, help="override the duration [s]")
    options.secure_option(parser)
    options.live_option(parser)
    options.net_options(parser)
    options.hold_option(parser)
    options.scene_option(parser)
    options.clock_option(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """``drhcc sim``: the simulator steps the robots that connect, its outputs written;
    the exit code."""
    from sim.cli.progress import Progress
    from sim.launch.launcher import make_simulator
    from sim.node.config import STARTUP_TIMEOUT, SimConfig
    from sim.node.simulator import open_recorder
    from sim.record.outputs import default_out_dir

    scenario = load_scenario(
        args.scenario, controller=args.controller, duration=args.duration, safety=args.safety
    )
    scene_hz = options.scene_hz(args)
    out_dir = Path(args.out) if args.out else default_out_dir(scenario.name)
    secure = options.secure_dir(args)
    clock, speed = options.clock(args)
    progress = Progress(scenario.duration)
    sim_config = SimConfig(
        scenario,
        args.swarm,
        step_timeout=options.step_timeout(args, None),
        stale_limit=args.stale_limit,
        sim_grace=options.sim_grace(args),
        lease=args.lease / 1000,
        hold=args.hold,
        scene_hz=scene_hz,
        clock=clock,
        speed=speed,
    )
    live = options.live_view(args, "drhcc sim")
    with (
        _sim_bus(args, secure) as bus,
        open_recorder(out_dir / "run.mcap", scenario, args.swarm, live) as rec,
    ):
        sim = make_simulator(
            bus, sim_config, rec, on_step=lambda r: progress.update(r.t, r.residual)
        )
        if args.hold:  # as drhcc run --hold: Ctrl-C ends it at the next step
            sim.finish = options.finish_on_ctrl_c("drhcc sim")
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
    return report.write_run(result, out_dir, "drhcc sim", with_mcap=False)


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
