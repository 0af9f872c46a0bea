"""What fault injection may plug into an agent process (built by ``faults.link``)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Protocol

from agents.net.bus import Event


class LinkHook(Protocol):
    """Link and compute faults acting in this process."""

    decisions: dict[str, int]
    log: list[list[Any]]

    def filter(self, ev: Event, swarm: str) -> list[tuple[float, Event]]: ...

    def lossy(self, k: int) -> bool: ...

    def extra_compute(self, rid: int, k: int) -> float: ...

    def take_log(self, limit: int) -> list[list[Any]]: ...


#: (the sim/faults table, the hosted robots, the sim time [s] per step k: h_c in
#: lockstep, dt in real time) -> the hook
LinkFactory = Callable[[dict[str, Any], Sequence[int], float], LinkHook]
