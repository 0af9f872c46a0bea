"""``drhcc agent`` (also ``python -m agents.node``): the command line of an agent
process. Parsing, checking and the process's life (its session, signals, the exit
codes: 0 a normal end, 1 the simulator lost or malformed, 2 bad options); what the process
does is ``agents.node.agent.AgentProcess``.
"""

from __future__ import annotations

import argparse
import signal
import sys
from collections.abc import Sequence
from typing import Any

from agents.hearing.setup import SwarmSetup, setup_from_message
from agents.machine.hooks import LinkFactory
from agents.net import protocol
from agents.net.bus import DEFAULT_ENDPOINT, LEASE_MS, Bus, open_client
from agents.net.liveness import rejoin_window
from agents.net.tls import SecureDir, SecureDirError
from agents.node.agent import SIM_GRACE, STARTUP_TIMEOUT, AgentProcess, Stop
from agents.node.agent import __doc__ as agent_doc
from agents.node.args import format_ids, lease_ms, parse_ids, positive_seconds


def _raise_stop(signum: int, _frame: object) -> None:
    raise Stop(signal.Signals(signum).name)


class _Leave(Exception):
    """The agent ends with exit code ``code``, saying why on stderr."""

    def __init__(self, code: int, why: str) -> None:
        super().__init__(why)
        self.code = code


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="drhcc agent", description=agent_doc.splitlines()[0])
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--id", type=int, help="the robot's id")
    group.add_argument("--ids", help="several robots in this process: 0-9 or 0-4,7")
    parser.add_argument(
        "--connect",
        action="append",
        default=[],
        help=f"Zenoh endpoint of the router (default {DEFAULT_ENDPOINT})",
    )
    parser.add_argument("--swarm", default="default", help="swarm name (key prefix)")
    parser.add_argument(
        "--lease",
        type=lease_ms,
        default=LEASE_MS,
        help=f"Zenoh lease [ms]: a freeze or cut link is noticed after it (default {LEASE_MS})",
    )
    parser.add_argument(
        "--sim-grace",
        type=positive_seconds,
        default=SIM_GRACE,
        help="[s] keep the robots through an outage of the simulator, the router or the "
        f"link to them this long, then exit (default {SIM_GRACE:g})",
    )
    parser.add_argument(
        "--secure",
        metavar="DIR",
        help="mutual TLS with a certificate of DIR (made by drhcc keys)",
    )
    parser.add_argument(
        "--identity",
        help="which identity of --secure DIR (default: the one that speaks for these robots)",
    )
    return parser


def _robots_and_identity(args: argparse.Namespace) -> tuple[list[int], SecureDir | None, str]:
    """The hosted ids, and the secure directory and identity (None, "": plain TCP)."""
    try:
        ids = [args.id] if args.id is not None else parse_ids(args.ids)
    except ValueError as err:
        raise _Leave(2, str(err)) from err
    secure, identity = None, ""
    if args.secure:
        try:
            secure = SecureDir.load(args.secure)
            identity = args.identity or secure.for_robots(ids).name
            secure.files(identity)
        except SecureDirError as err:
            raise _Leave(2, str(err)) from err
    if args.id is not None and args.id < 0:
        raise _Leave(2, "--id must be non-negative")
    return ids, secure, identity


def _join(
    bus: Bus, swarm: str, ids: list[int], connect: list[str]
) -> tuple[dict[str, Any], SwarmSetup]:
    """Subscribe to what the robots ``ids`` hear besides their tiles, and fetch the
    simulator's scenario: its message and the setup built from it."""
    prefix = protocol.key(swarm)
    # positions and centroids come by tile (agents.hearing.view); neighbours' plans ride
    # on their positions: agents never subscribe to plans
    bus.subscribe(f"{prefix}/sim/world")
    bus.subscribe(f"{prefix}/sim/control")
    bus.subscribe(f"{prefix}/sim/faults")
    for rid in ids:
        bus.subscribe(f"{prefix}/robot/{rid}/pose")
    bus.watch_liveliness(f"{prefix}/alive/**")
    raw = bus.fetch(f"{prefix}/sim/scenario", STARTUP_TIMEOUT)
    if raw is None:
        raise _Leave(
            1,
            f"no simulator answered on {prefix}/sim/scenario via {', '.join(connect)} "
            f"within {STARTUP_TIMEOUT:.0f} s",
        )
    try:
        message = protocol.decode("scenario", raw)
        setup = setup_from_message(message)
    except protocol.ProtocolError as err:
        raise _Leave(1, f"the simulator's scenario is malformed ({err})") from err
    unknown = [rid for rid in ids if rid not in setup.ids]
    if unknown:
        raise _Leave(2, f"ids {unknown} are not in the scenario (its ids: {setup.ids})")
    return message, setup


def main(argv: Sequence[str] | None = None, link_factory: LinkFactory | None = None) -> int:
    """``drhcc agent --id I | --ids 0-9 [--connect EP] [--swarm NAME]``.

    ``link_factory`` builds the link faults from the plan the simulator serves
    (``python -m faults.agent`` passes one; a plain agent has none).
    """
    args = _parser().parse_args(argv)
    try:
        ids, secure, identity = _robots_and_identity(args)
    except _Leave as leave:
        print(f"drhcc agent: {leave}", file=sys.stderr)
        return leave.code
    connect = args.connect or [DEFAULT_ENDPOINT]
    signal.signal(signal.SIGTERM, _raise_stop)
    signal.signal(signal.SIGINT, _raise_stop)
    bus: Bus | None = None
    try:
        bus = open_client(
            connect,
            lease_ms=args.lease,
            secure=secure,
            identity=identity,
            inline_callbacks=True,
        )
        message, setup = _join(bus, args.swarm, ids, connect)
        link = None
        if "faults" in message:
            if link_factory is None:
                print(
                    "drhcc agent: this swarm's plan has link faults; start agents with "
                    "python -m faults.agent to feel them",
                    file=sys.stderr,
                )
            else:
                link = link_factory(message["faults"], ids, setup.tick)
        rejoin = rejoin_window(args.lease / 1000)
        agent = AgentProcess(
            bus, args.swarm, ids, setup, link, link_factory, args.sim_grace, rejoin
        )
        for rid in ids:
            bus.token(f"{protocol.key(args.swarm)}/alive/{rid}/{bus.nonce}")
        agent.run()
        if not agent.heard.stop:  # the simulator's token has been gone for the grace
            print(
                f"drhcc agent: robots {format_ids(ids)}: the simulator {setup.sim or ''} "
                f"has been gone for {args.sim_grace:g} s (--sim-grace); leaving",
                file=sys.stderr,
            )
            return 1
        return 0
    except _Leave as leave:
        print(f"drhcc agent: {leave}", file=sys.stderr)
        return leave.code
    except Stop:
        if bus is not None:  # a graceful departure: say so before the tokens go
            for rid in ids:
                bus.put(
                    protocol.key(args.swarm, "agent", rid, "bye"),
                    protocol.encode("bye", 0, 0.0, id=rid, holder=bus.nonce),
                )
        return 0
    finally:
        if bus is not None:
            bus.close()
