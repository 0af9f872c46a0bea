"""A movie of a recorded run, frame by frame: ``drhcc replay FILE --movie out.gif``.

Each frame is one recorded update (sim/record/replay.load_recording), drawn like the map
figures (sim/record/figures.py: the density as the background, the region, the cells in
the robots' colours, the robots with their ids) plus the cells' centroids (x), every
robot's trail of past positions, and the world events as they happen: a red X where a
robot was removed (its last position at or before the removal), a green ring where one
joined, and the text of the latest events in the lower left corner. An event shows from
the first frame at or after its sim time on.

A run of more updates than ``max_frames`` is shown at ``max_frames`` updates evenly
spaced in the run (the first and the last always among them); the trails still go
through every update. The cells of an update recorded without them (``world/cells`` is
written at the scene rate, ``--scene-hz``) are cut again from its positions
(agents.geometry.voronoi.all_cells, the reference), so every frame has cells.

``.gif`` is written with Pillow (it comes with matplotlib) through :class:`GifWriter`, a
matplotlib movie writer like its PillowWriter but with one palette for every frame,
``.mp4`` with matplotlib's FFMpegWriter, which needs ``ffmpeg`` on PATH.
"""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path

import numpy as np
from matplotlib.animation import AbstractMovieWriter, FFMpegWriter
from matplotlib.artist import Artist
from matplotlib.axes import Axes
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from PIL import Image

from agents.arrays import FloatArray
from agents.errors import DrhccError
from agents.geometry.voronoi import all_cells
from sim.record.figures import draw_cells, draw_robots, map_bounds, map_figure, robot_colors
from sim.world.records import RunResult, StepRecord

__all__ = [
    "FPS",
    "GifWriter",
    "MAX_FRAMES",
    "MOVIE_DPI",
    "MOVIE_SIZE",
    "Mark",
    "Movie",
    "MovieError",
    "check_movie",
    "event_marks",
    "frame_steps",
    "step_cells",
    "write_movie",
]

FPS = 10
"""Default frame rate of the movie [frames / s of movie time]."""
MAX_FRAMES = 150
"""Default maximum number of frames: 15 s of movie at FPS."""
MOVIE_SIZE = (4.0, 4.3)
"""Size of a frame [inch]."""
MOVIE_DPI = 100
"""Resolution of a frame [dots / inch]: 400 x 430 px at MOVIE_SIZE."""
EVENT_LINES = 3
"""The latest events shown as text on a frame."""
PALETTE = 255
"""Colours of the GIF's palette (one for the whole movie)."""
REMOVED_COLOR = "red"
ADDED_COLOR = "green"


class MovieError(DrhccError, ValueError):
    """A --movie path, --fps or --frames that cannot make a movie."""


def check_movie(path: Path | str, fps: int = FPS, max_frames: int = MAX_FRAMES) -> str:
    """The movie format of ``path``: ``"gif"`` or ``"mp4"``, checked before any work.

    :param fps: frames per second of the movie [1/s], >= 1.
    :param max_frames: at most this many frames, >= 1.
    :raises MovieError: another extension, ``.mp4`` without ``ffmpeg`` on PATH, a bad
        ``fps`` or ``max_frames``, or a folder that does not exist.
    """
    path = Path(path)
    kind = path.suffix.lower().lstrip(".")
    if kind not in ("gif", "mp4"):
        raise MovieError(f"--movie {path}: give a .gif or .mp4 file (got {path.suffix!r})")
    if kind == "mp4" and shutil.which("ffmpeg") is None:
        raise MovieError(
            f"--movie {path}: an .mp4 needs ffmpeg on PATH (install it, e.g. "
            "apt-get install ffmpeg, or write a .gif)"
        )
    if fps < 1:
        raise MovieError(f"--fps must be at least 1 frame per second, got {fps}")
    if max_frames < 1:
        raise MovieError(f"--frames must be at least 1, got {max_frames}")
    if not path.parent.is_dir():
        raise MovieError(f"--movie {path}: the folder {path.parent} does not exist")
    return kind


def frame_steps(updates: int, max_frames: int = MAX_FRAMES) -> list[int]:
    """The updates drawn, as indices into ``result.steps``: every update if there are
    at most ``max_frames``, else ``max_frames`` of them evenly spaced, the first and the
    last included."""
    if updates <= max_frames:
        return list(range(updates))
    if max_frames == 1:
        return [updates - 1]
    return [round(i * (updates - 1) / (max_frames - 1)) for i in range(max_frames)]


def step_cells(result: RunResult, step: StepRecord) -> list[FloatArray]:
    """One update's cells [m], one vertex array per row of the update: the recorded
    ones, else (an update between two scene updates) cut again from the positions by
    agents.geometry.voronoi.all_cells; a robot of unknown position gets an empty cell."""
    cells = [np.asarray(c, dtype=float).reshape(-1, 2) for c in step.cells]
    if any(len(c) >= 3 for c in cells):
        return cells
    ids = result.step_ids(step)
    known = np.flatnonzero(np.isfinite(step.positions).all(axis=1))
    cut = all_cells(result.scenario.region, [ids[r] for r in known], step.positions[known])
    out = [np.zeros((0, 2)) for _ in ids]
    for r, cell in zip(known, cut, strict=True):
        out[r] = np.asarray(cell.vertices, dtype=float)
    return out


@dataclass(frozen=True)
class Mark:
    """A world event drawn on the map: robot ``id`` ``kind`` (``"removed"`` or
    ``"added"``) at sim time ``t`` [s], at ``position`` [m] (its last position at or
    before a removal, its first at or after an arrival)."""

    t: float
    id: int
    kind: str
    position: tuple[float, float]


def event_marks(result: RunResult) -> list[Mark]:
    """The removals and arrivals of a run that have a known position, in time order."""
    traj = result.trajectory
    col = {rid: j for j, rid in enumerate(result.all_ids)}
    times = np.array([s.t for s in result.steps])
    marks: list[Mark] = []
    for kind, entries in (("removed", result.removed), ("added", result.added)):
        for entry in entries:
            rid, t = entry.get("id"), entry.get("t")
            if rid is None or t is None or int(rid) not in col:
                continue
            rows = np.flatnonzero(times <= t) if kind == "removed" else np.flatnonzero(times >= t)
            rows = rows[::-1] if kind == "removed" else rows
            pts = traj[rows, col[int(rid)]]
            known = pts[np.isfinite(pts).all(axis=1)]
            if len(known):
                x, y = known[0]
                marks.append(Mark(float(t), int(rid), kind, (float(x), float(y))))
    return sorted(marks, key=lambda m: m.t)


class GifWriter(AbstractMovieWriter):
    """A matplotlib movie writer of GIFs with one palette for every frame.

    matplotlib's PillowWriter lets Pillow choose a palette per frame, so the same
    background comes out in slightly different colours from frame to frame and every
    pixel changes; with one palette the unchanged pixels stay the same and the file is
    about 40% smaller. The palette holds ``colors`` exactly (the robots' and markers':
    a few pixels each, which a palette fitted to the whole frame would shift), the rest
    of its PALETTE entries fitted to the first, middle and last frame. A frame lasts
    ``round(1000 / fps)`` ms (GIF counts in 10 ms; viewers slow down frames under 20 ms).

    :param colors: RGB colours [0, 1] the palette must hold.
    """

    def __init__(self, fps: int = FPS, colors: Sequence[Sequence[float]] = ()) -> None:
        super().__init__(fps=fps)
        exact = {tuple(round(255 * float(v)) for v in c[:3]) for c in colors}
        self._exact = sorted(exact)[: PALETTE - 16]

    def setup(self, fig: Figure, outfile: str | Path, dpi: float | None = None) -> None:
        super().setup(fig, outfile, dpi=dpi)
        self._frames: list[Image.Image] = []

    def grab_frame(self, **savefig_kwargs: object) -> None:
        """Draw the figure and keep the frame (no savefig options: every frame alike)."""
        buf = BytesIO()
        self.fig.savefig(buf, format="rgba", dpi=self.dpi)
        rgba = Image.frombuffer("RGBA", self.frame_size, buf.getvalue(), "raw", "RGBA", 0, 1)
        self._frames.append(rgba.convert("RGB"))

    def finish(self) -> None:
        if not self._frames:
            return
        frames = self._frames
        width, height = frames[0].size
        sheet = Image.new("RGB", (3 * width, height))
        for n, frame in enumerate((frames[0], frames[len(frames) // 2], frames[-1])):
            sheet.paste(frame, (n * width, 0))
        fitted = sheet.quantize(PALETTE - len(self._exact)).getpalette() or []
        palette = Image.new("P", (1, 1))
        palette.putpalette([v for c in self._exact for v in c] + fitted)
        out = [f.quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]
        out[0].save(self.outfile, save_all=True, append_images=out[1:],
                    duration=round(1000 / self.fps), loop=0)  # fmt: skip


@dataclass(frozen=True)
class Movie:
    """A written movie.

    :param path: the file.
    :param steps: per frame, the index of its update in ``result.steps``.
    :param times: per frame, the sim time of its update [s].
    :param marks: the removals and arrivals drawn (:func:`event_marks`).
    :param size: (width, height) of a frame [px].
    :param to_pixel: (3, 3) affine map from map coordinates [m] to the frame's pixels
        (column, row counted from the top) [px], the same for every frame.
    """

    path: Path
    steps: list[int]
    times: list[float]
    marks: list[Mark]
    size: tuple[int, int]
    to_pixel: FloatArray

    def pixels(self, points: FloatArray) -> FloatArray:
        """(n, 2) points [m] -> (n, 2) pixel coordinates (column, row) [px]."""
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        homogeneous = np.column_stack([pts, np.ones(len(pts))])
        out: FloatArray = (homogeneous @ self.to_pixel.T)[:, :2]
        return out


def write_movie(
    result: RunResult, path: Path | str, *, fps: int = FPS, max_frames: int = MAX_FRAMES
) -> Movie:
    """Draw the run into ``path`` (``.gif`` or ``.mp4``), one frame per drawn update.

    :param fps: frames per second of the movie [1/s]: a frame lasts ``1 / fps`` s
        whatever the sim time between two drawn updates.
    :param max_frames: at most this many frames (:func:`frame_steps`).
    :raises MovieError: as :func:`check_movie`.
    """
    path = Path(path)
    kind = check_movie(path, fps, max_frames)
    sc = result.scenario
    ids = result.all_ids
    col = {rid: j for j, rid in enumerate(ids)}
    traj = result.trajectory
    colors = robot_colors(len(ids))
    region = np.asarray(sc.region.vertices, dtype=float)
    title = f"{sc.name} ({result.controller})"
    fig, ax = map_figure(title, region, sc.density, map_bounds(region, traj))
    fig.set_size_inches(*MOVIE_SIZE)
    fig.set_dpi(MOVIE_DPI)
    ax.set_title(title, fontsize=9)
    ax.tick_params(labelsize=7)
    ax.xaxis.label.set_fontsize(8)
    ax.yaxis.label.set_fontsize(8)
    marks = event_marks(result)
    fig.legend(handles=_legend({m.kind for m in marks}), loc="outside lower center", ncols=5,
               fontsize=6, frameon=False, handlelength=1.0, columnspacing=0.8)  # fmt: skip
    steps = frame_steps(len(result.steps), max_frames)
    writer: AbstractMovieWriter
    if kind == "gif":
        markers = [to_rgb(c) for c in (REMOVED_COLOR, ADDED_COLOR, "black", "white")]
        writer = GifWriter(fps=fps, colors=[*colors, *markers])
    else:
        writer = FFMpegWriter(fps=fps, codec="h264", extra_args=["-pix_fmt", "yuv420p"])
    drawn: list[Artist] = []
    with writer.saving(fig, str(path), MOVIE_DPI):
        for n, i in enumerate(steps):
            for artist in drawn:
                artist.remove()
            before = set(ax.get_children())
            _draw_frame(ax, result, i, col, traj, colors, marks)
            drawn = [a for a in ax.get_children() if a not in before]
            if n == 0:  # one layout for every frame: the map stays where it is
                fig.canvas.draw()
                fig.set_layout_engine("none")
            writer.grab_frame()
    width, height = (round(v) for v in fig.bbox.size)
    flip = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, height], [0.0, 0.0, 1.0]])
    return Movie(
        path=path,
        steps=steps,
        times=[result.steps[i].t for i in steps],
        marks=marks,
        size=(width, height),
        to_pixel=flip @ ax.transData.get_affine().get_matrix(),
    )


def _legend(kinds: set[str]) -> list[Line2D]:
    """The key of the symbols; ``removed`` and ``joined`` only if the run has them."""
    keys = [
        Line2D([], [], ls="none", marker="o", mfc="gray", mec="black", ms=5, label="robots"),
        Line2D([], [], ls="none", marker="x", color="gray", ms=5, label="centroids"),
        Line2D([], [], color="gray", lw=1.0, label="trails"),
    ]
    if "removed" in kinds:
        keys.append(Line2D([], [], ls="none", marker="X", color=REMOVED_COLOR, ms=6,
                           label="removed"))  # fmt: skip
    if "added" in kinds:
        keys.append(Line2D([], [], ls="none", marker="o", mfc="none", mec=ADDED_COLOR, ms=7,
                           label="joined"))  # fmt: skip
    return keys


def _draw_frame(
    ax: Axes,
    result: RunResult,
    i: int,
    col: dict[int, int],
    traj: FloatArray,
    colors: Sequence[tuple[float, float, float, float]],
    marks: Sequence[Mark],
) -> None:
    """Draw ``result.steps[i]`` on the map: cells, trails, centroids, robots, events."""
    step = result.steps[i]
    n = traj.shape[1]
    cells: list[FloatArray] = [np.zeros((0, 2))] * n
    centroids = np.full((n, 2), np.nan)
    for rid, cell, c in zip(result.step_ids(step), step_cells(result, step), step.centroids,
                            strict=True):  # fmt: skip
        cells[col[rid]], centroids[col[rid]] = cell, c
    draw_cells(ax, cells, colors)
    for j in range(n):
        ax.plot(traj[: i + 1, j, 0], traj[: i + 1, j, 1], color=colors[j], lw=0.8, zorder=3)
    ax.scatter(centroids[:, 0], centroids[:, 1], marker="x", s=16, c=colors, lw=0.8, zorder=4)
    draw_robots(ax, traj[i], list(col), colors, result.scenario.params.radius)
    for m in marks:
        if m.t <= step.t:
            if m.kind == "removed":
                ax.scatter(*m.position, marker="X", s=60, c=REMOVED_COLOR, lw=0, zorder=7)
            else:
                ax.scatter(*m.position, marker="o", s=90, facecolors="none",
                           edgecolors=ADDED_COLOR, lw=1.5, zorder=7)  # fmt: skip
    happened = [(t, text) for t, text in result.events if t <= step.t][-EVENT_LINES:]
    lines = [f"t = {step.t:.2f} s"] + [f"{t:.2f} s  {text}"[:48] for t, text in happened]
    ax.text(0.02, 0.02, "\n".join(lines), transform=ax.transAxes, va="bottom", ha="left",
            fontsize=6, color="darkred" if happened else "black", zorder=8,
            bbox={"facecolor": "white", "alpha": 0.7, "edgecolor": "none", "pad": 1.5})  # fmt: skip
