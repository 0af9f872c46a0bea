"""``drhcc inspect FILE``: the channels, counts, robots and time span of a recording."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from sim.cli.options import EXIT_USAGE


def add_parser(sub: Any) -> None:
    """``drhcc inspect``'s options."""
    parser = sub.add_parser("inspect", help="channels, counts, robots, time span of a recording")
    parser.add_argument("file", help="a run.mcap")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """``drhcc inspect``: what the file holds; the exit code."""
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
