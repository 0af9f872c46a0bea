"""The CPU a run costs: user plus system time of every process of it, per robot-step.

``CpuMeter`` is hooked into a run (``on_started`` gets the agents' pids, ``on_step`` is
called after each update) and reads, after every update, the CPU time of this process
(the simulator and its router, or the in-process runner: every thread of it) and of
each agent process (``/proc/<pid>/stat``, every thread of it). The cost of the steps
between two updates is the difference, so start-up (imports, sessions, the robots
coming up) and the first updates are left out.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from sim.world.records import StepRecord

#: updates left out at the start: the first ones pay for warm-up (first solves, tiles)
WARM_UP = 2
_TICK = os.sysconf("SC_CLK_TCK")  # clock ticks per second of /proc/<pid>/stat


def process_cpu(pid: int) -> float:
    """[s] user + system CPU time of process pid, all its threads; 0 once it is gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return 0.0
    fields = stat.rsplit(")", 1)[1].split()  # after "pid (comm)": field 3 onwards
    return (int(fields[11]) + int(fields[12])) / _TICK  # utime, stime (fields 14, 15)


@dataclass
class CpuMeter:
    """The CPU time [s] of a run's processes after each update (see the module)."""

    pids: list[int] = field(default_factory=list)  # the agent processes
    marks: list[tuple[int, float]] = field(default_factory=list)  # (k, CPU [s] so far)

    def on_started(self, pids: list[int]) -> None:
        self.pids = list(pids)

    def on_step(self, rec: StepRecord) -> None:
        own = time.process_time()
        self.marks.append((rec.k, own + sum(process_cpu(pid) for pid in self.pids)))

    def per_robot_step(self, robots: int) -> float:
        """[s] CPU per robot and update, from update WARM_UP to the last (NaN if the run
        had no updates past its warm-up)."""
        if len(self.marks) <= WARM_UP + 1:
            return float("nan")
        (k0, cpu0), (k1, cpu1) = self.marks[WARM_UP], self.marks[-1]
        return (cpu1 - cpu0) / ((k1 - k0) * robots)
