"""Shared by the benches: scratch folders, the table printer, the swarms they run."""

from __future__ import annotations

import copy
import math
import tempfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from sim.world.records import RunResult, StepRecord
from sim.world.scenario import Scenario, load_scenario, scenario_from_table

PAPER = (
    "paper-uniform-20",
    "paper-gaussian-20",
    "paper-line-20",
    "paper-disk-20",
    "paper-lqr-3-near",
    "paper-lqr-3-far",
    "paper-lqr-20",
)


@contextmanager
def scratch(prefix: str, root: Path | None = None) -> Iterator[Path]:
    """A fresh directory for one bench run's outputs (recordings, keys): under root if
    given (kept), else a temporary one, removed when the block ends, also on Ctrl-C."""
    if root is not None:
        yield Path(tempfile.mkdtemp(prefix=prefix, dir=root))
        return
    with tempfile.TemporaryDirectory(prefix=prefix) as path:
        yield Path(path)


def table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A plain fixed-width table (markdown-compatible)."""
    cells = [[str(h) for h in headers]] + [[fmt(v) for v in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(headers))]
    lines = [
        "| " + " | ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) + " |" for r in cells
    ]
    lines.insert(1, "|" + "|".join("-" * (w + 2) for w in widths) + "|")
    return "\n".join(lines)


def fmt(v: Any) -> str:
    if isinstance(v, float):
        if v == 0 or (1e-3 <= abs(v) < 1e5):
            return f"{v:.4g}"
        return f"{v:.3e}"
    return str(v)


def stats_us(samples: list[float]) -> tuple[float, float]:
    a = np.array(samples) * 1e6
    return float(np.median(a)), float(np.percentile(a, 90))


def swarm_scenario(n: int, seed: int = 11, density: str = "gaussian") -> Scenario:
    dens = (
        {"kind": "gaussian", "center": [0.8, 0.8], "k": 1.0}
        if density == "gaussian"
        else {"kind": "uniform"}
    )
    base = load_scenario("paper-gaussian-20").table
    tab = copy.deepcopy(base)
    tab.update({"name": f"bench-{n}", "density": dens, "robots": {"count": n, "seed": seed}})
    return scenario_from_table(tab, f"bench-{n}")


def swarm_at_scale(n: int) -> Scenario:
    """swarm-1000's world for n robots at its density (10 robots per m^2): the box and
    the mixture shrunk by sqrt(n / 1000), so a robot has the same neighbourhood at any n."""
    tab = copy.deepcopy(load_scenario("swarm-1000").table)
    f = math.sqrt(n / 1000)
    side = tab["region"]["box"][2] * f
    tab["region"] = {"box": [0.0, 0.0, side, side]}
    tab["density"]["components"] = [
        {**c, "mean": [m * f for m in c["mean"]], "cov": [[v * f * f for v in r] for r in c["cov"]]}
        for c in tab["density"]["components"]
    ]
    tab.update({"name": f"swarm-at-scale-{n}", "robots": {"count": n, "seed": 7}})
    return scenario_from_table(tab, f"swarm-at-scale-{n}")


def fixed_steps(sc: Scenario, updates: int) -> Scenario:
    """The same scenario, run for exactly ``updates`` updates (no early stop)."""
    return replace(sc, duration=updates * sc.params.h_c, residual_tol=1e-12)


def step_period(step: StepRecord) -> float:
    """[s] a step's period: its wall time and the recording after it."""
    return step.wall + step.runner.record


def median_period(res: RunResult) -> float:
    """Median period [s] of a step (``step_period``), first and last left out."""
    return float(np.median([step_period(s) for s in res.steps[1:-1]]))
