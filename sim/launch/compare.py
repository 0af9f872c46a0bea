"""``drhcc compare``: several controllers on one scenario, side by side.

Each controller runs the same scenario (same start, density, bodies and timing), in one
process or over Zenoh. The comparison is one table, ``compare.md`` and ``compare.json``
(a row per controller), and one figure, ``compare.png``: every controller's
trajectories in one map, and the residual and J over time (the paper's Fig. 7, LQR
against DRHCC, for any scenario).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Polygon

from sim.record.figures import DPI
from sim.world.records import RunResult
from sim.world.scenario import Scenario

#: one colour per controller, in the order given
COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red")


@dataclass(frozen=True)
class CompareRow:
    """One controller's run: ``steps`` [updates] to the tolerance (or to the end),
    ``final_J``, ``min_separation`` [m] (None: fewer than two robots), ``wall_time`` [s]."""

    controller: str
    steps: int
    converged: bool
    final_J: float
    left_region: int
    collisions: int
    min_separation: float | None
    fallbacks: int
    wall_time: float

    @classmethod
    def of(cls, result: RunResult) -> CompareRow:
        closest = result.min_separation
        return cls(
            controller=result.controller,
            steps=len(result.steps) - 1,
            converged=result.converged,
            final_J=float(result.steps[-1].J),
            left_region=result.left_region,
            collisions=result.collisions,
            min_separation=closest if math.isfinite(closest) else None,
            fallbacks=result.fallbacks,
            wall_time=result.wall_time,
        )


def compare(
    scenarios: Sequence[Scenario], run: Callable[[Scenario], RunResult], out_dir: Path
) -> list[CompareRow]:
    """Run each scenario (one per controller) with ``run`` and write ``compare.md``,
    ``compare.json`` and ``compare.png`` into ``out_dir``; the rows, in that order."""
    results = [run(sc) for sc in scenarios]
    rows = [CompareRow.of(r) for r in results]
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "compare.json").write_text(json.dumps([asdict(r) for r in rows], indent=1))
    (out_dir / "compare.md").write_text(markdown(scenarios[0].name, rows))
    overlay(results, out_dir / "compare.png")
    return rows


def markdown(name: str, rows: Sequence[CompareRow]) -> str:
    """The rows as a Markdown table under the scenario's name."""
    head = [
        "controller",
        "steps",
        "converged",
        "final J",
        "left region",
        "collisions",
        "min separation [m]",
        "fallbacks",
        "wall [s]",
    ]
    lines = [f"# {name}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        sep = "-" if r.min_separation is None else f"{r.min_separation:.4g}"
        cells = [
            r.controller,
            str(r.steps),
            str(r.converged).lower(),
            f"{r.final_J:.6g}",
            str(r.left_region),
            str(r.collisions),
            sep,
            str(r.fallbacks),
            f"{r.wall_time:.2f}",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def overlay(results: Sequence[RunResult], path: Path) -> None:
    """One figure: every run's trajectories over the region (one colour per controller,
    circles at the starts, dots at the ends), and residual [m] (log) and J over t [s]."""
    fig = Figure(figsize=(12.0, 6.0), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(2, 2, width_ratios=(1.1, 1.0))
    ax_map = fig.add_subplot(grid[:, 0])
    ax_res = fig.add_subplot(grid[0, 1])
    ax_j = fig.add_subplot(grid[1, 1], sharex=ax_res)
    region = results[0].scenario.region.vertices
    ax_map.add_patch(Polygon(region, closed=True, fill=False, edgecolor="black", lw=1.5))
    handles = []
    for result, colour in zip(results, COLOURS * len(results), strict=False):
        traj = result.trajectory
        for j in range(traj.shape[1]):
            ax_map.plot(traj[:, j, 0], traj[:, j, 1], color=colour, lw=1.0)
        ax_map.scatter(traj[0, :, 0], traj[0, :, 1], s=30, facecolors="none", edgecolors=colour)
        ax_map.scatter(traj[-1, :, 0], traj[-1, :, 1], s=14, color=colour)
        t = [s.t for s in result.steps]
        ax_res.semilogy(t, [max(s.residual, 1e-300) for s in result.steps], color=colour)
        ax_j.plot(t, [s.J for s in result.steps], color=colour)
        handles.append(Line2D([], [], color=colour, label=result.controller))
    lo, hi = np.nanmin(region, axis=0), np.nanmax(region, axis=0)
    pad = 0.05 * float(max(hi - lo))
    ax_map.set_xlim(lo[0] - pad, hi[0] + pad)
    ax_map.set_ylim(lo[1] - pad, hi[1] + pad)
    ax_map.set_aspect("equal")
    ax_map.set_title(f"{results[0].scenario.name}: trajectories")
    ax_res.set_ylabel("residual [m]")
    ax_j.set_ylabel("J")
    ax_j.set_xlabel("t [s]")
    fig.legend(handles=handles, loc="outside lower center", ncols=len(handles), frameon=False)
    fig.savefig(path, dpi=DPI)
