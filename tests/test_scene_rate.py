"""--scene-hz: the Foxglove scene and world/cells at a chosen rate, every other world
channel every update; recordings replay either way."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from sim.launch.launcher import Launch, run_zenoh
from sim.node.config import SimConfig
from sim.record.outputs import SceneRateError, check_scene_hz, scene_due
from sim.record.recording import read_messages
from sim.record.replay import load_recording
from sim.world.records import RunResult
from sim.world.scenario import load_scenario
from tests.processes import drhcc

H_C = 0.01  # [s] the bundled scenarios' update period (100 Hz)


def test_scene_due_every_period_first_and_final() -> None:
    due = [k for k in range(35) if scene_due(k, H_C, 10.0, final=k == 34)]
    assert due == [0, 10, 20, 30, 34]
    assert [k for k in range(35) if scene_due(k, H_C, 0.0, final=k == 34)] == [0, 34]
    for hz in (100.0, 250.0, math.inf):
        assert all(scene_due(k, H_C, hz, final=False) for k in range(35))
    # a rate that does not divide the update rate: 30 per second of sim time on average
    assert sum(scene_due(k, H_C, 30.0, final=False) for k in range(1, 101)) == 30


@pytest.mark.parametrize("bad", ["-1", "nan", "-inf", "fast"])
def test_check_scene_hz_refuses_non_rates(bad: str) -> None:
    with pytest.raises(SceneRateError, match="--scene-hz must be a rate >= 0") as err:
        check_scene_hz(bad)
    assert err.value.exit_code == 2
    assert check_scene_hz("0") == 0.0 and check_scene_hz("inf") == math.inf


@pytest.mark.parametrize("command", ["run", "sim"])
def test_bad_scene_hz_exits_2_with_one_line(command: str, tmp_path: Path) -> None:
    out = drhcc(command, "paper-uniform-20", "--scene-hz", "nan", "--out", str(tmp_path))
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "--scene-hz" in lines[0] and ">= 0" in lines[0], out.stderr
    assert not (tmp_path / "run.mcap").exists()


def _scene_updates(path: Path) -> tuple[list[int], list[int], list[int]]:
    """The updates (k) of world/positions, world/cells and, by its sim time, the scene."""
    msgs, complete = read_messages(path)
    assert complete
    ks = {kind: [] for kind in ("positions", "cells")}
    scenes: list[int] = []
    for m in msgs:
        kind = m.topic.rsplit("/", 1)[-1]
        if "/world/" in m.topic and kind in ks:
            ks[kind].append(int(m.decode()["k"]))
        elif m.topic.endswith("/foxglove/scene"):
            scenes.append(round(m.publish_time_ns / 1e9 / H_C))
    return ks["positions"], ks["cells"], scenes


def _check_every_tenth(path: Path, result: RunResult) -> None:
    updates, cells, scenes = _scene_updates(path)
    last = updates[-1]
    assert updates == list(range(last + 1)) and last >= 20
    want = sorted({k for k in updates if k % 10 == 0} | {last})
    assert cells == want and scenes == want
    replayed, info = load_recording(path)
    assert info.complete and len(replayed.steps) == len(result.steps) == last + 1
    assert replayed.steps[-1].positions.tolist() == result.steps[-1].positions.tolist()
    assert all(len(c) >= 3 for c in replayed.steps[0].cells + replayed.steps[-1].cells)
    assert all(len(c) == 0 for c in replayed.steps[1].cells)


def test_local_run_records_the_scene_at_its_rate(tmp_path: Path) -> None:
    """drhcc run --transport local --scene-hz 10 at 100 updates per second: the scene
    and the cells on every 10th update and the last; the run replays."""
    out = drhcc(
        "run",
        "paper-uniform-20",
        "--transport",
        "local",
        "--duration",
        "0.25",
        "--scene-hz",
        "10",
        "--out",
        str(tmp_path / "run"),
    )
    assert out.returncode == 0, out.stderr
    result, _ = load_recording(tmp_path / "run" / "run.mcap")
    _check_every_tenth(tmp_path / "run" / "run.mcap", result)
    rep = drhcc("replay", str(tmp_path / "run" / "run.mcap"), "--out", str(tmp_path / "rep"))
    assert rep.returncode == 0, rep.stderr
    assert (tmp_path / "rep" / "final.png").stat().st_size > 1000


def test_networked_run_records_the_scene_at_its_rate(tmp_path: Path) -> None:
    """The simulator with scene_hz 10 (two agent processes, ten robots): the same."""
    scenario = load_scenario("triangle-uniform-10", duration=0.25)
    net = run_zenoh(
        SimConfig(scenario, hold=True, scene_hz=10.0), Launch(tmp_path, max_processes=2)
    )
    assert net.missed == 0
    _check_every_tenth(tmp_path / "run.mcap", net)
