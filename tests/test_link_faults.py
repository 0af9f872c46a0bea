"""Link faults in the message path: decisions, partitions, and real runs."""

from __future__ import annotations

import random
from pathlib import Path

import pytest

from agents.net import protocol
from agents.net.bus import Event
from agents.net.protocol import key_matches
from faults.link import LinkFaults
from faults.plan import load_plan, plan_from_table
from sim.launch.launcher import Launch, run_zenoh
from sim.node.config import SimConfig
from sim.world.scenario import load_scenario, scenario_from_table

H_C = 0.01  # [s]


def _stream(steps: int = 50, robots: int = 20) -> list[Event]:
    """Position samples of every robot for every step, as they would arrive."""
    return [
        Event(
            "put",
            protocol.key("default", "agent", r, "position"),
            protocol.encode("position", k, k * H_C, id=r, p=[0.5, 0.5]),
            0,
        )
        for k in range(steps)
        for r in range(robots)
    ]


def _delivered(link: LinkFaults, events: list[Event]) -> set[tuple[str, int]]:
    out = set()
    for ev in events:
        for _, got in link.filter(ev, "default"):
            out.add((got.key, int(protocol.unpack(got.payload)["k"])))
    return out


def test_key_patterns_match_like_zenoh() -> None:
    """* is one chunk, ** any number of chunks."""
    assert key_matches("agent/**", "agent/3/position")
    assert key_matches("agent/*/plan", "agent/3/plan")
    assert not key_matches("agent/*/plan", "agent/3/position")
    assert not key_matches("robot/**", "agent/3/position")


def test_same_plan_and_seed_give_the_same_decisions_in_any_arrival_order() -> None:
    """Decisions depend on (seed, event, receiver, key, step), not on arrival order;
    another seed gives other decisions; the drop rate is about the plan's 20 %."""
    plan = load_plan("drop-20")
    events = _stream()
    shuffled = events[:]
    random.Random(1).shuffle(shuffled)
    a = _delivered(LinkFaults(plan, [5], H_C), events)
    b = _delivered(LinkFaults(plan, [5], H_C), shuffled)
    assert a == b
    lost = 1 - len(a) / len(events)
    assert 0.16 < lost < 0.24
    other = plan_from_table({**_table(plan), "seed": plan.seed + 1}, "test")
    assert _delivered(LinkFaults(other, [5], H_C), events) != a


def _table(plan) -> dict:
    from faults.link import plan_to_table

    return plan_to_table(plan)


def test_a_one_way_link_fault_hits_only_that_sender_and_receiver() -> None:
    """robots = [3], to = [5]: robot 5 loses everything robot 3 sends, and nothing else;
    robot 6 hears robot 3; a `to` naming an unknown robot is refused by the plan check."""
    from faults.plan import FaultPlanError, check_against

    table = {
        "name": "one-way",
        "events": [{"t": 0.0, "kind": "drop", "rate": 1.0, "robots": [3], "to": [5]}],
    }
    plan = plan_from_table(table, "test")
    events = _stream(steps=10, robots=8)
    at5 = _delivered(LinkFaults(plan, [5], H_C), events)
    at6 = _delivered(LinkFaults(plan, [6], H_C), events)
    everything = {(e.key, int(protocol.unpack(e.payload)["k"])) for e in events}
    assert at6 == everything
    assert at5 == {(key, k) for key, k in everything if key.split("/")[3] != "3"}
    bad = plan_from_table({**table, "events": [{**table["events"][0], "to": [42]}]}, "test")
    with pytest.raises(FaultPlanError, match=r"events\[0\]\.to: unknown robot id 42"):
        check_against(bad, ids=range(8), duration=1.0)


def test_partition_cuts_the_halves_until_the_heal() -> None:
    """A receiver in 0-9 hears nobody of 10-19 between the split and the heal."""
    plan = load_plan("partition-halves")
    link = LinkFaults(plan, [3], H_C)
    split = min(e.t for e in plan.events if e.kind == "partition")
    heal = min(e.t for e in plan.events if e.kind == "heal")
    got = _delivered(link, _stream(steps=int(heal / H_C) + 20))
    for key, k in {
        (e.key, int(protocol.unpack(e.payload)["k"])) for e in _stream(steps=int(heal / H_C) + 20)
    }:
        sender = int(key.split("/")[3])
        cut = split <= k * H_C < heal and sender >= 10
        assert ((key, k) in got) == (not cut)


def test_corrupted_payloads_no_longer_decode() -> None:
    """corrupt-1: every sample from robot 2 is garbled; the hardened decode refuses it."""
    link = LinkFaults(load_plan("corrupt-1"), [7], H_C)
    for ev in _stream(steps=40, robots=4):
        for _, got in link.filter(ev, "default"):
            sender = int(ev.key.split("/")[3])
            k = int(protocol.unpack(ev.payload)["k"])
            if sender == 2 and k * H_C >= 0.2:
                with pytest.raises(protocol.ProtocolError):
                    protocol.decode("position", got.payload, 2)
            else:
                assert got.payload == ev.payload


@pytest.mark.parametrize("plan", ["drop-20", "partition-halves"])
def test_the_swarm_still_converges_under_link_faults(plan: str, tmp_path: Path) -> None:
    """20 % loss, or a split and a heal: the swarm converges, nobody leaves S, nobody is
    removed (the tokens stay alive), and the agents report their link-fault decisions.
    The run stops once converged; its duration is only the bound. After the heal at 1.5 s
    the two halves' coverings merge, and how long that takes depends on where the halves
    stood (which samples beat each step's close): 2.7, 3.1 and 3.7 s in three runs, and
    once over 4 s, so the bound is 8 s."""
    sc = load_scenario("paper-uniform-20", duration=8.0)
    res = run_zenoh(SimConfig(sc, step_timeout=0.3), Launch(tmp_path, faults=load_plan(plan)))
    assert res.converged and res.left_region == 0
    assert res.steps[-1].residual < sc.residual_tol * sc.region.diameter
    kind = {"drop-20": "drop", "partition-halves": "partition"}[plan]
    assert res.link.get(kind, 0) > 0
    assert len(res.ids) == 20 and not res.removed
    if plan == "partition-halves":
        _check_halves(res)


def _check_halves(res) -> None:
    """While split, each half converges to the CVT of its own robots over all of S (its
    own residual falls below the tolerance), so the halves overlap and the true residual
    grows; after the heal the whole swarm converges (checked by the caller)."""
    from sim.world.groups import group_course

    plan = load_plan("partition-halves")
    split = next(e for e in plan.events if e.kind == "partition")
    heal = next(e for e in plan.events if e.kind == "heal")
    tol = res.scenario.residual_tol * res.scenario.region.diameter
    halves = group_course(res, split.params["groups"], split.t, heal.t)
    true_at_heal = [s.residual for s in res.steps if s.t < heal.t][-1]
    for half in halves:
        assert half.residual[-1] < tol < half.residual[0]
        assert half.residual[-1] < 0.1 * true_at_heal
    assert true_at_heal > 10 * tol


def test_a_garbled_robot_is_counted_and_the_others_go_on(tmp_path: Path) -> None:
    """corrupt-1: everything robot 2 sends is garbled on the way to the other agents from
    0.2 s on. They drop and count it, stop waiting for robot 2 once its last data is
    older than the staleness limit, and carry on as the swarm of the 19 they can hear:
    their own residual (cells of the 19) falls below the tolerance. Nobody misses a
    deadline or leaves S. (Robot 2 itself hears everyone, so the true configuration is
    not a CVT.)"""
    from agents.hearing.heard import STALE_LIMIT
    from sim.world.groups import group_course

    sc = load_scenario("paper-uniform-20", duration=2.0)
    res = run_zenoh(
        SimConfig(sc, step_timeout=0.3), Launch(tmp_path, faults=load_plan("corrupt-1"))
    )
    assert len(res.steps) == 201 and res.missed == 0 and res.fallbacks == 0
    assert res.left_region == 0
    assert res.link.get("corrupt", 0) > 0 and res.dropped.get("agents", 0) > 0
    assert len(res.ids) == 20 and not res.removed
    # at most a position and a centroid wait per step while robot 2 is still recent
    assert res.stale <= 19 * 2 * (STALE_LIMIT + 1)
    others = [r for r in range(20) if r != 2]
    (course,) = group_course(res, [others], 0.0, sc.duration + 1.0)
    assert course.residual[-1] < sc.residual_tol * sc.region.diameter
    assert res.steps[-1].residual > 10 * course.residual[-1]


def _lossy_run(out: Path, seed: int) -> tuple[set, int]:
    """8 robots over Zenoh with drops, duplicates and corruption on all agent traffic
    from 0.1 to 0.6 s; returns the recorded decisions and the last step."""
    from faults.plan import plan_from_table
    from sim.record.replay import link_decisions

    events = [
        {"t": 0.1, "kind": "drop", "rate": 0.3, "until": 0.6},
        {"t": 0.1, "kind": "duplicate", "rate": 0.2, "until": 0.6},
        {"t": 0.1, "kind": "corrupt", "rate": 0.1, "until": 0.6, "robots": [1, 2]},
    ]
    plan = plan_from_table({"name": "lossy", "seed": seed, "events": events}, "test")
    sc = scenario_from_table(
        {
            "region": {"box": [0, 0, 1, 1]},
            "density": {"kind": "uniform"},
            "robots": {"count": 8, "seed": 1},
            "timing": {"duration": 0.8},
            "stop": {"residual_tol": 1e-12},  # no early stop: both runs end at 0.8 s
        },
        "lossy-8",
    )
    res = run_zenoh(SimConfig(sc, step_timeout=0.3), Launch(out, faults=plan))
    return link_decisions(out / "run.mcap"), res.steps[-1].k


def test_same_plan_and_seed_record_the_same_decisions_in_two_runs(tmp_path: Path) -> None:
    """Two whole runs with the same plan and seed make the same link-fault decisions on
    every sample (receiver, key, step) that reached the receiver in both; a third run
    with another seed makes others. Which samples reach a process depends on the tiles
    its robots hear, so on the run's own course: the test also checks that nearly all
    decided samples are common to the two runs. Decisions up to two steps before the end
    are compared: the last plans of a run carry the decisions made after them."""
    a, last_a = _lossy_run(tmp_path / "a", seed=5)
    b, last_b = _lossy_run(tmp_path / "b", seed=5)
    c, last_c = _lossy_run(tmp_path / "c", seed=6)
    end = min(last_a, last_b, last_c) - 2

    def upto(d: set) -> set:
        return {x for x in d if x[3] < end}

    def by_sample(d: set) -> dict[tuple, set[str]]:
        out: dict[tuple, set[str]] = {}
        for receiver, kind, key, k in upto(d):
            out.setdefault((receiver, key, k), set()).add(kind)
        return out

    assert len(upto(a)) > 500
    assert {x[1] for x in a} == {"drop", "duplicate", "corrupt"}
    assert all(10 <= x[3] < 60 for x in a)  # only inside the window [0.1, 0.6) s
    da, db = by_sample(a), by_sample(b)
    common = da.keys() & db.keys()
    assert len(common) >= 0.9 * max(len(da), len(db)), (len(common), len(da), len(db))
    assert all(da[s] == db[s] for s in common)
    overlap = len(upto(a) & upto(c)) / len(upto(a))
    assert overlap < 0.5, overlap


def test_a_process_knows_when_its_links_may_lose_samples() -> None:
    """LinkFaults.lossy: true while a message fault acts on what reaches the process (its
    window, its receivers) or a partition is in force; a slowed robot is late, not
    lost. Only then do an agent's waits end on a deadline (agents.node.agent)."""
    events = [
        {"t": 0.1, "kind": "drop", "rate": 0.5, "until": 0.2, "to": [5]},
        {"t": 0.3, "kind": "partition", "groups": [[0, 1], [2, 3]]},
        {"t": 0.4, "kind": "heal"},
        {"t": 0.5, "kind": "slow", "extra": 0.1},
    ]
    plan = plan_from_table({"name": "windows", "events": events}, "test")
    five, seven = LinkFaults(plan, [5], H_C), LinkFaults(plan, [7], H_C)
    assert [five.lossy(k) for k in (5, 10, 19, 20, 25)] == [False, True, True, False, False]
    assert not any(seven.lossy(k) for k in (10, 15, 19))  # the drop is only to robot 5
    assert all(seven.lossy(k) for k in (30, 35, 39)) and not seven.lossy(40)  # split
    assert not five.lossy(55)  # slow
