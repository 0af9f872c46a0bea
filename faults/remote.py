"""``drhcc faults ACTION ... --swarm NAME``: faults against a running swarm.

The request goes to the swarm's simulator over Zenoh (``faults.runtime``), which stamps,
checks and records it. What needs a process on the robots' host is then done here:
kill, terminate, pause and resume send the signal to the pid that holds the robot's
liveliness token (``alive/<id>/<pid>-<nonce>-<host>``), so they must run on that host
(the simulator refuses them from another);
add starts the new robot's agent process here, on any host that reaches the router.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
import uuid
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from agents.errors import DrhccError
from agents.net import protocol
from agents.net.bus import AGENT_RUNTIME, Bus, host_name, make_config
from agents.net.tls import OPERATOR, SecureDir
from faults.process import send

REPLY_TIMEOUT = 5.0  # [s] for the simulator to answer a request


class RemoteError(DrhccError, RuntimeError):
    """The swarm could not be reached or refused the request (message says why)."""

    exit_code = 1

    def __init__(self, message: str, usage: bool = False) -> None:
        super().__init__(message)
        self.usage = usage  # the request itself was wrong (exit 2), not the swarm
        self.exit_code = 2 if usage else 1


def request(
    swarm: str,
    connect: Sequence[str],
    entry: Mapping[str, Any],
    after: float = 0.0,
    span: float | None = None,
    timeout: float = REPLY_TIMEOUT,
    secure: SecureDir | None = None,
) -> dict[str, Any]:
    """Send one fault request to the swarm's simulator; returns its ``injected`` reply.
    ``secure``: as the operator identity over mutual TLS (on a secure swarm the router
    lets only that identity put fault requests).

    Raises RemoteError if no router or simulator answers, or the simulator refuses it."""
    nonce = uuid.uuid4().hex
    try:
        config = make_config(
            "client", connect=connect, connect_timeout_ms=5000, secure=secure, identity=OPERATOR
        )
        bus = Bus(config)
    except Exception as err:  # zenoh raises its own ZError
        raise RemoteError(f"no router answered at {', '.join(connect)} ({err})") from err
    with bus:
        reply_key = protocol.key(swarm, "fault", "reply", nonce)
        bus.subscribe(reply_key)  # declared before the request goes out on this link
        fields: dict[str, Any] = {
            "event": dict(entry),
            "after": float(after),
            "nonce": nonce,
            "host": host_name(),
        }
        if span is not None:
            fields["span"] = float(span)
        bus.put(protocol.key(swarm, "fault", "request"), protocol.encode("inject", 0, 0, **fields))
        deadline = time.monotonic() + timeout
        while (remaining := deadline - time.monotonic()) > 0:
            ev = bus.next_event(remaining)
            if ev is None or ev.key != reply_key:
                continue
            try:
                reply = protocol.decode("injected", ev.payload)
            except protocol.ProtocolError as err:
                raise RemoteError(f"the simulator's reply is malformed ({err})") from err
            if not reply["ok"]:
                raise RemoteError(reply["text"], usage=True)
            return reply
    raise RemoteError(
        f"no simulator of swarm {swarm!r} answered within {timeout:g} s via "
        f"{', '.join(connect)} (is it running, and is the run not over?)"
    )


def signal_holders(action: str, pids: Mapping[str, Any]) -> list[tuple[int, int]]:
    """Send the action's signal to each robot's process; returns (robot, pid) pairs.

    ``pids`` maps robot id -> [pid, host] as the simulator saw them in the tokens; it
    has refused the request already if a host is not this one (``request`` says which
    host asks)."""
    targets: list[tuple[int, int]] = []
    for robot, holder in pids.items():
        # a pid of 0 or -1 would signal a whole group or every process: never trust it
        if not (
            robot.isdigit()
            and isinstance(holder, list)
            and len(holder) == 2
            and type(holder[0]) is int
            and holder[0] > 1
        ):
            raise RemoteError(f"the simulator's reply has a malformed holder for robot {robot}")
        targets.append((int(robot), holder[0]))
    done = []
    for rid, pid in targets:
        try:
            send(pid, action)
        except ProcessLookupError:
            continue
        done.append((rid, pid))
    return done


def spawn_agent(
    rid: int,
    connect: Sequence[str],
    swarm: str,
    log: Path | None,
    secure: SecureDir | None = None,
) -> int:
    """Start robot rid's agent process here, in its own session so that it outlives this
    command; it leaves by itself when the simulator stops. Returns its pid."""
    cmd = [sys.executable, "-m", "faults.agent", "--id", str(rid), "--swarm", swarm]
    for ep in connect:
        cmd += ["--connect", ep]
    if secure is not None:
        cmd += ["--secure", str(secure.root)]
    err: Any = subprocess.DEVNULL if log is None else open(log, "ab")  # noqa: SIM115
    env = {"ZENOH_RUNTIME": AGENT_RUNTIME, **os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        cmd,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=err,
        env=env,
        start_new_session=True,
    )
    return proc.pid
