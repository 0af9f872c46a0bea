"""The image and compose.yaml as a user runs them: the simulator (and router) and two
agent hosts of ten robots each, in three containers on a bridge network.

The test starts a Docker engine of its own (tests/containers.py) and imports a Debian
base image made with debootstrap (cached between runs on one machine). It builds the
image from the Dockerfile with a wheelhouse made here as the build context (no network
in the build), runs ``docker-compose up`` on the repository's compose.yaml with a short
held run, kills the agents-b container once the swarm has converged, and checks the
recording that lands on the host. It needs root, docker.io, docker-compose and
debootstrap (.ci/run installs them) and, the first time, a reachable Debian mirror; it
skips with the reason otherwise. ``-s`` shows how long each step took.
"""

from __future__ import annotations

import json
import queue
import re
import shutil
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from datetime import datetime
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
import pytest

from agents.net.bus import LEASE_MS
from agents.net.liveness import rejoin_window
from sim.record.recording import read_messages
from sim.record.replay import load_recording
from sim.world.scenario import load_scenario
from tests.containers import ContainersUnavailable, Engine, base_image
from tests.foxglove_log import log_text

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = "paper-uniform-20"  # compose.yaml's
PROJECT = "drhcctest"
IMAGE = "drhcc:test"
SWARM = "ctest"
DURATION = 3.0  # [s] simulated, held; the swarm converges by 1 s, then the kill
USER = "65534:65534"  # DRHCC_USER: the simulator writes the recording as nobody
KILLED = list(range(10, 20))  # agents-b's robots
UP_WAIT = 150.0  # [s] from `up` to convergence, start-up included
END_WAIT = 120.0  # [s] from the kill to the exit of every container
PROGRESS = re.compile(r"^sim[-_]1\s*\|.* t = (\S+) / \S+ s\s+residual (\S+) m")
FORWARD = Path("/proc/sys/net/ipv4/ip_forward")
SOURCES = ("pyproject.toml", "README.md", "agents", "sim", "faults")

TIMES: dict[str, float] = {}  # [s] per step, printed when the engine stops


def _say(text: str) -> None:
    print(f"test_containers: {text}", file=sys.stderr, flush=True)


@contextmanager
def _timed(name: str) -> Iterator[None]:
    start = time.monotonic()
    try:
        yield
    finally:
        TIMES[name] = time.monotonic() - start


def _skip(reason: str) -> NoReturn:
    _say(f"skipped: {reason}")
    pytest.skip(reason)


@pytest.fixture(scope="module")
def engine() -> Iterator[Engine]:
    """A dockerd of the test's own, stopped by PID at the end (skip if none can run)."""
    try:
        with _timed("engine start"):
            eng = Engine.start()
    except ContainersUnavailable as err:
        _skip(str(err))
    try:
        yield eng
    finally:
        with _timed("engine stop, data root deleted"):
            left = eng.stop()
        for name, value in TIMES.items():
            _say(f"{name:<42} {value:8.3f} s")
        assert left == [], f"processes of the engine left after dockerd: {left}"


def _wheelhouse(out: Path) -> Path:
    """``pip wheel`` of a copy of the sources (the tree stays clean): drhcc and every
    dependency, for this Python, which is the base image's."""
    src = out / "src"
    src.mkdir()
    for name in SOURCES:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy2(ROOT / name, src / name)
    wheels = out / "wheels"
    argv = [sys.executable, "-m", "pip", "wheel", "-q", "--disable-pip-version-check",
            str(src), "-w", str(wheels)]  # fmt: skip
    done = subprocess.run(argv, capture_output=True, text=True, timeout=600, check=False)
    if done.returncode != 0:
        _skip(f"pip wheel failed (no index reachable?): {done.stderr.strip()[-300:]}")
    shutil.rmtree(src)
    return wheels


def _image(engine: Engine, tmp: Path) -> None:
    """The base image (made or from the cache) and the wheelhouse side by side, then
    the build: ``docker build -f Dockerfile --build-arg BASE=... WHEELHOUSE``."""

    def timed_base() -> str:
        with _timed("base image (debootstrap or cache, import)"):
            return base_image(engine)

    with ThreadPoolExecutor(max_workers=1) as pool:
        base = pool.submit(timed_base)
        with _timed("wheelhouse (pip wheel)"):
            wheels = _wheelhouse(tmp)
        try:
            name = base.result()
        except ContainersUnavailable as err:
            _skip(str(err))
    with _timed("image build"):
        engine.docker(
            "build", "-q", "-t", IMAGE, "-f", str(ROOT / "Dockerfile"), "--build-arg",
            f"BASE={name}", str(wheels), timeout=600,
        )  # fmt: skip
    shutil.rmtree(wheels)


def _reader(proc: subprocess.Popen[str], lines: queue.Queue[str | None], log: Path) -> None:
    """Every line of ``docker-compose up`` into the queue and the log file; None at EOF."""
    assert proc.stdout is not None
    with log.open("w") as f:
        for line in proc.stdout:
            f.write(line)
            f.flush()
            lines.put(line.rstrip("\n"))
    lines.put(None)


def _wait_converged(lines: queue.Queue[str | None], tol: float, deadline: float) -> float:
    """The sim time of the simulator's first progress line with the residual below tol:
    it is stepping and the swarm has converged (the line is the event)."""
    seen: deque[str] = deque(maxlen=20)
    while True:
        try:
            line = lines.get(timeout=max(deadline - time.monotonic(), 0.0))
        except queue.Empty:
            pytest.fail("the swarm did not converge in time; last lines:\n" + "\n".join(seen))
        if line is None:
            pytest.fail("docker-compose up ended before convergence:\n" + "\n".join(seen))
        seen.append(line)
        m = PROGRESS.match(line)
        if m and float(m.group(2)) < tol:
            return float(m.group(1))


def _container(engine: Engine, service: str) -> str:
    """The ID of the compose service's container (by compose's labels, v1 and v2)."""
    labels = [f"label=com.docker.compose.{k}" for k in (f"project={PROJECT}", f"service={service}")]
    cid = engine.docker("ps", "-aq", "--filter", labels[0], "--filter", labels[1]).strip()
    assert cid and len(cid.split()) == 1, f"one container expected for {service}: {cid!r}"
    return cid


def _finished_ns(engine: Engine, container: str) -> int:
    """When the engine saw the container's process end [ns since the epoch]."""
    stamp = engine.docker("inspect", "-f", "{{.State.FinishedAt}}", container).strip()
    whole, _, frac = stamp.rstrip("Z").partition(".")
    seconds = datetime.fromisoformat(whole + "+00:00").timestamp()
    return int(seconds) * 10**9 + int((frac + "000000000")[:9])


@pytest.mark.timeout(900)
def test_compose_swarm_converges_and_survives_a_killed_agent_host(
    engine: Engine, tmp_path: Path
) -> None:
    """The 20 robots of two agent containers converge; agents-b killed (SIGKILL, the
    container) is noticed by the simulator, robots 10-19 are removed as lost, and the
    other ten re-cover the square and converge again. run.mcap and summary.json land in
    the host folder, written as DRHCC_USER; no container or network is left."""
    _image(engine, tmp_path)
    rec = tmp_path / "recordings"
    rec.mkdir()
    rec.chmod(0o777)  # DRHCC_USER writes it
    env = dict(
        engine.env,
        DRHCC_IMAGE=IMAGE,
        DRHCC_DURATION=str(DURATION),
        DRHCC_RECORDINGS=str(rec),
        DRHCC_SWARM=SWARM,
        DRHCC_USER=USER,
    )
    compose = ["docker-compose", "-p", PROJECT, "-f", str(ROOT / "compose.yaml")]
    scenario = load_scenario(SCENARIO)
    tol = scenario.residual_tol * scenario.region.diameter
    links = sorted(p.name for p in Path("/sys/class/net").iterdir())
    forward = FORWARD.read_text()
    lines: queue.Queue[str | None] = queue.Queue()
    up = None
    try:
        with _timed("compose up to convergence"):
            up = subprocess.Popen(
                [*compose, "up", "--no-build", "--no-color"],
                env=env,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                text=True,
            )
            log = tmp_path / "compose.log"
            threading.Thread(target=_reader, args=(up, lines, log), daemon=True).start()
            t_kill = _wait_converged(lines, tol, time.monotonic() + UP_WAIT)
        kill_ns = time.time_ns()
        with _timed("docker kill agents-b"):
            engine.docker("kill", _container(engine, "agents-b"))
        with _timed("kill to the end of the run"):
            try:
                up.wait(timeout=END_WAIT)
            except subprocess.TimeoutExpired:
                pytest.fail(f"containers still running {END_WAIT:.0f} s after the kill")
        ids = {svc: _container(engine, svc) for svc in ("sim", "agents-a", "agents-b")}
        codes = {
            svc: int(engine.docker("inspect", "-f", "{{.State.ExitCode}}", cid).strip())
            for svc, cid in ids.items()
        }
        died_ns = _finished_ns(engine, ids["agents-b"])
    finally:
        if up is not None and up.poll() is None:
            up.kill()
            up.wait(timeout=30)
        with _timed("compose down"):
            engine.run([*compose, "down", "--remove-orphans"], env=env, check=False)
        left = engine.docker("ps", "-aq").split()
        nets = engine.docker("network", "ls", "--filter", "type=custom", "-q").split()
    assert left == [] and nets == [], f"left behind: containers {left}, networks {nets}"
    assert sorted(p.name for p in Path("/sys/class/net").iterdir()) == links, "host links"
    assert FORWARD.read_text() == forward, "the host's IP forwarding changed"
    assert codes == {"sim": 0, "agents-a": 0, "agents-b": 137}, codes

    # the recording landed on the host, written as DRHCC_USER
    runs = sorted(rec.glob(f"{SCENARIO}-*/"))
    assert len(runs) == 1, f"one run folder expected in {rec}: {runs}"
    out = runs[0]
    for name in ("run.mcap", "summary.json"):
        assert (out / name).stat().st_uid == int(USER.split(":")[0]), f"{name}'s owner"
    summary: dict[str, Any] = json.loads((out / "summary.json").read_text())

    # robots 10-19 removed as lost, all at one step, after the kill was asked for
    removed = summary["removed"]
    assert removed, f"nobody removed: the kill took {TIMES['docker kill agents-b']:.1f} s"
    assert sorted(r["id"] for r in removed) == KILLED, removed
    assert {r["cause"] for r in removed} == {"lost"}, removed
    assert len({r["t"] for r in removed}) == 1, f"removed at different steps: {removed}"
    t_removed = float(removed[0]["t"])
    assert t_kill <= t_removed < DURATION, (t_kill, t_removed)
    assert summary["ids"] == list(range(10)), summary["ids"]
    assert summary["added"] == []

    # 20 robots converged before the kill; 10 re-covered (residual up) and converged
    t = np.array(summary["t"])
    residual = np.array(summary["residual"])
    before, after = residual[t < t_removed], residual[t >= t_removed]
    assert before.min() < tol, "the 20 robots never converged before the kill"
    assert after.max() > 10 * tol, "the survivors' cells did not grow (no re-covering)"
    assert summary["converged"] and summary["final_residual"] < tol, summary["final_residual"]
    assert summary["fallbacks"] == 0 and summary["left_region"] == 0
    assert summary["sim_time"] == pytest.approx(DURATION), "a held run steps to the end"

    # the recording: every update, 20 robots, then agents-a's 10, who moved to re-cover
    result, info = load_recording(out / "run.mcap")
    assert info.complete and info.updates == len(summary["t"]) == len(result.steps)
    assert sorted(info.robots) == list(range(20))
    assert list(result.steps[0].ids) == list(range(20))
    at_removal = next(s for s in result.steps if s.t >= t_removed)
    assert list(at_removal.ids) == list(range(10))
    moved = np.linalg.norm(result.steps[-1].positions - at_removal.positions, axis=1)
    assert moved.max() > 0.05, f"the survivors hardly moved: {moved.max():.3f} m"

    # on the wall clock: the kill, the container's end (the engine's stamp, which can
    # come a few ms after the connection closed), the simulator's token event and the
    # removal (their log times in the recording)
    messages, _ = read_messages(out / "run.mcap")
    token = re.compile(rf"gone drhcc/{SWARM}/alive/(\d+)/")
    gone_ns = min(
        m.log_time_ns
        for m in messages
        if m.topic == f"drhcc/{SWARM}/foxglove/log"
        and (g := token.match(log_text(m.data)))
        and int(g.group(1)) in KILLED
    )
    removal_ns = min(
        m.log_time_ns
        for m in messages
        if m.topic == f"drhcc/{SWARM}/world/events" and m.decode().get("kind") == "removed"
    )
    TIMES["container end to tokens gone (engine stamp)"] = (gone_ns - died_ns) / 1e9
    TIMES["container end to robots removed"] = (removal_ns - died_ns) / 1e9
    again = t[(t >= t_removed) & (residual < tol)][0]
    _say(f"converged by t = {t_kill:.2f} s, removed at {t_removed:.2f} s, again by {again:.2f} s")
    assert kill_ns < gone_ns <= removal_ns, "the tokens went before the kill, or after removal"
    assert gone_ns - died_ns < 1e9, "the tokens went over 1 s after the container ended"
    # another host's process may only have lost its link: it is waited for to rejoin
    wait = rejoin_window(LEASE_MS / 1000)
    assert wait * 1e9 <= removal_ns - gone_ns < (wait + 1.0) * 1e9, (
        f"robots removed {(removal_ns - gone_ns) / 1e9:.2f} s after their tokens went, "
        f"not within 1 s after the rejoin wait of {wait:g} s"
    )
