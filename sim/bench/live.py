"""``drhcc bench live``: what serving the Foxglove channels live costs a run."""

from __future__ import annotations

from pathlib import Path

from sim.bench.common import fixed_steps, median_period, scratch, table
from sim.world.scenario import load_scenario


def watch(url: str) -> None:
    """A Foxglove WebSocket client on url (websockets, the dev extra's): subscribes to
    every channel it is told of and counts message frames until SIGTERM, then prints the
    count. ``bench_live`` runs it as a process of its own, as Foxglove would be."""
    import json
    import signal

    from websockets.sync.client import connect

    frames = 0

    def done(_signum: int, _frame: object) -> None:
        print(frames, flush=True)
        raise SystemExit(0)

    signal.signal(signal.SIGTERM, done)
    with connect(url, subprotocols=["foxglove.sdk.v1"], open_timeout=10) as ws:  # type: ignore[list-item]
        subscribed = 0
        while True:
            frame = ws.recv()
            if isinstance(frame, str):
                op = json.loads(frame)
                if op["op"] == "advertise":
                    subs = [
                        {"id": subscribed + i + 1, "channelId": ch["id"]}
                        for i, ch in enumerate(op["channels"])
                    ]
                    subscribed += len(subs)
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            else:
                frames += 1


def bench_live(quick: bool = False, out_root: Path | None = None) -> str:
    """paper-uniform-20 over Zenoh (20 agent processes) without and with ``--live`` and a
    Foxglove client (a process of its own) subscribed to every channel, alternately
    (twice each; once with --quick); steps/s is the median step rate of each run."""
    import importlib.util
    import subprocess
    import sys

    from sim.launch.launcher import Launch, run_zenoh
    from sim.node.config import SimConfig
    from sim.record.live import LiveView

    has_client = importlib.util.find_spec("websockets") is not None
    sc = fixed_steps(load_scenario("paper-uniform-20"), 30 if quick else 150)
    rows = []
    for rep in range(1 if quick else 2):
        with scratch("bench-live-", out_root) as out:
            plain = run_zenoh(SimConfig(sc), Launch(out / "plain"))
            frames = 0
            with LiveView("127.0.0.1", 0) as view:
                watcher = None
                if has_client:
                    code = f"from sim.bench.live import watch; watch({view.url!r})"
                    watcher = subprocess.Popen(
                        [sys.executable, "-c", code], stdout=subprocess.PIPE, text=True
                    )
                try:
                    live = run_zenoh(SimConfig(sc), Launch(out / "live", live=view))
                finally:
                    if watcher is not None:
                        watcher.terminate()
                        out_text, _ = watcher.communicate(timeout=30)
                        frames = int(out_text.strip() or 0)
        plain_rate, live_rate = 1.0 / median_period(plain), 1.0 / median_period(live)
        rows.append([rep + 1, plain_rate, live_rate, live_rate / plain_rate, frames])
    note = "" if has_client else " (websockets not installed: no client)"
    return (
        f"--live cost, {len(sc.ids)} robots, {len(plain.steps)} updates per run{note}:\n\n"
        + table(
            ["run", "plain steps/s", "--live steps/s", "live/plain", "frames to the client"],
            rows,
        )
    )
