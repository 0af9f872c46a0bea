"""What a run leaves behind: summary.json, run.mcap and the paper's figures."""

from __future__ import annotations

import json
import math
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from agents.errors import DrhccError
from sim.record.figures import FigureRun, write_figures
from sim.record.foxglove import write_density, write_foxglove, write_log, write_metrics
from sim.record.recording import Recorder
from sim.world.records import NOT_APPLICABLE, RunResult, StepRecord

SCHEMA_VERSION = 1
LOCAL_SWARM = "local"
#: the default rate [1/s of sim time] of the Foxglove scene and of ``world/cells``: at
#: n = 1000 a scene costs about 130 ms to write and the cells 5 ms, the other world
#: channels 8 ms per update; one update in ten at the usual h_c = 0.01 s
SCENE_HZ = 10.0


class SceneRateError(DrhccError, ValueError):
    """A --scene-hz that is not a rate."""


def check_scene_hz(value: str | float) -> float:
    """The --scene-hz rate [1/s]: a number >= 0 (inf: every update)."""
    try:
        hz = float(value)
    except ValueError:
        hz = math.nan
    if not hz >= 0.0:
        raise SceneRateError(
            f"--scene-hz must be a rate >= 0 [1/s of sim time] (0: only the first and "
            f"last update; default {SCENE_HZ:g}), got {value!r}"
        )
    return hz


def scene_due(k: int, h_c: float, hz: float, final: bool) -> bool:
    """Whether update k (at t = k h_c [s]) records the scene and the cells: the first and
    the final update always, else the first update in each period 1/hz of sim time
    (every update once hz >= 1/h_c; none between first and last for hz = 0)."""
    if k == 0 or final:
        return True
    if not hz > 0.0:
        return False
    if hz * h_c >= 1.0:
        return True
    return math.floor(k * h_c * hz + 1e-9) > math.floor((k - 1) * h_c * hz + 1e-9)


def default_out_dir(scenario_name: str, root: Path = Path("recordings")) -> Path:
    """recordings/<scenario>-<UTC stamp>/ (stamp to the millisecond, so runs never collide)."""
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S.%fZ")
    return root / f"{scenario_name}-{stamp[:-4]}Z"


def body_size(radius: float) -> float | None:
    """A robot's drawn diameter [m]: its body's, 2 r, or None for points (drawn at a
    size of the scene's)."""
    return 2.0 * radius if radius > 0 else None


def _finite_or_none(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def summary_dict(result: RunResult) -> dict[str, Any]:
    """The summary.json content, per-step lists included (sim/record/replay.py says
    which fields a replay rebuilds from the recording)."""
    sc = result.scenario
    steps = result.steps
    last = steps[-1]
    h_star = [_finite_or_none(s.H_star) for s in steps]
    rises = [
        (b - a) / a
        for a, b in zip(h_star, h_star[1:], strict=False)
        if a is not None and b is not None and a > 0 and b > a
    ]
    at_02 = [s.residual for s in steps if abs(s.t - 0.2) < 1e-9]
    return {
        "scenario": sc.name,
        "controller": result.controller,
        "region": sc.region.vertices.tolist(),
        "density": sc.density_table,
        "params": {
            k: (v if not isinstance(v, float) or math.isfinite(v) else str(v))
            for k, v in vars(sc.params).items()
        },
        "ids": list(result.ids),
        "initial_positions": steps[0].positions.tolist(),
        "final_positions": last.positions.tolist(),
        "steps": len(steps) - 1,
        "sim_time": last.t,
        "wall_time": result.wall_time,
        "converged": result.converged,
        "clock": result.clock,
        **result.realtime,
        "residual_tol": sc.residual_tol * sc.region.diameter,
        "final_residual": last.residual,
        "residual_at_0.2s": at_02[0] if at_02 else None,
        "final_J": last.J,
        "t": [s.t for s in steps],
        "residual": [s.residual for s in steps],
        "J": [s.J for s in steps],
        "H_star": h_star,
        "H_star_rises": {
            "count": len(rises),
            "of": max(len([h for h in h_star if h]) - 1, 0),
            "largest_relative": max(rises) if rises else 0.0,
        },
        "left_region": result.left_region,
        "min_separation": _finite_or_none(result.min_separation),
        "collisions": result.collisions,
        "blocked": result.blocked,
        "deadlocked": result.deadlocked,
        "fallbacks": result.fallbacks,
        "removed": list(result.removed),
        "added": list(result.added),
        "events": [{"t": t, "text": text} for t, text in result.events],
        "link_faults": dict(result.link),
        "missed": result.missed,
        "stale_waits": result.stale,
        "inexact_centroids": result.inexact,
        "inexact_steps": result.inexact_steps,
        "exact": result.exact,
        "dropped": dict(result.dropped),
        "received_per_robot_step": dict(result.received_per_robot_step),
    }


def step_messages(rec: StepRecord, ids: list[int], cells: bool = True) -> dict[str, dict[str, Any]]:
    """One msgpack message per kind for this update (``cells`` only if asked)."""
    base = {"v": SCHEMA_VERSION, "k": rec.k, "t": rec.t, "ids": ids}
    msgs: dict[str, dict[str, Any]] = {
        "positions": {**base, "positions": rec.positions.tolist()},
        "centroids": {**base, "centroids": rec.centroids.tolist()},
    }
    if cells:
        msgs["cells"] = {**base, "cells": [c.tolist() for c in rec.cells]}
    msgs |= {
        "neighbours": {**base, "neighbours": [list(n) for n in rec.neighbours]},
        "metrics": {
            **base,
            "residual": rec.residual,
            "J": rec.J,
            "H_star": rec.H_star,
            "fallbacks": rec.fallbacks,
            "wall": rec.wall,
            "min_separation": _finite_or_none(rec.min_separation),
            "collisions": rec.collisions,
            "blocked": list(rec.blocked),
        },
    }
    if rec.plans is not None:
        msgs["plans"] = {**base, "plans": rec.plans.tolist()}
    else:  # the last update of a run (converged, out of time, or ended early)
        msgs["metrics"]["final"] = True
    return msgs


def _clock_rows(summary: dict[str, Any]) -> list[tuple[str, Any]]:
    """The summary table's rows of a real-time run: its robots' clocks."""
    if summary.get("clock", "lockstep") != "realtime":
        return [("clock", "lockstep")]

    def fmt(x: float | None, spec: str = ".1f") -> str:
        return "-" if x is None else format(x, spec)

    rate, lat, age = (
        summary[key] for key in ("control_rate_hz", "plan_latency_ms", "neighbour_age_ms")
    )
    kept = summary.get("ticks_kept")
    return [
        ("clock", "realtime"),
        ("control rate [Hz] (median, min)", f"{fmt(rate['median'])}, {fmt(rate['min'])}"),
        ("plan latency [ms] (median, p99)", f"{fmt(lat['median'])}, {fmt(lat['p99'])}"),
        ("neighbour age [ms] (median, p99)", f"{fmt(age['median'])}, {fmt(age['p99'])}"),
        ("speed [sim s / wall s] (achieved)", fmt(summary.get("speed_achieved"), ".3f")),
        (
            "overruns [ticks]",
            f"{summary['overruns']} of {summary['ticks']} ({fmt(kept and 100 * kept)} % kept)",
        ),
        ("late plans", summary.get("late_plans", 0)),
    ]


def _blocked_line(summary: dict[str, Any]) -> str:
    """The robots that other robots' bodies keep from their centroid at the end, and
    whether the swarm came to rest that way (deadlocked)."""
    blocked = summary.get("blocked") or []
    if not blocked:
        return "0"
    state = "deadlocked: at rest short of a CVT" if summary.get("deadlocked") else "not converged"
    return f"{len(blocked)} ({state})"


def write_mcap(
    path: Path, result: RunResult, swarm: str = LOCAL_SWARM, scene_hz: float = math.inf
) -> None:
    """run.mcap: the density's ``foxglove.Grid`` once, the run's events as ``foxglove.Log``
    at their times, and per update the positions,
    centroids, cells, neighbours, plans, metrics, the Foxglove metrics and the update's
    ``foxglove.SceneUpdate`` (sim/record/foxglove.py); the cells and the scene only at
    ``scene_hz`` [1/s] (:func:`scene_due`; default every update)."""
    sc = result.scenario
    meta = {
        "scenario": {
            "name": sc.name,
            "source": sc.source,
            "table": json.dumps(sc.table, default=str),
        },
        "run": {
            "controller": result.controller,
            "transport": "local",
            "schema_version": str(SCHEMA_VERSION),
            "swarm": swarm,
        },
    }
    region = sc.region.vertices
    # chunks close by size only, not every flush interval of wall time: written after
    # the run, the file is the same bytes however busy the machine (a truncated copy
    # keeps the same updates)
    with Recorder(path, metadata=meta, flush_interval=math.inf) as rec:
        write_density(rec, sc.density, region, swarm)
        h_c = sc.params.h_c
        events = sorted(result.events, key=lambda e: e[0])
        for step in result.steps:
            t_ns = int(round(step.t * 1e9))
            while events and events[0][0] <= step.t:  # the run's events, in time order
                t, text = events.pop(0)
                write_log(rec, swarm, t, text, log_time_ns=int(round(t * 1e9)))
            scene = scene_due(step.k, h_c, scene_hz, final=step.plans is None)
            for kind, payload in step_messages(step, result.ids, cells=scene).items():
                rec.write(
                    f"drhcc/{swarm}/world/{kind}", payload, log_time_ns=t_ns, publish_time_ns=t_ns
                )
            write_metrics(rec, step, swarm)
            if scene:
                write_foxglove(
                    rec,
                    step,
                    result.ids,
                    swarm,
                    region=region,
                    robot_size=body_size(sc.params.radius),
                    dt=sc.params.dt,
                )
        for t, text in events:
            write_log(rec, swarm, t, text, log_time_ns=int(round(t * 1e9)))


def write_report(
    result: RunResult, out_dir: Path, summary: dict[str, Any] | None = None
) -> dict[str, Path]:
    """Write summary.json and the four figures into out_dir (not the recording).

    Shared by a run (:func:`write_outputs`) and by ``sim.record.replay.replay``, so a replayed
    recording yields the same files as the run did.

    :param summary: the summary to write; default :func:`summary_dict` of ``result``.
    :returns: ``{"summary": path, "start": path, "final": ..., "trajectories": ...,
        "metrics": ...}``.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    if summary is None:
        summary = summary_dict(result)
    paths = {"summary": out_dir / "summary.json"}
    paths["summary"].write_text(json.dumps(summary, indent=1))
    first, last = result.steps[0], result.steps[-1]
    all_ids = result.all_ids
    figs = write_figures(
        out_dir,
        FigureRun(
            region=result.scenario.region.vertices,
            density=result.scenario.density,
            ids=all_ids,
            trajectory=result.trajectory,
            cells_start=_by_id(result, first, first.cells, all_ids, np.zeros((0, 2))),
            cells_end=_by_id(result, last, last.cells, all_ids, np.zeros((0, 2))),
            centroids_end=np.array(
                _by_id(result, last, list(last.centroids), all_ids, np.full(2, np.nan))
            ).reshape(-1, 2),
            t=summary["t"],
            residual=summary["residual"],
            J=summary["J"],
            H_star=summary["H_star"],
            title=f"{result.scenario.name} ({result.controller})",
            events=result.events,
            radius=result.scenario.params.radius,
        ),
    )
    for f in figs:
        paths[f.stem] = f
    return paths


def _by_id(
    result: RunResult, step: StepRecord, rows: list[Any], ids: list[int], missing: Any
) -> list[Any]:
    """One step's per-robot rows re-ordered to ``ids``; ``missing`` for absent robots."""
    mine = dict(zip(result.step_ids(step), rows, strict=True))
    return [mine.get(rid, missing) for rid in ids]


def write_outputs(result: RunResult, out_dir: Path, scene_hz: float = math.inf) -> dict[str, Path]:
    """Write summary.json, run.mcap (the scene and cells at ``scene_hz`` [1/s]) and the
    figures into out_dir; return their paths."""
    report = write_report(result, out_dir)
    mcap = out_dir / "run.mcap"
    write_mcap(mcap, result, scene_hz=scene_hz)
    return {"summary": report.pop("summary"), "mcap": mcap, **report}


def exactness_warning(summary: dict[str, Any]) -> str | None:
    """One line for a run that was not exact (None for one that was): how many updates
    it touched, what made them inexact, and what to change."""
    if summary.get("exact", True) in (True, None):  # None: a real-time run, not applicable
        return None
    counts = {
        "stale waits": summary.get("stale_waits", 0),
        "missed plans": summary.get("missed", 0),
        "centroids not the agents' exact ones": summary.get("inexact_centroids", 0),
    }
    why = ", ".join(f"{name} {n}" for name, n in counts.items() if n)
    return (
        f"warning: not exact: {summary.get('inexact_steps', 0)} of {summary['steps'] + 1} "
        f"updates planned on data that was not the in-process run's ({why}); with no fault "
        "injected, the machine stalled for longer than the step timeout, or a robot's link "
        "lapsed under load (its lease): raise --step-timeout, or --lease"
    )


#: the share of its ticks a real-time run must keep, at 0.95 of the speed asked for or
#: better, to count as having kept up (``clock_warning``, ``drhcc bench realtime``)
KEPT_UP = 0.95


def clock_warning(summary: dict[str, Any]) -> str | None:
    """One line for a real-time run that fell behind (None for one that kept up, or a
    lockstep run): the speed asked for and achieved, the ticks kept, and a speed this
    machine would keep up with. That speed is the achieved speed times the share of
    ticks kept, ``s_kept = s_achieved * kept`` [sim s / wall s]: the rate of the ticks
    the robots did take; a guess on the safe side, since an overloaded machine also
    spends on the ticks it skips."""
    if summary.get("clock") != "realtime":
        return None
    asked, achieved, kept = (summary.get(k) for k in ("speed", "speed_achieved", "ticks_kept"))
    if asked is None or achieved is None or kept is None:
        return None
    if kept >= KEPT_UP and achieved >= KEPT_UP * asked:
        return None
    kept_up = achieved * kept
    return (
        f"warning: fell behind the wall clock: --speed {asked:g} achieved {achieved:.3g} and "
        f"the robots kept {100 * kept:.1f} % of their ticks; this machine keeps up with "
        f"about --speed {kept_up:.2g} or lower"
    )


def _exact_line(exact: bool | None) -> str:
    """The summary table's ``exact``: True, False, or n/a for a real-time run."""
    if exact is None:
        return NOT_APPLICABLE
    return str(exact)


def summary_table(summary: dict[str, Any]) -> str:
    """A few lines a person reads at the end of a run."""
    rows = [
        ("scenario", summary["scenario"]),
        ("controller", summary["controller"]),
        ("robots", len(summary["ids"])),
        ("steps", summary["steps"]),
        ("sim time [s]", f"{summary['sim_time']:.3f}"),
        ("wall time [s]", f"{summary['wall_time']:.2f}"),
        ("converged", summary["converged"]),
        *_clock_rows(summary),
        ("residual [m]", f"{summary['final_residual']:.3e} (tol {summary['residual_tol']:.1e})"),
        (
            "residual at 0.2 s [m]",
            "-" if summary["residual_at_0.2s"] is None else f"{summary['residual_at_0.2s']:.3e}",
        ),
        ("J (start -> end)", f"{summary['J'][0]:.4e} -> {summary['J'][-1]:.4e}"),
        ("H* rises", f"{summary['H_star_rises']['count']} of {summary['H_star_rises']['of']}"),
        ("left region [robot-steps]", summary["left_region"]),
        (
            "min separation [m]",
            "-" if summary.get("min_separation") is None else f"{summary['min_separation']:.4g}",
        ),
        ("collisions [pair-samples]", summary.get("collisions", 0)),
        ("blocked by bodies (end)", _blocked_line(summary)),
        ("fallbacks", summary["fallbacks"]),
        ("missed plans [robot-steps]", summary.get("missed", 0)),
        ("stale waits", summary.get("stale_waits", 0)),
        ("exact", _exact_line(summary.get("exact", True))),
        (
            "dropped payloads",
            ", ".join(f"{k} {v}" for k, v in summary.get("dropped", {}).items()) or "0",
        ),
    ]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)
