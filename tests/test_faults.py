"""Process faults on a real swarm: kill, pause and resume, add."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from faults.plan import load_plan
from sim.launch.launcher import Launch, run_zenoh
from sim.node.config import SimConfig
from sim.record.replay import load_recording
from sim.world.records import RunResult
from sim.world.scenario import Scenario, load_scenario
from tests.processes import drhcc, reap, start_run

ROOT = Path(__file__).resolve().parents[1]


def _run(plan: str, out: Path, duration: float = 4.0) -> RunResult:
    sc = load_scenario("paper-uniform-20", duration=duration)
    return run_zenoh(SimConfig(sc), Launch(out, faults=load_plan(plan)))


def _check_adapted(res: RunResult, sc: Scenario) -> None:
    """Converged to tolerance with the robots alive at the end; nobody ever left S;
    a removed robot is in no later step, nor in any later neighbour set."""
    assert res.converged
    assert res.steps[-1].residual < sc.residual_tol * sc.region.diameter
    assert res.left_region == 0
    for gone in res.removed:
        back = [a["t"] for a in res.added if a["id"] == gone["id"] and a["t"] > gone["t"]]
        until = back[0] if back else np.inf
        for step in res.steps:
            if gone["t"] <= step.t < until:
                assert gone["id"] not in res.step_ids(step)
                assert all(gone["id"] not in nb for nb in step.neighbours)


@pytest.mark.parametrize("plan", ["kill-5", "kill-5-at-once"])
def test_killed_robots_are_removed_and_the_survivors_converge(plan: str, tmp_path: Path) -> None:
    """SIGKILL 5 of 20: they leave every neighbour set, the 15 reach the tolerance, and the
    recording shows the removals."""
    res = _run(plan, tmp_path)
    killed = {3, 7, 11, 15, 19}
    assert {r["id"] for r in res.removed} == killed
    assert all(r["cause"] == "lost" for r in res.removed)
    assert sorted(res.ids) == sorted(set(range(20)) - killed)
    _check_adapted(res, load_scenario("paper-uniform-20"))
    replayed, _ = load_recording(tmp_path / "run.mcap")
    assert {r["id"] for r in replayed.removed} == killed
    assert any("fault kill" in text for _, text in replayed.events)


def test_paused_robot_is_dropped_and_taken_back(tmp_path: Path) -> None:
    """SIGSTOP longer than the lease: robot 4 is removed, returns after SIGCONT, and the
    20 converge again."""
    res = _run("pause-1", tmp_path)
    assert [(r["id"], r["cause"]) for r in res.removed] == [(4, "lost")]
    assert [(a["id"], a["cause"]) for a in res.added] == [(4, "returned")]
    assert res.removed[0]["t"] < res.added[0]["t"]
    assert len(res.ids) == 20
    _check_adapted(res, load_scenario("paper-uniform-20"))


def test_added_robots_are_taken_in(tmp_path: Path) -> None:
    """Three new agent processes join mid-run, at the update of their add (the world
    waits for their processes to start, so every run of the plan has them join then):
    23 robots converge."""
    res = _run("add-3", tmp_path)
    assert sorted(a["id"] for a in res.added) == [20, 21, 22]
    assert all(a["t"] == pytest.approx(0.5) for a in res.added)
    assert len(res.ids) == 23
    _check_adapted(res, load_scenario("paper-uniform-20"))
    last = res.steps[-1]
    assert all(len(nb) > 0 for nb in last.neighbours)


def test_plan_naming_an_unknown_robot_is_refused(tmp_path: Path) -> None:
    """A kill of robot 42 in a 20-robot scenario: exit 2 before anything starts."""
    plan = tmp_path / "bad.toml"
    plan.write_text('name = "bad"\n[[events]]\nt = 0.5\nkind = "kill"\nrobots = [42]\n')
    out = drhcc("run", "paper-uniform-20", "--faults", str(plan), "--out", str(tmp_path / "o"))
    assert out.returncode == 2 and "42" in out.stderr
    assert not (tmp_path / "o").exists()


def test_plan_past_the_end_of_the_run_is_refused(tmp_path: Path) -> None:
    """An event after the scenario's duration: exit 2 and the event named."""
    plan = tmp_path / "late.toml"
    plan.write_text('name = "late"\n[[events]]\nt = 50.0\nkind = "kill"\nrobots = [1]\n')
    out = drhcc("run", "paper-uniform-20", "--faults", str(plan))
    assert out.returncode == 2 and "events[0]" in out.stderr


def test_faults_kill_from_another_terminal(tmp_path: Path) -> None:
    """`drhcc faults kill 3` finds robot 3's process by its token and kills it; the
    running swarm removes it and goes on."""
    import json
    import signal

    from sim.launch.launcher import free_port

    port = free_port()
    # held open (no early stop, 60 s at most) until its Ctrl-C, however slow the machine
    scenario = tmp_path / "long.toml"
    scenario.write_text(
        '[region]\nbox = [0, 0, 1, 1]\n[density]\nkind = "uniform"\n'
        "[robots]\ncount = 20\nseed = 1\n[timing]\nduration = 60.0\n"
    )
    run = start_run(str(scenario), "--hold", "--port", str(port), "--out", str(tmp_path / "out"))
    try:
        assert run.stderr is not None
        lines = [run.stderr.readline() for _ in range(3)]  # agents, router, stepping
        assert "agent processes" in lines[0] and "residual" in lines[2], lines
        out = drhcc("faults", "kill", "3", "--connect", f"tcp/127.0.0.1:{port}")
        assert out.returncode == 0, out.stderr
        assert "robot 3" in out.stdout
        missing = drhcc("faults", "kill", "99", "--connect", f"tcp/127.0.0.1:{port}")
        assert missing.returncode == 2 and "99" in missing.stderr
        run.send_signal(signal.SIGINT)  # ends the held run at the next step
        stdout, stderr = run.communicate(timeout=180)
        assert run.returncode == 0, stderr[-2000:]
    finally:
        reap(run)
    assert (tmp_path / "out" / "summary.json").exists(), stdout[-2000:] + stderr[-2000:]
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert [r["id"] for r in summary["removed"]] == [3]
    assert 3 not in summary["ids"]


def test_terminate_reaches_a_paused_process() -> None:
    """A graceful departure of a paused agent: its SIGTERM handler must get to run, so
    terminate sends SIGCONT after SIGTERM and the process leaves (exit 0)."""
    import os
    import signal

    from faults.process import send

    child = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import signal, sys, time\n"
            "signal.signal(signal.SIGTERM, lambda *a: sys.exit(0))\n"
            "print('ready', flush=True)\n"
            "time.sleep(60)\n",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert child.stdout is not None and child.stdout.readline() == "ready\n"
        send(child.pid, "pause")
        send(child.pid, "terminate")
        assert child.wait(timeout=10) == 0
    finally:
        if child.poll() is None:
            os.kill(child.pid, signal.SIGKILL)
            child.wait()
