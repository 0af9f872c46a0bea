"""``drhcc compare SCENARIO``: several controllers on one scenario, side by side."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING, Any

from agents.control.params import CONTROLLERS
from sim.cli.options import UsageError
from sim.world.scenario import load_scenario

if TYPE_CHECKING:
    from sim.world.records import RunResult
    from sim.world.scenario import Scenario


def add_parser(sub: Any) -> None:
    """``drhcc compare``'s options."""
    parser = sub.add_parser("compare", help="several controllers on one scenario, side by side")
    parser.add_argument("scenario", help="a bundled scenario name or a TOML path")
    parser.add_argument(
        "--controllers",
        default="drhcc,lqr,lloyd",
        help=f"comma-separated, of {', '.join(CONTROLLERS)} (default drhcc,lqr,lloyd)",
    )
    parser.add_argument(
        "--out", help="output folder (default recordings/<scenario>-compare-<stamp>/)"
    )
    parser.add_argument(
        "--transport",
        choices=("local", "zenoh"),
        default="local",
        help="local: every robot in this process (default); zenoh: a process per robot",
    )
    parser.add_argument("--duration", type=float, help="override the scenario's duration [s]")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """``drhcc compare``: every controller run, compare.md printed; the exit code."""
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

    def run_one(sc: Scenario) -> RunResult:
        if args.transport == "local":
            from sim.world.local import run_local

            return run_local(sc)
        from sim.launch.launcher import Launch, run_zenoh
        from sim.node.config import SimConfig

        return run_zenoh(SimConfig(sc), Launch(out / sc.params.kind))

    rows = compare(scenarios, run_one, out)
    print((out / "compare.md").read_text(), end="")
    print(f"drhcc compare: {len(rows)} runs; compare.md, compare.json, compare.png in {out}")
    return 0
