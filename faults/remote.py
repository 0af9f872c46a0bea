"""Process faults against a running swarm, from another terminal on the agents' host.

A robot's liveliness token is ``drhcc/<swarm>/alive/<id>/<pid>-<nonce>``: the pid of
the process hosting it. ``signal_robots`` finds the tokens and signals those pids.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

from agents import protocol
from agents.net import Bus, make_config
from faults.process import SIGNALS


def robot_pids(swarm: str, connect: Sequence[str]) -> dict[int, int]:
    """robot id -> pid of its agent process, from the live tokens."""
    out: dict[int, int] = {}
    try:
        bus = Bus(make_config("client", connect=connect, connect_timeout_ms=5000))
    except Exception as err:  # zenoh raises its own ZError
        raise LookupError(f"no router answered at {', '.join(connect)} ({err})") from err
    with bus:
        for key in bus.alive_tokens(f"{protocol.key(swarm)}/alive/**"):
            parts = key.split("/")
            if len(parts) >= 5 and parts[3].isdigit():
                pid = parts[4].split("-")[0]
                if pid.isdigit():
                    out[int(parts[3])] = int(pid)
    return out


def signal_robots(
    action: str, robots: Sequence[int], swarm: str, connect: Sequence[str]
) -> list[tuple[int, int]]:
    """Send the action's signal to each robot's process; returns (robot, pid) pairs.

    Raises LookupError naming the robots that have no live token."""
    pids = robot_pids(swarm, connect)
    missing = [r for r in robots if r not in pids]
    if missing:
        raise LookupError(f"no live robot {missing} in swarm {swarm!r} (alive: {sorted(pids)})")
    done = []
    for rid in robots:
        os.kill(pids[rid], SIGNALS[action])
        done.append((rid, pids[rid]))
    return done
