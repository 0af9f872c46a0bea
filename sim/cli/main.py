"""The ``drhcc`` command line.

    drhcc run SCENARIO [--controller K] [--transport zenoh|local] [--out DIR] [--duration S]
    drhcc sim SCENARIO [--listen EP | --connect EP] [--swarm NAME]
    drhcc agent --id I | --ids 0-9 [--connect EP] [--swarm NAME]
    drhcc scenarios
    drhcc bench core [--quick]

Bad input (an unknown scenario, a scenario file that does not validate) is refused
before anything runs: one line on stderr naming the problem, exit code 2. Each command's
options and body are in its module of sim.cli.commands.
"""

from __future__ import annotations

import argparse
import signal
import sys

from agents.errors import DrhccError
from sim.cli.commands import (
    agent,
    bench,
    compare,
    faults,
    inspect,
    keys,
    replay,
    run,
    scenarios,
)
from sim.cli.commands import sim as simulator

#: the commands in the order ``drhcc --help`` lists them
COMMANDS = (run, simulator, agent, keys, scenarios, faults, replay, inspect, bench, compare)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="drhcc",
        description="Distributed receding-horizon coverage control for robot swarms.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        command.add_parser(sub)
    return parser


def _terminate(signum: int, _frame: object) -> None:
    """SIGTERM unwinds like Ctrl-C, so every ``finally`` (agents, recorder) runs."""
    raise KeyboardInterrupt(signal.Signals(signum).name)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script; returns the exit code."""
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["agent"]:  # its own parser: argparse's REMAINDER drops a leading --id
        return agent.run(argv[1:])
    args = build_parser().parse_args(argv)
    if args.command != "agent":  # the agent installs its own handlers
        signal.signal(signal.SIGTERM, _terminate)
    try:
        return int(args.func(args))
    except DrhccError as err:  # bad input (exit 2) or a run that failed (exit 1)
        print(f"drhcc: {err}", file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt:
        print("drhcc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
