"""The options several drhcc commands share, each beside the code that reads it.

An option that is wrong is refused before anything runs: one line, exit code 2.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from typing import TYPE_CHECKING

from agents.errors import DrhccError
from agents.hearing.heard import STALE_LIMIT
from agents.net.bus import LEASE_MS, MIN_LEASE_MS
from agents.node.args import lease_ms, positive_seconds, stale_limit

if TYPE_CHECKING:
    from agents.net.tls import SecureDir
    from faults.plan import FaultPlan
    from sim.record.live import LiveView

EXIT_USAGE = 2


class UsageError(DrhccError):
    """A command-line option that is wrong: one line, exit code 2."""

    exit_code = EXIT_USAGE


def secure_option(parser: argparse.ArgumentParser) -> None:
    """--secure DIR."""
    parser.add_argument(
        "--secure",
        metavar="DIR",
        help="mutual TLS and the router's access control, with the keys of DIR "
        "(drhcc keys DIR --robots ...); endpoints become tls/",
    )


def secure_dir(args: argparse.Namespace) -> SecureDir | None:
    """The --secure directory, read and checked (a SecureDirError exits 2)."""
    from agents.net.tls import SecureDir

    return SecureDir.load(args.secure) if getattr(args, "secure", None) else None


def live_option(parser: argparse.ArgumentParser) -> None:
    """--live [HOST:]PORT."""
    parser.add_argument(
        "--live",
        metavar="[HOST:]PORT",
        help="serve the Foxglove channels live on Foxglove's WebSocket protocol (host "
        "127.0.0.1 unless given; port 0: any free one)",
    )


def live_view(args: argparse.Namespace, name: str) -> LiveView | None:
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


def clock_option(parser: argparse.ArgumentParser) -> None:
    """--realtime and --speed X."""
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


class ClockError(DrhccError, ValueError):
    """--realtime / --speed that cannot run."""


def clock(args: argparse.Namespace, transport: str = "zenoh") -> tuple[str, float]:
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


def scene_option(parser: argparse.ArgumentParser) -> None:
    """--scene-hz HZ."""
    from sim.record.outputs import SCENE_HZ

    parser.add_argument(
        "--scene-hz",
        metavar="HZ",
        help="rate [1/s of sim time] of the recording's Foxglove scene and world/cells "
        f"(default {SCENE_HZ:g}; 0: only the first and last update; inf: every update); "
        "the other world channels are recorded every update",
    )


def scene_hz(args: argparse.Namespace) -> float:
    """--scene-hz checked (a SceneRateError exits 2), or the default."""
    from sim.record.outputs import SCENE_HZ, check_scene_hz

    return SCENE_HZ if args.scene_hz is None else check_scene_hz(args.scene_hz)


def hold_option(parser: argparse.ArgumentParser) -> None:
    """--hold (its Ctrl-C: finish_on_ctrl_c)."""
    parser.add_argument(
        "--hold",
        action="store_true",
        help="keep stepping after convergence until the duration ends, so that faults "
        "can be injected from another terminal (drhcc faults ... --swarm NAME)",
    )


def finish_on_ctrl_c(name: str = "drhcc run") -> threading.Event:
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


def net_options(parser: argparse.ArgumentParser) -> None:
    """The timing of the networked swarm: --lease, --stale-limit, --startup-timeout,
    --step-timeout, --sim-grace."""
    parser.add_argument(
        "--lease",
        type=lease_ms,
        default=LEASE_MS,
        help=f"Zenoh lease [ms] of every session: a freeze or cut link is noticed after it "
        f"(default {LEASE_MS}, at least {MIN_LEASE_MS})",
    )
    parser.add_argument(
        "--stale-limit",
        type=stale_limit,
        default=STALE_LIMIT,
        help="staleness rule [steps]: a neighbour whose data is older is dropped from a "
        f"robot's step and no longer waited for (default {STALE_LIMIT})",
    )
    parser.add_argument(
        "--startup-timeout",
        type=positive_seconds,
        default=None,
        help="how long to wait for every robot's agent [s] (default 120)",
    )
    parser.add_argument(
        "--step-timeout",
        type=positive_seconds,
        default=None,
        help="[s] a step that goes this long without news from any robot is closed: the "
        "agents go on with what they have, and a robot whose plan is still missing "
        "holds still (default 2, or 0.3 with link faults or --hold, where waiting out "
        "losses is normal)",
    )
    parser.add_argument(
        "--sim-grace",
        type=positive_seconds,
        default=None,
        help="[s] an outage of the simulator, router or a link that the swarm outlives: "
        "agents keep their robots that long, an emptied world waits that long for its "
        "robots to come back, and so does a simulator that was frozen (default 30)",
    )


def step_timeout(args: argparse.Namespace, plan: FaultPlan | None) -> float:
    """--step-timeout [s], or its default for the run (shorter with link faults or
    --hold)."""
    from sim.node.config import step_timeout_for

    return step_timeout_for(args.step_timeout, bool(plan and plan.loses()), args.hold)


def sim_grace(args: argparse.Namespace) -> float:
    """--sim-grace [s], or the default."""
    from agents.node.agent import SIM_GRACE

    return SIM_GRACE if args.sim_grace is None else float(args.sim_grace)
