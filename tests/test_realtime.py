"""Robots on their own clocks: the simulator on the wall clock applies time-indexed plans,
every robot plans on its own timer from the newest data (agents/machine/timed.py,
sim/node/realtime.py), and a delay is what a network delay is to a robot; in lockstep a
delay only makes the waits longer."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from agents.control.problem import rollout, shift_and_pad
from agents.geometry.tessellation import tessellate
from agents.geometry.voronoi import all_cell_metrics
from agents.machine.timed import as_of, input_at, phase_of, predicted
from agents.net import protocol
from faults.plan import load_plan, plan_from_table
from sim.launch.launcher import Launch, run_zenoh
from sim.node.config import SimConfig
from sim.record.outputs import KEPT_UP, clock_warning, summary_dict
from sim.record.recording import RecordedMessage, read_messages
from sim.record.replay import load_recording
from sim.world.local import run_local
from sim.world.lockstep import residual_of
from sim.world.records import RunResult
from sim.world.scenario import load_scenario, scenario_from_table
from tests.processes import drhcc

SPEED = 0.25  # [sim s / wall s]
#: every agent link delayed 20 ms +- 10 ms of wall time
DELAY = {"t": 0.0, "kind": "delay", "mean": 0.02, "jitter": 0.01}
#: robots 0-9 hear the other robots 160 ms +- 10 ms of wall time late (40 ms of sim time,
#: 4 ticks, at SPEED; still 2 ticks should the simulator fall to half of it under load)
LATE_HEARERS = list(range(10))
DELAY_IN = {
    "t": 0.0,
    "kind": "delay",
    "mean": 0.16,
    "jitter": 0.01,
    "keys": "agent/**",
    "to": LATE_HEARERS,
}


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


def _plans(msgs: list[RecordedMessage]) -> dict[int, list[dict[str, Any]]]:
    """Every recorded ``agent/<id>/plan`` message, by robot, in log-time order."""
    out: dict[int, list[dict[str, Any]]] = {}
    for m in msgs:
        parts = m.topic.split("/")
        if len(parts) == 5 and parts[2] == "agent" and parts[4] == "plan":
            for msg in protocol.decode_batch("plan", m.data, int(parts[3])):
                out.setdefault(msg["id"], []).append(msg)
    return out


def _clocks_ran(summary: dict[str, Any], mcap: Path) -> None:
    """The robots planned on their timers, and the summary says how the clocks ran as the
    recording shows it: the ticks and overruns are the sums of the robots' own counts on
    their newest plans (the most ticks), the neighbour ages those the plans reported; the
    speed achieved is the sim time over the wall time the world's ticks were sent in
    (``sim/world``, log time = send time), plus at most 2 s before the first and after
    the last; and the late ticks are those sent a tick behind the schedule, give or take
    a tick."""
    assert summary["clock"] == "realtime"
    assert summary["control_rate_hz"]["median"] > 0 and summary["ticks"] > 0
    assert summary["plan_latency_ms"]["median"] >= 10.0  # a plan acts a tick after its pose
    msgs, _ = read_messages(mcap)
    plans = _plans(msgs)
    newest = [max(p, key=lambda msg: msg["ticks"]) for p in plans.values()]  # each robot's
    assert summary["ticks"] == sum(msg["ticks"] for msg in newest)
    assert summary["overruns"] == sum(msg["overruns"] for msg in newest)
    assert summary["ticks_kept"] == (summary["ticks"] - summary["overruns"]) / summary["ticks"]
    ages_ms = [a * 1e3 for p in plans.values() for msg in p for a in msg["ages"]]
    for stat, q in (("median", 50), ("p99", 99)):
        assert summary["neighbour_age_ms"][stat] == np.percentile(ages_ms, q), stat

    sent = [(m.log_time_ns / 1e9, m.decode()["t"]) for m in msgs if m.topic.endswith("/sim/world")]
    wall, t = np.array(sent).T  # [s] send time, sim time of every tick
    assert len(t) == summary["steps"] + 1 and t[-1] == summary["sim_time"]
    span = wall[-1] - wall[0]
    ran = summary["sim_time"] / summary["speed_achieved"]  # [s] the run's wall time
    assert span * (1 - 1e-3) <= ran <= span + 2.0
    assert summary["speed_achieved"] <= SPEED * (1 + 1e-6)  # never ahead of the wall clock
    # [s] how far behind its schedule start + t / SPEED each tick went out (the start:
    # the earliest, every tick waits for its time)
    behind = wall - t / SPEED
    behind -= behind.min()
    tick = summary["params"]["dt"] / SPEED  # [s] of wall time
    late = summary["sim_late_ticks"]
    assert np.sum(behind > 2 * tick) <= late <= np.sum(behind > 0.5 * tick)


def test_paper_gaussian_in_real_time_converges_and_replays(tmp_path: Path) -> None:
    """`drhcc run paper-gaussian-20 --realtime --speed 0.25`: 20 agent processes on
    their own timers converge to the scenario's tolerance; the summary says how the
    clocks ran, and the recording replays to the same trajectory and the same numbers."""
    out = tmp_path / "run"
    done = drhcc("run", "paper-gaussian-20", "--realtime", "--speed", str(SPEED), "--out", str(out))
    assert done.returncode == 0, done.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["converged"] and summary["final_residual"] < summary["residual_tol"]
    _clocks_ran(summary, out / "run.mcap")
    assert "plan latency [ms]" in done.stdout
    replayed, _ = load_recording(out / "run.mcap")
    assert replayed.clock == "realtime"
    _replays_to_the_run(replayed, summary, out / "run.mcap")
    # a real-time run is never the in-process run: exact is not applicable, everywhere
    assert summary["exact"] is None and replayed.exact is None
    assert "exact" in done.stdout and "n/a (real time" in done.stdout
    assert "warning: not exact" not in done.stderr
    behind = summary["ticks_kept"] < KEPT_UP or summary["speed_achieved"] < KEPT_UP * SPEED
    assert ("warning: fell behind" in done.stderr) == behind, done.stderr
    shown = drhcc("inspect", str(out / "run.mcap"))
    assert shown.returncode == 0 and "exact       n/a (real time" in shown.stdout


@pytest.mark.parametrize(
    ("speed", "achieved", "kept", "warns"),
    [
        (1.0, 0.175, 0.175, True),  # far behind on both counts
        (0.5, 0.5, 0.9, True),  # on time, but the robots skipped a tenth of their ticks
        (0.5, 0.4, 0.99, True),  # the robots kept up with a simulator that fell behind
        (0.1, 0.0995, 0.966, False),  # kept up
    ],
)
def test_a_real_time_run_that_fell_behind_ends_on_one_warning(
    speed: float, achieved: float, kept: float, warns: bool
) -> None:
    """The warning line names the speed asked for and achieved, the ticks kept, and a
    speed to try: the rate of the ticks taken, achieved x kept. A lockstep run never
    gets it."""
    summary = {"clock": "realtime", "speed": speed, "speed_achieved": achieved, "ticks_kept": kept}
    line = clock_warning(summary)
    assert (line is not None) == warns
    if line is not None:
        assert f"--speed {speed:g} achieved {achieved:.3g}" in line
        assert f"{100 * kept:.1f} % of their ticks" in line
        assert f"about --speed {achieved * kept:.2g} or lower" in line
    assert clock_warning({**summary, "clock": "lockstep"}) is None


def _replays_to_the_run(replayed: RunResult, summary: dict[str, Any], mcap: Path) -> None:
    """What the replay rebuilds is the run's: every summary field but the unrecorded
    wall time (converged, left_region, min_separation and collisions recomputed through
    the run's own sums, Lockstep.replayed; residual and J as recorded); each tick's
    positions are the poses the simulator sent the robots at that tick, and the last
    tick's moved by the dt its plans' first inputs give (the world's dynamics); and each
    tick's recorded centroids, residual and J are those of its positions' cells."""
    again = json.loads(json.dumps(summary_dict(replayed)))
    assert again.keys() == summary.keys()
    for key in summary.keys() - {"wall_time"}:
        assert again[key] == summary[key], key
    msgs, _ = read_messages(mcap)
    sent: dict[int, dict[int, list[float]]] = {}  # k -> robot -> the pose sent at tick k
    for m in msgs:
        parts = m.topic.split("/")
        if len(parts) == 5 and parts[2] == "robot" and parts[4] == "pose":
            for pose in protocol.decode_batch("pose", m.data, int(parts[3])):
                sent.setdefault(pose["k"], {})[pose["id"]] = pose["p"]
    sc = replayed.scenario
    steps = replayed.steps
    assert [s.k for s in steps] == list(range(summary["steps"] + 1))
    for step, after in zip(steps, [*steps[1:], None], strict=True):
        assert np.array_equal(step.positions, [sent[step.k][rid] for rid in step.ids]), step.k
        if after is not None:
            assert step.plans is not None and after.ids == step.ids
            moved = step.positions + sc.params.dt * step.plans[:, 0, :]
            assert np.array_equal(after.positions, moved), step.k
        cells = tessellate(sc.region, step.ids, step.positions)
        metrics = all_cell_metrics([cells[row] for row in range(len(cells))], sc.density)
        assert np.array_equal(step.centroids, [m.centroid for m in metrics]), step.k
        assert step.J == float(sum(m.cost for m in metrics)), step.k
        assert step.residual == residual_of(step.positions, step.centroids), step.k


def test_robots_that_hear_their_neighbours_late_plan_with_older_data(tmp_path: Path) -> None:
    """In real time, the other robots' messages reach robots 0-9 160 ms +- 10 ms of wall
    time late (4 ticks of sim time at SPEED), and reach robots 10-19 at once: the
    neighbour data robots 0-9 plan with, as their plans report its age, is older by half
    a tick or more on average than that of robots 10-19 in the same run, on the same
    machine under the same load (however slow the simulator, a late hearer's newest data
    is a tick older); and the swarm still converges."""
    res = _realtime("paper-gaussian-20", tmp_path, [DELAY_IN])
    assert res.converged and res.link.get("delay", 0) > 0
    mcap = tmp_path / "out" / "run.mcap"
    _clocks_ran(summary_dict(res), mcap)
    msgs, _ = read_messages(mcap)
    ages: dict[bool, list[float]] = {True: [], False: []}  # heard late -> ages [s]
    for rid, plans in _plans(msgs).items():
        ages[rid in LATE_HEARERS].extend(a for msg in plans for a in msg["ages"])
    dt = res.scenario.params.dt
    assert np.mean(ages[True]) >= np.mean(ages[False]) + dt / 2


def test_robots_with_update_every_2_plan_once_per_h_c_in_real_time(tmp_path: Path) -> None:
    """paper-gaussian-20 with update_every = 2 (h_c = 2 dt) in real time: every robot's
    timer ticks once per h_c of sim time, h_c / SPEED of wall time (as its plans' tick
    counts over their log times show), half as often as once per dt; and the swarm
    converges."""
    table = copy.deepcopy(load_scenario("paper-gaussian-20").table)
    table["timing"]["update_every"] = 2
    sc = scenario_from_table(table, "paper-gaussian-20-m2.toml")
    out = tmp_path / "out"
    res = run_zenoh(SimConfig(sc, clock="realtime", speed=SPEED), Launch(out))
    assert res.converged
    _clocks_ran(summary_dict(res), out / "run.mcap")
    msgs, _ = read_messages(out / "run.mcap")
    logged: dict[int, list[float]] = {}  # robot -> the log times [s] of its plans
    for m in msgs:
        parts = m.topic.split("/")
        if len(parts) == 5 and parts[2] == "agent" and parts[4] == "plan":
            logged.setdefault(int(parts[3]), []).append(m.log_time_ns / 1e9)
    plans = _plans(msgs)
    assert sorted(plans) == sorted(sc.ids)
    h_c = sc.params.h_c
    assert h_c == pytest.approx(2 * sc.params.dt)
    for rid, p in plans.items():
        ticks = p[-1]["ticks"] - p[0]["ticks"]
        wall = logged[rid][-1] - logged[rid][0]
        assert ticks / wall == pytest.approx(SPEED / h_c, rel=0.1), rid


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
    pause: dict[str, Any] = {"t": 0.2, "kind": "pause", "robots": [4]}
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
