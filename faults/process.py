"""Process faults: real signals to real agent processes, fired at sim times.

kill -> SIGKILL (a crash: the token vanishes when the kernel closes the socket),
terminate -> SIGTERM (a graceful departure: the agent says ``bye`` and drops its token),
pause / resume -> SIGSTOP / SIGCONT (a freeze: noticed when the 1 s lease expires),
add -> a new agent process for a new robot id.
"""

from __future__ import annotations

import os
import signal
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from agents.arrays import FloatArray
from agents.geometry.region import ConvexRegion
from faults.plan import FaultEvent

SIGNALS = {
    "kill": signal.SIGKILL,
    "terminate": signal.SIGTERM,
    "pause": signal.SIGSTOP,
    "resume": signal.SIGCONT,
}


def send(pid: int, action: str) -> None:
    """The action's signal to process pid. A terminate is followed by SIGCONT: a paused
    process would otherwise hold the SIGTERM and never leave."""
    os.kill(pid, SIGNALS[action])
    if action == "terminate":
        os.kill(pid, signal.SIGCONT)


@dataclass
class ProcessInjector:
    """Fires the plan's process events whose time has come.

    ``pids`` maps robot id -> the pid of the process hosting it; ``spawn(id)`` starts
    an agent for a new robot and returns its pid.
    """

    events: Sequence[FaultEvent]
    pids: dict[int, int]
    spawn: Callable[[int], int]
    fired: list[tuple[float, str]] = field(default_factory=list)  # (t [s], what)
    _next: int = 0

    def due(self, t: float) -> list[FaultEvent]:
        """Events with time <= t [s] not fired yet, in plan order."""
        out = []
        while self._next < len(self.events) and self.events[self._next].t <= t + 1e-9:
            out.append(self.events[self._next])
            self._next += 1
        return out

    def fire(self, event: FaultEvent) -> str:
        """Carry out one event; returns what was done, for the record."""
        if event.kind == "add":
            rid = int(event.params["id"])
            self.pids[rid] = self.spawn(rid)
            text = f"fault add: robot {rid} (pid {self.pids[rid]})"
        else:
            done = []
            for rid in event.robots:
                pid = self.pids.get(rid)
                if pid is None:
                    continue
                try:
                    send(pid, event.kind)
                    done.append(str(rid))
                except ProcessLookupError:
                    done.append(f"{rid} (already gone)")
            text = f"fault {event.kind}: robots {', '.join(done) or 'none'}"
        self.fired.append((event.t, text))
        return text

    def resume_all(self) -> None:
        """SIGCONT to every paused process, so that shutting down never hangs on one."""
        for pid in self.pids.values():
            try:
                os.kill(pid, signal.SIGCONT)
            except ProcessLookupError:
                pass


def join_position(
    region: ConvexRegion, others: Sequence[FloatArray], seed: int, rid: int, radius: float = 0.0
) -> FloatArray:
    """Where robot ``rid``, added without a position, starts [m]: a random free position
    (``random_free_position``, and at least 2 ``radius`` [m] from every other robot's
    centre: bodies do not overlap) drawn from a generator seeded by (the plan's seed, the
    robot's id), so a plan replays to the same start however the robot was added."""
    rng = np.random.default_rng([seed, rid])
    return random_free_position(region, others, rng, apart=2.0 * radius)


def random_free_position(
    region: ConvexRegion,
    others: Sequence[FloatArray],
    rng: np.random.Generator,
    min_separation: float = 0.05,
    apart: float = 0.0,
) -> FloatArray:
    """A point [m] inside the region at least ``min_separation * diam`` and ``apart`` [m]
    from every other robot (rejection sampling in the bounding box, seeded)."""
    lo, hi = region.vertices.min(axis=0), region.vertices.max(axis=0)
    gap = max(min_separation * region.diameter, apart)
    pts = np.asarray(others, dtype=float).reshape(-1, 2)
    for _ in range(100_000):
        p = rng.uniform(lo, hi)
        if region.contains(p[None, :], tol=-1e-9)[0] and (
            len(pts) == 0 or np.min(np.linalg.norm(pts - p, axis=1)) >= gap
        ):
            return p
    raise RuntimeError("no free position found in the region: it is too crowded")
