"""Fault plans: bundled ones load and fit the 20-robot scenarios; bad ones are refused."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from faults.plan import (
    EVENT_KINDS,
    FaultPlan,
    FaultPlanError,
    bundled_plans,
    check_against,
    load_plan,
    plan_from_scenario_table,
    plan_from_table,
)

BUNDLED = [name for name, _ in bundled_plans()]
REQUIRED_BUNDLED = {
    "kill-5",
    "kill-5-at-once",
    "pause-1",
    "add-3",
    "drop-20",
    "corrupt-1",
    "partition-halves",
}
IDS = range(20)
DURATION = 3.0  # [s]


def _write(tmp_path: Path, events: str, head: str = 'name = "t"\nseed = 1\n') -> str:
    path = tmp_path / "plan.toml"
    path.write_text(head + events, encoding="utf-8")
    return str(path)


def _refused(tmp_path: Path, events: str, *needles: str, head: str | None = None) -> str:
    """Load the plan (and check it against 20 robots, 3 s); return the error message."""
    path = _write(tmp_path, events) if head is None else _write(tmp_path, events, head)
    with pytest.raises(FaultPlanError) as info:
        check_against(load_plan(path), ids=IDS, duration=DURATION)
    message = str(info.value)
    assert "\n" not in message
    for needle in needles:
        assert needle in message, message
    return message


def _ok(tmp_path: Path, events: str) -> FaultPlan:
    plan = load_plan(_write(tmp_path, events))
    check_against(plan, ids=IDS, duration=DURATION)
    return plan


# --- bundled plans ------------------------------------------------------------------------


def test_required_plans_are_bundled() -> None:
    """Every plan the issue names is bundled, and each has a one-line description."""
    assert REQUIRED_BUNDLED <= set(BUNDLED)
    for name, description in bundled_plans():
        assert description and "\n" not in description, name


@pytest.mark.parametrize("name", BUNDLED)
def test_bundled_plan_fits_20_robots_for_3_s(name: str) -> None:
    """A bundled plan loads, keeps its name and passes check_against(ids 0-19, 3 s)."""
    plan = load_plan(name)
    assert plan.name == name
    assert plan.events
    assert [e.t for e in plan.events] == sorted(e.t for e in plan.events)
    check_against(plan, ids=IDS, duration=DURATION, region_contains=lambda p: True)


def test_bundled_plans_say_what_the_issue_says() -> None:
    """The bundled plans hold the events, times and robots the issue specifies."""
    kill5 = load_plan("kill-5")
    assert [(e.t, e.kind, e.robots) for e in kill5.events] == [
        (0.3, "kill", (3,)),
        (0.4, "kill", (7,)),
        (0.5, "kill", (11,)),
        (0.6, "kill", (15,)),
        (0.7, "kill", (19,)),
    ]
    at_once = load_plan("kill-5-at-once")
    assert [(e.t, e.kind, set(e.robots)) for e in at_once.events] == [
        (0.5, "kill", {3, 7, 11, 15, 19})
    ]
    pause = load_plan("pause-1")
    assert [(e.t, e.kind, e.robots) for e in pause.events] == [
        (0.3, "pause", (4,)),
        (2.3, "resume", (4,)),
    ]
    add = load_plan("add-3")
    assert [(e.t, e.kind, e.params["id"], e.params["position"]) for e in add.events] == [
        (0.5, "add", 20, None),
        (0.5, "add", 21, None),
        (0.5, "add", 22, None),
    ]
    (drop,) = load_plan("drop-20").events
    assert (drop.t, drop.kind, drop.robots) == (0.0, "drop", ())
    assert dict(drop.params) == {"rate": 0.2, "until": None, "keys": "agent/**"}
    (corrupt,) = load_plan("corrupt-1").events
    assert (corrupt.t, corrupt.kind, corrupt.robots, corrupt.params["rate"]) == (
        0.2,
        "corrupt",
        (2,),
        1.0,
    )
    split, heal = load_plan("partition-halves").events
    assert (split.t, split.kind, heal.t, heal.kind) == (0.3, "partition", 1.5, "heal")
    assert split.params["groups"] == (tuple(range(10)), tuple(range(10, 20)))


def test_process_and_link_events_split_the_plan() -> None:
    """process_events and link_events partition a plan's events by kind, keeping order."""
    plan = plan_from_table(
        {
            "events": [
                {"t": 0.1, "kind": kind, **extra}
                for kind, extra in [
                    ("kill", {"robots": [0]}),
                    ("drop", {"rate": 0.5}),
                    ("add", {"id": 30}),
                    ("slow", {"extra": 0.01, "robots": [1]}),
                    ("partition", {"groups": [[1], [2]]}),
                    ("heal", {}),
                ]
            ]
        },
        "x.toml",
    )
    assert [e.kind for e in plan.process_events()] == ["kill", "add"]
    assert [e.kind for e in plan.link_events()] == ["drop", "slow", "partition", "heal"]


def test_events_are_sorted_by_time_stably(tmp_path: Path) -> None:
    """Events come out ordered by t; events with equal t keep the file's order."""
    plan = _ok(
        tmp_path,
        '[[events]]\nt = 0.5\nkind = "kill"\nrobots = [1]\n'
        '[[events]]\nt = 0.1\nkind = "kill"\nrobots = [2]\n'
        '[[events]]\nt = 0.5\nkind = "kill"\nrobots = [0]\n',
    )
    assert [(e.t, e.robots) for e in plan.events] == [(0.1, (2,)), (0.5, (1,)), (0.5, (0,))]
    assert [e.where for e in plan.events] == ["events[1]", "events[0]", "events[2]"]


def test_defaults_fill_optional_keys(tmp_path: Path) -> None:
    """Without name/seed/until/keys/jitter the plan takes the stem, 0, None, agent/**, 0."""
    path = tmp_path / "my-plan.toml"
    path.write_text('[[events]]\nt = 0\nkind = "delay"\nmean = 0.05\n', encoding="utf-8")
    plan = load_plan(str(path))
    assert (plan.name, plan.description, plan.seed) == ("my-plan", "", 0)
    (e,) = plan.events
    assert dict(e.params) == {"mean": 0.05, "jitter": 0.0, "until": None, "keys": "agent/**"}
    assert e.robots == ()


def test_window_is_half_open(tmp_path: Path) -> None:
    """A windowed fault acts for t <= time < until."""
    (e,) = _ok(tmp_path, '[[events]]\nt = 0.5\nkind = "drop"\nrate = 0.1\nuntil = 1.0\n').events
    assert not e.active(0.49) and e.active(0.5) and e.active(0.99) and not e.active(1.0)


# --- refused before the run: file and format -------------------------------------------


def test_unknown_plan_name_lists_bundled() -> None:
    """An unknown plan name is refused, listing the bundled plans."""
    with pytest.raises(FaultPlanError, match="not a bundled plan") as info:
        load_plan("no-such-plan")
    assert "kill-5" in str(info.value) and "partition-halves" in str(info.value)


def test_missing_file_is_refused(tmp_path: Path) -> None:
    """A .toml path that does not exist is refused naming the file."""
    with pytest.raises(FaultPlanError, match="cannot read"):
        load_plan(str(tmp_path / "nope.toml"))


def test_toml_syntax_error_is_refused(tmp_path: Path) -> None:
    """A file that is not TOML is refused as a syntax error."""
    _refused(tmp_path, "[[events]\n", "TOML syntax error")


def test_unknown_top_level_key(tmp_path: Path) -> None:
    """An unknown top-level key is refused, naming it and listing the known keys."""
    _refused(tmp_path, "", "colour: unknown key", "events", head='colour = "red"\n')


def test_events_must_be_an_array_of_tables(tmp_path: Path) -> None:
    """A single [events] table instead of [[events]] is refused."""
    _refused(tmp_path, '[events]\nt = 0\nkind = "heal"\n', "events: must be an array of tables")


def test_seed_must_be_a_non_negative_integer(tmp_path: Path) -> None:
    """seed = 1.5 or -1 is refused, naming seed."""
    _refused(tmp_path, "", "seed: must be a non-negative integer", head="seed = 1.5\n")
    _refused(tmp_path, "", "seed: must be a non-negative integer", head="seed = -1\n")


def test_unknown_kind_lists_kinds(tmp_path: Path) -> None:
    """An unknown event kind is refused, naming the event and listing every kind."""
    message = _refused(tmp_path, '[[events]]\nt = 0\nkind = "explode"\n', "events[0].kind")
    assert all(kind in message for kind in EVENT_KINDS)


def test_missing_kind(tmp_path: Path) -> None:
    """An event without kind is refused, naming events[i].kind."""
    _refused(tmp_path, "[[events]]\nt = 0\n", "events[0].kind: missing")


def test_unknown_event_key_names_the_kinds_keys(tmp_path: Path) -> None:
    """A key the kind does not take is refused, saying which keys that kind takes."""
    message = _refused(
        tmp_path,
        '[[events]]\nt = 0\nkind = "heal"\n[[events]]\nt = 0\nkind = "kill"\nrate = 0.5\n',
        "events[1].rate: unknown key for kind 'kill'",
    )
    assert "kill takes: t, kind, robots" in message


def test_missing_required_key(tmp_path: Path) -> None:
    """A kind's required key (here drop.rate) is refused when missing."""
    _refused(tmp_path, '[[events]]\nt = 0\nkind = "drop"\n', "events[0].rate: missing")


def test_time_must_be_given(tmp_path: Path) -> None:
    """An event without t is refused."""
    _refused(tmp_path, '[[events]]\nkind = "heal"\n', "events[0].t: missing")


@pytest.mark.parametrize(
    "t, needle",
    [
        ("-0.1", "must be >= 0"),
        ("nan", "must be finite"),
        ("inf", "must be finite"),
        ('"1"', "must be a number"),
        ("true", "must be a number"),
    ],
)
def test_time_must_be_a_finite_non_negative_number(tmp_path: Path, t: str, needle: str) -> None:
    """t must be a number (not a bool or string), finite and >= 0."""
    _refused(tmp_path, f'[[events]]\nt = {t}\nkind = "kill"\nrobots = [1]\n', "events[0].t", needle)


@pytest.mark.parametrize("kind", ["drop", "duplicate", "reorder", "corrupt"])
@pytest.mark.parametrize("rate", ["1.5", "-0.1"])
def test_rate_must_be_in_unit_interval(tmp_path: Path, kind: str, rate: str) -> None:
    """rate outside [0, 1] is refused with the events[i].rate message."""
    message = _refused(tmp_path, f'[[events]]\nt = 0\nkind = "{kind}"\nrate = {rate}\n')
    assert message.startswith(f"events[0].rate: must be in [0, 1], got {float(rate):g}")


def test_rate_bool_is_not_a_number(tmp_path: Path) -> None:
    """rate = true is refused: booleans are not numbers."""
    _refused(
        tmp_path,
        '[[events]]\nt = 0\nkind = "drop"\nrate = true\n',
        "events[0].rate",
        "must be a number",
    )


@pytest.mark.parametrize(
    "body, key",
    [
        ('kind = "delay"\nmean = -0.1', "mean"),
        ('kind = "delay"\nmean = 0.1\njitter = -1', "jitter"),
        ('kind = "delay"\nmean = inf', "mean"),
        ('kind = "slow"\nextra = -0.01', "extra"),
        ('kind = "slow"\nextra = nan', "extra"),
    ],
)
def test_durations_must_be_finite_and_non_negative(tmp_path: Path, body: str, key: str) -> None:
    """mean, jitter and extra must be finite and >= 0."""
    _refused(tmp_path, f"[[events]]\nt = 0\n{body}\n", f"events[0].{key}")


@pytest.mark.parametrize("until", ["0.5", "0.2", "inf"])
def test_until_must_be_after_t(tmp_path: Path, until: str) -> None:
    """until must be finite and > t."""
    _refused(
        tmp_path,
        f'[[events]]\nt = 0.5\nkind = "drop"\nrate = 0.1\nuntil = {until}\n',
        "events[0].until",
    )


@pytest.mark.parametrize(
    "robots, needle",
    [
        ("3", "must be a list"),
        ("[-1]", "robots[0]"),
        ("[1.0]", "robots[0]"),
        ("[true]", "robots[0]"),
        ("[2, 2]", "listed twice"),
        ("[]", "must not be empty"),
    ],
)
def test_robots_must_be_a_list_of_distinct_non_negative_ints(
    tmp_path: Path, robots: str, needle: str
) -> None:
    """robots is a non-empty list (for process events) of distinct non-negative ints."""
    _refused(
        tmp_path,
        f'[[events]]\nt = 0\nkind = "kill"\nrobots = {robots}\n',
        "events[0].robots",
        needle,
    )


def test_add_id_must_be_a_non_negative_integer(tmp_path: Path) -> None:
    """add.id must be a non-negative integer."""
    _refused(tmp_path, '[[events]]\nt = 0\nkind = "add"\nid = -3\n', "events[0].id")
    _refused(tmp_path, '[[events]]\nt = 0\nkind = "add"\nid = "a"\n', "events[0].id")


def test_add_ids_must_be_unique(tmp_path: Path) -> None:
    """Two add events with the same id are refused, naming both."""
    _refused(
        tmp_path,
        '[[events]]\nt = 0.1\nkind = "add"\nid = 30\n[[events]]\nt = 0.2\nkind = "add"\nid = 30\n',
        "events[1].id: robot 30 is added twice",
        "events[0]",
    )


def test_add_position_must_be_a_finite_pair(tmp_path: Path) -> None:
    """add.position must be [x, y] of finite numbers."""
    _refused(
        tmp_path, '[[events]]\nt = 0\nkind = "add"\nid = 30\nposition = [1]\n', "events[0].position"
    )
    _refused(
        tmp_path,
        '[[events]]\nt = 0\nkind = "add"\nid = 30\nposition = [0.5, nan]\n',
        "events[0].position",
        "finite",
    )


@pytest.mark.parametrize(
    "keys",
    ['""', '"/agent/**"', '"agent//plan"', '"agent/#"', '"drhcc/lab/agent/**"', '"agent/a**"', "3"],
)
def test_key_pattern_must_be_a_relative_key_expression(tmp_path: Path, keys: str) -> None:
    """keys must be a non-empty key expression relative to drhcc/<swarm>/."""
    _refused(
        tmp_path, f'[[events]]\nt = 0\nkind = "drop"\nrate = 0.1\nkeys = {keys}\n', "events[0].keys"
    )


@pytest.mark.parametrize(
    "groups, needle",
    [
        ("[[0, 1, 2]]", "at least two"),
        ("[[0, 1], []]", "groups[1]: must not be empty"),
        ("[[0, 1], [1, 2]]", "robot 1 is in groups [0] and [1]"),
    ],
)
def test_partition_groups_must_be_disjoint_and_non_empty(
    tmp_path: Path, groups: str, needle: str
) -> None:
    """partition needs at least two non-empty, non-overlapping groups."""
    _refused(
        tmp_path,
        f'[[events]]\nt = 0\nkind = "partition"\ngroups = {groups}\n',
        "events[0].groups",
        needle,
    )


# --- refused before the run: against the scenario --------------------------------------


@pytest.mark.parametrize("t", ["3.0", "4.5"])
def test_time_outside_the_run(tmp_path: Path, t: str) -> None:
    """An event at or after the run's end (3 s) is refused, naming events[i].t."""
    _refused(
        tmp_path,
        f'[[events]]\nt = {t}\nkind = "kill"\nrobots = [1]\n',
        "events[0].t",
        "outside the run",
    )


def test_until_after_the_run(tmp_path: Path) -> None:
    """A window ending after the run is refused; ending at the run's end is fine."""
    _refused(
        tmp_path,
        '[[events]]\nt = 0\nkind = "drop"\nrate = 0.1\nuntil = 3.5\n',
        "events[0].until",
        "after the end of the run",
    )
    _ok(tmp_path, '[[events]]\nt = 0\nkind = "drop"\nrate = 0.1\nuntil = 3.0\n')


@pytest.mark.parametrize(
    "kind, extra", [("kill", ""), ("pause", ""), ("drop", "rate = 0.1"), ("slow", "extra = 0.01")]
)
def test_unknown_robot_id(tmp_path: Path, kind: str, extra: str) -> None:
    """A robot id not in the scenario is refused, naming the event's robots."""
    _refused(
        tmp_path,
        f'[[events]]\nt = 0\nkind = "{kind}"\nrobots = [25]\n{extra}\n',
        "events[0].robots",
        "unknown robot id 25",
    )


def test_added_robot_is_known_only_afterwards(tmp_path: Path) -> None:
    """An id added by an earlier add is known afterwards, but not before the add."""
    add = '[[events]]\nt = 0.5\nkind = "add"\nid = 20\n'
    _ok(tmp_path, add + '[[events]]\nt = 0.6\nkind = "kill"\nrobots = [20]\n')
    _refused(
        tmp_path,
        add + '[[events]]\nt = 0.4\nkind = "kill"\nrobots = [20]\n',
        "events[1].robots",
        "unknown robot id 20",
        "added only later",
    )


def test_add_with_an_id_in_use(tmp_path: Path) -> None:
    """add with a scenario robot's id (or a killed robot's) is refused."""
    _refused(
        tmp_path,
        '[[events]]\nt = 0.5\nkind = "add"\nid = 7\n',
        "events[0].id",
        "robot 7 is already in use",
    )
    _refused(
        tmp_path,
        '[[events]]\nt = 0.1\nkind = "kill"\nrobots = [7]\n'
        '[[events]]\nt = 0.5\nkind = "add"\nid = 7\n',
        "events[1].id",
        "used before",
    )


def test_add_position_outside_the_region(tmp_path: Path) -> None:
    """add at a position outside the region is refused when region_contains is given."""
    path = _write(tmp_path, '[[events]]\nt = 0.5\nkind = "add"\nid = 20\nposition = [1.5, 0.5]\n')
    plan = load_plan(path)
    check_against(plan, ids=IDS, duration=DURATION)  # no region: not checked
    with pytest.raises(FaultPlanError, match=r"events\[0\]\.position: \(1.5, 0.5\) is outside"):
        check_against(
            plan,
            ids=IDS,
            duration=DURATION,
            region_contains=lambda p: 0 <= p[0] <= 1 and 0 <= p[1] <= 1,
        )


def test_resume_of_a_robot_never_paused(tmp_path: Path) -> None:
    """resume of a robot that is not paused at that time is refused."""
    _refused(
        tmp_path,
        '[[events]]\nt = 0.5\nkind = "resume"\nrobots = [4]\n',
        "events[0].robots",
        "robot 4 is not paused",
    )
    _refused(
        tmp_path,
        '[[events]]\nt = 0.5\nkind = "resume"\nrobots = [4]\n'
        '[[events]]\nt = 0.6\nkind = "pause"\nrobots = [4]\n',
        "events[0].robots",
        "robot 4 is not paused",
    )


def test_pause_of_a_paused_robot(tmp_path: Path) -> None:
    """pause of a robot that is already paused is refused."""
    pause = '[[events]]\nt = 0.5\nkind = "pause"\nrobots = [4]\n'
    _refused(tmp_path, pause + pause.replace("0.5", "0.6"), "events[1].robots", "already paused")


def test_killed_robot_cannot_be_targeted_again(tmp_path: Path) -> None:
    """A process event on a robot killed or terminated earlier is refused."""
    _refused(
        tmp_path,
        '[[events]]\nt = 0.1\nkind = "terminate"\nrobots = [3]\n'
        '[[events]]\nt = 0.2\nkind = "kill"\nrobots = [3]\n',
        "events[1].robots",
        "robot 3 was terminated at t=0.1",
    )


def test_partition_naming_unknown_ids(tmp_path: Path) -> None:
    """A partition group naming a robot not in the scenario is refused."""
    _refused(
        tmp_path,
        '[[events]]\nt = 0.3\nkind = "partition"\ngroups = [[0, 1], [2, 99]]\n',
        "events[0].groups[1]",
        "unknown robot id 99",
    )


def test_partition_groups_that_overlap(tmp_path: Path) -> None:
    """A robot in two groups of one partition is refused, naming both groups."""
    _refused(
        tmp_path,
        '[[events]]\nt = 0.3\nkind = "partition"\ngroups = [[0, 1], [2, 1]]\n',
        "events[0].groups",
        "robot 1 is in groups [0] and [1] (groups must not overlap)",
    )


def test_heal_without_partition(tmp_path: Path) -> None:
    """heal with no partition before it is refused."""
    _refused(tmp_path, '[[events]]\nt = 0.3\nkind = "heal"\n', "events[0]", "without an earlier")


# --- plans inside scenario files --------------------------------------------------------


SCENARIO = """
name = "paper-uniform-20"
[region]
box = [0, 0, 1, 1]
[density]
kind = "uniform"
[robots]
count = 20
seed = 1

[faults]
description = "drop then kill"
seed = 9
[[faults.events]]
t = 0.5
kind = "drop"
rate = 0.25
until = 1.0
keys = "agent/*/position"
robots = [1, 2]
[[faults.events]]
t = 0.2
kind = "kill"
robots = [3]
"""


def test_scenario_faults_table_round_trip(tmp_path: Path) -> None:
    """A scenario's [faults] table gives the same plan as the same table in a plan file."""
    scenario = tomllib.loads(SCENARIO)
    plan = plan_from_scenario_table(scenario, "s.toml")
    assert plan is not None
    assert (plan.name, plan.description, plan.seed) == ("paper-uniform-20", "drop then kill", 9)
    assert [(e.t, e.kind, e.robots) for e in plan.events] == [
        (0.2, "kill", (3,)),
        (0.5, "drop", (1, 2)),
    ]
    assert dict(plan.events[1].params) == {
        "rate": 0.25,
        "until": 1.0,
        "keys": "agent/*/position",
    }
    check_against(plan, ids=IDS, duration=DURATION)
    # the same table standing alone, and the scenario file given as a plan path
    alone = plan_from_table({"name": "paper-uniform-20", **scenario["faults"]}, "p.toml")
    assert alone == plan
    path = tmp_path / "scenario.toml"
    path.write_text(SCENARIO, encoding="utf-8")
    assert load_plan(str(path)) == plan


def test_scenario_without_faults_has_no_plan() -> None:
    """A scenario table without [faults] gives None."""
    scenario = tomllib.loads(SCENARIO)
    del scenario["faults"]
    assert plan_from_scenario_table(scenario) is None


def test_scenario_faults_errors_name_the_faults_key() -> None:
    """Errors in a scenario's [faults] table name the key as faults.events[i].<key>."""
    scenario = tomllib.loads(SCENARIO)
    scenario["faults"]["events"][0]["rate"] = 2.0
    with pytest.raises(FaultPlanError, match=r"^faults\.events\[0\]\.rate: must be in \[0, 1\]"):
        plan_from_scenario_table(scenario)
    with pytest.raises(FaultPlanError, match="^faults: must be a table"):
        plan_from_scenario_table({"faults": 3})
