"""``drhcc keys DIR --robots IDS``: the keys of a secure swarm."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from sim.cli.options import EXIT_USAGE


def add_parser(sub: Any) -> None:
    """``drhcc keys``'s options."""
    parser = sub.add_parser(
        "keys",
        help="a certificate authority and certificates for a secure swarm (--secure DIR)",
        description="Make DIR: a certificate authority, the simulator's and router's "
        "certificate, an operator certificate (drhcc faults), and one certificate per robot "
        "or, with --hosts, per agent host. The router allows each identity to speak only "
        "for its own robots.",
    )
    parser.add_argument("dir", help="a new directory for the keys")
    parser.add_argument("--robots", required=True, help="the robots' ids, e.g. 0-19 or 0-4,7")
    parser.add_argument(
        "--hosts",
        nargs="+",
        help="one identity per agent host: NAME=IDS speaks for IDS; a bare NAME takes a "
        "share of the robots no host names (default: one identity per robot)",
    )
    parser.add_argument(
        "--router-name",
        action="append",
        help="a DNS name or IP address agents dial the router by (repeat; default "
        "localhost and 127.0.0.1): clients check the router's certificate against it",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """``drhcc keys``: the keys made, one line per identity; the exit code."""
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
