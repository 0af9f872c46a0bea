"""The drhcc command line, run as a real process."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from sim.record.recording import read_messages, read_metadata
from tests.processes import drhcc

REQUIRED = [
    "scenario",
    "controller",
    "region",
    "density",
    "ids",
    "initial_positions",
    "final_positions",
    "steps",
    "sim_time",
    "wall_time",
    "converged",
    "t",
    "residual",
    "J",
    "H_star",
    "left_region",
    "fallbacks",
]

GOOD = """
[region]
box = [0, 0, 1, 1]
[density]
kind = "uniform"
[robots]
positions = [[0.2, 0.2], [0.8, 0.3], [0.5, 0.8]]
[timing]
duration = 0.05
"""


def test_scenarios_lists_every_paper_scenario() -> None:
    """`drhcc scenarios` prints one line per bundled scenario, the paper's names included."""
    out = drhcc("scenarios")
    assert out.returncode == 0
    names = {line.split()[0] for line in out.stdout.splitlines() if line.strip()}
    for name in (
        "paper-uniform-20",
        "paper-gaussian-20",
        "paper-line-20",
        "paper-disk-20",
        "paper-lqr-3-near",
        "paper-lqr-3-far",
        "paper-lqr-20",
    ):
        assert name in names


def test_run_writes_summary_recording_and_figures(tmp_path: Path) -> None:
    """A short run writes summary.json with every field, a readable run.mcap, 4 figures."""
    out = drhcc(
        "run",
        "paper-uniform-20",
        "--transport",
        "local",
        "--duration",
        "0.05",
        "--out",
        str(tmp_path),
    )
    assert out.returncode == 0, out.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    for key in REQUIRED:
        assert key in summary, key
    assert summary["steps"] == 5 and len(summary["t"]) == 6
    assert len(summary["ids"]) == 20 == len(summary["final_positions"])
    msgs, complete = read_messages(tmp_path / "run.mcap")
    assert complete
    topics = {m.topic for m in msgs}
    for kind in ("positions", "centroids", "cells", "neighbours", "plans", "metrics"):
        assert f"drhcc/local/world/{kind}" in topics
    last = [m for m in msgs if m.topic.endswith("/positions")][-1].decode()
    assert last["positions"] == summary["final_positions"]
    assert "scenario" in read_metadata(tmp_path / "run.mcap")
    for fig in ("start", "final", "trajectories", "metrics"):
        assert (tmp_path / f"{fig}.png").stat().st_size > 1000
    assert "residual" in out.stdout and "converged" in out.stdout


def test_controller_switch(tmp_path: Path) -> None:
    """--controller replaces the scenario's controller in the run and its summary."""
    out = drhcc(
        "run",
        "paper-uniform-20",
        "--controller",
        "lloyd",
        "--duration",
        "0.03",
        "--out",
        str(tmp_path),
    )
    assert out.returncode == 0, out.stderr
    assert json.loads((tmp_path / "summary.json").read_text())["controller"] == "lloyd"


BAD = {
    "unknown key": (GOOD.replace("[timing]", "[timing]\nspeed = 3"), "timing.speed"),
    "wrong type": (
        GOOD.replace('kind = "uniform"', 'kind = "uniform"\nweight = "heavy"'),
        "density.weight",
    ),
    "non-convex region": (
        GOOD.replace("box = [0, 0, 1, 1]", "vertices = [[0,0],[2,0],[1,0.5],[2,2],[0,2]]"),
        "convex",
    ),
    "robot outside": (GOOD.replace("[0.5, 0.8]", "[1.5, 0.8]"), "robots.positions"),
    "robots on top of each other": (GOOD.replace("[0.5, 0.8]", "[0.2, 0.2]"), "robots.positions"),
    "non-positive weight": (GOOD + "\n[controller]\neta = -1.0\n", "controller.eta"),
    "non-finite number": (GOOD + "\n[controller]\nxi = nan\n", "controller.xi"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_scenario_is_refused_with_exit_2(case: str, tmp_path: Path) -> None:
    """Each bad scenario file: exit 2, one line naming the key, nothing written."""
    text, fragment = BAD[case]
    path = tmp_path / "bad.toml"
    path.write_text(text)
    out_dir = tmp_path / "out"
    out = drhcc("run", str(path), "--out", str(out_dir))
    assert out.returncode == 2
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and fragment in lines[0], out.stderr
    assert not out_dir.exists()


def test_unknown_scenario_name_is_refused() -> None:
    """An unknown bundled name: exit 2 and the known names in the message."""
    out = drhcc("run", "no-such-scenario")
    assert out.returncode == 2 and "paper-uniform-20" in out.stderr


def test_replay_and_inspect_a_recording(tmp_path: Path) -> None:
    """`drhcc replay` rebuilds the same summary from run.mcap; `inspect` lists channels."""
    run_dir = tmp_path / "run"
    out = drhcc(
        "run",
        "paper-uniform-20",
        "--transport",
        "local",
        "--duration",
        "0.05",
        "--out",
        str(run_dir),
    )
    assert out.returncode == 0, out.stderr
    rep = drhcc("replay", str(run_dir / "run.mcap"), "--out", str(tmp_path / "rep"))
    assert rep.returncode == 0, rep.stderr
    a = json.loads((run_dir / "summary.json").read_text())
    b = json.loads((tmp_path / "rep" / "summary.json").read_text())
    assert a["final_positions"] == b["final_positions"] and a["residual"] == b["residual"]
    ins = drhcc("inspect", str(run_dir / "run.mcap"))
    assert ins.returncode == 0 and "world/positions" in ins.stdout


def test_replay_of_a_missing_file_exits_2(tmp_path: Path) -> None:
    """A path that is not a recording: exit 2 and a message naming it."""
    out = drhcc("replay", str(tmp_path / "nope.mcap"))
    assert out.returncode == 2 and "nope.mcap" in out.stderr
    out = drhcc("inspect", str(tmp_path / "nope.mcap"))
    assert out.returncode == 2


@pytest.mark.parametrize("command", ["run", "sim"])
@pytest.mark.parametrize("value", ["-1", "0", "nan", "soon"])
def test_a_bad_startup_timeout_is_refused(command: str, value: str) -> None:
    """--startup-timeout must be a positive number of seconds: exit 2, naming the option,
    before anything starts."""
    out = drhcc(command, "paper-uniform-20", "--startup-timeout", value)
    assert out.returncode == 2 and "--startup-timeout" in out.stderr
