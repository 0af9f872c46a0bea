"""Outages the swarm outlives, on real processes: the simulator (the swarm's router) frozen
with SIGSTOP for longer than every lease; and a world that empties, which ends the run
with one line and exit code 1 instead of stepping nothing to its end."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import time
from pathlib import Path

import numpy as np

from agents.net.bus import LEASE_MS
from sim.record.recording import read_messages
from sim.record.replay import load_recording
from sim.world.local import run_local
from sim.world.scenario import load_scenario
from tests.foxglove_log import log_text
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


#: [s] a freeze of a live agent just past the default lease: its link's lease runs out, and
#: its token is back well within the rejoin wait (two leases), once it runs again and
#: reconnects
SHORT_LAPSE = 1.3 * LEASE_MS / 1000


def test_a_live_agent_whose_link_lapses_for_less_than_a_reconnect_is_waited_for(
    tmp_path: Path,
) -> None:
    """No fault plan: robot 4's agent process is stopped (SIGSTOP) just past the default
    lease, as a starved process or a late router would leave it, then runs again. Its
    token vanishes (the recording's log says so) and comes back when its session
    reconnects, within the rejoin wait: the step waits for it, it is sent the step's world and
    pose again, it asks for what it missed and sends again what it sent, so no robot
    leaves the world and the run is exact and equal to the in-process run to the bit
    (docs/reliability.md, "Lease lapses")."""
    out = tmp_path / "out"
    run = start_run("paper-uniform-20", "--out", str(out), "--swarm", "lapse")
    pids: list[int] = []
    try:
        pids = agent_pids(run)  # one per robot, in id order
        wait_for_progress(run, LAPSE_FROM)
        os.kill(pids[4], signal.SIGSTOP)
        time.sleep(SHORT_LAPSE)  # the freeze itself lasts this long
        os.kill(pids[4], signal.SIGCONT)
        stdout, stderr = run.communicate(timeout=300)
        assert run.returncode == 0, stderr[-2000:]
    finally:
        _stop_left(pids)
        reap(run)
    messages, complete = read_messages(out / "run.mcap")
    assert complete
    tokens = [
        log_text(m.data).split()[0]
        for m in messages
        if m.topic == "drhcc/lapse/foxglove/log" and "/alive/4/" in log_text(m.data)
    ]
    # the lapse happened, and ended: its token went, and came back after that
    assert "gone" in tokens and "alive" in tokens[tokens.index("gone") :], tokens
    summary = json.loads((out / "summary.json").read_text())
    assert summary["removed"] == [] and summary["added"] == [], summary
    assert summary["exact"] is True, stderr[-2000:]
    replayed, _ = load_recording(out / "run.mcap")
    local = run_local(load_scenario("paper-uniform-20"))
    assert len(replayed.steps) == len(local.steps)
    for a, b in zip(replayed.steps, local.steps, strict=True):
        assert np.array_equal(a.positions, b.positions), f"step {a.k} differs"


LAPSE_LEASE = 500  # [ms] of every session: a short lease, so that a short freeze lapses it
LAPSE_FROM = 0.3  # [s] of sim time the freeze begins after (a progress line): exact before


def test_a_live_agent_that_does_not_run_for_longer_than_a_reconnect_makes_the_run_inexact(
    tmp_path: Path,
) -> None:
    """No fault plan: robot 4's agent process is stopped (SIGSTOP) for five leases, as a
    starved process would be, then runs again. The router's link to it expires, and its
    token stays away for longer than it is waited for (two leases), so robot 4 leaves the
    world (lost) and comes back (returned) once its session reconnects. The
    run is not exact: its summary counts the updates touched, all of them between the
    freeze and the return, and it ends with the one warning line that names --lease
    (docs/reliability.md, "Lease lapses")."""
    out = tmp_path / "out"
    run = start_run(
        *("paper-uniform-20", "--lease", str(LAPSE_LEASE), "--out", str(out)),
        *("--swarm", "lapse"),
    )
    pids: list[int] = []
    try:
        pids = agent_pids(run)  # one per robot, in id order
        wait_for_progress(run, LAPSE_FROM)
        os.kill(pids[4], signal.SIGSTOP)
        time.sleep(5 * LAPSE_LEASE / 1000)  # the freeze itself lasts this long
        os.kill(pids[4], signal.SIGCONT)
        stdout, stderr = run.communicate(timeout=300)
        assert run.returncode == 0, stderr[-2000:]
        assert all(pid_gone(pid, 15.0) for pid in pids)
    finally:
        _stop_left(pids)
        reap(run)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["exact"] is False and summary["inexact_steps"] > 0, summary
    warning = [line for line in stderr.splitlines() if "not exact" in line]
    assert len(warning) == 1, stderr[-2000:]
    assert f"{summary['inexact_steps']} of " in warning[0] and "--lease" in warning[0]
    replayed, _ = load_recording(out / "run.mcap")
    assert replayed.inexact_steps == summary["inexact_steps"]
    assert sorted(summary["ids"]) == list(range(20)) and summary["converged"] is True
    removed = [(r["id"], r["cause"]) for r in summary["removed"]]
    if removed == [] and any("did not run for" in e["text"] for e in summary["events"]):
        # a machine so loaded that the simulator itself missed half a lease meanwhile:
        # its own outage kept robot 4 in the world and waited for it (docs/reliability.md,
        # "Outages"); the run is still not exact, as asserted above
        return
    assert removed == [(4, "lost")], summary["removed"]
    assert [(a["id"], a["cause"]) for a in summary["added"]] == [(4, "returned")]
    back = summary["added"][0]["t"]
    hit = [s.t for s in replayed.steps if not s.exact]
    assert all(LAPSE_FROM <= t <= back for t in hit), (hit, back)


def _stop_left(pids: list[int]) -> None:
    """SIGCONT, then SIGKILL, to each of these agent processes still running (a test that
    failed midway may have left one stopped)."""
    for pid in pids:
        if not pid_gone(pid, 0.0):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)
                os.kill(pid, signal.SIGKILL)
