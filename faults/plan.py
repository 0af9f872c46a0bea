"""Fault plans: timed process, link and compute faults for a run.

A plan is a bundled name (``drhcc faults plans`` lists them; the files live in
``faults/plans/<name>.toml``) or the path of a ``.toml`` file, given with
``drhcc run SCENARIO --faults PLAN``. A scenario file may also carry a plan as its
``[faults]`` table, in the same format (``plan_from_scenario_table``). Every key is
checked before the run starts: a wrong key, type or value is refused with a one-line
``FaultPlanError`` that names the event and key and says how to fix it. What depends on
the scenario (robot ids, the run's duration, the region) is checked by ``check_against``.

Format (times in [s] of sim time, positions in [m])::

    name = "kill-5"                # optional, defaults to the file's stem
    description = "5 robots killed one at a time, 0.3 s apart"   # optional, one line
    seed = 7                       # optional (default 0): link faults' random source

    [[events]]
    t = 0.3                        # [s] sim time the event fires, finite, >= 0
    kind = "kill"
    robots = [3]                   # who (non-empty)

    [[events]]
    t = 0.5
    kind = "drop"
    rate = 0.2                     # [0, 1]
    until = 2.0                    # optional end of the window [s] (> t); default: end of run
    keys = "agent/*/*"             # optional key pattern under drhcc/<swarm>/
                                   #   (default "agent/**": all agent traffic)
    robots = []                    # optional: only traffic sent by these robots (empty: all)
    to = [5, 6]                    # optional: only traffic received by these (empty: all)

    [[events]]
    t = 0.2
    kind = "add"
    id = 20                        # the new robot's id (not used before)
    position = [0.5, 0.5]          # optional; omitted = a random free position at run time

    [[events]]
    t = 0.4
    kind = "partition"
    groups = [[0, 1, 2], [3, 4, 5]]

Event kinds and the keys each takes (besides ``t`` and ``kind``; required ones first):

| kind        | keys                                   | what                                     |
|-------------|----------------------------------------|------------------------------------------|
| ``kill``    | robots                                 | SIGKILL the robots' agent processes      |
| ``terminate`` | robots                               | SIGTERM: a graceful departure            |
| ``pause``   | robots                                 | SIGSTOP                                  |
| ``resume``  | robots                                 | SIGCONT (each robot must be paused)      |
| ``add``     | id, position                           | start a new agent process for robot id   |
| ``drop``    | rate; until, keys, robots, to          | each message lost with probability rate  |
| ``delay``   | mean; jitter, until, keys, robots, to  | each message delivered after             |
|             |                                        | max(0, mean + U(-jitter, jitter)) [s]    |
| ``duplicate`` | rate; until, keys, robots, to        | each message delivered twice w.p. rate   |
| ``reorder`` | rate; until, keys, robots, to          | w.p. rate a message is held back and     |
|             |                                        | delivered after the next one on its key  |
| ``corrupt`` | rate; until, keys, robots, to          | w.p. rate the payload's bytes are garbled|
| ``partition`` | groups                               | robots in different groups cannot hear   |
|             |                                        | each other (both directions)             |
| ``heal``    | (none)                                 | ends the partition                       |
| ``slow``    | extra; until, robots                   | each step of the robots' agents takes    |
|             |                                        | ``extra`` [s] longer (empty robots: all) |

Semantics: a link or compute fault is active for ``t <= sim time < until`` (to the end of
the run without ``until``); faults that overlap act independently, in plan order. Link
faults draw from one random source seeded with ``seed``, so the same plan and seed give
the same run. ``robots`` of a link fault selects messages by their sender, ``to`` by
their receiver (the process hosting one of those robots); an empty list means all. So
``robots = [3], to = [5]`` is the link from robot 3 to robot 5, one way. ``jitter``
defaults to 0. A robot in no partition group is not cut off from anyone; a later
``partition`` replaces the current one; ``heal`` ends only the partition, not other
link faults. Events are ordered by ``t``; events with the same ``t``
keep the file's order.

Rules: integers are accepted where a number is expected, booleans never; ``seed``,
``id`` and robot ids must be non-negative integers. ``rate`` lies in [0, 1]; ``mean``,
``jitter`` and ``extra`` are finite and >= 0; ``until`` is finite and > ``t``. A robot is
listed at most once per event, partition groups are non-empty and disjoint (at least
two), and two ``add`` events never use the same id. ``keys`` is a Zenoh key expression
relative to ``drhcc/<swarm>/`` (non-empty chunks, ``*`` and ``**`` wildcards).

``check_against`` replays the plan against a scenario: every ``t`` lies in
``[0, duration)`` and every ``until`` is <= duration; robot ids are known at that time
(the scenario's ids plus those added by earlier ``add`` events); a killed or terminated
robot is not targeted again by a process event; ``add`` uses an id never used before
and a position inside the region; ``pause`` needs a running robot, ``resume`` a paused
one; ``heal`` needs an earlier ``partition``; partition groups name known robots only.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

from agents.errors import DrhccError
from agents.tomlfiles import bundled_descriptions, load_toml
from agents.values import is_int as _is_int
from agents.values import number, one_line, pair
from agents.values import type_name as _type

_WINDOW = ("until", "keys", "robots", "to")
#: every event kind, once: (the keys it requires, the keys it may take) besides t and kind
_KINDS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "kill": (("robots",), ()),
    "terminate": (("robots",), ()),
    "pause": (("robots",), ()),
    "resume": (("robots",), ()),
    "add": (("id",), ("position",)),
    "drop": (("rate",), _WINDOW),
    "delay": (("mean",), ("jitter", *_WINDOW)),
    "duplicate": (("rate",), _WINDOW),
    "reorder": (("rate",), _WINDOW),
    "corrupt": (("rate",), _WINDOW),
    "partition": (("groups",), ()),
    "heal": ((), ()),
    "slow": (("extra",), ("until", "robots")),
}
EVENT_KINDS = tuple(_KINDS)
#: events the launcher carries out on agent processes
SIGNAL_KINDS = ("kill", "terminate", "pause", "resume")  # a signal to the robot's process
PROCESS_KINDS = (*SIGNAL_KINDS, "add")
#: events that act in the message path (and ``slow``, in the agent's step)
#: link faults on single messages: they take keys, robots (senders) and to (receivers)
MESSAGE_KINDS = ("drop", "delay", "duplicate", "reorder", "corrupt")
#: the message faults that lose a sample (a corrupt one is dropped where it is decoded);
#: the others only make it late (or come twice), and lockstep waits for it
LOSING_KINDS = ("drop", "corrupt")
LINK_KINDS = (*MESSAGE_KINDS, "partition", "heal", "slow")
#: link faults that act over a window of sim time (``until``)
WINDOW_KINDS = (*MESSAGE_KINDS, "slow")
#: key pattern of link faults without ``keys``, under drhcc/<swarm>/: all agent traffic
DEFAULT_KEYS = "agent/**"
DEFAULT_SEED = 0

_TOP_KEYS = ("name", "description", "seed", "events")
#: per kind: the keys it takes besides t and kind, required ones first
_KIND_KEYS = {kind: required + optional for kind, (required, optional) in _KINDS.items()}
_REQUIRED = {kind: required for kind, (required, _) in _KINDS.items()}


def required_keys(kind: str) -> tuple[str, ...]:
    """The keys an event of ``kind`` must have besides t and kind (e.g. ``("rate",)``)."""
    return _REQUIRED[kind]


_KEY_FORBIDDEN = set("#?$ \t\r\n")


class FaultPlanError(DrhccError, ValueError):
    """A fault plan that cannot be run; the one-line message names the event/key and fix."""

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(message.split()))


@dataclass(frozen=True)
class FaultEvent:
    """One timed fault.

    ``t`` [s] is the sim time it fires; ``kind`` one of ``EVENT_KINDS``. ``robots`` are
    the targets: who, for kill/terminate/pause/resume/slow (slow: empty means all); the
    senders whose traffic is affected, for link faults (empty means all); ``(id,)`` for
    add; ``()`` for partition and heal. ``params`` (read-only) by kind:

    - add: ``{"id": int, "position": (x, y) [m] | None}`` (None: random free position)
    - drop, duplicate, reorder, corrupt: ``{"rate": p, "until": t_end | None, "keys": str,
      "to": (receiving robots...)}``
    - delay: ``{"mean": s, "jitter": s, "until": t_end | None, "keys": str, "to": (...)}``
    - partition: ``{"groups": ((ids...), (ids...), ...)}``
    - heal, kill, terminate, pause, resume: ``{}``
    - slow: ``{"extra": s, "until": t_end | None}``

    ``where`` is the event's key path in its file (e.g. ``"events[2]"``), for messages.
    """

    t: float
    kind: str
    robots: tuple[int, ...]
    params: Mapping[str, Any]
    where: str = field(default="", compare=False)

    @property
    def until(self) -> float | None:
        """End of the event's window [s], or None (to the end of the run / not windowed)."""
        until = self.params.get("until")
        return None if until is None else float(until)

    def active(self, time: float) -> bool:
        """Whether a windowed fault acts at sim time ``time`` [s]: t <= time < until."""
        until = self.until
        return self.t <= time and (until is None or time < until)


@dataclass(frozen=True)
class FaultPlan:
    """A validated fault plan: events sorted by ``t`` (stable: ties keep file order).

    ``seed`` seeds the link faults' random source. ``source`` is the bundled name, the
    file path, or ``"<scenario source>#faults"`` for a plan inside a scenario file.
    """

    name: str
    description: str
    seed: int
    events: tuple[FaultEvent, ...]
    source: str = field(default="", compare=False)

    def process_events(self) -> list[FaultEvent]:
        """The events the launcher carries out: kill, terminate, pause, resume, add."""
        return [e for e in self.events if e.kind in PROCESS_KINDS]

    def loses(self) -> bool:
        """Whether the plan may lose samples on their way: a drop or corrupt fault, or a
        partition (the short step timeout is then the default)."""
        return any(e.kind in (*LOSING_KINDS, "partition") for e in self.events)

    def link_events(self) -> list[FaultEvent]:
        """The events that act in the message path or step: link faults, heal and slow."""
        return [e for e in self.events if e.kind in LINK_KINDS]


# --- public API -----------------------------------------------------------------------


def bundled_plans() -> list[tuple[str, str]]:
    """(name, one-line description) of every bundled fault plan, sorted by name."""
    return bundled_descriptions("faults.plans")


def load_plan(name_or_path: str) -> FaultPlan:
    """Load a bundled plan by name, or a ``.toml`` file by path, and validate it.

    The file is a plan (see the module docstring) or a scenario file whose ``[faults]``
    table is the plan.
    """
    table, source = load_toml(name_or_path, "faults.plans", "fault plan", "plan", FaultPlanError)
    return plan_from_table(table, source)


def plan_from_table(table: dict[str, Any], source: str) -> FaultPlan:
    """Validate a parsed plan table (see the module docstring) and build the FaultPlan.

    A table with a ``faults`` key is taken as a scenario file, and its ``[faults]`` table
    is the plan (the scenario's other keys are not looked at here).
    """
    if "faults" in table:
        plan = plan_from_scenario_table(table, source)
        assert plan is not None
        return plan
    return _plan(table, source, "", Path(source).stem)


def plan_from_scenario_table(
    scenario_table: Mapping[str, Any], source: str = "scenario"
) -> FaultPlan | None:
    """The plan in a scenario table's optional ``[faults]`` table, or None without one.

    Messages name keys as ``faults.events[i].<key>``; the plan's name defaults to the
    scenario's ``name`` (else the stem of ``source``).
    """
    if "faults" not in scenario_table:
        return None
    faults = scenario_table["faults"]
    if not isinstance(faults, dict):
        raise FaultPlanError(
            f"faults: must be a table, got {_type(faults)} (write it as [faults] "
            "with [[faults.events]] entries)"
        )
    scenario_name = scenario_table.get("name")
    default_name = scenario_name if isinstance(scenario_name, str) and scenario_name else None
    return _plan(faults, f"{source}#faults", "faults.", default_name or Path(source).stem)


def check_pause_resume(
    kind: str, robots: Iterable[int], paused: Collection[int], key: str, when: str = ""
) -> None:
    """The rule of pause and resume, for a plan's timeline and for a live request alike: a
    robot is paused only while it runs, and resumed only while paused. ``key`` names
    the field in the error, ``when`` says when (e.g. `` at t=0.5``)."""
    for r in robots:
        if kind == "pause" and r in paused:
            raise FaultPlanError(
                f"{key}: robot {r} is already paused{when} (resume it first, or leave it out)"
            )
        if kind == "resume" and r not in paused:
            raise FaultPlanError(
                f"{key}: robot {r} is not paused{when} (pause it first, or leave it out)"
            )


def check_against(
    plan: FaultPlan,
    *,
    ids: Sequence[int],
    duration: float,
    region_contains: Callable[[tuple[float, float]], bool] | None = None,
) -> None:
    """Refuse a plan that does not fit the scenario (raises FaultPlanError).

    ``ids`` are the scenario's robot ids, ``duration`` [s] the run's sim time and
    ``region_contains`` (optional) tells whether a point [m] lies in the region. The
    events are replayed in order; see the module docstring for the rules.
    """
    timeline = _Timeline(
        known={int(i) for i in ids},
        added=frozenset(int(e.params["id"]) for e in plan.events if e.kind == "add"),
    )
    for e in plan.events:
        w = e.where or f"event at t={e.t:g} ({e.kind})"
        _check_window(e, w, duration)
        if e.kind == "add":
            timeline.add(e, w, region_contains)
        elif e.kind == "partition":
            timeline.partition(e, w)
        elif e.kind == "heal":
            timeline.heal(e, w)
        else:
            timeline.check_targets(e, w)
            if e.kind in PROCESS_KINDS:
                timeline.signal(e, w)


def _check_window(e: FaultEvent, w: str, duration: float) -> None:
    """Refuse an event ``w`` that fires outside the run [0, duration) [s] or whose
    window ends after it."""
    if not (math.isfinite(e.t) and 0.0 <= e.t < duration):
        raise FaultPlanError(
            f"{w}.t: {e.t:g} s is outside the run [0, {duration:g}) s "
            "(fire it before the run ends, or run longer with --duration)"
        )
    until = e.until
    if until is not None and until > duration:
        raise FaultPlanError(
            f"{w}.until: {until:g} s is after the end of the run ({duration:g} s) "
            "(drop until to last to the end, or run longer with --duration)"
        )


@dataclass
class _Timeline:
    """The robots as a plan's events leave them, replayed in order by ``check_against``:
    each method checks one event ``e`` (named ``w`` in errors) against the state so far,
    then applies it.

    ``known``: the robots in the run so far (the scenario's and those added); ``added``:
    every id an ``add`` of the plan brings, at any time; ``ever``: every id used so far
    (an added id must be new); ``gone``: robot -> ``"killed at t=..."`` or
    ``"terminated at t=..."``; ``paused``: the robots paused now; ``partitioned``:
    whether a partition holds now.
    """

    known: set[int]
    added: frozenset[int]
    ever: set[int] = field(default_factory=set)
    gone: dict[int, str] = field(default_factory=dict)
    paused: set[int] = field(default_factory=set)
    partitioned: bool = False

    def __post_init__(self) -> None:
        self.ever.update(self.known)

    def add(
        self,
        e: FaultEvent,
        w: str,
        region_contains: Callable[[tuple[float, float]], bool] | None,
    ) -> None:
        """An ``add``: a new id, at a position inside the region (if both are given)."""
        rid = int(e.params["id"])
        if rid in self.ever:
            state = "in use" if rid in self.known and rid not in self.gone else "used before"
            raise FaultPlanError(
                f"{w}.id: robot {rid} is already {state} at t={e.t:g} (add a new id)"
            )
        position = e.params.get("position")
        if position is not None and region_contains is not None:
            x, y = position
            if not region_contains((float(x), float(y))):
                raise FaultPlanError(
                    f"{w}.position: ({x:g}, {y:g}) is outside the region "
                    "(move it inside, or omit position for a random free one)"
                )
        self.known.add(rid)
        self.ever.add(rid)

    def partition(self, e: FaultEvent, w: str) -> None:
        """A ``partition``: its groups name known robots only (that they do not overlap is
        checked where they are parsed: ``_groups``)."""
        for g, group in enumerate(e.params["groups"]):
            for r in group:
                if r not in self.known:
                    raise FaultPlanError(
                        f"{w}.groups[{g}]: unknown robot id {r} at t={e.t:g} "
                        f"(known: {_ids_text(self.known)})"
                    )
        self.partitioned = True

    def heal(self, e: FaultEvent, w: str) -> None:
        """A ``heal``: only after a partition."""
        if not self.partitioned:
            raise FaultPlanError(
                f"{w}: heal at t={e.t:g} without an earlier partition "
                "(add a partition before it or remove the heal)"
            )
        self.partitioned = False

    def check_targets(self, e: FaultEvent, w: str) -> None:
        """Any other event: its ``robots`` and ``to`` are known robots."""
        for field_name, targets in (("robots", e.robots), ("to", e.params.get("to", ()))):
            for r in targets:
                if r not in self.known:
                    later = "; it is added only later" if r in self.added else ""
                    raise FaultPlanError(
                        f"{w}.{field_name}: unknown robot id {r} at t={e.t:g} "
                        f"(known: {_ids_text(self.known)}{later})"
                    )

    def signal(self, e: FaultEvent, w: str) -> None:
        """A kill, terminate, pause or resume: never of a robot gone; pause a running
        robot, resume a paused one (``check_pause_resume``)."""
        for r in e.robots:
            if r in self.gone:
                raise FaultPlanError(
                    f"{w}.robots: robot {r} was {self.gone[r]} (remove it from this {e.kind})"
                )
        if e.kind in ("pause", "resume"):
            check_pause_resume(e.kind, e.robots, self.paused, f"{w}.robots", f" at t={e.t:g}")
            if e.kind == "pause":
                self.paused.update(e.robots)
            else:
                self.paused.difference_update(e.robots)
        else:  # kill, terminate
            verb = "killed" if e.kind == "kill" else "terminated"
            for r in e.robots:
                self.gone[r] = f"{verb} at t={e.t:g}"
                self.paused.discard(r)


# --- the plan and its events ------------------------------------------------------------


def _plan(table: Mapping[str, Any], source: str, prefix: str, default_name: str) -> FaultPlan:
    for key in table:
        if key not in _TOP_KEYS:
            raise FaultPlanError(f"{prefix}{key}: unknown key (known: {', '.join(_TOP_KEYS)})")
    name = _string(table, "name", default_name, prefix)
    if not name:
        raise FaultPlanError(f"{prefix}name: must not be empty (give the plan a name)")
    description = _string(table, "description", "", prefix)
    seed = table.get("seed", DEFAULT_SEED)
    if not _is_int(seed) or seed < 0:
        raise FaultPlanError(
            f"{prefix}seed: must be a non-negative integer, got {_type(seed)} {seed!r} "
            "(write e.g. seed = 7)"
        )
    raw = table.get("events", [])
    if not isinstance(raw, list):
        raise FaultPlanError(
            f"{prefix}events: must be an array of tables, got {_type(raw)} "
            f"(write each event as [[{prefix}events]])"
        )
    events = [_event(ev, f"{prefix}events[{i}]") for i, ev in enumerate(raw)]
    _check_add_ids(events)
    events.sort(key=lambda e: e.t)  # stable: ties keep the file's order
    return FaultPlan(
        name=name, description=description, seed=int(seed), events=tuple(events), source=source
    )


def _event(ev: Any, w: str) -> FaultEvent:
    if not isinstance(ev, dict):
        raise FaultPlanError(f"{w}: must be a table, got {_type(ev)} (write it as [[events]])")
    if "kind" not in ev:
        raise FaultPlanError(f"{w}.kind: missing (use one of {', '.join(EVENT_KINDS)})")
    kind = ev["kind"]
    if not isinstance(kind, str) or kind not in EVENT_KINDS:
        raise FaultPlanError(
            f"{w}.kind: unknown event kind {kind!r} (use one of {', '.join(EVENT_KINDS)})"
        )
    takes = _KIND_KEYS[kind]
    for key in ev:
        if key not in ("t", "kind", *takes):
            said = ", ".join(("t", "kind", *takes))
            raise FaultPlanError(f"{w}.{key}: unknown key for kind {kind!r} ({kind} takes: {said})")
    for key in _REQUIRED[kind]:
        if key not in ev:
            raise FaultPlanError(f"{w}.{key}: missing (kind {kind!r} needs {key})")
    if "t" not in ev:
        raise FaultPlanError(f"{w}.t: missing (give the sim time [s] the event fires)")
    t = _number(ev["t"], f"{w}.t")
    if t < 0:
        raise FaultPlanError(f"{w}.t: must be >= 0, got {t:g} (sim time starts at 0 s)")

    params: dict[str, Any] = {}
    robots: tuple[int, ...] = ()
    if kind in SIGNAL_KINDS:
        robots = _robot_list(ev["robots"], f"{w}.robots")
        if not robots:
            raise FaultPlanError(f"{w}.robots: must not be empty (list the robots to {kind})")
    elif kind == "add":
        rid = ev["id"]
        if not _is_int(rid) or rid < 0:
            raise FaultPlanError(
                f"{w}.id: must be a non-negative integer, got {_type(rid)} {rid!r} "
                "(write e.g. id = 20)"
            )
        params["id"] = int(rid)
        params["position"] = (
            _position(ev["position"], f"{w}.position") if "position" in ev else None
        )
        robots = (int(rid),)
    elif kind == "partition":
        params["groups"] = _groups(ev["groups"], f"{w}.groups")
    elif kind == "heal":
        pass
    else:  # windowed: drop, delay, duplicate, reorder, corrupt, slow
        if kind == "delay":
            params["mean"] = _non_negative(ev["mean"], f"{w}.mean")
            params["jitter"] = _non_negative(ev.get("jitter", 0.0), f"{w}.jitter")
        elif kind == "slow":
            params["extra"] = _non_negative(ev["extra"], f"{w}.extra")
        else:
            rate = _number(ev["rate"], f"{w}.rate")
            if not 0.0 <= rate <= 1.0:
                raise FaultPlanError(
                    f"{w}.rate: must be in [0, 1], got {rate:g} (a probability per message)"
                )
            params["rate"] = rate
        params["until"] = None
        if "until" in ev:
            until = _number(ev["until"], f"{w}.until")
            if until <= t:
                raise FaultPlanError(
                    f"{w}.until: must be after t = {t:g} s, got {until:g} "
                    "(end the window after it starts, or omit until)"
                )
            params["until"] = until
        if kind != "slow":
            params["keys"] = _key_pattern(ev.get("keys", DEFAULT_KEYS), f"{w}.keys")
            if "to" in ev:
                params["to"] = _robot_list(ev["to"], f"{w}.to")
        robots = _robot_list(ev.get("robots", []), f"{w}.robots")
    return FaultEvent(t=t, kind=kind, robots=robots, params=MappingProxyType(params), where=w)


def _check_add_ids(events: list[FaultEvent]) -> None:
    seen: dict[int, str] = {}
    for e in events:
        if e.kind != "add":
            continue
        rid = int(e.params["id"])
        if rid in seen:
            raise FaultPlanError(
                f"{e.where}.id: robot {rid} is added twice (also by {seen[rid]}) "
                "(give every added robot its own id)"
            )
        seen[rid] = e.where


def _robot_list(value: Any, key: str) -> tuple[int, ...]:
    if not isinstance(value, list):
        raise FaultPlanError(
            f"{key}: must be a list of robot ids, got {_type(value)} {value!r} (write e.g. [3])"
        )
    seen: set[int] = set()
    for i, r in enumerate(value):
        if not _is_int(r) or r < 0:
            raise FaultPlanError(
                f"{key}[{i}]: must be a non-negative integer robot id, got {_type(r)} {r!r}"
            )
        if r in seen:
            raise FaultPlanError(f"{key}: robot {r} is listed twice (list each robot once)")
        seen.add(r)
    return tuple(int(r) for r in value)


def _groups(value: Any, key: str) -> tuple[tuple[int, ...], ...]:
    if not isinstance(value, list) or len(value) < 2:
        raise FaultPlanError(
            f"{key}: must be a list of at least two lists of robot ids, got {value!r} "
            "(write e.g. [[0, 1], [2, 3]])"
        )
    groups = []
    where: dict[int, int] = {}
    for g, group in enumerate(value):
        ids = _robot_list(group, f"{key}[{g}]")
        if not ids:
            raise FaultPlanError(f"{key}[{g}]: must not be empty (list the group's robots)")
        for r in ids:
            if r in where:
                raise FaultPlanError(
                    f"{key}: robot {r} is in groups [{where[r]}] and [{g}] "
                    "(groups must not overlap)"
                )
            where[r] = g
        groups.append(ids)
    return tuple(groups)


def _position(value: Any, key: str) -> tuple[float, float]:
    """A point [x, y] [m]."""
    return pair(value, key, FaultPlanError, hint="[m], or omit it for a random free position")


def _key_pattern(value: Any, key: str) -> str:
    """A Zenoh key expression relative to drhcc/<swarm>/ (light syntax check)."""
    if not isinstance(value, str) or not value:
        raise FaultPlanError(
            f"{key}: must be a non-empty key pattern, got {_type(value)} {value!r} "
            f'(write e.g. "agent/**")'
        )
    bad = sorted(set(value) & _KEY_FORBIDDEN)
    if bad:
        raise FaultPlanError(
            f"{key}: {value!r} contains {''.join(bad)!r} (use chunks, * and ** only)"
        )
    chunks = value.split("/")
    if any(not c for c in chunks):
        raise FaultPlanError(
            f"{key}: {value!r} has an empty chunk (no leading, trailing or double '/')"
        )
    if chunks[0] == "drhcc":
        raise FaultPlanError(
            f"{key}: {value!r} must be relative to drhcc/<swarm>/ "
            f"(write {'/'.join(chunks[2:]) or 'agent/**'!r})"
        )
    for c in chunks:
        if "**" in c and c != "**":
            raise FaultPlanError(f"{key}: {value!r}: ** must be a chunk of its own")
    return value


# --- typed getters ----------------------------------------------------------------------


def _number(v: Any, key: str) -> float:
    """A finite number; ``key`` is the dotted name for messages."""
    return number(v, key, FaultPlanError, example="0.5")


def _non_negative(v: Any, key: str) -> float:
    x = _number(v, key)
    if x < 0:
        raise FaultPlanError(f"{key}: must be >= 0, got {x:g} [s] (give a time >= 0)")
    return x


def _string(t: Mapping[str, Any], key: str, default: str, prefix: str) -> str:
    return one_line(t.get(key, default), f"{prefix}{key}", FaultPlanError)


def _ids_text(ids: set[int]) -> str:
    """Robot ids compactly: runs of consecutive ids as a-b."""
    out: list[str] = []
    for r in sorted(ids):
        if out and out[-1].rsplit("-", 1)[-1] == str(r - 1):
            out[-1] = f"{out[-1].split('-')[0]}-{r}"
        else:
            out.append(str(r))
    return ", ".join(out) or "none"
