"""Robots on their own clocks: the simulator on the wall clock applies time-indexed plans,
every robot plans on its own timer from the newest data (agents/machine/timed.py,
sim/node/realtime.py), and a delay is what a network delay is to a robot; in lockstep a
delay only makes the waits longer."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from agents.control.problem import rollout, shift_and_pad
from agents.machine.timed import as_of, input_at, phase_of, predicted
from agents.net import protocol
from faults.plan import load_plan, plan_from_table
from sim.launch.launcher import Launch, run_zenoh
from sim.node.config import SimConfig
from sim.record.recording import read_messages
from sim.record.replay import load_recording
from sim.world.local import run_local
from sim.world.records import RunResult
from sim.world.scenario import load_scenario
from tests.processes import drhcc

SPEED = 0.25  # [sim s / wall s]
#: every agent link delayed 20 ms +- 10 ms of wall time
DELAY = {"t": 0.0, "kind": "delay", "mean": 0.02, "jitter": 0.01}


def _plan(rng: np.random.Generator, horizon: int = 10) -> np.ndarray:
    return rng.uniform(-1.0, 1.0, (horizon, 2))


def test_a_plan_is_applied_by_its_stamp_and_predicted_along_it() -> None:
    """The simulator's input at tick k is u_{k - k_plan} (none past the horizon or before
    the plan's start); C3's prediction is the rollout of that plan; a plan presented as
    of an older or younger stamp gives the controller, after its shift by m, the inputs
    from now on."""
    rng = np.random.default_rng(4)
    u = _plan(rng)
    assert np.array_equal(input_at(u, 5, 5), u[0]) and np.array_equal(input_at(u, 5, 14), u[9])
    assert not input_at(u, 5, 15).any() and not input_at(u, 5, 4).any()
    p0 = np.array([0.3, 0.4])
    path = rollout(p0, u, 0.01)
    for steps in range(1, 11):
        assert np.allclose(predicted(p0, u, steps, 0.01), path[steps - 1])
    assert np.array_equal(predicted(p0, u, 0, 0.01), p0)
    assert np.allclose(predicted(p0, u, 14, 0.01), path[-1])  # zero input past the horizon
    for m in (1, 2):
        for age in range(0, 8):
            now_on = shift_and_pad(as_of(u, age, m), m, 10)  # what the controller takes
            expected = np.zeros_like(u)
            kept = 10 - max(age, m)  # a younger plan's last m - age inputs do not fit
            expected[:kept] = u[age : age + kept]
            assert np.array_equal(now_on, expected), (m, age)
    phases = [phase_of(rid) for rid in range(20)]
    assert all(0.0 <= p < 1.0 for p in phases) and len(set(phases)) == 20
    assert phases == [phase_of(rid) for rid in range(20)]  # seeded: every run alike


def _realtime(
    name: str, tmp_path: Path, events: list[dict[str, Any]] | None = None, lease: float = 1.0
) -> RunResult:
    """``name`` over Zenoh in real time at SPEED, with a fault plan of ``events``, every
    session's Zenoh lease ``lease`` [s]."""
    sc = load_scenario(name)
    plan = plan_from_table({"name": "plan", "events": events}, "plan") if events else None
    config = SimConfig(sc, clock="realtime", speed=SPEED, lease=lease)
    return run_zenoh(config, Launch(tmp_path / "out", faults=plan))


def _clocks_ran(summary: dict[str, Any]) -> None:
    """The robots planned on their timers: a rate, latencies and ages were measured."""
    assert summary["clock"] == "realtime"
    assert summary["control_rate_hz"]["median"] > 0 and summary["ticks"] > 0
    assert summary["plan_latency_ms"]["median"] >= 10.0  # a plan acts a tick after its pose
    assert summary["neighbour_age_ms"]["median"] is not None


def test_paper_gaussian_in_real_time_converges_and_replays(tmp_path: Path) -> None:
    """`drhcc run paper-gaussian-20 --realtime --speed 0.25`: 20 agent processes on
    their own timers converge to the scenario's tolerance; the summary says how the
    clocks ran, and the recording replays to the same trajectory and the same numbers."""
    out = tmp_path / "run"
    done = drhcc("run", "paper-gaussian-20", "--realtime", "--speed", str(SPEED), "--out", str(out))
    assert done.returncode == 0, done.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["converged"] and summary["final_residual"] < summary["residual_tol"]
    _clocks_ran(summary)
    assert "plan latency [ms]" in done.stdout
    replayed, _ = load_recording(out / "run.mcap")
    assert replayed.clock == "realtime"
    assert {k: replayed.realtime[k] for k in ("ticks", "overruns")} == {
        "ticks": summary["ticks"],
        "overruns": summary["overruns"],
    }
    final = np.array(summary["final_positions"])
    assert np.array_equal(replayed.steps[-1].positions, final)
    assert len(replayed.steps) == summary["steps"] + 1
    # a real-time run is never the in-process run: exact is not applicable, everywhere
    assert summary["exact"] is None and replayed.exact is None
    assert "exact" in done.stdout and "n/a (real time" in done.stdout
    assert "warning: not exact" not in done.stderr
    shown = drhcc("inspect", str(out / "run.mcap"))
    assert shown.returncode == 0 and "exact       n/a (real time" in shown.stdout


def test_with_a_delay_on_every_link_the_swarm_converges_in_real_time(tmp_path: Path) -> None:
    """Every agent link delayed 20 ms +- 10 ms: robots plan with older data, and the
    swarm still converges."""
    res = _realtime("paper-gaussian-20", tmp_path, [DELAY])
    assert res.converged and res.link.get("delay", 0) > 0
    _clocks_ran({"clock": res.clock, **res.realtime})


def test_killing_five_of_twenty_in_real_time_the_survivors_converge(tmp_path: Path) -> None:
    """SIGKILL 5 of 20 while every robot runs on its own timer: each leaves the world,
    and from the next tick on no robot's own cell (the neighbours its centroid message
    names) has it; the 15 converge."""
    sc = load_scenario("paper-uniform-20")
    plan = load_plan("kill-5")
    out = tmp_path / "out"
    res = run_zenoh(SimConfig(sc, clock="realtime", speed=SPEED), Launch(out, faults=plan))
    killed = {3, 7, 11, 15, 19}
    assert {r["id"] for r in res.removed} == killed
    assert sorted(res.ids) == sorted(set(range(20)) - killed) and res.converged
    gone_at = {r["id"]: r["t"] for r in res.removed}
    dt = sc.params.dt
    said = 0
    msgs, _ = read_messages(out / "run.mcap")
    for m in msgs:
        if "/agent/" not in m.topic or not m.topic.endswith("/centroid"):
            continue
        for entry in protocol.decode_batch("centroid", m.data, int(m.topic.split("/")[3])):
            gone = {rid for rid, t in gone_at.items() if t + 1.5 * dt < entry["t"]}
            assert not gone & set(entry["neighbours"]), (entry["id"], entry["t"])
            said += bool(gone)
    assert said > 0  # centroids from after the kills were checked


def test_a_paused_robot_follows_its_last_plan_until_it_runs_out(tmp_path: Path) -> None:
    """SIGSTOP robot 4 at t = 0.2 s in real time: the world keeps applying its last plan,
    so it moves on for at most the horizon (and the tick or two its last plan was late)
    after the pause, then stands still, as a real robot would, until its lease runs out
    and it leaves the world; resumed, it comes back and the swarm converges."""
    pause = {"t": 0.2, "kind": "pause", "robots": [4]}
    resume = {"t": 1.5, "kind": "resume", "robots": [4]}
    # a lease of 3 s of wall time: at least 15 ticks (horizon 10) while the simulator
    # reaches 0.05 of the wall clock or more, and over before the resume (5 s of wall
    # time even at the full 0.25)
    res = _realtime("paper-uniform-20", tmp_path, [pause, resume], lease=3.0)
    assert [(r["id"], r["cause"]) for r in res.removed] == [(4, "lost")]
    assert [(a["id"], a["cause"]) for a in res.added] == [(4, "returned")] and res.converged
    horizon = res.scenario.params.horizon
    track = [
        (s.k, s.positions[s.ids.index(4)])
        for s in res.steps
        if 4 in s.ids and pause["t"] <= s.t <= res.removed[0]["t"]
    ]
    k0 = track[0][0]
    still = [p for k, p in track if k > k0 + horizon + 2]
    assert len(still) >= 2 and all(np.array_equal(p, still[0]) for p in still)
    moved = [p for k, p in track if k <= k0 + horizon + 2]
    assert not np.array_equal(moved[0], still[0])  # it went on along its plan first


def test_in_lockstep_a_delay_changes_no_result(tmp_path: Path) -> None:
    """Lockstep with every agent link delayed 20 ms +- 10 ms: the waits are longer, and
    the run equals the in-process run to the bit (a late sample is waited for)."""
    sc = load_scenario("triangle-uniform-10", duration=0.2)
    plan = plan_from_table({"name": "delay", "events": [DELAY]}, "delay")
    net = run_zenoh(SimConfig(sc), Launch(tmp_path / "out", faults=plan))
    local = run_local(sc)
    assert net.link.get("delay", 0) > 0 and net.exact and net.clock == "lockstep"
    assert len(net.steps) == len(local.steps)
    for a, b in zip(net.steps, local.steps, strict=True):
        assert np.array_equal(a.positions, b.positions), f"step {a.k} differs"


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (("--speed", "0.5"), "--speed: only with --realtime"),
        (("--realtime", "--speed", "0"), "--speed: must be positive"),
        (("--realtime", "--speed", "nan"), "--speed"),
        (("--realtime", "--transport", "local"), "--realtime needs --transport zenoh"),
    ],
)
def test_a_clock_that_cannot_run_is_refused_with_exit_2(args: tuple[str, ...], says: str) -> None:
    done = drhcc("run", "paper-gaussian-20", *args)
    assert done.returncode == 2 and says in done.stderr, done.stderr
