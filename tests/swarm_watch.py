"""Watch a running swarm from outside: ``python -m tests.swarm_watch EP SWARM`` prints,
one line each as they happen, the robots' tokens coming and going (``alive ID``,
``gone ID``) and every step's metrics (``metrics K RESIDUAL``), flushed, until stdin
closes. A test that cannot reach the router from its own network namespace runs it in
one that can, and awaits the lines instead of sleeping. It only listens: no token, no
sample of its own."""

from __future__ import annotations

import select
import sys

from agents.net import protocol
from agents.net.bus import Bus, make_config


def main(endpoint: str, swarm: str) -> int:
    bus = Bus(make_config("client", connect=[endpoint]))
    try:
        prefix = protocol.key(swarm)
        bus.subscribe(f"{prefix}/sim/metrics")
        bus.watch_liveliness(f"{prefix}/alive/**")
        print("ready", flush=True)
        while not select.select([sys.stdin], [], [], 0)[0]:  # stdin closed or written
            ev = bus.next_event(0.2)
            if ev is None:
                continue
            if ev.kind in ("alive", "gone"):
                rid = ev.key.split("/")[3]
                if rid.isdigit():
                    print(f"{ev.kind} {rid}", flush=True)
            else:
                msg = protocol.decode("metrics", ev.payload)
                print(f"metrics {msg['k']} {msg['residual']!r}", flush=True)
        return 0
    finally:
        bus.close()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], sys.argv[2]))
