"""Three hosts on one machine: the simulator (and router) and two agent hosts, each in its
own network namespace, talking over TCP across a bridge.

Needs root and iproute2; skips with the reason otherwise. Every address is on the
private 10.231.7.0/24 that exists only inside the test's namespaces (sim .1, host A .2,
host B .3); no traffic goes anywhere else.
"""

from __future__ import annotations

import json
import select
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from agents.net import protocol
from sim.record.recording import read_messages
from sim.record.replay import load_recording
from sim.world.records import RunResult
from tests.foxglove_log import log_text
from tests.netns import Hosts, NetnsUnavailable, stop_processes
from tests.processes import ROOT, project_env

SCENARIO = "paper-uniform-20"
SWARM = "mh"
PORT = 7447
PRECHECK_PORT = 7446
SIM_WAIT = 160.0  # [s] for the whole run, start-up included (it takes ~60-90 s)
AGENTS_WAIT = 20.0  # [s] for the agents to leave after the sim's stop


@pytest.fixture
def hosts() -> Iterator[Hosts]:
    """sim, a and b namespaces on one bridge; torn down even when the test fails."""
    try:
        net = Hosts.create({"sim": 1, "a": 2, "b": 3})
    except NetnsUnavailable as err:
        print(f"test_multihost skipped: {err}", file=sys.stderr)
        pytest.skip(str(err))
    try:
        try:
            net.check_tcp("sim", ["a", "b"], PRECHECK_PORT, timeout=5.0)
        except NetnsUnavailable as err:
            print(f"test_multihost skipped: {err}", file=sys.stderr)
            pytest.skip(f"namespaces made but not connected: {err}")
        yield net
    finally:
        net.destroy()
        assert net.leftovers() == [], "namespaces left behind"


def _start(hosts: Hosts, host: str, args: list[str], **streams: Any) -> subprocess.Popen[str]:
    """``python args`` in host's namespace, from the repository with ``project_env()``; stdin,
    stdout and stderr go to DEVNULL unless ``streams`` names them."""
    std = {"stdin": subprocess.DEVNULL, "stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    return subprocess.Popen(
        hosts.exec_argv(host, [sys.executable, *args]), cwd=ROOT, env=project_env(), text=True,
        **{**std, **streams},
    )  # fmt: skip


def _tail(path: Path, lines: int = 40) -> str:
    try:
        text = path.read_text(errors="replace")
    except OSError as err:
        return f"({err})"
    # the progress bar rewrites one line with \r; keep only its last state
    return "\n".join(line.rsplit("\r", 1)[-1] for line in text.splitlines()[-lines:])


#: (scenario, robots of host A, of host B, simulated duration [s] or None: the file's)
SWARMS = {
    "20": (SCENARIO, "0-9", "10-19", None),
    "200": ("swarm-200", "0-99", "100-199", 0.25),
    # mutual TLS and the router's access control, one identity per host: the same
    # trajectory as in process (which the plain run equals too)
    "20-secure": (SCENARIO, "0-9", "10-19", 0.5),
    # every robot on its own timer, the simulator on the wall clock at a quarter speed:
    # the 20 converge (a real-time run is not the in-process run to the bit)
    "20-realtime": (SCENARIO, "0-9", "10-19", None),
}


@pytest.mark.timeout(180)
@pytest.mark.parametrize("size", list(SWARMS))
def test_sim_and_two_agent_hosts_in_namespaces(hosts: Hosts, tmp_path: Path, size: str) -> None:
    """20 robots on two agent hosts converge, in lockstep and in real time; 200 robots
    step in lockstep for 25 updates and equal the in-process run to the bit, and so do 20
    robots of a secure swarm (each host with its own certificate, the router's name its
    address on the bridge). The sim host records every robot's plans."""
    scenario, ids_a, ids_b, duration = SWARMS[size]
    extra = ["--duration", str(duration)] if duration is not None else []
    out = tmp_path / "run"
    logs = tmp_path / "logs"
    logs.mkdir()
    endpoint = f"tcp/{hosts.addr['sim']}:{PORT}"
    secure: list[str] = []
    clock = ["--realtime", "--speed", "0.25"] if size.endswith("realtime") else []
    if size.endswith("secure"):
        from sim.launch.keys import make_keys

        hosts_ids = [f"host-a={ids_a}", f"host-b={ids_b}"]
        ids = list(range(int(size.split("-")[0])))
        make_keys(tmp_path / "keys", ids, hosts_ids, router_names=[hosts.addr["sim"]])
        secure = ["--secure", str(tmp_path / "keys")]
        endpoint = f"tls/{hosts.addr['sim']}:{PORT}"
    commands = {
        "sim": (
            "sim",
            [
                "-m", "sim.cli", "sim", scenario, "--listen", endpoint, "--swarm", SWARM,
                "--out", str(out), "--startup-timeout", "120", *extra, *secure, *clock,
            ],
        ),
        "agent-a": ("a", ["-m", "agents.node", "--ids", ids_a, "--connect", endpoint,
                          "--swarm", SWARM, *secure]),
        "agent-b": ("b", ["-m", "agents.node", "--ids", ids_b, "--connect", endpoint,
                          "--swarm", SWARM, *secure]),
    }  # fmt: skip
    procs: dict[str, subprocess.Popen[str]] = {}
    files = []
    start = time.monotonic()
    ok = False
    try:
        for name, (host, args) in commands.items():
            stdout = (logs / f"{name}.out").open("w")
            stderr = (logs / f"{name}.err").open("w")
            files += [stdout, stderr]
            procs[name] = _start(hosts, host, args, stdout=stdout, stderr=stderr)
        try:
            sim_rc = procs["sim"].wait(timeout=SIM_WAIT)
        except subprocess.TimeoutExpired:
            pytest.fail(f"the simulator did not finish within {SIM_WAIT:.0f} s")
        assert sim_rc == 0, f"sim exited with {sim_rc}"
        for name in ("agent-a", "agent-b"):
            try:
                rc = procs[name].wait(timeout=AGENTS_WAIT)
            except subprocess.TimeoutExpired:
                pytest.fail(f"{name} still running {AGENTS_WAIT:.0f} s after the sim's stop")
            assert rc == 0, f"{name} exited with {rc}"
        ok = True
    finally:
        stop_processes(list(procs.values()))
        for f in files:
            f.close()
        elapsed = time.monotonic() - start
        print(f"\nmulti-host run: {elapsed:.1f} s, exit codes "
              + ", ".join(f"{n}={p.returncode}" for n, p in procs.items()))  # fmt: skip
        if not ok:
            for name in procs:
                print(f"--- {name} stderr ---\n{_tail(logs / f'{name}.err')}")
                print(f"--- {name} stdout ---\n{_tail(logs / f'{name}.out')}")
    assert all(p.poll() is not None for p in procs.values()), "a started process is alive"

    summary = json.loads((out / "summary.json").read_text())
    print(
        f"summary: {summary['steps']} updates, sim time {summary['sim_time']:.2f} s, "
        f"final residual {summary['final_residual']:.2e} (tol {summary['residual_tol']:.2e}), "
        f"missed {summary['missed']}, dropped {summary['dropped']}"
    )
    ids = list(range(int(size.split("-")[0])))
    assert summary["ids"] == ids
    assert summary["missed"] == 0
    assert summary["clock"] == ("realtime" if clock else "lockstep")
    if duration is None:
        assert summary["converged"] is True
        assert summary["final_residual"] < summary["residual_tol"]
    else:  # lockstep over the bridge equals the in-process run, update for update
        from sim.world.local import run_local
        from sim.world.scenario import load_scenario

        res, _ = load_recording(out / "run.mcap")
        local = run_local(load_scenario(scenario, duration=duration))
        assert len(res.steps) == len(local.steps)
        for a, b in zip(res.steps, local.steps, strict=True):
            assert np.array_equal(a.positions, b.positions), f"step {a.k} differs"

    messages, complete = read_messages(out / "run.mcap")
    assert complete, "run.mcap is not complete (no footer or a damaged chunk)"
    topics: dict[str, int] = {}
    for m in messages:
        topics[m.topic] = topics.get(m.topic, 0) + 1
    prefix = f"drhcc/{SWARM}"
    planned = {  # a process sends its robots' plans in one batch, under the first's key
        msg["id"]
        for m in messages
        if m.topic.startswith(f"{prefix}/agent/") and m.topic.endswith("/plan")
        for msg in protocol.decode_batch("plan", m.data, int(m.topic.split("/")[3]))
    }
    no_plans = [rid for rid in ids if rid not in planned]
    assert no_plans == [], f"no recorded plans from robots {no_plans}"
    assert topics.get(f"{prefix}/world/positions") == summary["steps"] + 1


def _announced_neighbours(
    res: RunResult, mcap: Path, removed: dict[int, dict], returned: dict[int, dict]
) -> dict[str, int]:
    """Check the neighbour set every robot in the world announced in its recorded
    centroids (its agent's own cell, not the simulator's): it names no robot that is out
    of the world at that step, and when the agent claims the cell exact it is the
    simulator's neighbour set of that robot at that step (``world/neighbours``). Returns
    how many announcements were checked: all, while gone, claimed exact (and both)."""
    steps = {s.k: s for s in res.steps}
    counts = {"all": 0, "while_gone": 0, "exact": 0, "exact_while_gone": 0}
    for m in read_messages(mcap)[0]:
        if "/agent/" not in m.topic or not m.topic.endswith("/centroid"):
            continue
        for entry in protocol.decode_batch("centroid", m.data, int(m.topic.split("/")[3])):
            step = steps.get(entry["k"])
            if step is None or entry["id"] not in res.step_ids(step):
                continue  # a robot out of the world, or a step not recorded: no claim
            said = tuple(entry["neighbours"])
            gone = {r for r in removed if removed[r]["t"] <= step.t < returned[r]["t"]}
            assert not gone & set(said), (entry["id"], step.k, sorted(gone & set(said)))
            counts["all"] += 1
            counts["while_gone"] += bool(gone)
            if entry.get("exact") is True:
                own = step.neighbours[res.step_ids(step).index(entry["id"])]
                assert said == own, (entry["id"], step.k, said, own)
                counts["exact"] += 1
                counts["exact_while_gone"] += bool(gone)
    return counts


def _gone_robot(text: str) -> int | None:
    """The robot of a recorded token loss ``gone drhcc/<swarm>/alive/<id>/...``."""
    parts = text.split("/")
    if text.startswith("gone ") and len(parts) >= 4 and parts[3].isdigit():
        return int(parts[3])
    return None


CUT = 5.0  # [s] of wall time host B's link is down: five leases, within the agents' grace
SETTLED = 3  # [updates] after host B's robots are back, the residual must fall under tol


def _next_line(proc: subprocess.Popen[str], until: float, waiting_for: str) -> str:
    """The next line proc prints, by the monotonic deadline (else fail naming it)."""
    assert proc.stdout is not None
    ready, _, _ = select.select([proc.stdout], [], [], max(until - time.monotonic(), 0.0))
    line = proc.stdout.readline() if ready else ""
    if not line:
        pytest.fail(f"the swarm watcher saw no {waiting_for} in time (or ended)")
    return line


@pytest.mark.timeout(300)
def test_a_cut_host_is_noticed_dropped_and_taken_back(hosts: Hosts, tmp_path: Path) -> None:
    """Host B's link goes down for 5 s mid-run: its 10 robots are noticed by the lease
    and removed (cause lost) and are in no neighbour set while gone. B's agent keeps its
    robots (the outage is within its grace); when the link is back it reconnects, its
    robots return, and the 20 converge again. A watcher on the sim's host awaits the
    tokens and the residual, so the held run is ended (Ctrl-C) once that happened."""
    out = tmp_path / "run"
    logs = tmp_path / "logs"
    logs.mkdir()
    endpoint = f"tcp/{hosts.addr['sim']}:{PORT}"
    sim_cmd = [
        "-m", "sim.cli", "sim", SCENARIO, "--listen", endpoint, "--swarm", SWARM,
        "--out", str(out), "--startup-timeout", "120", "--hold", "--duration", "600",
    ]  # fmt: skip
    procs: dict[str, subprocess.Popen[str]] = {}
    files = []
    b_ids = {str(i) for i in range(10, 20)}  # as the watcher prints them
    try:
        procs["sim"] = _start(hosts, "sim", sim_cmd, stderr=subprocess.PIPE)
        watch = ["-m", "tests.swarm_watch", endpoint, SWARM]
        procs["watch"] = _start(hosts, "sim", watch, stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        for name, host, ids in (("agent-a", "a", "0-9"), ("agent-b", "b", "10-19")):
            stderr = (logs / f"{name}.err").open("w")
            files.append(stderr)
            argv = ["-m", "agents.node", "--ids", ids, "--connect", endpoint]
            procs[name] = _start(hosts, host, [*argv, "--swarm", SWARM], stderr=stderr)
        until = time.monotonic() + SIM_WAIT
        while not (words := _next_line(procs["watch"], until, "step 20").split()) or not (
            words[0] == "metrics" and int(words[1]) >= 20  # the swarm is under way
        ):
            pass
        cut_ns = time.time_ns()
        hosts.set_link("b", up=False)
        time.sleep(CUT)  # the fault itself lasts this long; nothing is awaited here
        hosts.set_link("b", up=True)
        # await B's robots gone (noticed by the lease), back, and the swarm converged
        left: set[str] = set()
        back: set[str] = set()
        back_at: int | None = None  # the last metrics step seen when all were back
        tol = 1e-3 * np.sqrt(2.0)  # paper-uniform-20: residual_tol diam(S)
        while True:
            word, *rest = _next_line(procs["watch"], until, "return of host B").split()
            if word == "gone" and rest[0] in b_ids:
                left.add(rest[0])
            elif word == "alive" and rest[0] in left:
                back.add(rest[0])
            elif word == "metrics" and back == b_ids:
                k, residual = int(rest[0]), float(rest[1])
                back_at = k if back_at is None else back_at
                if k >= back_at + SETTLED and residual < tol:
                    break
        procs["sim"].send_signal(signal.SIGINT)  # a held run: it ends at the next step
        try:
            rest_err = procs["sim"].communicate(timeout=SIM_WAIT)[1]
        except subprocess.TimeoutExpired:
            pytest.fail(f"the simulator did not finish within {SIM_WAIT:.0f} s")
        assert procs["sim"].returncode == 0, rest_err[-2000:]
        for name in ("agent-a", "agent-b"):
            assert procs[name].wait(timeout=AGENTS_WAIT) == 0, _tail(logs / f"{name}.err")
    finally:
        if "watch" in procs and procs["watch"].stdin is not None:
            procs["watch"].stdin.close()  # it ends when its stdin closes
        stop_processes(list(procs.values()))
        for f in files:
            f.close()

    summary = json.loads((out / "summary.json").read_text())
    host_b = set(range(10, 20))
    removed = {r["id"]: r for r in summary["removed"]}
    returned = {a["id"]: a for a in summary["added"]}
    assert set(removed) == host_b and all(r["cause"] == "lost" for r in removed.values())
    assert set(returned) == host_b and all(a["cause"] == "returned" for a in returned.values())
    assert summary["ids"] == list(range(20))
    # the 20 converged again: the recording has the update the watcher saw under the
    # tolerance (not necessarily the last one: the held run ends a step or two after the
    # watcher's Ctrl-C, and the largest distance to a centroid need not fall every update)
    res, _ = load_recording(out / "run.mcap")
    back = max(a["t"] for a in returned.values())
    after = [s.residual for s in res.steps if s.t >= back and len(s.ids) == 20]
    assert min(after) < summary["residual_tol"]
    assert summary["left_region"] == 0
    for step in res.steps:
        gone = {r for r in host_b if removed[r]["t"] <= step.t < returned[r]["t"]}
        assert not gone & set(res.step_ids(step))
    # the agents' own cells: what each robot announced in its centroids, against the world
    checks = _announced_neighbours(res, out / "run.mcap", removed, returned)
    assert checks["while_gone"] >= 10 * 5, checks  # host A's robots, over 5 updates at least
    assert checks["exact_while_gone"] > 0 and checks["exact"] > 20 * 20, checks
    # how soon the cut was noticed [ms of wall time]: the recorded token losses (the log
    # time of a foxglove/log record is when the sim saw it); a figure, not an assertion
    gone_ms = [
        (m.log_time_ns - cut_ns) / 1e6
        for m in read_messages(out / "run.mcap")[0]
        if m.topic == f"drhcc/{SWARM}/foxglove/log"
        and m.log_time_ns > cut_ns
        and _gone_robot(log_text(m.data)) in host_b
    ]
    assert len(gone_ms) >= 10
    print(
        f"cut host B for {CUT} s: tokens gone after {min(gone_ms):.0f}-{max(gone_ms):.0f} ms, "
        f"removed at t = {min(r['t'] for r in removed.values()):.2f} s, "
        f"back at t = {min(a['t'] for a in returned.values()):.2f} s; "
        f"announced neighbour sets checked {checks}"
    )
