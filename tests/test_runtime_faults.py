"""Faults injected into a running swarm from another terminal:
``drhcc faults drop|delay|partition|heal|add|kill ... --swarm NAME --connect EP``."""

from __future__ import annotations

import json
import os
import signal
import subprocess
from pathlib import Path

import pytest

from agents.net import protocol
from agents.net.bus import Bus, make_config
from faults.plan import FaultPlanError
from faults.runtime import describe, stamp
from sim.launch.launcher import free_port
from sim.record.replay import load_recording
from tests.processes import drhcc, pid_gone, reap, start_run

ROOT = Path(__file__).resolve().parents[1]
SWARM = "rt"


def test_stamp_sets_the_sim_time_and_refuses_what_a_plan_would() -> None:
    """The simulator's stamp: t and until from the request; bad rates, unknown robots,
    a heal with nothing to heal and a time past the end are refused with the option named."""
    kw = {"known": range(8), "duration": 5.0, "partition_in_force": False}
    event, entry = stamp({"kind": "drop", "rate": 0.2}, 1.25, 0.5, **kw)
    assert (event.t, event.until, entry["keys"]) == (1.25, 1.75, "agent/**")
    assert describe(entry) == "drop rate 0.2 on agent/** from all to all, 1.25-1.75 s"
    with pytest.raises(FaultPlanError, match=r"^rate: must be in \[0, 1\]"):
        stamp({"kind": "drop", "rate": 2.0}, 1.0, None, **kw)
    with pytest.raises(FaultPlanError, match="unknown robot id 42"):
        stamp({"kind": "drop", "rate": 0.5, "robots": [42]}, 1.0, None, **kw)
    with pytest.raises(FaultPlanError, match="no partition is in force"):
        stamp({"kind": "heal"}, 1.0, None, **kw)
    with pytest.raises(FaultPlanError, match="the run ends at 5 s"):
        stamp({"kind": "drop", "rate": 0.5}, 5.0, None, **kw)
    with pytest.raises(FaultPlanError, match="stamped by the simulator"):
        stamp({"kind": "drop", "rate": 0.5, "t": 0.1}, 1.0, None, **kw)
    with pytest.raises(FaultPlanError, match="already in use"):
        stamp({"kind": "add", "id": 3}, 1.0, None, **kw)


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (("drop",), "--rate is required"),
        (("delay", "--jitter", "0.1"), "--mean is required"),
        (("partition", "--groups", "0-3"), "two groups"),
        (("kill",), "name the robots"),
        (("heal", "--for", "1"), "no window"),
        (("add", "--position", "half,way"), "--position"),
        (("kill", "3", "--to", "5"), "takes no --to"),
    ],
)
def test_bad_fault_options_are_refused_before_anything_is_sent(
    args: tuple[str, ...], says: str
) -> None:
    out = drhcc("faults", *args, "--connect", "tcp/127.0.0.1:9")
    assert out.returncode == 2 and says in out.stderr, out.stderr
    assert "Traceback" not in out.stderr


def test_no_swarm_to_inject_into_is_a_clear_error() -> None:
    port = free_port()  # nothing listens there
    out = drhcc("faults", "drop", "--rate", "0.5", "--connect", f"tcp/127.0.0.1:{port}")
    assert out.returncode == 1 and "no router answered" in out.stderr


def test_faults_injected_at_runtime_reach_the_swarm_and_the_recording(tmp_path: Path) -> None:
    """A held 8-robot swarm over Zenoh: link faults, a partition and its heal, an added
    robot and a kill from other processes; refused requests exit 2 and change nothing;
    a malformed request is dropped and counted; everything lands in the recording. The
    held run lasts until its Ctrl-C (60 s of sim time at most), however slow the
    machine is, and still writes every output."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    scenario = tmp_path / "held.toml"
    scenario.write_text(
        '[region]\nbox = [0, 0, 1, 1]\n[density]\nkind = "uniform"\n'
        "[robots]\ncount = 8\nseed = 1\n[timing]\nduration = 60.0\n"
    )
    out_dir = tmp_path / "out"
    run = start_run(
        str(scenario), "--hold", "--port", str(port), "--swarm", SWARM, "--out", str(out_dir)
    )
    added_pid = None
    try:
        assert run.stderr is not None
        lines = [run.stderr.readline() for _ in range(3)]  # agents, router, stepping
        assert ep in lines[1] and "residual" in lines[2], lines

        def inject(*args: str) -> subprocess.CompletedProcess[str]:
            return drhcc("faults", *args, "--swarm", SWARM, "--connect", ep)

        drop = inject("drop", "--rate", "0.3", "--for", "0.3")
        assert drop.returncode == 0 and "drop rate 0.3" in drop.stdout, drop.stderr
        split = inject("partition", "--groups", "0-3", "4-7")
        assert split.returncode == 0, split.stderr
        heal = inject("heal")
        assert heal.returncode == 0, heal.stderr
        again = inject("heal")
        assert again.returncode == 2 and "no partition is in force" in again.stderr
        bad = inject("drop", "--rate", "2")
        assert bad.returncode == 2 and "rate: must be in [0, 1]" in bad.stderr
        stranger = inject("kill", "42")
        assert stranger.returncode == 2 and "robot 42 is not in swarm" in stranger.stderr
        awake = inject("resume", "1")
        assert awake.returncode == 2 and "robot 1 is not paused" in awake.stderr
        add = inject("add", "--position", "0.5,0.5", "--log", str(tmp_path / "added.log"))
        assert add.returncode == 0 and "robot 8" in add.stdout, add.stderr
        added_pid = int(add.stdout.split("agent pid")[1].split()[0])
        with Bus(make_config("client", connect=[ep])) as bus:
            bus.watch_liveliness(protocol.key(SWARM, "alive", 3, "**"))
            kill = inject("kill", "3")
            assert kill.returncode == 0 and "robot 3" in kill.stdout, kill.stderr
            while (ev := bus.next_event(10.0)) is not None and ev.kind != "gone":
                pass  # robot 3's token: alive first (history), then gone when it dies
            assert ev is not None, "robot 3's token did not go"
            bus.put(protocol.key(SWARM, "fault", "request"), b"\xc1 not msgpack")
            # a signal asked for from another host is refused before anything happens
            reply_key = protocol.key(SWARM, "fault", "reply", "elsewhere")
            bus.subscribe(reply_key)
            request = {"event": {"kind": "kill", "robots": [1]}, "after": 0.0}
            bus.put(
                protocol.key(SWARM, "fault", "request"),
                protocol.encode("inject", 0, 0, **request, nonce="elsewhere", host="elsewhere"),
            )
            ev = bus.next_event(10.0)
            assert ev is not None and ev.key == reply_key
            reply = protocol.decode("injected", ev.payload)
            assert not reply["ok"] and "robot 1 runs on host" in reply["text"]
        run.send_signal(signal.SIGINT)  # a held run: Ctrl-C ends it at the next step
        stdout, stderr = run.communicate(timeout=240)
        assert run.returncode == 0, stderr[-2000:]
        assert "finishing at the next step" in stderr
    finally:
        reap(run)
        if added_pid is not None and not pid_gone(added_pid, 15.0):
            os.kill(added_pid, signal.SIGKILL)
            pytest.fail(f"the added agent (pid {added_pid}) outlived the swarm")
    summary = json.loads((out_dir / "summary.json").read_text())
    assert summary["sim_time"] < 60.0 and summary["converged"] is False  # cut short
    assert summary["link_faults"].get("drop", 0) > 0
    assert summary["link_faults"].get("partition", 0) > 0
    assert [(a["id"], a["cause"]) for a in summary["added"]] == [(8, "added")]
    assert [(r["id"], r["cause"]) for r in summary["removed"]] == [(3, "lost")]
    assert sorted(summary["ids"]) == [0, 1, 2, 4, 5, 6, 7, 8]
    assert summary["dropped"].get("not_msgpack", 0) >= 1
    texts = [e["text"] for e in summary["events"]]
    runtime = [t for t in texts if t.endswith("(runtime)")]
    assert [t.split()[1] for t in runtime] == ["drop", "partition", "heal", "add", "kill"]
    replayed, _ = load_recording(out_dir / "run.mcap")
    assert [t for _, t in replayed.events if t.endswith("(runtime)")] == runtime
    assert 3 not in replayed.steps[-1].ids and 8 in replayed.steps[-1].ids
