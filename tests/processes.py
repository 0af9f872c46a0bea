"""Running ``drhcc`` commands and awaiting processes, for the tests that start them."""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def drhcc(*args: str, timeout: float = 300.0) -> subprocess.CompletedProcess[str]:
    """``drhcc ARGS`` from the project root, output captured, bounded by timeout [s]."""
    return subprocess.run(
        [sys.executable, "-m", "sim.cli", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


def pid_gone(pid: int, timeout: float) -> bool:
    """Wait (on a pidfd, no polling) until process pid has exited, at most timeout [s];
    a zombie (exited, not reaped yet) counts as gone."""
    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:
        return True
    try:
        ready, _, _ = select.select([fd], [], [], timeout)
        if ready:
            return True
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ")[1].startswith("Z")
    except FileNotFoundError:
        return True
    finally:
        os.close(fd)


def start_run(*args: str) -> subprocess.Popen[str]:
    """``drhcc run ARGS`` from the project root in its own session (so a test can stop
    it and its agents by process group), stdout and stderr piped as text."""
    return subprocess.Popen(
        [sys.executable, "-m", "sim.cli", "run", *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )


def project_env() -> dict[str, str]:
    """This environment, with the project importable by a child started anywhere."""
    path = [str(ROOT), os.environ.get("PYTHONPATH")]
    return dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in path if p))


def agent_pids(run: subprocess.Popen[str]) -> list[int]:
    """The pids of the agent processes a ``drhcc run`` started: its first stderr line."""
    assert run.stderr is not None
    line = run.stderr.readline()
    assert "agent processes, pids" in line, line
    return [int(p) for p in line.split("pids")[1].split()]


def wait_for_progress(run: subprocess.Popen[str], t: float = 0.0) -> None:
    """Block until a ``drhcc run`` prints a progress line at sim time >= t [s] (the first
    comes after its first step, then one each tenth of the duration)."""
    assert run.stderr is not None
    lines = []
    while True:
        line = run.stderr.readline()
        assert line, lines  # EOF: the run ended without getting there
        lines.append(line)
        if "residual" in line and float(line.split("t = ")[1].split()[0]) >= t:
            return


def reap(run: subprocess.Popen[str]) -> None:
    """Stop a run started by ``start_run`` and its agents (its process group), if it is
    still going, and wait for it."""
    if run.poll() is None:
        os.killpg(run.pid, signal.SIGKILL)
    run.wait(timeout=30)
