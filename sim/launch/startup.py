"""Agents that die at start-up: found while the simulator waits for their robots.

An agent process that exits non-zero before its robots' tokens appear (a scenario it
refuses, a crash on import) would otherwise leave the simulator waiting out its whole
start-up timeout. ``agent_failures`` builds the check that ``Simulator.wait_for_robots``
polls: it names the robots, the exit code and the last line of the agent's log.
"""

from __future__ import annotations

import subprocess
from collections.abc import Callable, Collection, Sequence
from pathlib import Path


def last_line(path: Path) -> str:
    """The last non-empty line of a text file ("" if it is missing or empty)."""
    try:
        text = path.read_bytes()[-8192:].decode("utf-8", errors="replace")
    except OSError:
        return ""
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return lines[-1] if lines else ""


def agent_failures(
    groups: Sequence[Sequence[int]],
    procs: Sequence[subprocess.Popen[bytes]],
    log_dir: Path | None,
    alive: Callable[[], Collection[int]],
) -> Callable[[], str | None]:
    """A check for agents (``procs[i]`` hosting ``groups[i]``, logging to
    ``log_dir/agent-<first id>.log``) that exited non-zero while some of their robots'
    tokens were not in ``alive()``: None while there are none, else one line naming them."""

    def check() -> str | None:
        failures: dict[tuple[int, str], list[list[int]]] = {}  # (code, last line) -> groups
        up = alive()
        for group, proc in zip(groups, procs, strict=False):
            code = proc.poll()
            if code is None or code == 0 or all(rid in up for rid in group):
                continue
            line = last_line(log_dir / f"agent-{group[0]}.log") if log_dir else ""
            failures.setdefault((code, line), []).append(list(group))
        parts = []
        for (code, line), failed in sorted(failures.items(), key=lambda f: min(f[1][0])):
            robots = sorted(rid for group in failed for rid in group)
            agents = "its agent" if len(robots) == 1 else "their agent" + "s" * (len(failed) > 1)
            parts.append(
                f"robots {robots} failed to start: {agents} exited with code {code}"
                + (f" ({line})" if line else "")
            )
        return "; ".join(parts) or None

    return check
