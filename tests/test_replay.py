"""Tests of sim.record.replay: a run rebuilt from its recording alone."""

from __future__ import annotations

import json
import queue
import shutil
import time
import types
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from agents.net.bus import Bus, make_config, open_client
from agents.node.args import format_ids, parse_ids
from sim.launch.launcher import free_port
from sim.record.outputs import step_messages, summary_dict, write_mcap, write_outputs
from sim.record.recording import Recorder, read_messages
from sim.record.replay import (
    WORLD_KINDS,
    inspect_text,
    load_recording,
    replay,
    republish,
)
from sim.world.local import run_local
from sim.world.records import RunResult
from sim.world.scenario import Scenario, load_scenario, scenario_from_table
from tests.processes import drhcc

SAME_KEYS = (
    "scenario",
    "controller",
    "ids",
    "initial_positions",
    "final_positions",
    "steps",
    "sim_time",
    "t",
    "residual",
    "J",
    "H_star",
    "converged",
    "left_region",
    "fallbacks",
)
FIGURES = ("start", "final", "trajectories", "metrics")
NOT_RECORDED = ("wall_time",)
"""Summary fields a recording cannot rebuild (see the sim.record.replay docstring)."""


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory, uniform_run: RunResult) -> Path:
    """A short local run's outputs (summary.json, run.mcap, figures)."""
    out = tmp_path_factory.mktemp("run")
    write_outputs(uniform_run, out)
    return out


def _summary(path: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads(path.read_text())
    return data


# -- replay of a local run ----------------------------------------------------------------


def test_replay_reproduces_the_runs_summary_and_figures(
    run_dir: Path, tmp_path: Path, uniform_run: RunResult
) -> None:
    """Replaying run.mcap gives the run's summary (floats exactly) and the four figures."""
    paths = replay(run_dir / "run.mcap", tmp_path / "replay")
    original = _summary(run_dir / "summary.json")
    replayed = _summary(paths["summary"])
    for key in SAME_KEYS:
        assert replayed[key] == original[key], key
    assert replayed["steps"] == len(uniform_run.steps) - 1
    for fig in FIGURES:
        assert paths[fig].stat().st_size > 1000
    assert not (tmp_path / "replay" / "run.mcap").exists()


def test_replay_keeps_every_summary_field_of_a_local_run(run_dir: Path, tmp_path: Path) -> None:
    """Every summary.json field but the unrecorded ones is the run's, exactly."""
    original = _summary(run_dir / "summary.json")
    replayed = _summary(replay(run_dir / "run.mcap", tmp_path / "replay")["summary"])
    assert replayed.keys() == original.keys()
    for key in original.keys() - set(NOT_RECORDED):
        assert replayed[key] == original[key], key


def test_replay_counts_steps_outside_the_region_between_updates(tmp_path: Path) -> None:
    """A Lloyd law overshooting its centroids (gain * dt = 1.9) with 3 dt steps per
    update: robots leave S, also between updates; the replay counts every dt step
    outside, as the run did, and keeps every other summary field too."""
    sc = scenario_from_table(
        {
            "region": {"box": [0, 0, 1, 1]},
            "density": {"kind": "uniform"},
            "robots": {"count": 6, "seed": 2},
            "controller": {"kind": "lloyd", "lloyd_gain": 190.0, "u_max": 100.0},
            "timing": {"horizon": 5, "update_every": 3, "duration": 0.3},
        },
        "overshoot-6",
    )
    write_outputs(run_local(sc), tmp_path / "run")
    original = _summary(tmp_path / "run" / "summary.json")
    replayed = _summary(replay(tmp_path / "run" / "run.mcap", tmp_path / "replay")["summary"])
    assert original["left_region"] > 0
    for key in original.keys() - set(NOT_RECORDED):
        assert replayed[key] == original[key], key


def test_loaded_steps_equal_the_runs_steps(run_dir: Path, uniform_run: RunResult) -> None:
    """load_recording rebuilds every StepRecord field that is recorded, exactly."""
    result, info = load_recording(run_dir / "run.mcap")
    original = uniform_run
    assert info.complete and info.updates == len(original.steps)
    assert result.ids == original.ids and result.controller == original.controller
    assert result.fallbacks == original.fallbacks
    assert result.wall_time == pytest.approx(sum(s.wall for s in original.steps))
    for got, want in zip(result.steps, original.steps, strict=True):
        assert (got.k, got.t, got.residual, got.J, got.H_star) == (
            want.k,
            want.t,
            want.residual,
            want.J,
            want.H_star,
        )
        np.testing.assert_array_equal(got.positions, want.positions)
        np.testing.assert_array_equal(got.centroids, want.centroids)
        assert got.neighbours == want.neighbours
        assert len(got.cells) == len(want.cells)
        for a, b in zip(got.cells, want.cells, strict=True):
            np.testing.assert_array_equal(a, b)
        if want.plans is None:
            assert got.plans is None
        else:
            assert got.plans is not None
            np.testing.assert_array_equal(got.plans, want.plans)


def test_truncated_recording_replays_a_prefix(
    run_dir: Path, tmp_path: Path, uniform_run: RunResult
) -> None:
    """A run.mcap cut at 60% replays as a prefix of the run's updates."""
    cut = tmp_path / "cut.mcap"
    shutil.copy(run_dir / "run.mcap", cut)
    size = cut.stat().st_size
    with cut.open("r+b") as f:
        f.truncate(int(0.6 * size))
    paths = replay(cut, tmp_path / "replay")
    summary = _summary(paths["summary"])
    original = uniform_run
    n = summary["steps"]
    assert 0 <= n < len(original.steps) - 1
    assert summary["t"] == [s.t for s in original.steps[: n + 1]]
    assert summary["final_positions"] == original.steps[n].positions.tolist()
    assert summary["initial_positions"] == original.steps[0].positions.tolist()
    for fig in FIGURES:
        assert paths[fig].is_file()
    _, info = load_recording(cut)
    assert not info.complete
    assert "truncated" in inspect_text(cut)


def test_inspect_names_every_channel_and_the_robots(run_dir: Path) -> None:
    """inspect_text lists every world channel, the robot count and says complete."""
    text = inspect_text(run_dir / "run.mcap")
    for kind in WORLD_KINDS:
        assert f"drhcc/local/world/{kind}" in text
    assert "drhcc/local/foxglove/scene" in text
    assert "robots      20: 0-19" in text
    assert "complete" in text and "truncated" not in text
    assert "0.000 .. 0.100 s" in text


# -- zenoh-shaped recordings -------------------------------------------------------------


def _zenoh_recording(
    path: Path, uniform_run: RunResult, *, missing_last: tuple[str, ...] = ()
) -> RunResult:
    """A recording shaped like a zenoh run's: swarm s1, raw samples, missed/dropped.

    The last of its 5 updates lacks the world channels ``missing_last``, like an update
    cut by a killed writer.
    """
    result = uniform_run
    sc = result.scenario
    meta = {
        "scenario": {"name": sc.name, "source": sc.source, "table": json.dumps(sc.table)},
        "run": {"controller": "drhcc", "transport": "zenoh", "schema_version": "1", "swarm": "s1"},
    }
    steps = result.steps[:5]
    with Recorder(path, metadata=meta) as rec:
        for n, step in enumerate(steps):
            t_ns = round(step.t * 1e9)
            for rid in result.ids[:3]:
                rec.write(
                    f"drhcc/s1/agent/{rid}/plan",
                    {"k": step.k, "id": rid},
                    log_time_ns=t_ns + rid,
                    publish_time_ns=t_ns,
                )
            if n == 1:  # a runtime fault request: recorded, never republished
                rec.write(
                    "drhcc/s1/fault/request",
                    {"event": {"kind": "heal"}, "after": 0.0, "nonce": "x"},
                    log_time_ns=t_ns + 7,
                    publish_time_ns=t_ns,
                )
            msgs = step_messages(step, result.ids)
            msgs["metrics"]["missed"] = [result.ids[n]] if n % 2 else []
            # running totals, as the simulator records them: 1 malformed and n stale
            # samples more at update n
            msgs["metrics"]["dropped"] = {"stale": n * (n + 1) // 2, "malformed": n + 1}
            for kind in WORLD_KINDS:
                if kind not in msgs:
                    continue
                if n == len(steps) - 1 and kind in missing_last:
                    continue
                rec.write(
                    f"drhcc/s1/world/{kind}",
                    msgs[kind],
                    log_time_ns=t_ns + 100,
                    publish_time_ns=t_ns,
                )
    return result


def test_zenoh_recording_counts_raw_samples_missed_and_dropped(
    tmp_path: Path, uniform_run: RunResult
) -> None:
    """A zenoh-shaped recording: world channels of its swarm, raw samples only counted."""
    path = tmp_path / "zenoh.mcap"
    original = _zenoh_recording(path, uniform_run)
    result, info = load_recording(path)
    assert (info.swarm, info.transport) == ("s1", "zenoh")
    assert info.updates == 5 and info.dropped_updates == 0
    assert info.raw_samples == 16 and info.channels["drhcc/s1/agent/0/plan"] == 5
    assert info.channels["drhcc/s1/fault/request"] == 1  # 15 plans and a fault request
    assert info.missed == 2  # updates 1 and 3
    assert info.dropped == {"malformed": 5, "stale": 0 + 1 + 2 + 3 + 4}
    assert info.dropped_total == 15
    assert info.time_span == (0.0, original.steps[4].t)
    np.testing.assert_array_equal(result.steps[-1].positions, original.steps[4].positions)
    text = inspect_text(path)
    assert "dropped     15 samples (malformed 5, stale 10)" in text
    assert "missed      2" in text
    assert "drhcc/s1/agent/*/plan" in text and "15  (3 keys)" in text


@pytest.mark.parametrize("missing", [("plans",), ("plans", "metrics"), ("neighbours",)])
def test_incomplete_update_is_dropped(
    tmp_path: Path, missing: tuple[str, ...], uniform_run: RunResult
) -> None:
    """An update missing some world channel is left out; the ones before it are kept."""
    path = tmp_path / "partial.mcap"
    original = _zenoh_recording(path, uniform_run, missing_last=missing)
    result, info = load_recording(path)
    assert info.updates == 4 and info.dropped_updates == 1
    assert [s.k for s in result.steps] == [s.k for s in original.steps[:4]]
    assert "1 incomplete left out" in inspect_text(path)


def test_update_without_cells_is_kept(tmp_path: Path, uniform_run: RunResult) -> None:
    """Cells are recorded at the scene's rate only: an update without them is complete
    and replays with empty cells, the rest of it exact."""
    path = tmp_path / "sparse.mcap"
    original = _zenoh_recording(path, uniform_run, missing_last=("cells",))
    result, info = load_recording(path)
    assert info.updates == 5 and info.dropped_updates == 0
    last, want = result.steps[-1], original.steps[4]
    assert [len(c) for c in last.cells] == [0] * len(want.ids or original.ids)
    np.testing.assert_array_equal(last.positions, want.positions)
    assert last.neighbours == want.neighbours


def test_id_ranges_fold_runs() -> None:
    """Robot ids print sorted with consecutive runs folded."""
    assert format_ids([9, 0, 1, 2, 4, 7, 8, 12], ", ") == "0-2, 4, 7-9, 12"
    assert format_ids([5]) == "5" and format_ids([]) == ""
    assert parse_ids(format_ids([9, 0, 1, 2, 4, 7, 8, 12])) == [0, 1, 2, 4, 7, 8, 9, 12]


def test_not_a_drhcc_recording_is_refused(tmp_path: Path) -> None:
    """A valid MCAP file without scenario metadata raises a ValueError naming it."""
    path = tmp_path / "other.mcap"
    with Recorder(path) as rec:
        rec.write("x", {"a": 1}, log_time_ns=0, publish_time_ns=0)
    with pytest.raises(ValueError, match="scenario"):
        load_recording(path)


# -- republish -----------------------------------------------------------------------------

WIRE_WAIT = 10.0
"""[s] at most, for each thing the wire must bring (a route, a sample, a closed session)."""


class _LiveSwarm:
    """A Zenoh router on loopback and a listener: a client session subscribed to a swarm's
    keys through the router, as the swarm's processes are. The router reports every
    session's transport as it opens and closes."""

    def __init__(self, swarm: str) -> None:
        self.prefix = f"drhcc/{swarm}"
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.transports: queue.SimpleQueue[tuple[zenoh.SampleKind, str]] = queue.SimpleQueue()
        self.router = Bus(make_config("router", listen=[self.endpoint]))
        self.listener: Bus | None = None
        try:
            self._transport_events = self.router.session.info.declare_transport_events_listener(
                lambda ev: self.transports.put((ev.kind, str(ev.transport.zid)))
            )
            self.listener = open_client([self.endpoint])
            self.listener.subscribe(f"{self.prefix}/**")
            # the listener's subscription has reached the router: a republisher connecting
            # now hears of it
            assert self.router.heard_of_subscriber(f"{self.prefix}/route", WIRE_WAIT)
        except BaseException:
            self.close()
            raise

    def closed(self, zid: str) -> bool:
        """Wait at most WIRE_WAIT [s] for the router to see session ``zid``'s transport
        close; False if it does not."""
        until = time.monotonic() + WIRE_WAIT
        while (left := until - time.monotonic()) > 0:
            try:
                kind, seen = self.transports.get(timeout=left)
            except queue.Empty:
                return False
            if seen == zid and kind == zenoh.SampleKind.DELETE:
                return True
        return False

    def heard(self) -> list[tuple[str, bytes]]:
        """Every sample the listener has received, (key, payload) in order of arrival: an
        end marker put by the router is drained up to. Call it once a publisher's session
        is closed: its samples reached the router before its close did, and are ahead of
        the marker on the router's link to the listener."""
        assert self.listener is not None
        end = f"{self.prefix}/end"
        self.router.put(end, b"")
        got: list[tuple[str, bytes]] = []
        while (ev := self.listener.next_event(WIRE_WAIT)) is not None and ev.key != end:
            got.append((ev.key, ev.payload))
        assert ev is not None, f"no end marker within {WIRE_WAIT} s after {len(got)} samples"
        return got

    def close(self) -> None:
        if self.listener is not None:
            self.listener.close()
        self.router.close()


@pytest.fixture
def live_swarm() -> Iterator[Callable[[str], _LiveSwarm]]:
    """Starts a _LiveSwarm of a swarm name; closes each at the end of the test."""
    started: list[_LiveSwarm] = []

    def start(swarm: str) -> _LiveSwarm:
        started.append(_LiveSwarm(swarm))
        return started[-1]

    yield start
    for swarm in started:
        swarm.close()


@pytest.fixture
def opened_buses(monkeypatch: pytest.MonkeyPatch) -> Iterator[list[Bus]]:
    """The real buses republish opens (agents.net.bus.open_client's), kept until the end
    of the test, then closed: zenoh closes a session dropped unclosed, which would hide a
    republish that does not close its bus."""
    import agents.net.bus

    opened: list[Bus] = []
    real_open_client = agents.net.bus.open_client

    def keep(*args: Any, **kwargs: Any) -> Bus:
        opened.append(real_open_client(*args, **kwargs))
        return opened[-1]

    monkeypatch.setattr(agents.net.bus, "open_client", keep)
    yield opened
    for bus in opened:
        bus.close()


def test_republish_sends_raw_samples_paced_by_log_time(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    uniform_run: RunResult,
    live_swarm: Callable[[str], _LiveSwarm],
    opened_buses: list[Bus],
) -> None:
    """Through a real Zenoh router on loopback, to a client subscribed to the swarm's
    keys: every raw sample arrives, in log-time order, with its recorded bytes, and
    nothing else (the recorded fault request does not go out: that would inject it
    again); the samples are spaced by dt / speed (a fake clock, so the test does not
    wait); the republisher's session is closed afterwards."""
    import sim.record.replay

    path = tmp_path / "zenoh.mcap"
    _zenoh_recording(path, uniform_run)
    messages, _ = read_messages(path)
    raw = [m for m in messages if "/agent/" in m.topic]

    clock = [0.0]
    sleeps: list[float] = []

    def sleep(seconds: float) -> None:
        sleeps.append(seconds)
        clock[0] += seconds

    fake_time = types.SimpleNamespace(monotonic=lambda: clock[0], sleep=sleep)
    monkeypatch.setattr(sim.record.replay, "time", fake_time)
    swarm = live_swarm("s1")
    sent = republish(path, [swarm.endpoint], speed=2.0)
    (bus,) = opened_buses
    assert swarm.closed(str(bus.session.zid()))
    assert sent == len(raw) == 15
    assert swarm.heard() == [(m.topic, m.data) for m in raw]
    span = (raw[-1].log_time_ns - raw[0].log_time_ns) / 1e9
    assert sum(sleeps) == pytest.approx(span / 2.0)
    with pytest.raises(ValueError, match="speed"):
        republish(path, [], speed=0.0)


def test_republish_closes_the_bus_on_error(
    tmp_path: Path, live_swarm: Callable[[str], _LiveSwarm], opened_buses: list[Bus]
) -> None:
    """A publish that fails (a recorded topic that is not a Zenoh key expression) raises
    out of republish, after the samples before it reached the swarm's subscriber; the
    republisher's session is closed all the same."""
    path = tmp_path / "bad-key.mcap"
    good = [("drhcc/s/agent/1/plan", b"\x01"), ("drhcc/s/agent/2/plan", b"\x02")]
    with Recorder(path) as rec:
        for n, (topic, data) in enumerate(good):
            rec.write_raw(topic, data, log_time_ns=n, publish_time_ns=n)
        rec.write_raw("drhcc/s/agent//plan", b"\x03", log_time_ns=2, publish_time_ns=2)
    swarm = live_swarm("s")
    with pytest.raises(zenoh.ZError, match="Invalid Key Expr"):
        republish(path, [swarm.endpoint], speed=1000.0)
    (bus,) = opened_buses
    assert swarm.closed(str(bus.session.zid()))
    assert swarm.heard() == good


# -- replay of a networked run with faults -----------------------------------------------

_FAULTY_SCENARIO = """\
name = "faulty-8"
[region]
box = [0.0, 0.0, 1.0, 1.0]
[density]
kind = "uniform"
[robots]
count = 8
seed = 1
[timing]
duration = 0.6
"""

# a kill and a pause (missed deadlines, removals, a return), loss and garbling on the
# agents' links (link-fault decisions, stale waits, payloads the agents dropped)
_FAULTY_PLAN = """\
name = "mixed"
seed = 3
[[events]]
t = 0.1
kind = "kill"
robots = [3]
[[events]]
t = 0.2
kind = "pause"
robots = [5]
[[events]]
t = 0.3
kind = "resume"
robots = [5]
[[events]]
t = 0.1
kind = "drop"
rate = 0.2
until = 0.4
[[events]]
t = 0.1
kind = "corrupt"
rate = 0.5
until = 0.4
robots = [1]
"""


def test_replay_of_a_faulty_networked_run_keeps_every_summary_field(tmp_path: Path) -> None:
    """`drhcc run` over Zenoh with a kill, a pause and link faults, then `drhcc replay`
    of its run.mcap: the replayed summary.json equals the run's on every field but
    NOT_RECORDED, among them the missed deadlines, drops, stale waits, removals,
    arrivals, events and link-fault decisions, each non-zero in this run. (About 15 s.)"""
    scenario, plan = tmp_path / "faulty-8.toml", tmp_path / "mixed.toml"
    scenario.write_text(_FAULTY_SCENARIO)
    plan.write_text(_FAULTY_PLAN)
    run_dir, rep_dir = tmp_path / "run", tmp_path / "rep"
    out = drhcc("run", str(scenario), "--faults", str(plan), "--out", str(run_dir), timeout=120)
    assert out.returncode == 0, out.stderr
    rep = drhcc("replay", str(run_dir / "run.mcap"), "--out", str(rep_dir), timeout=60)
    assert rep.returncode == 0, rep.stderr
    original = _summary(run_dir / "summary.json")
    replayed = _summary(rep_dir / "summary.json")

    # the run has something in every field a replay used to lose
    assert original["missed"] > 0  # robots 3 (killed) and 5 (paused) until removed
    assert {r["id"] for r in original["removed"]} == {3, 5}
    assert [(a["id"], a["cause"]) for a in original["added"]] == [(5, "returned")]
    assert original["stale_waits"] > 0 and original["dropped"].get("agents", 0) > 0
    assert {"drop", "corrupt"} <= original["link_faults"].keys()
    assert any("fault kill" in e["text"] for e in original["events"])

    assert replayed.keys() == original.keys()
    differ = {
        key: (original[key], replayed[key])
        for key in original.keys() - set(NOT_RECORDED)
        if replayed[key] != original[key]
    }
    assert differ == {}
    assert replayed["missed"] == original["missed"]


# -- replay of a run with bodies ------------------------------------------------------------


def _bodies_scenario(case: str) -> Scenario:
    """packed-corner-30 for 0.2 s without safety (``collide``: pairs closer than 2 r) and
    with the buffered cells (``apart``: none closer, some robots blocked on the way); four
    robots of radius 0.3 in the unit square, whose CVT is closer than 2 r (``deadlock``:
    each at rest short of its centroid, tests/test_bodies.py)."""
    if case == "deadlock":
        corners = [[0.15, 0.15], [0.85, 0.15], [0.15, 0.85], [0.85, 0.85]]
        table = {
            "region": {"box": [0.0, 0.0, 1.0, 1.0]},
            "density": {"kind": "uniform"},
            "robots": {"positions": corners, "radius": 0.3},
            "timing": {"duration": 2.0},
        }
        return scenario_from_table(table, "stuck-4.toml")
    safety = {"collide": "none", "apart": "bvc"}[case]
    return load_scenario("packed-corner-30", duration=0.2, safety=safety)


@pytest.mark.parametrize("case", ["collide", "apart", "deadlock"])
def test_replay_recomputes_the_bodies_of_a_run(case: str, tmp_path: Path) -> None:
    """A run with bodies written to run.mcap and loaded again: the pairs closer than 2 r
    (at every dt sample), the closest distance and the robots blocked at every update,
    and whether the swarm deadlocked, recomputed from the recorded positions, plans,
    neighbours and centroids (Lockstep.replayed, not the recorded metrics), are the run's;
    and each case shows what it is for (collisions, blocked robots, a deadlock)."""
    run = run_local(_bodies_scenario(case))
    write_mcap(tmp_path / "run.mcap", run)
    replayed, _ = load_recording(tmp_path / "run.mcap")
    want, got = summary_dict(run), summary_dict(replayed)
    for key in ("collisions", "min_separation", "blocked", "deadlocked", "converged"):
        assert got[key] == want[key], key
    assert len(replayed.steps) == len(run.steps)
    for a, b in zip(replayed.steps, run.steps, strict=True):
        assert (a.collisions, a.min_separation, a.blocked) == (
            b.collisions,
            b.min_separation,
            b.blocked,
        ), b.k
    shown = {
        "collide": want["collisions"] > 0,
        "apart": want["collisions"] == 0 and any(s.blocked for s in run.steps),
        "deadlock": want["deadlocked"] and want["blocked"] == [0, 1, 2, 3],
    }
    assert shown[case]
