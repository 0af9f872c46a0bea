"""What ``drhcc run``, ``sim`` and ``replay`` print of a run: the summary table, the
outputs written, the line of a run that failed or was not exact."""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from sim.world.records import RunResult


def write_run(
    result: RunResult, out_dir: Path, name: str, *, with_mcap: bool, scene_hz: float = math.inf
) -> int:
    """Summary and figures; the recording too unless a networked recorder wrote it. The
    exit code: 1 for a run that failed (one line says why), else 0; a run that was not
    exact ends with one warning line."""
    from sim.record.outputs import summary_dict, write_outputs, write_report

    if with_mcap:
        paths = write_outputs(result, out_dir, scene_hz=scene_hz)
    else:
        paths = {**write_report(result, out_dir), "mcap": out_dir / "run.mcap"}
    print_summary(summary_dict(result), name)
    print(f"outputs in {out_dir}/: " + ", ".join(sorted(p.name for p in paths.values())))
    if result.failure is not None:
        print(f"{name}: {result.failure}", file=sys.stderr)
        return 1
    return 0


def print_summary(summary: dict[str, Any], name: str) -> None:
    """The summary table, and the warning line of a run that was not exact or, in real
    time, fell behind."""
    from sim.record.outputs import clock_warning, exactness_warning, summary_table

    print(summary_table(summary))
    for warning in (exactness_warning(summary), clock_warning(summary)):
        if warning is not None:
            print(f"{name}: {warning}", file=sys.stderr)
