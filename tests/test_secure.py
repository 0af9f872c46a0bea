"""Secure mode: certificates (``drhcc keys``), mutual TLS, and the router's access control.

The router here is the product's: a router-mode session with ``sim.launch.access``'s rules,
on loopback; the clients hold the certificates ``drhcc keys`` made. A message that the
router should drop is followed by a legitimate one from the same session on the same
link (a sentinel): links deliver in order, so once the sentinel is in, the forged one
would have been too.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from agents.net import protocol
from agents.net.bus import Bus, make_config
from agents.net.tls import SecureDir, SecureDirError, common_name
from sim.launch.access import access_control
from sim.launch.keys import make_keys, plan_identities
from sim.launch.launcher import Launch, free_port, run_zenoh
from sim.node.config import SimConfig
from sim.record.replay import republish
from sim.world.scenario import load_scenario
from tests.processes import drhcc, pid_gone, reap, start_run

SWARM = "drhcc/s"
WAIT = 5.0  # [s] at most, for an event that must come
#: [s] at most, for a loop of waits to see what it waits for (a route, a sentinel)
DEADLINE = 20.0


@pytest.fixture(scope="module")
def keys(tmp_path_factory: pytest.TempPathFactory) -> SecureDir:
    root = tmp_path_factory.mktemp("keys") / "k"
    make_keys(root, list(range(6)))
    return SecureDir.load(root)


class Router:
    """The secure router on loopback, and clients of it by identity."""

    def __init__(self, keys: SecureDir) -> None:
        self.keys = keys
        self.endpoint = f"tls/127.0.0.1:{free_port()}"
        self.bus = Bus(
            make_config(
                "router",
                listen=[self.endpoint],
                secure=keys,
                identity="sim",
                access=access_control(keys),
            )
        )
        self.clients: list[Bus] = []

    def client(self, identity: str, secure: SecureDir | None = None) -> Bus:
        bus = Bus(
            make_config(
                "client",
                connect=[self.endpoint],
                connect_timeout_ms=3000,
                secure=secure or self.keys,
                identity=identity,
            )
        )
        self.clients.append(bus)
        return bus

    def close(self) -> None:
        for bus in self.clients:
            bus.close()
        self.bus.close()


@pytest.fixture
def router(keys: SecureDir) -> Iterator[Router]:
    r = Router(keys)
    try:
        yield r
    finally:
        r.close()


def _keys_until(bus: Bus, sentinel: str, kind: str = "put") -> list[str]:
    """The keys of the events on bus up to and including the sentinel's, within DEADLINE
    (and WAIT for each)."""
    seen: list[str] = []
    deadline = time.monotonic() + DEADLINE
    while True:
        left = deadline - time.monotonic()
        ev = bus.next_event(min(WAIT, left)) if left > 0 else None
        assert ev is not None, (
            f"the sentinel {sentinel} never came within {DEADLINE} s; saw {len(seen)} events, "
            f"the last {seen[-10:]}"
        )
        if ev.kind == kind or ev.kind == "put":
            seen.append(ev.key)
        if ev.key == sentinel:
            return seen


def _route_up(sender: Bus, key: str, *receivers: Bus) -> None:
    """Put on key until every receiver has it, within DEADLINE: the route from sender
    is up (a client's publisher sends only once it has heard of a subscriber). Then
    drain them."""
    waiting = list(receivers)
    deadline = time.monotonic() + DEADLINE
    while waiting:
        assert time.monotonic() < deadline, (
            f"{len(waiting)} of {len(receivers)} receivers never got {key} within {DEADLINE} s"
        )
        sender.put(key, b"warm-up")
        for bus in list(waiting):
            ev = bus.next_event(0.2)
            if ev is not None and ev.key == key:
                waiting.remove(bus)
    for bus in receivers:
        while bus.next_event(0.05) is not None:
            pass


def test_an_agent_speaks_only_for_its_own_robots(router: Router) -> None:
    """Robot 3's certificate may put on agent/3/**; its puts on another robot's keys, on
    the world's keys and on fault requests reach neither robot 4 nor the simulator."""
    robot3, robot4 = router.client("robot-3"), router.client("robot-4")
    router.bus.subscribe(f"{SWARM}/**", remote_only=True)
    robot4.subscribe(f"{SWARM}/**")
    sentinel = f"{SWARM}/agent/3/tile/0/0/position"
    _route_up(robot3, sentinel, robot4, router.bus)
    forged = [
        f"{SWARM}/agent/4/tile/0/0/position",
        f"{SWARM}/agent/4/plan",
        f"{SWARM}/robot/4/pose",
        f"{SWARM}/sim/control",
        f"{SWARM}/sim/world",
        f"{SWARM}/fault/request",
    ]
    for key in forged:
        robot3.put(key, b"forged")
    robot3.put(sentinel, b"own")
    at_robot4 = _keys_until(robot4, sentinel)
    at_sim = _keys_until(router.bus, sentinel)
    assert not set(forged) & set(at_robot4), at_robot4
    assert not set(forged) & set(at_sim), at_sim


def test_only_the_operator_requests_faults(router: Router) -> None:
    operator, robot0 = router.client("operator"), router.client("robot-0")
    router.bus.subscribe(f"{SWARM}/**", remote_only=True)
    request = f"{SWARM}/fault/request"
    _route_up(operator, request, router.bus)
    _route_up(robot0, f"{SWARM}/agent/0/plan", router.bus)
    robot0.put(request, b"from a robot")
    robot0.put(f"{SWARM}/agent/0/plan", b"sentinel")
    operator.put(f"{SWARM}/robot/1/pose", b"forged")  # the operator is not the world
    operator.put(request, b"from the operator")
    got: list[tuple[str, bytes]] = []
    while len(got) < 2:
        ev = router.bus.next_event(WAIT)
        assert ev is not None, got
        got.append((ev.key, ev.payload))
    assert sorted(got) == [
        (f"{SWARM}/agent/0/plan", b"sentinel"),
        (request, b"from the operator"),
    ]


def test_a_forged_liveliness_token_is_seen_by_nobody(router: Router) -> None:
    robot3, watcher = router.client("robot-3"), router.client("robot-5")
    robot3.token(f"{SWARM}/alive/4/forged")
    robot3.token(f"{SWARM}/alive/sim/forged")
    robot3.token(f"{SWARM}/alive/3/own")  # declared last: the sentinel
    watcher.watch_liveliness(f"{SWARM}/alive/**")
    seen = _keys_until(watcher, f"{SWARM}/alive/3/own", kind="alive")
    assert seen == [f"{SWARM}/alive/3/own"]


def test_a_reply_with_another_robots_sample_is_dropped(router: Router) -> None:
    """Agents answer tile queries; one may answer only with its own robots' samples."""
    robot3, asker = router.client("robot-3"), router.client("robot-5")

    def replies(_selector: str) -> list[tuple[str, bytes]]:
        return [
            (f"{SWARM}/agent/4/tile/0/0/position", b"forged"),
            (f"{SWARM}/agent/3/tile/0/0/position", b"own"),
        ]

    robot3.answer(f"{SWARM}/agent/*/tile/**", replies)
    got: list[str] = []
    deadline = time.monotonic() + DEADLINE
    while not got:  # until the queryable's declaration has reached the router
        assert time.monotonic() < deadline, (
            f"no reply to a tile query within {DEADLINE} s (robot 3's queryable never seen)"
        )
        got = [ev.key for ev in asker.query(f"{SWARM}/agent/*/tile/0/0/**", 1.0)]
    assert got == [f"{SWARM}/agent/3/tile/0/0/position"]


def test_strangers_cannot_connect(router: Router, tmp_path: Path) -> None:
    """No certificate, a certificate of another authority, or plain TCP: refused."""
    make_keys(tmp_path / "other", [3])
    other = SecureDir.load(tmp_path / "other")
    with pytest.raises(Exception, match="Unable to connect"):
        router.client("robot-3", secure=other)
    no_cert = make_config("client", connect=[router.endpoint], connect_timeout_ms=2000)
    no_cert.insert_json5(
        "transport/link/tls", json.dumps({"root_ca_certificate": str(router.keys.ca)})
    )
    with pytest.raises(Exception, match="Unable to connect"):
        Bus(no_cert)
    plain = router.endpoint.replace("tls/", "tcp/")
    with pytest.raises(Exception, match="Unable to connect"):
        Bus(make_config("client", connect=[plain], connect_timeout_ms=2000))


def test_a_secure_run_equals_the_plain_run(tmp_path: Path) -> None:
    """Same scenario over mutual TLS and access control, and over plain TCP: the same
    trajectory to the bit, nothing dropped; the secure recording republishes onto a
    secure router (replay --republish --secure) sample for sample."""
    scenario = load_scenario("triangle-uniform-10", duration=0.3)
    make_keys(tmp_path / "keys", scenario.ids)
    keys = SecureDir.load(tmp_path / "keys")
    # the default step timeout: lockstep waits for liveness, so no wait runs out
    secure = run_zenoh(SimConfig(scenario), Launch(tmp_path / "secure", secure=keys))
    plain = run_zenoh(SimConfig(scenario), Launch(tmp_path / "plain"))
    assert secure.exact and plain.exact and secure.missed == 0 and secure.stale == 0
    assert len(secure.steps) == len(plain.steps) > 0
    for a, b in zip(secure.steps, plain.steps, strict=True):
        assert np.array_equal(a.positions, b.positions), f"step {a.k} differs"
    # the recording republishes onto a secure router, as the simulator's identity
    router = Router(keys)
    try:
        router.bus.subscribe("drhcc/default/**", remote_only=True)  # within the rules
        sent = republish(tmp_path / "secure" / "run.mcap", [router.endpoint], 20.0, keys)
        got = 0
        while got < sent and router.bus.next_event(WAIT) is not None:
            got += 1
    finally:
        router.close()
    assert sent > 0 and got == sent


def test_identities_per_robot_and_per_host() -> None:
    per_robot = plan_identities([0, 1, 2])
    assert [(i.name, i.robots) for i in per_robot if i.role == "agent"] == [
        ("robot-0", (0,)),
        ("robot-1", (1,)),
        ("robot-2", (2,)),
    ]
    hosts = plan_identities(list(range(10)), ["a", "b=0,1", "c"])
    agents = {i.name: i.robots for i in hosts if i.role == "agent"}
    assert agents == {"a": (2, 3, 4, 5), "b": (0, 1), "c": (6, 7, 8, 9)}
    assert sorted(r for ids in agents.values() for r in ids) == list(range(10))


@pytest.mark.parametrize(
    ("hosts", "says"),
    [
        (["a=0-3"], "have no host"),
        (["a=0-4", "a"], "taken"),
        (["sim=0-4"], "taken"),
        (["a=9"], "not in --robots"),
        (["a/b"], "a name is"),
    ],
)
def test_bad_hosts_are_refused(hosts: list[str], says: str) -> None:
    with pytest.raises(SecureDirError, match=says):
        plan_identities(list(range(5)), hosts)


def test_the_agent_picks_the_identity_that_speaks_for_its_robots(tmp_path: Path) -> None:
    make_keys(tmp_path / "k", list(range(6)), ["left=0-2", "right=3-5"])
    keys = SecureDir.load(tmp_path / "k")
    assert keys.for_robots([4, 5]).name == "right"
    assert keys.for_robots([0]).cn == common_name("left")
    with pytest.raises(SecureDirError, match=r"speaks for robots \[2, 3\]"):
        keys.for_robots([2, 3])


def test_keys_cli_makes_the_directory_and_refuses_bad_input(tmp_path: Path) -> None:
    out = drhcc("keys", str(tmp_path / "k"), "--robots", "0-2", timeout=60)
    assert out.returncode == 0, out.stderr
    keys = SecureDir.load(tmp_path / "k")
    assert [i.name for i in keys.agents()] == ["robot-0", "robot-1", "robot-2"]
    for name in ("sim", "operator", "robot-1"):
        cert, key = keys.files(name)
        assert key.stat().st_mode & 0o077 == 0, f"{key} is readable by others"
    again = drhcc("keys", str(tmp_path / "k"), "--robots", "0-2", timeout=60)
    assert again.returncode == 2 and "already holds keys" in again.stderr
    bad = drhcc("keys", str(tmp_path / "k2"), "--robots", "zero", timeout=60)
    assert bad.returncode == 2 and "--robots" in bad.stderr


def test_secure_options_refuse_bad_input(tmp_path: Path) -> None:
    missing = drhcc("run", "paper-lqr-3-near", "--secure", str(tmp_path / "none"), timeout=60)
    assert missing.returncode == 2 and "drhcc keys" in missing.stderr
    make_keys(tmp_path / "k", [0, 1, 2])
    local = drhcc(
        "run", "paper-lqr-3-near", "--secure", str(tmp_path / "k"), "--transport", "local"
    )
    assert local.returncode == 2 and "--transport zenoh" in local.stderr
    agent = drhcc("agent", "--ids", "5", "--secure", str(tmp_path / "k"), timeout=60)
    assert agent.returncode == 2 and "speaks for robots [5]" in agent.stderr


def test_an_open_insecure_router_says_so(tmp_path: Path) -> None:
    """drhcc sim listening beyond loopback without --secure warns in one line."""
    port = free_port()
    out = drhcc(
        "sim",
        "paper-lqr-3-near",
        "--listen",
        f"tcp/0.0.0.0:{port}",
        "--out",
        str(tmp_path),
        "--startup-timeout",
        "0.5",
        timeout=60,
    )
    warnings = [line for line in out.stderr.splitlines() if "anyone who reaches" in line]
    assert len(warnings) == 1, out.stderr
    quiet = drhcc(
        "sim",
        "paper-lqr-3-near",
        "--listen",
        f"tcp/127.0.0.1:{port}",
        "--out",
        str(tmp_path / "b"),
        "--startup-timeout",
        "0.5",
        timeout=60,
    )
    assert "anyone who reaches" not in quiet.stderr


def test_the_operator_steers_a_secure_swarm_and_a_robot_cannot(tmp_path: Path) -> None:
    """A held 5-robot secure run: the operator's certificate kills robot 3 and adds
    robot 5 (whose agent connects with its own certificate); robot 0's certificate puts
    a kill of robot 1 and garbage on fault/request, and neither reaches the simulator,
    while garbage it puts next on its own key does."""
    make_keys(tmp_path / "k", list(range(6)))
    keys = SecureDir.load(tmp_path / "k")
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    scenario = tmp_path / "held.toml"
    scenario.write_text(
        '[region]\nbox = [0, 0, 1, 1]\n[density]\nkind = "uniform"\n'
        "[robots]\ncount = 5\nseed = 1\n[timing]\nduration = 60.0\n"
    )
    out_dir = tmp_path / "out"
    swarm = "sec"
    run = start_run(
        *(str(scenario), "--hold", "--port", str(port), "--swarm", swarm),
        *("--out", str(out_dir), "--secure", str(keys.root)),
    )
    added_pid = None
    try:
        assert run.stderr is not None
        lines = [run.stderr.readline() for _ in range(3)]  # agents, router, stepping
        assert ep in lines[1] and "residual" in lines[2], lines

        def operator(*args: str) -> subprocess.CompletedProcess[str]:
            return drhcc("faults", *args, "--swarm", swarm, "--connect", ep, "--secure",
                         str(keys.root))  # fmt: skip

        robot0 = Bus(make_config("client", connect=[ep], secure=keys, identity="robot-0"))
        with robot0:
            # the simulator's token seen: the router has told robot 0 what it routes
            robot0.watch_liveliness(protocol.key(swarm, "alive", "sim", "**"))
            assert robot0.next_event(WAIT) is not None
            request = {"event": {"kind": "kill", "robots": [1]}, "after": 0.0}
            robot0.put(
                protocol.key(swarm, "fault", "request"),
                protocol.encode("inject", 0, 0, **request, nonce="n", host="h"),
            )
            robot0.put(protocol.key(swarm, "fault", "request"), b"\xc1 not msgpack")
            # the sentinel: garbage on robot 0's own key does reach the simulator
            robot0.put(protocol.key(swarm, "agent", 0, "plan"), b"\xc1 not msgpack")
        add = operator("add", "--id", "5", "--position", "0.5,0.5", "--log",
                       str(tmp_path / "added.log"))  # fmt: skip
        assert add.returncode == 0 and "robot 5" in add.stdout, add.stderr
        added_pid = int(add.stdout.split("agent pid")[1].split()[0])
        kill = operator("kill", "3")
        assert kill.returncode == 0 and "robot 3" in kill.stdout, kill.stderr
        run.send_signal(signal.SIGINT)
        _, stderr = run.communicate(timeout=240)
        assert run.returncode == 0, stderr[-2000:]
    finally:
        reap(run)
        if added_pid is not None and not pid_gone(added_pid, 15.0):
            os.kill(added_pid, signal.SIGKILL)
            pytest.fail(f"the added agent (pid {added_pid}) outlived the swarm")
    summary = json.loads((out_dir / "summary.json").read_text())
    assert [(a["id"], a["cause"]) for a in summary["added"]] == [(5, "added")]
    assert [(r["id"], r["cause"]) for r in summary["removed"]] == [(3, "lost")]
    assert sorted(summary["ids"]) == [0, 1, 2, 4, 5]  # robot 1 was never killed
    # the sentinel only: the garbage on fault/request reached nobody
    assert summary["dropped"].get("not_msgpack", 0) == 1, summary["dropped"]
    runtime = [e["text"] for e in summary["events"] if e["text"].endswith("(runtime)")]
    assert [t.split()[1] for t in runtime] == ["add", "kill"]
