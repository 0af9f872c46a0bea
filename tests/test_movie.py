"""Tests of sim.record.movie: ``drhcc replay FILE --movie out.gif``, a run frame by frame."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image, ImageChops

from sim.cli.main import main
from sim.record.figures import robot_colors
from sim.record.movie import Movie, frame_steps, step_cells, write_movie
from sim.record.outputs import step_messages, write_outputs
from sim.record.recording import Recorder
from sim.record.replay import WORLD_KINDS, load_recording
from sim.world.records import RunResult, StepRecord
from tests.processes import drhcc

GONE = 7  # the robot removed in the zenoh-shaped recording
GONE_AT = 4  # ... at this update


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory, uniform_run: RunResult) -> Path:
    """The local run's run.mcap, its cells recorded at the first and last update only."""
    out = tmp_path_factory.mktemp("run")
    write_outputs(uniform_run, out, scene_hz=0.0)
    return out / "run.mcap"


def _frames(path: Path) -> list[np.ndarray]:
    """Every frame of a GIF as an (h, w, 3) uint8 array."""
    with Image.open(path) as im:
        out = []
        for n in range(getattr(im, "n_frames", 1)):
            im.seek(n)
            out.append(np.asarray(im.convert("RGB")))
    return out


def _rgb(color: tuple[float, ...]) -> np.ndarray:
    return np.round(np.asarray(color[:3]) * 255)


def test_frame_steps_spread_evenly_with_the_first_and_last() -> None:
    """At most max_frames updates, evenly spaced, the first and the last among them."""
    assert frame_steps(98, 150) == list(range(98))
    assert frame_steps(11, 6) == [0, 2, 4, 6, 8, 10]
    assert frame_steps(5, 1) == [4]
    steps = frame_steps(1000, 150)
    assert len(steps) == 150 and steps[0] == 0 and steps[-1] == 999
    assert len(set(np.diff(steps))) <= 2  # strides of 6 and 7


def test_cells_missing_from_the_recording_are_cut_again(
    recording: Path, uniform_run: RunResult
) -> None:
    """An update recorded without cells gets them from its positions, the same as the
    run's own (the local run cuts them with the same all_cells)."""
    result, _ = load_recording(recording)
    middle = result.steps[5]
    assert all(len(c) == 0 for c in middle.cells)
    cut = step_cells(result, middle)
    for got, want in zip(cut, uniform_run.steps[5].cells, strict=True):
        np.testing.assert_allclose(got, want, atol=1e-12)
    first = result.steps[0]  # recorded with its cells: drawn as recorded
    assert all(len(c) >= 3 for c in first.cells)
    for got, recorded in zip(step_cells(result, first), first.cells, strict=True):
        np.testing.assert_array_equal(got, recorded)


def test_movie_of_a_local_run_shows_the_robots_where_they_were(
    recording: Path, tmp_path: Path
) -> None:
    """A GIF of 6 frames of the 11 updates; the first and last frames differ; in the last
    frame every robot's marker sits at its recorded final position mapped through the
    axes (its centre pixel has the robot's colour, nearer to it than to any other's)."""
    result, _ = load_recording(recording)
    movie = write_movie(result, tmp_path / "run.gif", max_frames=6)
    frames = _frames(movie.path)
    assert len(frames) == 6 and movie.steps == [0, 2, 4, 6, 8, 10]
    assert frames[0].shape == (movie.size[1], movie.size[0], 3)
    assert (frames[0] != frames[-1]).any()
    last = result.steps[-1]
    colors = np.array([_rgb(c) for c in robot_colors(len(result.all_ids))])
    for j, (col, row) in enumerate(np.floor(movie.pixels(last.positions)).astype(int)):
        pixel = frames[-1][row, col].astype(float)
        distance = np.abs(colors - pixel).max(axis=1)
        assert distance[j] < 30 and distance.argmin() == j, (j, pixel, colors[j])
    # the start positions are not where the robots are at the end
    start = np.floor(movie.pixels(result.steps[0].positions)).astype(int)
    moved = np.abs(start - np.floor(movie.pixels(last.positions))).max(axis=1) > 3
    assert moved.sum() > 10


def _with_removal(path: Path, uniform_run: RunResult) -> RunResult:
    """A recording shaped like a zenoh run's (swarm s1) of the local run's first 8
    updates in which robot GONE is lost at update GONE_AT: absent from its rows from
    then on, a ``removed`` world event at its time; cells at the first and last update."""
    run = uniform_run
    sc = run.scenario
    meta = {
        "scenario": {"name": sc.name, "source": sc.source, "table": json.dumps(sc.table)},
        "run": {"controller": "drhcc", "transport": "zenoh", "schema_version": "1", "swarm": "s1"},
    }
    steps: list[StepRecord] = []
    for n, step in enumerate(run.steps[:8]):
        ids = list(run.ids)
        if n >= GONE_AT:
            keep = [r for r, rid in enumerate(ids) if rid != GONE]
            plans = None if step.plans is None else step.plans[keep]
            step = dataclasses.replace(
                step,
                positions=step.positions[keep],
                centroids=step.centroids[keep],
                cells=[step.cells[r] for r in keep],
                neighbours=[step.neighbours[r] for r in keep],
                plans=plans,
                ids=[ids[r] for r in keep],
            )
            ids = step.ids
        steps.append(step)
    t_gone = steps[GONE_AT].t
    with Recorder(path, metadata=meta) as rec:
        for n, step in enumerate(steps):
            t_ns = round(step.t * 1e9)
            msgs = step_messages(step, step.ids or list(run.ids), cells=n in (0, len(steps) - 1))
            for kind in WORLD_KINDS:
                if kind in msgs:
                    rec.write(f"drhcc/s1/world/{kind}", msgs[kind], log_time_ns=t_ns,
                              publish_time_ns=t_ns)  # fmt: skip
            if n == GONE_AT:
                event = {"v": 1, "t": t_gone, "text": f"robot {GONE} lost", "marker": True,
                         "kind": "removed", "id": GONE, "cause": "lost"}  # fmt: skip
                rec.write("drhcc/s1/world/events", event, log_time_ns=t_ns + 1,
                          publish_time_ns=t_ns)  # fmt: skip
    return dataclasses.replace(run, steps=steps)


def _is_red(pixels: np.ndarray) -> bool:
    """Some pixel of (h, w, 3) is the removal marker's pure red."""
    red = np.array([255.0, 0.0, 0.0])
    return bool((np.abs(pixels.astype(float) - red).max(axis=-1) < 30).any())


def test_a_removal_is_marked_from_the_frame_of_its_event_on(
    tmp_path: Path, uniform_run: RunResult
) -> None:
    """The red X of a removed robot appears at its last position in the frame of the
    removal and stays; before, nothing red is there (the robot itself is)."""
    path = tmp_path / "zenoh.mcap"
    original = _with_removal(path, uniform_run)
    result, _ = load_recording(path)
    assert [r["id"] for r in result.removed] == [GONE]
    movie: Movie = write_movie(result, tmp_path / "removal.gif")
    frames = _frames(movie.path)
    assert len(frames) == 8
    [mark] = movie.marks
    last_seen = original.steps[GONE_AT - 1].positions[list(original.ids).index(GONE)]
    assert (mark.id, mark.kind, mark.t) == (GONE, "removed", original.steps[GONE_AT].t)
    np.testing.assert_array_equal(mark.position, last_seen)
    col, row = np.floor(movie.pixels(np.asarray(mark.position))[0]).astype(int)
    around = [f[row - 2 : row + 3, col - 2 : col + 3] for f in frames]
    assert [_is_red(a) for a in around] == [n >= GONE_AT for n in range(8)]
    # a robot with an unknown row later is not drawn: the frame after the removal
    # differs from the one before around the robot's last position
    assert not np.array_equal(around[GONE_AT - 1], around[GONE_AT])


def test_replay_writes_the_movie_of_a_truncated_recording(
    recording: Path, tmp_path: Path, uniform_run: RunResult
) -> None:
    """`drhcc replay cut.mcap --movie m.gif --frames F`, F one fewer than the updates the
    cut file still holds (which chunks survive depends on the messages' sizes): the GIF
    of those updates, F frames, and the command says where it is."""
    cut = tmp_path / "cut.mcap"
    shutil.copy(recording, cut)
    with cut.open("r+b") as f:
        f.truncate(int(0.6 * cut.stat().st_size))
    updates = len(load_recording(cut)[0].steps)
    assert 2 < updates < len(uniform_run.steps)
    frames = updates - 1
    gif = tmp_path / "m.gif"
    out = drhcc("replay", str(cut), "--out", str(tmp_path / "rep"), "--movie", str(gif),
                "--frames", str(frames), "--fps", "5", timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert f"movie in {gif} ({frames} frames at 5 frames/s)" in out.stdout
    with Image.open(gif) as im:
        assert (
            getattr(im, "n_frames", 1) == frames and im.info["duration"] == 200
        )  # [ms] per frame at 5 fps
    frames = _frames(gif)
    assert ImageChops.difference(Image.fromarray(frames[0]), Image.fromarray(frames[-1])).getbbox()


@pytest.mark.parametrize(
    ("movie", "extra", "says"),
    [
        ("m.avi", [], "give a .gif or .mp4"),
        ("m", [], "give a .gif or .mp4"),
        ("m.mp4", [], "needs ffmpeg on PATH"),
        ("m.gif", ["--fps", "0"], "--fps"),
        ("m.gif", ["--frames", "0"], "--frames"),
        ("no-such-dir/m.gif", [], "does not exist"),
    ],
)
def test_a_bad_movie_is_refused_before_anything_is_written(
    recording: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    movie: str,
    extra: list[str],
    says: str,
) -> None:
    """Exit 2, one line naming the problem, and no replay outputs (ffmpeg is hidden)."""
    monkeypatch.setattr("sim.record.movie.shutil.which", lambda _: None)
    out = tmp_path / "rep"
    code = main(["replay", str(recording), "--out", str(out), "--movie",
                 str(tmp_path / movie), *extra])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and says in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


def test_a_movie_of_a_missing_recording_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A recording that does not exist: exit 2 and its name, no movie."""
    code = main(["replay", str(tmp_path / "nope.mcap"), "--movie", str(tmp_path / "m.gif")])
    assert code == 2 and "nope.mcap" in capsys.readouterr().err
    assert not (tmp_path / "m.gif").exists()
