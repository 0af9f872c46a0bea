"""Network namespaces as stand-in hosts on one machine (a test helper, needs root).

``Hosts.create({"sim": 1, "a": 2, "b": 3})`` makes one namespace per host plus a bridge
namespace that holds a Linux bridge. Each host namespace gets ``lo`` up and one veth
(``eth0``) whose peer is a port of that bridge, with an address on a private /24
(``10.231.7.<n>/24`` by default). Nothing is created or changed in the caller's own
network namespace: the links are made inside the bridge namespace and their peers are
moved straight into the host namespaces. There is no default route in any of them, so
traffic cannot leave the /24. ``Hosts.destroy()`` deletes the bridge and every namespace
(and with them every veth); it ignores what is already gone and is safe to call twice.

Every ``ip`` call has a bounded timeout. Setup problems raise ``NetnsUnavailable`` with
a one-line reason, so that a test can skip on it instead of failing mysteriously.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

SUBNET = "10.231.7"  # /24, used only inside the namespaces
IP_TIMEOUT = 10.0  # [s] per ip(8) call


class NetnsUnavailable(Exception):
    """Namespaces cannot be used here; the message says why (a reason to skip)."""


def unavailable_reason() -> str | None:
    """Why namespaces cannot be tried at all (not root, no ip(8)), or None."""
    if not sys.platform.startswith("linux"):
        return f"network namespaces need Linux (this is {sys.platform})"
    if os.geteuid() != 0:
        return "network namespaces need root (ip netns add); run the test as root"
    if shutil.which("ip") is None:
        return "ip(8) not found; install iproute2 to run the multi-host test"
    return None


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    argv = ["ip", *args]
    try:
        out = subprocess.run(argv, capture_output=True, text=True, timeout=IP_TIMEOUT, check=False)
    except subprocess.TimeoutExpired as err:
        raise NetnsUnavailable(f"`{' '.join(argv)}` hung for {IP_TIMEOUT:.0f} s") from err
    if check and out.returncode != 0:
        raise NetnsUnavailable(
            f"`{' '.join(argv)}` failed ({out.returncode}): {out.stderr.strip() or out.stdout}"
        )
    return out


@dataclass
class Hosts:
    """Host namespaces on one bridge; ``ns[name]`` and ``addr[name]`` per host."""

    tag: str
    subnet: str
    ns: dict[str, str] = field(default_factory=dict)
    addr: dict[str, str] = field(default_factory=dict)
    bridge_ns: str = ""
    _created: list[str] = field(default_factory=list)

    @classmethod
    def create(
        cls, hosts: Mapping[str, int], *, tag: str | None = None, subnet: str = SUBNET
    ) -> Hosts:
        """Namespaces ``drhcc-<host>-<tag>`` (tag: this PID) and ``drhcc-br-<tag>``.

        On any failure what was already made is removed again before the
        ``NetnsUnavailable`` propagates.
        """
        reason = unavailable_reason()
        if reason:
            raise NetnsUnavailable(reason)
        self = cls(tag=tag or str(os.getpid()), subnet=subnet)
        try:
            self._build(hosts)
        except BaseException:
            self.destroy()
            raise
        return self

    def _add_ns(self, name: str) -> None:
        if name in _ip("netns", "list").stdout.split():
            raise NetnsUnavailable(f"namespace {name} already exists (a leftover run?)")
        _ip("netns", "add", name)
        self._created.append(name)
        _ip("-n", name, "link", "set", "lo", "up")

    def _build(self, hosts: Mapping[str, int]) -> None:
        self.bridge_ns = f"drhcc-br-{self.tag}"
        self._add_ns(self.bridge_ns)
        _ip("-n", self.bridge_ns, "link", "add", "br0", "type", "bridge")
        _ip("-n", self.bridge_ns, "link", "set", "br0", "up")
        for i, (host, octet) in enumerate(hosts.items()):
            ns = f"drhcc-{host}-{self.tag}"
            self._add_ns(ns)
            port = f"p{i}"
            # made in the bridge namespace; the peer goes straight into the host's
            _ip(
                "-n", self.bridge_ns, "link", "add", port,
                "type", "veth", "peer", "name", "eth0", "netns", ns,
            )  # fmt: skip
            _ip("-n", self.bridge_ns, "link", "set", port, "master", "br0")
            _ip("-n", self.bridge_ns, "link", "set", port, "up")
            addr = f"{self.subnet}.{octet}"
            _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")
            self.ns[host] = ns
            self.addr[host] = addr

    def exec_argv(self, host: str, argv: Sequence[str]) -> list[str]:
        """argv run inside host's namespace (ip netns exec execs it: same PID)."""
        return ["ip", "netns", "exec", self.ns[host], *argv]

    def set_link(self, host: str, up: bool) -> None:
        """Cut (down) or restore (up) host's only link, as a pulled cable would."""
        _ip("-n", self.ns[host], "link", "set", "eth0", "up" if up else "down")

    def destroy(self) -> None:
        """Delete the bridge and every namespace made; ignores what is already gone."""
        if self.bridge_ns in self._created:
            _ip("-n", self.bridge_ns, "link", "del", "br0", check=False)
        for name in reversed(self._created):
            _ip("netns", "del", name, check=False)
        self._created.clear()

    def leftovers(self) -> list[str]:
        """Namespaces with this run's tag that still exist (should be none after destroy)."""
        names = _ip("netns", "list", check=False).stdout.split()
        return [n for n in names if n.startswith("drhcc-") and n.endswith(f"-{self.tag}")]

    def check_tcp(self, server: str, clients: Sequence[str], port: int, timeout: float) -> None:
        """A TCP connect from every client namespace to a listener in server's.

        Raises ``NetnsUnavailable`` if a connect does not succeed within the timeout
        (retried, as a fresh bridge port may take a moment to forward).
        """
        addr = self.addr[server]
        listener = (
            "import socket,sys\n"
            f"s=socket.create_server(({addr!r},{port}))\n"
            f"s.settimeout({timeout})\n"
            "print('listening',flush=True)\n"
            f"for _ in range({len(clients)}):\n"
            "    c,_=s.accept(); c.sendall(b'ok'); c.close()\n"
        )
        connector = (
            "import socket,sys,time\n"
            f"end=time.monotonic()+{timeout}\n"
            "while True:\n"
            "    try:\n"
            f"        c=socket.create_connection(({addr!r},{port}),timeout=1.0)\n"
            "        sys.exit(0 if c.recv(2)==b'ok' else 3)\n"
            "    except OSError as e:\n"
            "        if time.monotonic()>end: print(e,file=sys.stderr); sys.exit(1)\n"
            "        time.sleep(0.2)\n"
        )
        proc = subprocess.Popen(
            self.exec_argv(server, [sys.executable, "-c", listener]),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            line = proc.stdout.readline() if proc.stdout else ""
            if line.strip() != "listening":
                err = proc.stderr.read() if proc.stderr and proc.poll() is not None else ""
                raise NetnsUnavailable(
                    f"no TCP listener in {self.ns[server]} on {addr}:{port}: {err.strip()}"
                )
            for client in clients:
                try:
                    out = subprocess.run(
                        self.exec_argv(client, [sys.executable, "-c", connector]),
                        capture_output=True,
                        text=True,
                        timeout=timeout + 10.0,
                        check=False,
                    )
                except subprocess.TimeoutExpired as err:
                    raise NetnsUnavailable(
                        f"TCP connect {self.ns[client]} -> {addr}:{port} hung"
                    ) from err
                if out.returncode != 0:
                    raise NetnsUnavailable(
                        f"TCP connect {self.ns[client]} -> {addr}:{port} failed: "
                        f"{out.stderr.strip() or out.returncode}"
                    )
        finally:
            stop_processes([proc], grace=2.0)
            for stream in (proc.stdout, proc.stderr):
                if stream is not None:
                    stream.close()


def stop_processes(procs: Sequence[subprocess.Popen[str]], grace: float = 10.0) -> None:
    """SIGTERM every process still running, then SIGKILL what is left after grace [s]."""
    for proc in procs:
        if proc.poll() is None:
            try:
                proc.terminate()
            except ProcessLookupError:
                pass
    end = time.monotonic() + grace
    for proc in procs:
        try:
            proc.wait(timeout=max(end - time.monotonic(), 0.01))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10.0)
