"""The agents' link faults as the simulator serves them: one table, changed at run time."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from agents.net import protocol
from faults.link import partition_at
from faults.plan import plan_from_table


@dataclass
class LinkTable:
    """The link-fault table of the run's plan and its runtime faults (None: none). Agents
    get it with the scenario and, when it changes, on ``sim/faults``."""

    table: dict[str, Any] | None = None

    def partition_in_force(self, t: float) -> bool:
        """Whether the table has the swarm split at sim time t [s]."""
        if not self.table:
            return False
        return partition_at(plan_from_table(self.table, "link faults"), t) is not None

    def message(self, k: int, h_c: float, sim: str) -> bytes:
        """The ``sim/faults`` payload of the table at step k (t = k h_c [s]) from the
        simulator ``sim`` (its token's nonce)."""
        return protocol.encode("faults", k, k * h_c, faults=self.table, sim=sim)
