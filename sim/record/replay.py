"""Replay: rebuild a run from its ``run.mcap`` alone, describe it, re-publish it.

docs/architecture.md, "Recording" and "Replay". Works on recordings of both transports:

- ``local`` runs (sim/outputs.write_mcap): the world channels and the Foxglove scene;
- ``zenoh`` runs: the same world channels (their metrics also carry ``missed`` and
  ``dropped``) plus every raw sample seen on the network, under its own key.

The run is rebuilt from the world channels ``drhcc/<swarm>/world/<kind>`` only; raw
samples are counted (and re-published by :func:`republish`), never interpreted. The
scenario comes from the ``scenario`` metadata record (its TOML table as JSON), so no
scenario file is needed.

A truncated recording (writer killed) replays as the prefix of complete updates it
holds: an update missing one of its channels at the cut is dropped. The cells are
recorded with the scene (``--scene-hz``: the first and the final update, and some in
between); the other updates replay with empty cells. The figures draw the cells of the
first and the last update (none for a truncated file's last if it had none).

What the replayed summary.json (sim/record/outputs.summary_dict) rebuilds, from what:

- the scenario, region, density, params, residual_tol: the ``scenario`` metadata;
- ``controller``: the ``run`` metadata;
- ``t``, ``residual``, ``J``, ``H_star`` (and its rises), ``steps``, ``sim_time``,
  ``final_*``, ``initial_positions``, ``final_positions``, ``ids`` (the robots in the
  world at the last update), ``converged``, ``fallbacks``, ``missed`` (the ``missed``
  ids of each update's metrics, counted), ``inexact_centroids``, ``inexact_steps`` and
  ``exact`` (each update's ``stale`` and ``inexact`` metrics, with ``missed`` and
  ``stale_waits``): the world channels, exactly;
- ``left_region``: the recorded positions and plans of each update integrated again
  (sim.world.lockstep.integrate, the run's own dynamics on the same numbers), exactly;
- ``dropped``: the last complete update's metrics (the simulator records its running
  totals, ``agents`` included);
- ``removed``, ``added``, ``events``: the ``world/events`` channel (zenoh runs);
- ``stale_waits`` and ``link_faults``: the raw ``agent/<id>/plan`` samples, taken as
  the simulator took them (each robot's last valid plan in log-time order: its
  ``stale`` count and its link-fault decision counts ``faults``, summed over the
  robots). Zero and empty for a local run, which has neither.

Not rebuilt: ``wall_time``. The recording holds each update's compute time ``wall``
but not the run's wall time (which also covers recording, fault injection and the
waits between updates), so the replay reports the sum of the updates' ``wall``. Nor
are the per-update ``timings`` recorded (they are not in the summary).
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agents.net import protocol
from agents.net.tls import SIM, SecureDir
from agents.node.args import format_ids
from sim.record.outputs import LOCAL_SWARM, SCHEMA_VERSION, write_report
from sim.record.recording import RecordedMessage, read_messages, read_metadata
from sim.world.lockstep import Lockstep, covered, max_updates
from sim.world.records import NOT_APPLICABLE, RunResult, RxMeter, StepRecord
from sim.world.scenario import Scenario, ScenarioError, scenario_from_table

__all__ = [
    "WORLD_KINDS",
    "RecordingInfo",
    "load_recording",
    "replay",
    "inspect_text",
    "republish",
]

_log = logging.getLogger(__name__)

REQUIRED_KINDS = ("positions", "centroids", "neighbours", "metrics")
"""World channels every update has."""
WORLD_KINDS = ("positions", "centroids", "cells", "neighbours", "plans", "metrics")
"""Every world channel, in the order a run writes them. ``plans`` is absent from an
update after which nothing was planned (the last update of a run); ``cells`` from the
updates between the scene's (``--scene-hz``; the first and the final update have them),
whose rebuilt cells are empty."""


@dataclass(frozen=True)
class RecordingInfo:
    """What a recording holds, as read (see :func:`inspect_text`).

    :param path: the file.
    :param complete: the file has its summary and footer and every chunk reads; False
        for a truncated or damaged file, whose messages are a prefix.
    :param channels: message count per topic, every topic of the file.
    :param robots: robot ids seen in the world channels, in order of first appearance.
    :param time_span: (first, last) sim time of the complete updates [s].
    :param updates: number of complete updates (``len(result.steps)``).
    :param dropped_updates: updates with some world channel missing, left out.
    :param dropped: network samples dropped by the simulator per reason, the last
        update's running totals (zenoh runs; empty for local ones).
    :param missed: plans that missed their deadline, summed over the metrics.
    :param swarm: the swarm name of the world channels.
    :param transport: ``"local"`` or ``"zenoh"`` (from the metadata).
    :param raw_samples: messages that are neither world nor Foxglove channels (the
        network samples of a zenoh run).
    :param metadata: every metadata record of the file.
    """

    path: Path
    complete: bool
    channels: dict[str, int]
    robots: list[int]
    time_span: tuple[float, float]
    updates: int
    dropped_updates: int
    dropped: dict[str, int]
    missed: int
    swarm: str
    transport: str
    raw_samples: int
    metadata: dict[str, dict[str, str]] = field(repr=False)

    @property
    def dropped_total(self) -> int:
        """All dropped samples, every reason."""
        return sum(self.dropped.values())


# -- loading ---------------------------------------------------------------------------


def _is_raw(topic: str) -> bool:
    """A network sample's topic: neither a world nor a Foxglove channel."""
    return "/world/" not in topic and "/foxglove/" not in topic


def _world_kind(topic: str, swarm: str) -> str | None:
    prefix = f"drhcc/{swarm}/world/"
    return topic[len(prefix) :] if topic.startswith(prefix) else None


def _swarm(metadata: dict[str, dict[str, str]], messages: list[RecordedMessage]) -> str:
    """The swarm of the world channels: the metadata's, else from the topics."""
    swarm = metadata.get("run", {}).get("swarm")
    if swarm:
        return swarm
    for m in messages:
        parts = m.topic.split("/")
        if len(parts) == 4 and parts[0] == "drhcc" and parts[2] == "world":
            return parts[1]
    return LOCAL_SWARM


def _scenario(metadata: dict[str, dict[str, str]], path: Path) -> Scenario:
    meta = metadata.get("scenario")
    if not meta or "table" not in meta:
        raise ValueError(
            f"{path}: no 'scenario' metadata with a 'table' (not a drhcc recording, or "
            "cut before its first flush)"
        )
    try:
        table = json.loads(meta["table"])
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: scenario metadata is not JSON ({exc})") from None
    try:
        return scenario_from_table(table, meta.get("source", meta.get("name", "recording")))
    except ScenarioError as exc:
        raise ValueError(f"{path}: the recorded scenario does not validate: {exc}") from None


def _floats(value: Any, shape: tuple[int, ...]) -> np.ndarray:
    """A float array; ``None`` entries (unknown) become NaN."""
    if value is None:
        return np.full(shape, np.nan)
    a = np.array(value, dtype=float)
    return a.reshape(shape) if a.size == math.prod(shape) else a


def _opt_float(value: Any) -> float | None:
    return None if value is None else float(value)


def _step(k: int, parts: dict[str, dict[str, Any]]) -> StepRecord:
    """A StepRecord from one update's decoded world messages, one row per robot that
    was in the world at that update (in the recorded order), as the run itself had."""
    ids = [int(i) for i in parts["positions"]["ids"]]
    n = len(ids)
    metrics = parts["metrics"]

    def rows(kind: str) -> dict[int, Any]:
        msg = parts[kind]
        return dict(zip((int(i) for i in msg["ids"]), msg[kind], strict=True))

    pos, cen, nbr = rows("positions"), rows("centroids"), rows("neighbours")
    cel = rows("cells") if "cells" in parts else {}
    positions = np.full((n, 2), np.nan)
    centroids = np.full((n, 2), np.nan)
    for row, rid in enumerate(ids):
        if rid in pos:
            positions[row] = _floats(pos[rid], (2,))
        if rid in cen:
            centroids[row] = _floats(cen[rid], (2,))
    plans = None
    if "plans" in parts:
        pl = rows("plans")
        horizon = max((len(p) for p in pl.values() if p is not None), default=0)
        plans = np.full((n, horizon, 2), np.nan)
        for row, rid in enumerate(ids):
            if pl.get(rid) is not None:
                plans[row] = _floats(pl[rid], (horizon, 2))
    t = float(parts["positions"]["t"])
    return StepRecord(
        k=k,
        t=t,
        positions=positions,
        centroids=centroids,
        cells=[np.array(cel.get(rid) or [], dtype=float).reshape(-1, 2) for rid in ids],
        neighbours=[tuple(int(j) for j in nbr.get(rid) or ()) for rid in ids],
        residual=float(metrics["residual"]),
        J=float(metrics["J"]),
        H_star=_opt_float(metrics.get("H_star")),
        plans=plans,
        fallbacks=int(metrics.get("fallbacks", 0)),
        wall=float(metrics.get("wall", 0.0)),
        missed=[int(i) for i in metrics.get("missed") or ()],
        ids=ids,
        stale=int(metrics.get("stale", 0)),
        inexact=[int(i) for i in metrics.get("inexact") or ()],
    )


def _is_final(parts: dict[str, dict[str, Any]], scenario: Scenario) -> bool:
    """True if nothing is planned after this update: marked final by the writer (also a
    run ended early: Ctrl-C of a held run, a wall-time limit), or, in a recording from
    before that mark, converged or out of time."""
    if parts["metrics"].get("final") is True:
        return True
    ids = parts["positions"].get("ids") or ()
    residual = float(parts["metrics"]["residual"])
    return int(parts["metrics"]["k"]) >= max_updates(scenario) or covered(scenario, ids, residual)


def load_recording(path: Path) -> tuple[RunResult, RecordingInfo]:
    """Rebuild the run of a recording, and describe the recording.

    The :class:`RunResult` has the scenario of the metadata, one :class:`StepRecord`
    per complete update (sorted by ``k``; ``timings`` are not recorded and stay
    empty), and totals recomputed from those updates by the run's own sums
    (``Lockstep.replayed``, ``Lockstep.result``):

    - ``converged``: final residual < ``residual_tol * diam(S)``, with robots in the
      world (an empty world covers nothing);
    - ``wall_time``: the sum of the updates' compute times ``wall`` [s] (the run's own
      wall time is not recorded);
    - ``fallbacks``: the sum of the updates' fallbacks;
    - ``missed``: the robots of the updates' ``missed`` lists, counted;
    - ``left_region``: robot positions outside S after every dt step, each update's
      recorded positions integrated again with its recorded plans (as the run did);
    - ``dropped``: the last update's running totals;
    - ``removed``, ``added``, ``events``: from ``world/events``;
    - ``stale``, ``link``: from the raw plan samples (:func:`_agent_reports`) recorded
      up to the last update.

    An update is complete when it has positions, centroids, neighbours and metrics
    (cells are recorded at the scene's rate only), and plans too unless it is a final
    update (converged or out of time) or the recording has no plans at all. In a
    complete file every update is; in a truncated one the update at the cut usually is
    not and is dropped.

    :raises ValueError: not an MCAP file, no scenario metadata, no complete update.
    """
    path = Path(path)
    messages, complete = read_messages(path)
    metadata = read_metadata(path)
    run_meta = metadata.get("run", {})
    _warn_if_newer(path, run_meta.get("schema_version"))
    scenario = _scenario(metadata, path)
    swarm = _swarm(metadata, messages)
    by_k = _world_updates(messages, swarm)
    kept = _complete_updates(by_k, scenario)
    if not kept:
        raise ValueError(
            f"{path}: no complete update in the recording "
            f"({len(messages)} messages, {'complete' if complete else 'truncated'} file)"
        )
    ids = _robots_in_order(kept)
    steps = [_step(k, parts) for k, parts in kept]
    result = _rebuilt_run(scenario, steps, ids, kept[-1][1]["metrics"], messages, swarm)
    result.controller = run_meta.get("controller") or scenario.params.kind

    channels = Counter(m.topic for m in messages)
    info = RecordingInfo(
        path=path,
        complete=complete,
        channels=dict(sorted(channels.items())),
        robots=list(ids),
        time_span=(steps[0].t, steps[-1].t),
        updates=len(steps),
        dropped_updates=len(by_k) - len(kept),
        dropped=dict(sorted(result.dropped.items())),
        missed=result.missed,
        swarm=swarm,
        transport=run_meta.get("transport", "local"),
        raw_samples=sum(n for topic, n in channels.items() if _is_raw(topic)),
        metadata=metadata,
    )
    return result, info


def _warn_if_newer(path: Path, version: str | None) -> None:
    """Log a warning if the recording's schema ``version`` is newer than this reader's."""
    if version is not None and version.isdigit() and int(version) > SCHEMA_VERSION:
        _log.warning(
            "%s: schema version %s is newer than this reader's %d; reading anyway",
            path,
            version,
            SCHEMA_VERSION,
        )


def _world_updates(
    messages: list[RecordedMessage], swarm: str
) -> dict[int, dict[str, dict[str, Any]]]:
    """The decoded world messages of each update: ``{k: {kind: payload}}``, the last
    message of a kind winning; other channels are left out."""
    by_k: dict[int, dict[str, dict[str, Any]]] = {}
    for m in messages:
        kind = _world_kind(m.topic, swarm)
        if kind not in WORLD_KINDS:
            continue
        payload = m.decode()
        by_k.setdefault(int(payload["k"]), {})[kind] = payload
    return by_k


def _complete_updates(
    by_k: dict[int, dict[str, dict[str, Any]]], scenario: Scenario
) -> list[tuple[int, dict[str, dict[str, Any]]]]:
    """The complete updates, by ``k`` (see :func:`load_recording`): every required
    channel, and plans unless final or the recording has none."""
    with_plans = any("plans" in parts for parts in by_k.values())
    kept: list[tuple[int, dict[str, dict[str, Any]]]] = []
    for k in sorted(by_k):
        parts = by_k[k]
        if any(kind not in parts for kind in REQUIRED_KINDS):
            continue
        if with_plans and "plans" not in parts and not _is_final(parts, scenario):
            continue
        kept.append((k, parts))
    return kept


def _robots_in_order(kept: list[tuple[int, dict[str, dict[str, Any]]]]) -> list[int]:
    """Every robot id of the updates' positions, once, in order of first appearance."""
    ids: list[int] = []
    seen: set[int] = set()
    for _, parts in kept:
        for rid in parts["positions"]["ids"]:
            if int(rid) not in seen:
                seen.add(int(rid))
                ids.append(int(rid))
    return ids


def _rebuilt_run(
    scenario: Scenario,
    steps: list[StepRecord],
    ids: list[int],
    last_metrics: dict[str, Any],
    messages: list[RecordedMessage],
    swarm: str,
) -> RunResult:
    """The run of the complete updates ``steps`` (see :func:`load_recording`), its
    totals summed by the run's own code (``Lockstep``); ``ids`` are every robot seen,
    ``last_metrics`` the last update's metrics (its running totals ``dropped``)."""
    events, removed, added = _world_events(messages, swarm)
    # the simulator records running totals: the last update's are the run's
    dropped = {str(r): int(n) for r, n in (last_metrics.get("dropped") or {}).items()}
    stale, link, rx = _agent_reports(messages, swarm, scenario, round(steps[-1].t * 1e9))
    clock, measured = _clock(messages, swarm)
    lock = Lockstep(scenario)  # the run's sums, through the run's own code
    lock.moves_per_step = 1 if clock == "realtime" else None
    for step in steps:
        lock.replayed(step)
    return lock.result(
        [int(i) for i in steps[-1].ids] or ids,
        wall_time=float(sum(s.wall for s in steps)),
        dropped=dropped,
        stale=stale,
        removed=removed,
        added=added,
        events=events,
        link=link,
        received_per_robot_step=rx.per_robot_step(),
        clock=clock,
        realtime=measured,
    )


# -- replay and inspect ------------------------------------------------------------------


def replay(path: Path, out_dir: Path) -> dict[str, Path]:
    """Write the run's summary.json and figures again, from the recording alone.

    The same files as the run wrote (sim/record/outputs.write_report), not the
    recording. Every summary field is the run's except ``wall_time``, which is not
    recorded (the sum of the updates' compute times here; see the module docstring).

    :returns: ``{"summary": ..., "start": ..., "final": ..., "trajectories": ...,
        "metrics": ...}`` paths.
    """
    result, _ = load_recording(path)
    return write_report(result, Path(out_dir))


def inspect_text(path: Path) -> str:
    """A few lines about a recording: state, scenario, robots, time span, channels."""
    result, info = load_recording(path)
    sc = result.scenario
    state = "complete" if info.complete else "truncated (a prefix was read)"
    t0, t1 = info.time_span
    dropped = ", ".join(f"{k} {v}" for k, v in info.dropped.items()) or "none"
    lines = [
        f"file        {info.path}",
        f"state       {state}",
        f"scenario    {sc.name} (source {sc.source})",
        f"controller  {result.controller}, transport {info.transport}, swarm {info.swarm}",
        f"robots      {len(info.robots)}: {format_ids(info.robots, ', ')}",
        f"time span   {t0:.3f} .. {t1:.3f} s ({info.updates} complete updates"
        + (f", {info.dropped_updates} incomplete left out)" if info.dropped_updates else ")"),
        f"dropped     {info.dropped_total} samples ({dropped})",
        f"missed      {info.missed} plans past their deadline",
        f"stale waits {result.stale}",
        f"exact       {_exactness(result)}",
        f"raw samples {info.raw_samples}",
        "channels (a * stands for a robot id):",
    ]
    groups = _channel_groups(info.channels)
    width = max((len(t) for t in groups), default=0)
    for pattern, (count, keys) in groups.items():
        note = f"  ({keys} keys)" if keys > 1 else ""
        lines.append(f"  {pattern:<{width}}  {count:>7}{note}")
    return "\n".join(lines)


def _exactness(result: RunResult) -> str:
    """``yes``, ``n/a`` for a real-time run, or ``no`` with the updates it touched and
    the counts that decided it."""
    if result.exact is None:
        return NOT_APPLICABLE
    if result.exact:
        return "yes (every update as in one process)"
    return (
        f"no: {result.inexact_steps} of {len(result.steps)} updates planned on data that was "
        f"not exact ({result.stale} stale waits, {result.missed} missed plans, "
        f"{result.inexact} centroids not the agents' exact ones)"
    )


def _channel_groups(channels: dict[str, int]) -> dict[str, tuple[int, int]]:
    """Message count and number of topics per topic pattern, numeric segments as ``*``.

    World and Foxglove channels have no numeric segment and stay one line each; the
    per-robot network keys of a zenoh run (``agent/3/plan``) fold into one line each.
    """
    groups: dict[str, tuple[int, int]] = {}
    for topic, count in channels.items():
        pattern = "/".join("*" if part.isdigit() else part for part in topic.split("/"))
        total, keys = groups.get(pattern, (0, 0))
        groups[pattern] = (total + count, keys + 1)
    return dict(sorted(groups.items()))


# -- republish ---------------------------------------------------------------------------


#: [s] at most, how long a republish waits to hear of a subscriber before its first sample
ROUTE_WAIT = 2.0


def republish(
    path: Path, swarm_connect: list[str], speed: float = 1.0, secure: SecureDir | None = None
) -> int:
    """Publish every recorded network sample again on Zenoh, paced like the recording.

    Raw samples only (topics outside ``/world/``, ``/foxglove/`` and ``/fault/``: a
    fault request republished would be injected again), each on its own
    key with its recorded bytes, in log-time order; sample i goes out
    ``(log_time_i - log_time_0) / speed`` after the first. A truncated file
    re-publishes its prefix.

    :param swarm_connect: Zenoh endpoints to connect to as a client, e.g.
        ``["tcp/127.0.0.1:7447"]``.
    :param speed: playback speed, > 0 (1 = real time, 10 = ten times faster).
    :param secure: connect with mutual TLS as the simulator's identity (it speaks for the
        world, and a recording is the world's).
    :returns: the number of samples published.
    """
    if not (math.isfinite(speed) and speed > 0.0):
        raise ValueError(f"speed must be finite and > 0, got {speed}")
    messages, _ = read_messages(Path(path))
    # stable: a truncated file is in file order, equal log times keep it
    # fault requests and replies are not republished: that would inject the faults again
    wanted = (m for m in messages if _is_raw(m.topic) and "/fault/" not in m.topic)
    samples = sorted(wanted, key=lambda m: m.log_time_ns)
    if not samples:
        _log.info("%s: no network samples to re-publish", path)
        return 0
    from agents.net.bus import open_client  # the only module importing zenoh

    # lossless: a replay sheds no sample to a router that reads late (the swarm's DROP
    # would, after WAIT_BEFORE_DROP); and the first goes out once a subscriber is known
    bus = open_client(list(swarm_connect), secure=secure, identity=SIM, lossless=True)
    try:
        bus.heard_of_subscriber(samples[0].topic, ROUTE_WAIT)
        start = time.monotonic()
        t0 = samples[0].log_time_ns
        for sample in samples:
            due = start + (sample.log_time_ns - t0) / 1e9 / speed
            wait = due - time.monotonic()
            if wait > 0.0:
                time.sleep(wait)  # pacing: hold each sample until its due time
            bus.put(sample.topic, sample.data)
    finally:
        bus.close()
    return len(samples)


def _agent_reports(
    messages: list[RecordedMessage], swarm: str, scenario: Scenario, until_ns: int
) -> tuple[int, dict[str, int], RxMeter]:
    """The agents' stale waits, link-fault decision counts and receive counters, as the
    simulator summed them: each robot's last valid plan sample (recorded up to sim time
    ``until_ns``) gives its ``stale`` and, if it has them, its ``faults`` counts; every
    valid plan its ``rx`` counters."""
    rx = RxMeter()
    stale: dict[int, int] = {}
    link: dict[int, dict[str, int]] = {}
    for m in messages:
        if not _is_raw(m.topic) or m.publish_time_ns > until_ns:
            continue
        try:
            parsed = protocol.parse_key(swarm, m.topic)
        except protocol.ProtocolError:
            continue
        if parsed is None or parsed[0] != "plan" or parsed[1] is None:
            continue
        try:
            plans = protocol.decode_batch("plan", m.data, parsed[1])
        except (protocol.ProtocolError, ValueError):
            continue  # dropped by the simulator too
        for msg in plans:
            if len(msg["u"]) != scenario.params.horizon:
                continue  # refused by the simulator (schema)
            rid = msg["id"]
            stale[rid] = int(msg.get("stale", 0))
            if "rx" in msg:
                rx.note(rid, msg["k"], msg["rx"], msg.get("rx_bytes", 0.0))
            if "faults" in msg:
                link[rid] = {str(kind): int(n) for kind, n in msg["faults"].items()}
    totals: dict[str, int] = {}
    for counts in link.values():
        for kind, n in counts.items():
            totals[kind] = totals.get(kind, 0) + n
    return sum(stale.values()), dict(sorted(totals.items())), rx


def _clock(messages: list[RecordedMessage], swarm: str) -> tuple[str, dict[str, Any]]:
    """How the run's time ran, from its ``world/clock`` (lockstep when there is none: a
    recording from before the clock was written, or of an in-process run)."""
    topic = f"drhcc/{swarm}/world/clock"
    last = next((m.decode() for m in reversed(messages) if m.topic == topic), None)
    if last is None:
        return "lockstep", {}
    fields = {k: v for k, v in last.items() if k not in ("v", "t", "clock")}
    return str(last["clock"]), fields


def _world_events(
    messages: list[RecordedMessage], swarm: str
) -> tuple[list[tuple[float, str]], list[dict[str, Any]], list[dict[str, Any]]]:
    """Fault markers, removals and arrivals from the ``world/events`` channel."""
    events: list[tuple[float, str]] = []
    removed: list[dict[str, Any]] = []
    added: list[dict[str, Any]] = []
    topic = f"drhcc/{swarm}/world/events"
    for m in messages:
        if m.topic != topic:
            continue
        ev = m.decode()
        if ev.get("marker", True):
            events.append((float(ev["t"]), str(ev["text"])))
        entry = {"id": ev.get("id"), "t": ev.get("t"), "cause": ev.get("cause")}
        if ev.get("kind") == "removed":
            removed.append(entry)
        elif ev.get("kind") == "added":
            added.append(entry)
    return events, removed, added


Decision = tuple[int, str, str, int]  # (receiving robot, kind, key under the swarm, step k)


def link_decisions(path: Path) -> set[Decision]:
    """Every link-fault decision the agents of a recorded run reported on their plans
    (``fault_log``): which sample (key, step k) met which fault (drop, corrupt, delay,
    duplicate, reorder, partition) on the way to which robot's process. A process that
    hosts several robots reports its decisions on whichever robot plans next."""
    messages, _ = read_messages(Path(path))
    swarm = _swarm(read_metadata(Path(path)), messages)
    out: set[Decision] = set()
    for m in messages:
        parts = m.topic.split("/")
        if len(parts) != 5 or parts[:3] != ["drhcc", swarm, "agent"] or parts[4] != "plan":
            continue
        try:
            plans = protocol.decode_batch("plan", m.data, int(parts[3]))
        except (protocol.ProtocolError, ValueError):
            continue  # a garbled plan was dropped in the run too
        for msg in plans:
            for kind, key, k in msg.get("fault_log", ()):
                out.add((msg["id"], kind, key, k))
    return out
