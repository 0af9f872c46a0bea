"""Outages the swarm outlives, on real processes: the simulator (the swarm's router) frozen
with SIGSTOP for longer than every lease; and a world that empties, which ends the run
with one line and exit code 1 instead of stepping nothing to its end."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

from sim.record.replay import load_recording
from tests.processes import agent_pids, pid_gone, reap, start_run, wait_for_progress

FREEZE = 6.0  # [s] of wall time the simulator is stopped: six leases


def test_a_frozen_simulator_keeps_its_robots_and_the_swarm_converges(tmp_path: Path) -> None:
    """SIGSTOP to the simulator (and router) for 6 s mid-run, then SIGCONT: every agent's
    link runs out and comes back, yet no agent leaves (their grace is 30 s), no robot
    leaves the world, the outage is recorded, and the run goes on to converge; only the
    updates around the freeze are not exact."""
    out = tmp_path / "out"
    run = start_run("paper-uniform-20", "--out", str(out), "--swarm", "freeze")
    try:
        pids = agent_pids(run)
        wait_for_progress(run)  # stepping has begun
        os.kill(run.pid, signal.SIGSTOP)
        time.sleep(FREEZE)  # the fault itself lasts this long; nothing is awaited here
        os.kill(run.pid, signal.SIGCONT)
        stdout, stderr = run.communicate(timeout=300)
        assert run.returncode == 0, stderr[-2000:]
        assert all(pid_gone(pid, 15.0) for pid in pids)
    finally:
        reap(run)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["removed"] == [] and summary["added"] == [], summary["removed"]
    assert summary["ids"] == list(range(20))
    assert summary["converged"] is True
    assert any("did not run for" in e["text"] for e in summary["events"]), summary["events"]
    for log in (out / "logs").glob("agent-*.log"):  # no agent gave its robot up
        assert "has been gone" not in log.read_text(), log.read_text()
    replayed, _ = load_recording(out / "run.mcap")
    assert replayed.inexact_steps <= 2, [s.k for s in replayed.steps if not s.exact]


def test_a_world_that_empties_ends_the_run_with_exit_1(tmp_path: Path) -> None:
    """Every robot is killed: the world waits its grace for one to come back, then the
    run ends with its outputs written and one line that says why, exit code 1."""
    plan = tmp_path / "kill-all.toml"
    everyone = list(range(10))
    plan.write_text(f'[[events]]\nt = 0.05\nkind = "kill"\nrobots = {everyone}\n')
    out = tmp_path / "out"
    run = start_run(
        *("triangle-uniform-10", "--faults", str(plan), "--out", str(out)),
        *("--sim-grace", "1", "--duration", "30"),
    )
    try:
        stdout, stderr = run.communicate(timeout=300)
    finally:
        reap(run)
    assert run.returncode == 1, stderr[-2000:]
    said = [line for line in stderr.splitlines() if "the world emptied" in line]
    assert len(said) == 1 and "none came back within 1 s" in said[0], stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ids"] == [] and len(summary["removed"]) == 10
    assert summary["sim_time"] < 1.0  # it did not step an empty world to the end (30 s)
    _, info = load_recording(out / "run.mcap")
    assert info.complete
