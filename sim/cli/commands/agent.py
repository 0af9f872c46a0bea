"""``drhcc agent --id I | --ids 0-9``: one or more robots as an agent process."""

from __future__ import annotations

import argparse
from typing import Any


def add_parser(sub: Any) -> None:
    """``drhcc agent``'s options."""
    parser = sub.add_parser("agent", help="one or more robots as an agent process", add_help=False)
    parser.add_argument(
        "agent_args",
        nargs=argparse.REMAINDER,
        help="--id I | --ids 0-9, --connect EP, --swarm NAME (see --help)",
    )
    # main() hands `drhcc agent ...` to the agent's own parser before this one runs


def run(argv: list[str]) -> int:
    """The agent's own command line on ``argv`` (what follows ``drhcc agent``), with the
    fault layer on its links; returns the exit code."""
    from agents.node.cli import main as agent_main
    from faults.agent import link_factory

    return agent_main(argv, link_factory=link_factory)
