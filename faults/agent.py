"""``python -m faults.agent``: an agent process that feels the plan's link faults.

The same agent as ``python -m agents.node`` (which knows nothing of faults), with the
link and compute faults of the simulator's plan acting on its incoming samples.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import Any

from agents.node.cli import main as agent_main
from faults.link import LinkFaults


def link_factory(table: dict[str, Any], hosts: Sequence[int], h_c: float) -> LinkFaults:
    return LinkFaults.from_message(table, hosts, h_c)


if __name__ == "__main__":
    sys.exit(agent_main(sys.argv[1:], link_factory=link_factory))
