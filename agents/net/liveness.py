"""When a robot whose liveliness token vanished is given up: the one rule, for the
simulator and for every agent.

A token vanishes when its process dies, and also when a link's lease runs out while the
process at its other end still runs (the router read the link late on a busy machine,
or the process was stopped for a moment): the session then reconnects by itself, and the
token comes back within a fraction of a second. So a vanished token is given up at once
only when its process is known to be dead (it ran on this host, and its pid runs no
more); any other is waited for until it has been away for longer than a reconnect
(``rejoin_window``), and the robot is taken back at once if it returns before
(docs/reliability.md, "Lease lapses").
"""

from __future__ import annotations

import os
from pathlib import Path

from agents.net.bus import host_name

#: a vanished token is waited for this many leases before its robot is given up: a link
#: whose lease ran out reconnects, tokens and all, mostly within 0.2-0.4 s at a 1 s lease,
#: but beside two busy loops a 1000-robot swarm's tokens were once away for 1.19 s; a
#: killed process on another host is given up that much later (on this one, at once)
REJOIN_LEASES = 2.0


def rejoin_window(lease: float) -> float:
    """[s] how long a vanished token is waited for, at a Zenoh lease of ``lease`` [s]:
    ``REJOIN_LEASES * lease``."""
    return REJOIN_LEASES * lease


def rejoin_until(holder: str, window: float, now: float) -> float | None:
    """The monotonic time [s] until which a token that vanished at ``now`` [s] from
    ``holder`` is waited for (``now + window``), or None: it is given up at once (its
    process is known dead, or ``window`` is 0)."""
    if window <= 0 or process_dead(holder):
        return None
    return now + window


def process_dead(holder: str) -> bool:
    """Whether the process that held a token, ``<pid>-<nonce>-<host>``, is known to be
    dead: it ran on this host (the same host name) and its pid runs no more, or is a
    zombie (killed, not yet reaped by its parent). False when that cannot be told
    (another host, a malformed holder, a pid that runs): the caller then waits
    ``rejoin_window``."""
    pid, _, rest = holder.partition("-")
    host = rest.partition("-")[2]
    if not pid.isdigit() or host != host_name():
        return False
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return True
    except OSError:  # no /proc here: ask the kernel whether the pid exists
        return not _pid_exists(int(pid))
    state = stat.rpartition(")")[2].split()[:1]  # the field after "(comm)"
    return state in (["Z"], ["X"])


def _pid_exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it runs, as another user
        return True
    return True
