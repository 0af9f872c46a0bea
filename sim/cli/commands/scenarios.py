"""``drhcc scenarios``: the bundled scenarios, one line each."""

from __future__ import annotations

import argparse
from typing import Any

from sim.world.scenario import bundled_scenarios


def add_parser(sub: Any) -> None:
    """``drhcc scenarios``'s options."""
    parser = sub.add_parser("scenarios", help="list the bundled scenarios")
    parser.set_defaults(func=run)


def run(_: argparse.Namespace) -> int:
    """``drhcc scenarios``: one line per bundled scenario."""
    items = bundled_scenarios()
    width = max(len(name) for name, _ in items)
    for name, desc in items:
        print(f"{name:<{width}}  {desc}")
    return 0
