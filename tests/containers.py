"""A private Docker engine and a Debian base image made without a registry, for the test
that builds drhcc's image and runs compose.yaml (a test helper, needs root).

``Engine.start()`` runs ``dockerd`` in the background with everything of its own under
a fresh directory in /tmp (data root, exec root, pid file, socket; a tmpfs where the
memory allows). It makes no iptables rules, no IP forwarding and no default ``docker0``
bridge, so the host's network is left as it was; the containers of one user-defined
bridge network still reach each other by name, and nothing outside. Its containers live
in a containerd namespace of their own, should the machine run a containerd that this
dockerd then shares. ``Engine.stop()`` stops it by its PID and deletes that directory.

``base_image(engine)`` imports a Debian root file system with Python (debootstrap of the
suite whose Python is the one running the tests, so that wheels built here fit it). The
root file system is made once per machine and kept as a tar under ``CACHE``, keyed by
everything that goes into it.

Setup problems raise ``ContainersUnavailable`` with a one-line reason, for a skip.
"""

from __future__ import annotations

import hashlib
import os
import platform
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import urllib.request
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

#: where the base root file systems are kept between runs (one tar per key)
CACHE = Path("/var/cache/drhcc-tests")
#: the Debian suite whose python3 is this minor version
SUITES = {(3, 11): "bookworm", (3, 13): "trixie"}
PACKAGES = ("python3", "python3-venv")
DEFAULT_MIRROR = "http://deb.debian.org/debian"
READY_TIMEOUT = 30.0  # [s] for dockerd to listen
STOP_TIMEOUT = 30.0  # [s] for dockerd to exit on SIGTERM
DEBOOTSTRAP_TIMEOUT = 600.0  # [s]
#: the engine's directory is a tmpfs of this size [bytes] where the memory allows (builds
#: commit layers faster, and it is gone at once); the test needs about 1.2 GB of it
TMPFS_SIZE = 4 << 30
TOOLS = {
    "dockerd": "docker.io",
    "docker": "docker.io",
    "docker-compose": "docker-compose",
    "debootstrap": "debootstrap",
}


class ContainersUnavailable(Exception):
    """The container test cannot run here; the message says why (a reason to skip)."""


def unavailable_reason() -> str | None:
    """Why an engine cannot be tried at all (not Linux, not root, a tool missing)."""
    if not sys.platform.startswith("linux"):
        return f"a Docker engine needs Linux (this is {sys.platform})"
    if os.geteuid() != 0:
        return "starting a Docker engine needs root; run the test as root"
    missing = sorted({pkg for tool, pkg in TOOLS.items() if shutil.which(tool) is None})
    if missing:
        return f"not installed: {' '.join(missing)} (apt-get install {' '.join(missing)})"
    if sys.version_info[:2] not in SUITES:
        return f"no Debian suite known with Python {sys.version_info[0]}.{sys.version_info[1]}"
    return None


def _mem_available() -> int:
    """MemAvailable of /proc/meminfo [bytes], 0 if unknown."""
    for line in Path("/proc/meminfo").read_text().splitlines():
        if line.startswith("MemAvailable:"):
            return int(line.split()[1]) * 1024
    return 0


def debian_mirror() -> str:
    """The machine's own Debian mirror (apt's sources), or deb.debian.org."""
    deb822 = Path("/etc/apt/sources.list.d/debian.sources")
    if deb822.exists():
        for line in deb822.read_text().splitlines():
            if line.startswith("URIs:") and line.split()[1:]:
                return line.split()[1]
    legacy = Path("/etc/apt/sources.list")
    if legacy.exists():
        for line in legacy.read_text().splitlines():
            words = line.split()
            if len(words) >= 3 and words[0] == "deb" and "security" not in words[2]:
                return words[1]
    return DEFAULT_MIRROR


def _unmount_under(root: Path) -> None:
    """Unmount everything mounted at or below root, deepest first (lazily)."""
    mounts = [
        line.split()[4]
        for line in Path("/proc/self/mountinfo").read_text().splitlines()
        if line.split()[4] == str(root) or line.split()[4].startswith(f"{root}/")
    ]
    for mount in sorted(mounts, reverse=True):
        subprocess.run(["umount", "-l", mount], capture_output=True, check=False)


def _tail(text: str, lines: int = 3) -> str:
    return " | ".join(line.strip() for line in text.strip().splitlines()[-lines:])


def base_tarball(suite: str, mirror: str) -> Path:
    """The root file system of ``suite`` with Python, as a tar in ``CACHE``; made with
    debootstrap (about a minute) only if no tar of the same key is there yet."""
    arch = (
        subprocess.run(
            ["dpkg", "--print-architecture"], capture_output=True, text=True, check=False
        ).stdout.strip()
        or platform.machine()
    )
    key = hashlib.sha256(f"{suite} {arch} {mirror} minbase {','.join(PACKAGES)}".encode())
    tar = CACHE / f"debian-{suite}-{arch}-{key.hexdigest()[:12]}.tar"
    if tar.exists():
        return tar
    release = f"{mirror.rstrip('/')}/dists/{suite}/Release"
    try:
        with urllib.request.urlopen(release, timeout=10) as reply:
            reply.read(1)
    except OSError as err:
        raise ContainersUnavailable(f"Debian mirror unreachable ({release}: {err})") from err
    CACHE.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(dir=CACHE, prefix="rootfs-"))
    try:
        rootfs = work / "rootfs"
        argv = [
            "debootstrap", "--variant=minbase", f"--include={','.join(PACKAGES)}",
            f"--arch={arch}", suite, str(rootfs), mirror,
        ]  # fmt: skip
        try:
            out = subprocess.run(
                argv, capture_output=True, text=True, timeout=DEBOOTSTRAP_TIMEOUT, check=False
            )
        except subprocess.TimeoutExpired as err:
            raise ContainersUnavailable(
                f"debootstrap hung for {DEBOOTSTRAP_TIMEOUT:.0f} s"
            ) from err
        if out.returncode != 0:
            raise ContainersUnavailable(
                f"debootstrap {suite} failed ({out.returncode}): {_tail(out.stdout + out.stderr)}"
            )
        for deb in (rootfs / "var/cache/apt/archives").glob("*.deb"):
            deb.unlink()
        partial = work / "rootfs.tar"
        subprocess.run(["tar", "-C", str(rootfs), "-cf", str(partial), "."], check=True)
        os.replace(partial, tar)  # atomic: a run cut short leaves no half tar behind
    finally:
        _unmount_under(work)  # what a failed debootstrap left mounted (proc, devices)
        shutil.rmtree(work, ignore_errors=True)
    return tar


@dataclass
class Engine:
    """A dockerd of this test's own; ``env`` points docker and docker-compose at it."""

    root: Path
    proc: subprocess.Popen[bytes]
    env: dict[str, str]
    _log: threading.Thread = field(repr=False)

    @classmethod
    def start(cls) -> Engine:
        """dockerd under a fresh /tmp/drhcc-engine-* (short: socket paths are limited; a
        tmpfs if the memory allows), awaited until it listens on its socket (its log
        says so)."""
        reason = unavailable_reason()
        if reason:
            raise ContainersUnavailable(reason)
        root = Path(tempfile.mkdtemp(prefix="drhcc-engine-", dir="/tmp"))
        if _mem_available() >= 2 * TMPFS_SIZE:
            mount = ["mount", "-t", "tmpfs", "-o", f"size={TMPFS_SIZE},mode=0700", "tmpfs"]
            subprocess.run([*mount, str(root)], capture_output=True, check=False)
        sock = root / "docker.sock"
        argv = [
            "dockerd", "--data-root", str(root / "data"), "--exec-root", str(root / "exec"),
            "--pidfile", str(root / "dockerd.pid"), "--host", f"unix://{sock}",
            "--storage-driver", "overlay2", "--iptables=false", "--ip-forward=false",
            "--bridge=none", "--containerd-namespace", "drhcc-test",
            "--containerd-plugins-namespace", "drhcc-test-plugins",
        ]  # fmt: skip
        proc = subprocess.Popen(
            argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
        )
        ready = threading.Event()

        def log() -> None:  # keep reading dockerd's log (a full pipe would block it)
            assert proc.stderr is not None
            with (root / "dockerd.log").open("wb") as f:
                for line in proc.stderr:
                    f.write(line)
                    f.flush()
                    if b"API listen on" in line:
                        ready.set()
            ready.set()  # dockerd exited

        thread = threading.Thread(target=log, name="dockerd-log", daemon=True)
        thread.start()
        env = dict(os.environ, DOCKER_HOST=f"unix://{sock}", DOCKER_BUILDKIT="0")
        env.pop("DOCKER_CONTEXT", None)
        engine = cls(root, proc, env, thread)
        if not ready.wait(READY_TIMEOUT) or proc.poll() is not None:
            text = (root / "dockerd.log").read_text(errors="replace")
            engine.stop()
            raise ContainersUnavailable(f"dockerd did not start: {_tail(text)}")
        return engine

    def run(
        self,
        argv: Sequence[str],
        *,
        env: Mapping[str, str] | None = None,
        timeout: float = 120.0,
        check: bool = True,
    ) -> subprocess.CompletedProcess[str]:
        """A docker or docker-compose command against this engine (``env``: this one's
        with more variables), output captured; a failure raises RuntimeError."""
        out = subprocess.run(
            list(argv),
            env=dict(env or self.env),
            capture_output=True,
            text=True,
            timeout=timeout,
            check=False,
        )
        if check and out.returncode != 0:
            raise RuntimeError(
                f"`{' '.join(argv)}` failed ({out.returncode}): {_tail(out.stderr + out.stdout, 8)}"
            )
        return out

    def docker(self, *args: str, timeout: float = 120.0) -> str:
        return self.run(["docker", *args], timeout=timeout).stdout

    def leftover_processes(self) -> list[int]:
        """PIDs whose command line names this engine's directory (containerd, shims)."""
        pids = []
        for entry in Path("/proc").iterdir():
            if not entry.name.isdigit() or int(entry.name) == self.proc.pid:
                continue
            try:
                cmdline = (entry / "cmdline").read_bytes()
            except OSError:
                continue
            if str(self.root).encode() in cmdline:
                pids.append(int(entry.name))
        return pids

    def stop(self) -> list[int]:
        """SIGTERM to dockerd by its PID (SIGKILL after ``STOP_TIMEOUT``), then delete its
        directory. Returns the PIDs of its processes still alive after it exited (they
        are killed by PID); an empty list is a clean stop. Safe to call twice."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=STOP_TIMEOUT)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=STOP_TIMEOUT)
        self._log.join(timeout=5.0)
        leftovers = self.leftover_processes()
        for pid in leftovers:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        _unmount_under(self.root)
        shutil.rmtree(self.root, ignore_errors=True)
        return leftovers


def base_image(engine: Engine, tag: str = "local/debian-python") -> str:
    """The Debian base image with Python, imported into ``engine``; returns its name."""
    suite = SUITES[sys.version_info[:2]]
    tar = base_tarball(suite, debian_mirror())
    name = f"{tag}:{suite}"
    with tar.open("rb") as f:
        out = subprocess.run(
            ["docker", "import", "-c", 'CMD ["/bin/bash"]', "-c", "ENV LANG=C.UTF-8", "-", name],
            stdin=f, env=engine.env, capture_output=True, text=True, timeout=300, check=False,
        )  # fmt: skip
    if out.returncode != 0:
        raise RuntimeError(f"docker import failed: {_tail(out.stderr)}")
    return name
