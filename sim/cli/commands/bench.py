"""``drhcc bench SUITE``: a performance table, printed as Markdown."""

from __future__ import annotations

import argparse
from typing import Any


def add_parser(sub: Any) -> None:
    """``drhcc bench``'s options."""
    parser = sub.add_parser("bench", help="performance tables")
    parser.add_argument(
        "suite",
        choices=("core", "net", "faults", "soak", "live", "bodies", "realtime", "loaded"),
        help="core: step split, swarm step, convergence; net: the Zenoh swarm; "
        "bodies: the buffered Voronoi cells; realtime: robots on their own clocks; "
        "loaded: 1000 robots beside busy loops, run after run",
    )
    parser.add_argument("--quick", action="store_true", help="fewer repetitions")
    parser.add_argument("--minutes", type=float, default=10.0, help="soak length [min]")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """``drhcc bench``: the suite's table printed."""
    from sim.bench.core import bench_core
    from sim.bench.net import bench_net

    if args.suite == "core":
        bench_core(quick=args.quick)
    elif args.suite == "soak":
        from sim.bench.faults import bench_soak

        print("## Fault-free soak, paper-uniform-20 over Zenoh (20 agent processes)\n")
        print(bench_soak(args.minutes), flush=True)
    elif args.suite == "live":
        from sim.bench.live import bench_live

        print("## The live view's cost over Zenoh (loopback, this machine)\n")
        print(bench_live(quick=args.quick), flush=True)
    elif args.suite == "bodies":
        from sim.bench.bodies import bench_bodies

        print("## Bodies: the buffered Voronoi cells' cost and effect (this machine)\n")
        print(bench_bodies(quick=args.quick), flush=True)
    elif args.suite == "realtime":
        from sim.bench.realtime import bench_realtime

        print("## Real time: robots on their own clocks, against lockstep (this machine)\n")
        print(bench_realtime(quick=args.quick), flush=True)
    elif args.suite == "loaded":
        from sim.bench.loaded import BUSY_LOOPS, bench_loaded

        print(f"## swarm-1000 over Zenoh, default options, beside {BUSY_LOOPS} busy loops\n")
        print(bench_loaded(quick=args.quick), flush=True)
    elif args.suite == "faults":
        from sim.bench.faults import bench_faults

        print("## Faults on paper-uniform-20 over Zenoh (20 agent processes)\n")
        print(bench_faults(quick=args.quick), flush=True)
    else:
        print("## Networked lockstep over Zenoh (loopback, this machine)\n")
        print(bench_net(quick=args.quick), flush=True)
    return 0
