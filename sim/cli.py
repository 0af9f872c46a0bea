"""The ``drhcc`` command line.

    drhcc run SCENARIO [--controller K] [--transport local] [--out DIR] [--duration S]
    drhcc scenarios
    drhcc bench core [--quick]

Bad input (an unknown scenario, a scenario file that does not validate) is refused
before anything runs: one line on stderr naming the problem, exit code 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from agents.params import CONTROLLERS
from sim.scenario import ScenarioError, bundled_scenarios, load_scenario

EXIT_USAGE = 2


def _cmd_scenarios(_: argparse.Namespace) -> int:
    items = bundled_scenarios()
    width = max(len(name) for name, _ in items)
    for name, desc in items:
        print(f"{name:<{width}}  {desc}")
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from sim.local import run_local
    from sim.outputs import default_out_dir, summary_dict, summary_table, write_outputs
    from sim.progress import Progress

    if args.transport != "local":
        print(
            f"drhcc run: transport {args.transport!r} is not available yet; use --transport local",
            file=sys.stderr,
        )
        return EXIT_USAGE
    scenario = load_scenario(args.scenario, controller=args.controller, duration=args.duration)
    out_dir = Path(args.out) if args.out else default_out_dir(scenario.name)
    progress = Progress(scenario.duration)
    try:
        result = run_local(scenario, on_step=lambda rec: progress.update(rec.t, rec.residual))
    finally:
        progress.close()
    paths = write_outputs(result, out_dir)
    summary = summary_dict(result)
    print(summary_table(summary))
    print(f"outputs in {out_dir}/: " + ", ".join(p.name for p in paths.values()))
    if args.json:
        print(json.dumps({k: summary[k] for k in ("converged", "steps", "final_residual")}))
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from sim.bench import bench_core

    if args.suite != "core":
        print(f"drhcc bench: unknown suite {args.suite!r} (known: core)", file=sys.stderr)
        return EXIT_USAGE
    bench_core(quick=args.quick)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="drhcc",
        description="Distributed receding-horizon coverage control for robot swarms.",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="run a scenario and write summary, recording, figures")
    run.add_argument(
        "scenario", help="a bundled scenario name (see `drhcc scenarios`) or a TOML path"
    )
    run.add_argument("--controller", choices=CONTROLLERS, help="override the scenario's controller")
    run.add_argument(
        "--transport",
        default="local",
        choices=("local", "zenoh"),
        help="local: every robot in this process",
    )
    run.add_argument("--out", help="output folder (default recordings/<scenario>-<UTC stamp>/)")
    run.add_argument("--duration", type=float, help="override the scenario's duration [s]")
    run.add_argument("--json", action="store_true", help="also print a one-line JSON result")
    run.set_defaults(func=_cmd_run)

    scen = sub.add_parser("scenarios", help="list the bundled scenarios")
    scen.set_defaults(func=_cmd_scenarios)

    bench = sub.add_parser("bench", help="performance tables")
    bench.add_argument("suite", choices=("core",), help="core: step split, swarm step, convergence")
    bench.add_argument("--quick", action="store_true", help="fewer repetitions")
    bench.set_defaults(func=_cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script; returns the exit code."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except ScenarioError as err:
        print(f"drhcc: {err}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("drhcc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
