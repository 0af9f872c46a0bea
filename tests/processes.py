"""Running ``drhcc`` commands and awaiting processes, for the tests that start them."""

from __future__ import annotations

import os
import select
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
