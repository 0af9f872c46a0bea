"""Faults injected into a running swarm (``drhcc faults ACTION ... --swarm NAME``).

The caller sends a plan entry without a time on ``fault/request``; the simulator stamps
it with the sim time it takes effect (the next step, plus ``after`` [s]), checks it
against the robots it knows as it would check a plan, carries it out or hands it to the
agents, records it, and answers on ``fault/reply/<nonce>`` with the stamped entry. The
caller then does what only a process on the robots' host can do: send the signal, or
start the added robot's agent. Link faults stamped this way go into the table the
simulator publishes on ``sim/faults``, so they are as reproducible as a plan's.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

from faults.link import plan_to_table
from faults.plan import (
    SIGNAL_KINDS,
    FaultEvent,
    FaultPlanError,
    check_against,
    plan_from_table,
)

RUNTIME_PLAN = {"name": "runtime", "description": "faults injected at runtime", "seed": 0}


def stamp(
    entry: Mapping[str, Any],
    t_start: float,
    span: float | None,
    *,
    known: Sequence[int],
    duration: float,
    partition_in_force: bool,
    region_contains: Callable[[tuple[float, float]], bool] | None = None,
) -> tuple[FaultEvent, dict[str, Any]]:
    """The requested event at sim time ``t_start`` [s] (a window of ``span`` [s] if
    given), validated as a one-event plan against the robots ``known`` to the simulator.

    Returns the event and its plan-table entry; raises FaultPlanError naming the problem.
    """
    table = dict(entry)
    if "t" in table or "until" in table:
        raise FaultPlanError("request: t and until are stamped by the simulator (give after/span)")
    table["t"] = t_start
    if span is not None:
        if span <= 0:
            raise FaultPlanError(f"request: --for must be positive, got {span:g} s")
        table["until"] = t_start + span
    try:
        plan = plan_from_table({**RUNTIME_PLAN, "events": [table]}, "request")
        event = plan.events[0]
        if not 0.0 <= t_start < duration:
            raise FaultPlanError(f"events[0].t: the run ends at {duration:g} s")
        if event.kind == "heal" and not partition_in_force:
            raise FaultPlanError("events[0]: no partition is in force (nothing to heal)")
        if event.kind not in (*SIGNAL_KINDS, "heal"):  # these are checked against the swarm
            check_against(plan, ids=known, duration=duration, region_contains=region_contains)
    except FaultPlanError as err:  # name the option, not a plan file's event
        text = str(err).replace("events[0].", "").replace("events[0]", str(table.get("kind")))
        raise FaultPlanError(text) from None
    return event, plan_to_table(plan)["events"][0]


def with_event(table: Mapping[str, Any] | None, entry: Mapping[str, Any]) -> dict[str, Any]:
    """The link-fault table with one more event (a runtime plan if there was none)."""
    base: dict[str, Any] = dict(table) if table else dict(RUNTIME_PLAN)
    return {**base, "events": [*base.get("events", []), dict(entry)]}


def describe(entry: Mapping[str, Any]) -> str:
    """One line for the record: ``drop rate 0.2 on agent/** from all, 0.5-1.5 s``."""
    kind = entry["kind"]
    t = float(entry["t"])
    window = f"{t:g}-{float(entry['until']):g} s" if "until" in entry else f"from {t:g} s"
    if kind == "add":
        pos = entry.get("position")
        where = f" at ({pos[0]:.3g}, {pos[1]:.3g})" if pos is not None else ""
        return f"add robot {entry['id']}{where}"
    if kind == "partition":
        return f"partition {' | '.join(','.join(map(str, g)) for g in entry['groups'])}"
    if kind == "heal":
        return "heal"
    robots = ",".join(map(str, entry.get("robots", []))) or "all"
    if kind in SIGNAL_KINDS:
        return f"{kind} robots {robots}"
    if kind == "slow":
        return f"slow +{entry['extra']:g} s per step, robots {robots}, {window}"
    what = (
        f"mean {entry['mean']:g} s jitter {entry.get('jitter', 0):g} s"
        if kind == "delay"
        else f"rate {entry['rate']:g}"
    )
    to = ",".join(map(str, entry.get("to", []))) or "all"
    return f"{kind} {what} on {entry.get('keys', 'agent/**')} from {robots} to {to}, {window}"
