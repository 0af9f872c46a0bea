"""Tests of sim.record.figures: the four panels are written and are readable images."""

from __future__ import annotations

from pathlib import Path

import matplotlib.image
import numpy as np

from sim.record.figures import (
    DPI,
    MAP_SIZE,
    METRICS_SIZE,
    FigureRun,
    metrics_size,
    write_figures,
)

SQUARE = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0]])


def gaussian(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A bump at (3, 3) [m]."""
    return np.exp(-((x - 3.0) ** 2 + (y - 3.0) ** 2))


def halves() -> list[np.ndarray]:
    """The square split into left and right cells [m]."""
    return [
        np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 4.0], [0.0, 4.0]]),
        np.array([[2.0, 0.0], [4.0, 0.0], [4.0, 4.0], [2.0, 4.0]]),
    ]


def expected_shape(size: tuple[float, float]) -> tuple[int, int, int]:
    """(rows, columns, RGBA) of a PNG of ``size`` [inch] at DPI."""
    return round(size[1] * DPI), round(size[0] * DPI), 4


def check_images(paths: list[Path], out: Path, n_events: int = 0) -> None:
    names = ["start.png", "final.png", "trajectories.png", "metrics.png"]
    assert paths == [out / name for name in names]
    for path in paths:
        assert path.stat().st_size > 1000
        image = matplotlib.image.imread(path)
        size = metrics_size(n_events) if path.name == "metrics.png" else MAP_SIZE
        assert image.shape == expected_shape(size)
        assert image[..., :3].std() > 0  # something was drawn


def test_four_panels_are_written(tmp_path: Path) -> None:
    """Two robots moving to their centroids give four readable PNG files."""
    steps = 20
    start = np.array([[0.5, 0.5], [3.5, 0.5]])
    end = np.array([[1.0, 2.0], [3.0, 2.5]])
    s = np.linspace(0.0, 1.0, steps + 1)[:, None, None]
    trajectory = (1 - s) * start + s * end
    t = np.linspace(0.0, 2.0, steps + 1)
    residual = np.exp(-2 * t)
    residual[5] = np.nan  # a missing sample
    out = tmp_path / "figs"
    paths = write_figures(
        out,
        FigureRun(
            region=SQUARE,
            density=gaussian,
            ids=[3, 8],
            trajectory=trajectory,
            cells_start=halves(),
            cells_end=halves(),
            centroids_end=np.array([[1.0, 2.0], [3.0, 2.5]]),
            t=list(t),
            residual=list(residual),
            J=list(10 - t),
            H_star=[None if k < 3 else float(np.exp(-k)) for k in range(steps + 1)],
            title="two robots",
            events=[(0.5, "kill 3"), (1.5, "add 9")],
        ),
    )
    check_images(paths, out, n_events=2)
    # the markers' key makes the figure taller, a line per marker
    assert metrics_size(2)[1] > metrics_size(0)[1] == METRICS_SIZE[1]


def test_no_h_star_robot_outside_and_empty_cell(tmp_path: Path) -> None:
    """A robot outside the region, an empty cell, n=1 and no H* still give four panels."""
    trajectory = np.array([[[6.0, 5.0]], [[5.0, 4.5]], [[4.5, 4.2]]])  # outside the square
    paths = write_figures(
        tmp_path,
        FigureRun(
            region=SQUARE,
            density=None,
            ids=[0],
            trajectory=trajectory,
            cells_start=[np.zeros((0, 2))],  # empty: skipped
            cells_end=[SQUARE],
            centroids_end=np.array([[2.0, 2.0]]),
            t=[0.0, 0.1, 0.2],
            residual=[1.0, 0.5, float("nan")],
            J=[3.0, 2.0, 1.0],
            H_star=None,
            title="one robot",
        ),
    )
    check_images(paths, tmp_path)


def test_all_h_star_unknown_and_uniform_density(tmp_path: Path) -> None:
    """All-None H* and a scalar-valued density do not break the figures."""
    trajectory = np.array([[[1.0, 1.0], [3.0, 3.0]]] * 2)
    paths = write_figures(
        tmp_path,
        FigureRun(
            region=SQUARE,
            density=lambda x, y: np.asarray(1.0),
            ids=[1, 2],
            trajectory=trajectory,
            cells_start=halves(),
            cells_end=[np.zeros((2, 2)), halves()[1]],
            centroids_end=np.array([[1.0, 2.0], [3.0, 2.0]]),
            t=[0.0, 0.1],
            residual=[0.0, 0.0],
            J=[1.0, 1.0],
            H_star=[None, None],
            title="idle",
        ),
    )
    check_images(paths, tmp_path)
