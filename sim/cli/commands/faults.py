"""``drhcc faults ACTION``: the bundled fault plans, or one fault injected into a
running swarm."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from agents.net.bus import DEFAULT_ENDPOINT
from faults.plan import EVENT_KINDS
from sim.cli import options
from sim.cli.options import EXIT_USAGE


def add_parser(sub: Any) -> None:
    """``drhcc faults``'s options."""
    parser = sub.add_parser(
        "faults",
        help="fault plans; faults against a running swarm",
        description="List the bundled plans, or inject one fault into a running swarm. The "
        "swarm's simulator stamps it with a sim time, checks and records it. kill, "
        "terminate, pause and resume signal the robots' agent processes (run them on the "
        "agents' host); add starts the new robot's agent here; link faults (drop, delay, "
        "duplicate, reorder, corrupt, partition, heal, slow) reach every agent.",
    )
    parser.add_argument("action", choices=("plans", *EVENT_KINDS), help="what to do")
    parser.add_argument(
        "robots",
        nargs="*",
        type=int,
        help="robot ids: the targets (kill ... resume, slow) or the senders whose "
        "traffic is hit (link faults; none: all)",
    )
    parser.add_argument("--swarm", default="default", help="swarm name")
    parser.add_argument("--connect", action="append", help="router endpoint")
    options.secure_option(parser)
    parser.add_argument("--rate", type=float, help="drop/duplicate/reorder/corrupt probability")
    parser.add_argument("--mean", type=float, help="delay: mean [s]")
    parser.add_argument("--jitter", type=float, help="delay: +- jitter [s]")
    parser.add_argument("--extra", type=float, help="slow: extra time per step [s]")
    parser.add_argument("--keys", help="link faults: key pattern under drhcc/<swarm>/ (agent/**)")
    parser.add_argument("--to", help="link faults: only traffic received by these robots, e.g. 5,6")
    parser.add_argument(
        "--for", dest="span", type=float, help="link faults: window length [s] of sim time"
    )
    parser.add_argument(
        "--after", type=float, help="link faults: start this long [s] after the next step"
    )
    parser.add_argument("--groups", nargs="+", help="partition: the groups, e.g. 0-9 10-19")
    parser.add_argument("--id", type=int, help="add: the new robot's id (default: the next free)")
    parser.add_argument("--position", help="add: X,Y [m] (default: a random free position)")
    parser.add_argument("--log", help="add: append the new agent's stderr to this file")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """``drhcc faults``: the bundled plans listed, or the fault asked of the running
    swarm and its reply printed; the exit code."""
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
    secure = options.secure_dir(args)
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
