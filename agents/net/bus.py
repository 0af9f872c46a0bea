"""The one module that imports zenoh: sessions, a FIFO of incoming samples, tokens.

Settings follow docs/reliability.md: agents are clients of a router (the simulator's
embedded one or any zenohd), every session has a 1 s lease so a frozen or cut-off
process is noticed in about a second, multicast scouting is off (explicit endpoints
only), publications use DROP congestion control, and callbacks do no work but append
to a thread-safe queue that the main loop drains.
"""

from __future__ import annotations

import ctypes
import json
import os
import queue
import re
import socket
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import zenoh

from agents.net.tls import SecureDir, apply_tls, tls_endpoint

LEASE_MS = 1000
MIN_LEASE_MS, MAX_LEASE_MS = 100, 600_000  # below 100 ms a busy machine gives false alarms
KEEP_ALIVE = 4  # keep-alives per lease
TX_QUEUE_BATCHES = 16
WAIT_BEFORE_DROP_US = 500_000  # [us]
CONNECT_TRY_MS = 1000  # [ms] one try of a client that waits for its router
#: where ``drhcc sim`` listens and agents and tools connect unless told otherwise
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


class Event(NamedTuple):
    """One thing that arrived: a sample (``kind="put"``) or a liveliness change
    (``"alive"`` / ``"gone"``) on ``key``; ``recv_ns`` is the wall-clock receive time.
    (A named tuple: one is made on zenoh's thread for every sample, and a frozen
    dataclass costs several times as much to make.)"""

    kind: str
    key: str
    payload: bytes
    recv_ns: int


#: one worker thread per zenoh runtime in each agent: 20 processes share 2 cores, and
#: the default thread pools cost more in switching than they give (measured: 13 -> 18
#: steps/s at n = 20). A ZENOH_RUNTIME set by the user wins.
AGENT_RUNTIME = (
    "(app: (worker_threads: 1), acc: (worker_threads: 1), "
    "tx: (worker_threads: 1), rx: (worker_threads: 1), net: (worker_threads: 1))"
)


_KEPT: set[int] = set()  # the zenoh threads whose Python thread state is kept


def _keep_thread_state() -> None:
    """Keep the Python thread state of the zenoh thread that calls back now. Zenoh runs
    an inline callback on a thread of its own, and each call made a Python thread state
    for that thread and tore it down again (PyO3's with_gil on a thread Python did not
    start): about 20 us of a sample's 29 us of CPU, measured with one publisher and one
    subscriber on loopback; 9 us with the state kept. One PyGILState_Ensure, never
    released, keeps it for the thread's later calls (the session is closed before the
    interpreter ends, and with it the callbacks)."""
    tid = threading.get_ident()
    if tid not in _KEPT:
        _KEPT.add(tid)
        ctypes.pythonapi.PyGILState_Ensure()


def host_name() -> str:
    """This host's name as it can appear in a key chunk (no ``/ * $ ? #``)."""
    return re.sub(r"[^A-Za-z0-9._-]", "_", socket.gethostname())[:64] or "host"


def make_config(
    mode: str,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    lease_ms: int = LEASE_MS,
    connect_timeout_ms: int = -1,
    secure: SecureDir | None = None,
    identity: str = "",
    access: dict[str, Any] | None = None,
) -> zenoh.Config:
    """A zenoh.Config: mode "client", "peer" or "router"; endpoints like tcp/127.0.0.1:7447.

    ``secure``: every link is mutual TLS as ``identity`` of that secure directory
    (endpoints move to ``tls/``); ``access``: a router's access control (``sim.launch.access``).
    """
    if mode not in ("client", "peer", "router"):
        raise ValueError(f"zenoh mode must be client, peer or router, got {mode!r}")
    if secure is not None:
        connect = [tls_endpoint(ep) for ep in connect]
        listen = [tls_endpoint(ep) for ep in listen]
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false" if mode == "client" else "true")
    cfg.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    cfg.insert_json5("transport/link/tx/keep_alive", str(KEEP_ALIVE))
    # DROP congestion control, but not at a scheduling hiccup: a message lost is a wait
    # that only the step's close ends. With 20 processes on 2 cores the default (2
    # batches, 1 ms before dropping) shed lockstep messages in bursts, and 8 batches and
    # 10 ms still lost some at n = 1000 under load (a busy router reads late). A frozen
    # peer costs one wait: once a message to it has been dropped, zenoh marks its queue
    # congested and drops the next ones at once, until the queue drains or the peer's
    # lease runs out
    cfg.insert_json5("transport/link/tx/queue/size/data", str(TX_QUEUE_BATCHES))
    cfg.insert_json5(
        "transport/link/tx/queue/congestion_control/drop/wait_before_drop", str(WAIT_BEFORE_DROP_US)
    )
    if mode == "client":
        # agents retry forever at start-up (the router may come up after them);
        # one-shot tools pass a bound and fail with a clear error instead
        cfg.insert_json5("connect/timeout_ms", str(int(connect_timeout_ms)))
    if secure is not None:
        apply_tls(cfg, secure, identity, listen=bool(listen))
    if access is not None:
        cfg.insert_json5("access_control", json.dumps(access))
    return cfg


def open_client(
    connect: Sequence[str],
    *,
    lease_ms: int = LEASE_MS,
    secure: SecureDir | None = None,
    identity: str = "",
    inline_callbacks: bool = False,
    lossless: bool = False,
) -> Bus:
    """A client's Bus on ``connect`` (``make_config("client", ...)``), however long its
    router takes to come up: it tries ``CONNECT_TRY_MS`` at a time, and between tries this
    thread runs Python again, so a SIGTERM or Ctrl-C stops a process whose router is not
    up yet (a single unbounded ``zenoh.open`` waits in Rust, and the signal's handler with
    it, until a router answers). Errors other than an unreachable router are raised.
    ``lossless``: see ``Bus``."""
    while True:
        config = make_config(
            "client",
            connect=connect,
            lease_ms=lease_ms,
            connect_timeout_ms=CONNECT_TRY_MS,
            secure=secure,
            identity=identity,
        )
        try:
            return Bus(config, inline_callbacks, lossless)
        except zenoh.ZError as err:
            if "Unable to connect" not in str(err):
                raise


class Bus:
    """A zenoh session whose incoming samples and liveliness changes queue up in order.

    Use as a context manager: the session (and everything declared on it) is closed on
    exit, also on an exception.
    """

    def __init__(
        self, config: zenoh.Config, inline_callbacks: bool = False, lossless: bool = False
    ) -> None:
        """``inline_callbacks``: subscriber callbacks run on zenoh's own threads (they only
        queue the sample) instead of on a Python thread of their own each, which
        zenoh-python starts per callback by default: an agent that hears a hundred tiles
        would run a hundred threads (measured: 14 -> 21 steps/s at n = 20, 4 -> 6.7 at
        n = 100). The router's session keeps them off zenoh's threads, so that a callback
        waiting for the GIL never holds up the routing. ``lossless``: publications use
        BLOCK congestion control, never dropped, for a tool whose every sample counts (a
        replay); the swarm's processes use DROP, so that a frozen peer stalls nobody."""
        self.session = zenoh.open(config)
        self.inline_callbacks = inline_callbacks
        self._congestion = (
            zenoh.CongestionControl.BLOCK if lossless else zenoh.CongestionControl.DROP
        )
        self.events: queue.SimpleQueue[Event] = queue.SimpleQueue()
        self._declared: list[Any] = []
        self._publishers: dict[str, Any] = {}
        # <pid>-<nonce>-<host>: who holds a token, so faults can be signalled to it
        self.nonce = f"{os.getpid()}-{time.monotonic_ns() % 10**9}-{host_name()}"

    # -- receiving ---------------------------------------------------------------------

    def subscribe(self, key_expr: str, remote_only: bool = False) -> Any:
        """Queue every sample on key_expr as Event("put", ...); returns the subscriber
        (``undeclare`` it to stop, or let ``close`` do it). ``remote_only``: not the
        samples this session publishes itself."""
        events, inline = self.events, self.inline_callbacks

        def on_sample(sample: zenoh.Sample) -> None:
            if inline:
                _keep_thread_state()
            events.put(
                Event("put", str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())
            )

        origin = zenoh.Locality.REMOTE if remote_only else zenoh.Locality.ANY
        handler = zenoh.handlers.Callback(on_sample, indirect=not self.inline_callbacks)
        sub = self.session.declare_subscriber(key_expr, handler, allowed_origin=origin)
        self._declared.append(sub)
        return sub

    def undeclare(self, item: Any) -> None:
        """Undeclare one subscriber, queryable or token declared on this bus."""
        if item in self._declared:
            self._declared.remove(item)
        try:
            item.undeclare()
        except Exception:  # noqa: BLE001 - already gone with its session
            pass

    def answer(self, key_expr: str, replies: Callable[[str], list[tuple[str, bytes]]]) -> Any:
        """Answer queries on key_expr with ``replies(query key expression)``: (key, payload)
        pairs, called on zenoh's thread (it must only read). Returns the queryable."""

        def on_query(query: zenoh.Query) -> None:
            for key, payload in replies(str(query.key_expr)):
                query.reply(key, payload)

        queryable = self.session.declare_queryable(key_expr, on_query)
        self._declared.append(queryable)
        return queryable

    def query(self, selector: str, timeout: float) -> list[Event]:
        """Every reply to a query on selector from all matching queryables, as put events,
        waiting at most timeout [s] (replies that are errors are left out)."""
        return self.query_all([selector], timeout)

    def query_all(self, selectors: Sequence[str], timeout: float) -> list[Event]:
        """``query`` on each selector, all at once: the queries run side by side, so the
        wait is at most timeout [s] in all, not per selector."""
        pending = [
            self.session.get(
                selector,
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
                timeout=timeout,
            )
            for selector in selectors
        ]
        out = []
        for replies in pending:
            for reply in replies:
                if reply.ok is not None:
                    sample = reply.ok
                    key, payload = str(sample.key_expr), sample.payload.to_bytes()
                    out.append(Event("put", key, payload, time.time_ns()))
        return out

    def ask(self, selectors: Sequence[str], timeout: float, remote_only: bool = False) -> None:
        """``query_all`` without waiting: every reply joins the events as a put event
        when it comes (replies that are errors, such as the timeout after timeout [s],
        are left out). ``remote_only``: not asked of this session's own queryables."""
        events, inline = self.events, self.inline_callbacks

        def on_reply(reply: zenoh.Reply) -> None:
            if inline:
                _keep_thread_state()
            if reply.ok is not None:
                sample = reply.ok
                events.put(
                    Event("put", str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())
                )

        destination = zenoh.Locality.REMOTE if remote_only else zenoh.Locality.ANY
        for selector in selectors:
            self.session.get(
                selector,
                zenoh.handlers.Callback(on_reply, indirect=not self.inline_callbacks),
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
                timeout=timeout,
                allowed_destination=destination,
            )

    def watch_liveliness(self, key_expr: str) -> None:
        """Queue Event("alive"/"gone", key) for tokens on key_expr, current ones first."""
        events = self.events

        def on_token(sample: zenoh.Sample) -> None:
            kind = "alive" if sample.kind == zenoh.SampleKind.PUT else "gone"
            events.put(Event(kind, str(sample.key_expr), b"", time.time_ns()))

        self._declared.append(
            self.session.liveliness().declare_subscriber(key_expr, on_token, history=True)
        )

    def next_event(self, timeout: float | None) -> Event | None:
        """The next event, waiting at most timeout [s] (None: forever); None on timeout."""
        try:
            return (
                self.events.get(timeout=timeout)
                if timeout is None or timeout > 0
                else self.events.get_nowait()
            )
        except queue.Empty:
            return None

    def alive_tokens(self, key_expr: str, timeout: float = 2.0) -> list[str]:
        """Keys of the liveliness tokens alive now (a query, not the event stream)."""
        replies = self.session.liveliness().get(key_expr, timeout=timeout)
        return [str(r.ok.key_expr) for r in replies if r.ok is not None]

    # -- sending -----------------------------------------------------------------------

    def put(self, key: str, payload: bytes) -> None:
        """Publish bytes on key (declared publisher; DROP congestion control unless the
        bus is ``lossless``)."""
        self._publisher(key).put(payload)

    def heard_of_subscriber(self, key: str, timeout: float) -> bool:
        """Wait up to ``timeout`` [s] until this session knows of a subscriber matching
        ``key``: a publisher drops what it puts before it has heard of one (a client
        learns of the router's subscriptions just after it connects)."""
        pub = self._publisher(key)
        until = time.monotonic() + timeout
        while not pub.matching_status.matching:
            if time.monotonic() >= until:
                return False
            time.sleep(0.01)
        return True

    def _publisher(self, key: str) -> Any:
        pub = self._publishers.get(key)
        if pub is None:
            pub = self.session.declare_publisher(key, congestion_control=self._congestion)
            self._publishers[key] = pub
            self._declared.append(pub)
        return pub

    def token(self, key: str) -> Any:
        """Declare a liveliness token; undeclare it (or close the bus) to depart."""
        tok = self.session.liveliness().declare_token(key)
        self._declared.append(tok)
        return tok

    def serve(self, key: str, payload: bytes | Callable[[], bytes]) -> None:
        """Answer every query on key with the payload (the scenario, for agents), or with
        what ``payload()`` returns at the time of the query."""

        def on_query(query: zenoh.Query) -> None:
            query.reply(key, payload() if callable(payload) else payload)

        self._declared.append(self.session.declare_queryable(key, on_query))

    def fetch(self, key: str, timeout: float) -> bytes | None:
        """The first reply's payload to a query on key, or None within timeout [s]."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            remaining = max(deadline - time.monotonic(), 0.05)
            for reply in self.session.get(key, timeout=min(remaining, 1.0)):
                if reply.ok is not None:
                    return bytes(reply.ok.payload.to_bytes())
        return None

    # -- lifetime ----------------------------------------------------------------------

    def close(self) -> None:
        """Undeclare everything and close the session (idempotent)."""
        for item in reversed(self._declared):
            try:
                item.undeclare()
            except Exception:  # noqa: BLE001 - already gone with its session
                pass
        self._declared.clear()
        self._publishers.clear()
        if not self.session.is_closed():
            self.session.close()

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
