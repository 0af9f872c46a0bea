"""Figures of the paper's panels: start and final configurations, trajectories, metrics.

Drawn with matplotlib's object-oriented API (``matplotlib.figure.Figure`` rendered by
the Agg canvas), never ``pyplot``: no global backend switch, no figure registry to
leak, works headless and from any thread. This is the same headless Agg rendering as
``matplotlib.use("Agg")``, without changing the backend for whoever imports us.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PatchCollection
from matplotlib.colors import Colormap
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Polygon
from matplotlib.path import Path as MplPath

from agents.arrays import FloatArray

__all__ = ["DPI", "MAP_SIZE", "METRICS_SIZE", "FigureRun", "metrics_size", "write_figures"]

DensityFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
Rgba = tuple[float, float, float, float]

DPI = 110
"""Resolution of every figure [dots / inch]."""
MAP_SIZE = (6.0, 6.0)
"""Size of the map figures (start, final, trajectories) [inch]: 660 x 660 px."""
METRICS_SIZE = (7.0, 7.5)
"""Size of the metrics figure [inch]: 770 x 825 px."""
_GRID = 200  # density samples per bbox side


@dataclass(frozen=True)
class FigureRun:
    """What the figures of one run show.

    :param region: (K, 2) vertices of the region [m].
    :param density: ``phi(x, y)`` on coordinate arrays [m] -> same-shape array, drawn
        as the background inside the region; ``None`` for no background.
    :param ids: robot ids, one per column of ``trajectory``.
    :param trajectory: (steps + 1, n, 2) positions [m]; NaN where a robot is unknown.
    :param cells_start: n polygons (K_i, 2) [m] at the start; fewer than 3 vertices
        (an empty cell) are skipped.
    :param cells_end: n polygons (K_i, 2) [m] at the end.
    :param centroids_end: (n, 2) cell centroids at the end [m].
    :param t: sample times of the metrics [s].
    :param residual: distance to the centroids per sample [m] (log axis).
    :param J: coverage cost per sample.
    :param H_star: optimal cost per sample, ``None`` entries (or ``None``) where
        unknown (log axis).
    :param title: run name, put in every figure's title.
    :param events: ``(time [s], label)`` markers on the metrics (faults, joins).
    :param radius: the robots' body radius [m], drawn as discs (0: points).
    """

    region: np.ndarray
    density: DensityFn | None
    ids: Sequence[int]
    trajectory: np.ndarray
    cells_start: Sequence[np.ndarray]
    cells_end: Sequence[np.ndarray]
    centroids_end: np.ndarray
    t: Sequence[float]
    residual: Sequence[float]
    J: Sequence[float]
    H_star: Sequence[float | None] | None
    title: str
    events: Sequence[tuple[float, str]] = ()
    radius: float = 0.0  # [m] the robots' bodies, drawn as discs (0: points)


def write_figures(out_dir: Path, run: FigureRun) -> list[Path]:
    """Write ``start.png``, ``final.png``, ``trajectories.png``, ``metrics.png`` of
    ``run`` into ``out_dir`` (created if missing); returns the four paths, in that
    order. Raises ValueError naming the field whose shape does not fit."""
    region, density, ids, title = run.region, run.density, run.ids, run.title
    trajectory, cells_start, cells_end = run.trajectory, run.cells_start, run.cells_end
    centroids_end, t, H_star = run.centroids_end, run.t, run.H_star
    region = _points(region, "region")
    if len(region) < 3 or not np.isfinite(region).all():
        raise ValueError(f"region needs at least 3 finite vertices, got {region.tolist()}")
    traj = np.asarray(trajectory, dtype=float)
    n = len(ids)
    if traj.ndim != 3 or traj.shape[1:] != (n, 2) or traj.shape[0] < 1:
        raise ValueError(
            f"trajectory must have shape (steps + 1, {n}, 2) for {n} ids, got {traj.shape}"
        )
    for name, cells in (("cells_start", cells_start), ("cells_end", cells_end)):
        if len(cells) != n:
            raise ValueError(f"{name} has {len(cells)} polygons for {n} ids")
    centroids = np.asarray(centroids_end, dtype=float).reshape(-1, 2)
    if len(centroids) != n:
        raise ValueError(f"centroids_end has {len(centroids)} rows for {n} ids")
    times = np.asarray(t, dtype=float)
    series = {"residual": run.residual, "J": run.J}
    if H_star is not None:
        series["H_star"] = [math.nan if h is None else h for h in H_star]
    for name, values in series.items():
        if len(values) != len(times):
            raise ValueError(f"{name} has {len(values)} samples for {len(times)} times t")

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    colors = robot_colors(n)
    bounds = map_bounds(region, traj)
    paths = [out_dir / name for name in ("start.png", "final.png", "trajectories.png")]

    fig, ax = map_figure(f"{title}: start", region, density, bounds)
    draw_cells(ax, cells_start, colors)
    draw_robots(ax, _first_finite(traj), ids, colors, run.radius)
    _save(fig, paths[0])

    fig, ax = map_figure(f"{title}: final", region, density, bounds)
    draw_cells(ax, cells_end, colors)
    ax.scatter(
        centroids[:, 0], centroids[:, 1], marker="x", s=30, c=colors, zorder=4, label="centroids"
    )
    draw_robots(ax, _last_finite(traj), ids, colors, run.radius)
    fig.legend(loc="outside lower center", ncols=3, fontsize=8, frameon=False)
    _save(fig, paths[1])

    fig, ax = map_figure(f"{title}: trajectories", region, density, bounds)
    start, end = _first_finite(traj), _last_finite(traj)
    for j in range(n):
        ax.plot(traj[:, j, 0], traj[:, j, 1], color=colors[j], lw=1.2, zorder=3)
    ax.scatter(
        start[:, 0],
        start[:, 1],
        s=36,
        facecolors="none",
        edgecolors=colors,
        zorder=4,
        label="start",
    )
    ax.scatter(end[:, 0], end[:, 1], s=20, c=colors, zorder=5, label="end")
    fig.legend(loc="outside lower center", ncols=3, fontsize=8, frameon=False)
    _save(fig, paths[2])

    paths.append(out_dir / "metrics.png")
    marks = [(float(when), str(text)) for when, text in run.events if math.isfinite(when)]
    _metrics_figure(title, times, series, marks, paths[3])
    return paths


def _points(array: np.ndarray, name: str) -> FloatArray:
    pts = np.asarray(array, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"{name} must have shape (K, 2), got {pts.shape}")
    return pts


def robot_colors(n: int) -> list[Rgba]:
    """One RGBA colour per robot (cycling past 20 robots)."""
    cmap: Colormap = matplotlib.colormaps["tab20" if n > 10 else "tab10"]
    out: list[Rgba] = []
    for i in range(n):
        r, g, b, a = cmap(i % cmap.N)
        out.append((float(r), float(g), float(b), float(a)))
    return out


def map_bounds(region: FloatArray, traj: np.ndarray) -> tuple[float, float, float, float]:
    """(xmin, xmax, ymin, ymax) [m] holding the region and every known position."""
    pts = np.concatenate([region, traj.reshape(-1, 2)])
    pts = pts[np.isfinite(pts).all(axis=1)]
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = 0.05 * float(max(hi[0] - lo[0], hi[1] - lo[1], 1e-9))
    return float(lo[0] - pad), float(hi[0] + pad), float(lo[1] - pad), float(hi[1] + pad)


def _first_finite(traj: np.ndarray) -> FloatArray:
    """(n, 2): each robot's first known position (NaN if never known)."""
    out = np.full(traj.shape[1:], np.nan)
    for j in range(traj.shape[1]):
        known = np.flatnonzero(np.isfinite(traj[:, j]).all(axis=1))
        if known.size:
            out[j] = traj[known[0], j]
    return out


def _last_finite(traj: np.ndarray) -> FloatArray:
    return _first_finite(traj[::-1])


def map_figure(
    title: str,
    region: FloatArray,
    density: DensityFn | None,
    bounds: tuple[float, float, float, float],
) -> tuple[Figure, Axes]:
    fig = Figure(figsize=MAP_SIZE, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    if density is not None:
        _draw_density(ax, region, density)
    ax.add_patch(Polygon(region, closed=True, fill=False, edgecolor="black", lw=1.5, zorder=2))
    ax.set_xlim(bounds[0], bounds[1])
    ax.set_ylim(bounds[2], bounds[3])
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title)
    return fig, ax


def _draw_density(ax: Axes, region: FloatArray, density: DensityFn) -> None:
    """phi sampled on a grid over the region's bbox, masked outside the polygon."""
    (xmin, ymin), (xmax, ymax) = region.min(axis=0), region.max(axis=0)
    xs, ys = np.linspace(xmin, xmax, _GRID), np.linspace(ymin, ymax, _GRID)
    x, y = np.meshgrid(xs, ys)
    values = np.broadcast_to(np.asarray(density(x, y), dtype=float), x.shape)
    inside = (
        MplPath(region)
        .contains_points(np.column_stack([x.ravel(), y.ravel()]), radius=1e-9)
        .reshape(x.shape)
    )
    masked = np.ma.masked_where(~inside | ~np.isfinite(values), values)
    if masked.count() == 0:
        return
    ax.imshow(
        masked,
        origin="lower",
        extent=(xmin, xmax, ymin, ymax),
        cmap="Blues",
        alpha=0.6,
        interpolation="bilinear",
        zorder=0,
        aspect="auto",
    )


def draw_cells(ax: Axes, cells: Sequence[np.ndarray], colors: Sequence[Rgba]) -> None:
    for j, cell in enumerate(cells):
        if cell is None:
            continue
        pts = np.asarray(cell, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 3 or not np.isfinite(pts).all():
            continue
        ax.add_patch(
            Polygon(
                pts,
                closed=True,
                facecolor=(*colors[j][:3], 0.15),
                edgecolor=colors[j],
                lw=1.0,
                zorder=1,
            )
        )


def draw_robots(
    ax: Axes, pos: FloatArray, ids: Sequence[int], colors: Sequence[Rgba], radius: float = 0.0
) -> None:
    """The robots at ``pos`` [m] with their ids; robots with a body (``radius`` [m] > 0)
    as discs of that radius too, in the map's own units."""
    if radius > 0:
        shown = np.isfinite(pos).all(axis=1)
        discs = [Circle((float(x), float(y)), radius) for x, y in pos[shown]]
        face = [colors[int(j)] for j in np.flatnonzero(shown)]
        ax.add_collection(
            PatchCollection(
                discs, facecolors=face, edgecolors="black", lw=0.4, alpha=0.45, zorder=5
            )
        )
    ax.scatter(
        pos[:, 0],
        pos[:, 1],
        s=24,
        c=colors,
        edgecolors="black",
        linewidths=0.5,
        zorder=5,
        label="robots",
    )
    for j, rid in enumerate(ids):
        if np.isfinite(pos[j]).all():
            ax.annotate(
                str(rid), pos[j], xytext=(4, 4), textcoords="offset points", fontsize=8, zorder=6
            )


def _metrics_figure(
    title: str,
    t: FloatArray,
    series: dict[str, Sequence[float]],
    events: Sequence[tuple[float, str]],
    path: Path,
) -> None:
    lines = _event_key(events)
    width, height = metrics_size(len(events))
    key_height = height - METRICS_SIZE[1]
    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    if lines:
        grid = fig.add_gridspec(4, 1, height_ratios=[1, 1, 1, key_height / (METRICS_SIZE[1] / 3)])
        axes = [fig.add_subplot(grid[0])]
        axes += [fig.add_subplot(grid[i], sharex=axes[0]) for i in (1, 2)]
        note = fig.add_subplot(grid[3])
        note.axis("off")
        note.text(0, 1, "\n".join(lines), va="top", ha="left", fontsize=7, color="darkred",
                  family="monospace", transform=note.transAxes)  # fmt: skip
    else:
        axes = list(fig.subplots(3, 1, sharex=True))
    panels = (("residual", "residual [m]", True), ("J", "J", False), ("H_star", "H*", True))
    for ax, (key, label, log) in zip(axes, panels, strict=True):
        values = np.asarray(series.get(key, []), dtype=float)
        finite = np.isfinite(values)
        if log:
            finite &= values > 0
        if finite.any():
            shown = np.where(finite, values, np.nan)
            ax.plot(t, shown, lw=1.2, marker="." if finite.sum() < 30 else None)
            if log:
                ax.set_yscale("log")
        else:
            ax.text(
                0.5, 0.5, "no data", transform=ax.transAxes, ha="center", va="center", color="gray"
            )
        ax.set_ylabel(label)
        ax.grid(True, which="major", alpha=0.3)
        for when, _ in events:
            ax.axvline(when, color="red", ls="--", lw=0.8, alpha=0.7)
    for n, (when, _) in enumerate(events):  # numbers on the plot, the texts in the key
        axes[0].annotate(
            str(n + 1),
            (when, 1.0),
            xycoords=("data", "axes fraction"),
            xytext=(2, -2 - 8 * (n % 3)),  # staggered: close markers stay readable
            textcoords="offset points",
            va="top",
            fontsize=7,
            color="red",
        )
    for ax in axes[:2]:
        ax.tick_params(labelbottom=False)
    span = np.concatenate([t, [when for when, _ in events]])
    span = span[np.isfinite(span)]
    if span.size and span.max() > span.min():
        axes[-1].set_xlim(float(span.min()), float(span.max()))
    axes[-1].set_xlabel("t [s]")
    axes[0].set_title(f"{title}: metrics")
    _save(fig, path)


MAX_KEY_LINES = 16
KEY_WIDTH = 88  # [characters] per line of the marker key
KEY_LINE = 0.16  # [in] per line of 7 pt text


def metrics_size(n_events: int) -> tuple[float, float]:
    """The metrics figure's size [in]: METRICS_SIZE plus the key of its markers."""
    n_lines = min(n_events, MAX_KEY_LINES) + (n_events > MAX_KEY_LINES)
    extra = KEY_LINE * n_lines + 0.2 if n_lines else 0.0
    return METRICS_SIZE[0], METRICS_SIZE[1] + extra


def _event_key(events: Sequence[tuple[float, str]]) -> list[str]:
    """One line per marker, ``n  t = ... s  text``, at most MAX_KEY_LINES (then a count)."""
    lines = [
        f"{n + 1:>2}  t = {when:7.3f} s  {text}"[:KEY_WIDTH]
        for n, (when, text) in enumerate(events[:MAX_KEY_LINES])
    ]
    if len(events) > MAX_KEY_LINES:
        lines.append(f"    ... and {len(events) - MAX_KEY_LINES} more (summary.json: events)")
    return lines


def _save(fig: Figure, path: Path) -> None:
    fig.savefig(path, dpi=DPI)
