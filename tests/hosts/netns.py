"""Test hosts: Linux network namespaces joined by veth pairs, created and removed by the test.

Each host is a namespace of its own with its loopback up and one veth end on a private
subnet, :data:`SUBNET` (``10.77.0.0/24``: the project's test hosts, chosen here once). Both
ends of every veth pair live inside the test's namespaces, never in the machine's own, so
the addresses are seen by nobody else and two test runs side by side do not collide (their
namespace and interface names carry the test's pid). Nothing is routed out: a host reaches
its own loopback and the other test hosts, nothing more.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

#: The test hosts' subnet (/24); host i (1, 2, ...) is SUBNET.i.
SUBNET = "10.77.0"
PREFIX_LEN = 24

IP = shutil.which("ip") or "/usr/sbin/ip"


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    out = subprocess.run([IP, *args], capture_output=True, text=True, timeout=30, check=False)
    if check and out.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {out.stderr.strip() or out.returncode}")
    return out


def unavailable() -> str | None:
    """Why this machine cannot run the multi-host tests, or None if it can."""
    if os.geteuid() != 0:
        return "network namespaces need root (run the multi-host tests as root, as CI does)"
    if not os.path.exists(IP):
        return "iproute2's ip is not installed (scripts/setup.sh installs it)"
    probe = f"lapprobe{os.getpid()}"
    made = _ip("netns", "add", probe, check=False)
    if made.returncode != 0:
        return f"cannot create a network namespace: {made.stderr.strip()}"
    try:
        veth = _ip("-n", probe, "link", "add", "p0", "type", "veth", "peer", "name", "p1",
                   check=False)  # fmt: skip
        if veth.returncode != 0:
            return f"cannot create a veth pair: {veth.stderr.strip()}"
        run = _ip("netns", "exec", probe, "true", check=False)  # it mounts /sys: containers
        if run.returncode != 0:
            return f"cannot run a process in a network namespace: {run.stderr.strip()}"
    finally:
        _ip("netns", "delete", probe, check=False)
    return None


@dataclass(frozen=True)
class Host:
    """One test host: its namespace, its veth interface and its address."""

    name: str
    netns: str
    iface: str
    address: str

    def command(self, argv: Sequence[str]) -> list[str]:
        """``argv`` run inside this host (``ip netns exec``: it execs, so the pid is argv's)."""
        return [IP, "netns", "exec", self.netns, *argv]

    def endpoint(self, port: int) -> str:
        return f"tcp/{self.address}:{port}"


@dataclass(frozen=True)
class Link:
    """The veth pair between two hosts (a cable): cut and restored at one end."""

    a: Host
    b: Host

    def cut(self) -> None:
        """Pull the cable at ``b``: ``b``'s interface goes down (its routes with it: its
        sends fail at once) and ``a``'s loses its carrier (its sends vanish silently)."""
        _ip("-n", self.b.netns, "link", "set", self.b.iface, "down")

    def restore(self) -> None:
        _ip("-n", self.b.netns, "link", "set", self.b.iface, "up")

    def up(self) -> bool:
        out = _ip("-n", self.a.netns, "-o", "link", "show", self.a.iface)
        return "LOWER_UP" in out.stdout


@contextlib.contextmanager
def two_hosts(tag: str = "") -> Iterator[tuple[Host, Host, Link]]:
    """Hosts ``a`` (SUBNET.1) and ``b`` (SUBNET.2), joined by one veth pair; both
    namespaces are removed when the block ends, however it ends (their processes must be
    stopped by then: a namespace with processes in it lives on unnamed until they exit)."""
    tag = tag or str(os.getpid())
    hosts = [
        Host(name, f"lap-{name}-{tag}", f"v{name}{tag}"[:15], f"{SUBNET}.{i}")
        for i, name in enumerate(("a", "b"), start=1)
    ]
    made: list[str] = []
    try:
        for h in hosts:
            _ip("netns", "add", h.netns)
            made.append(h.netns)
            _ip("-n", h.netns, "link", "set", "lo", "up")
        a, b = hosts
        _ip("-n", a.netns, "link", "add", a.iface, "type", "veth", "peer", "name", b.iface,
            "netns", b.netns)  # fmt: skip
        for h in hosts:
            _ip("-n", h.netns, "addr", "add", f"{h.address}/{PREFIX_LEN}", "dev", h.iface)
            _ip("-n", h.netns, "link", "set", h.iface, "up")
        yield a, b, Link(a, b)
    finally:
        for ns in reversed(made):
            _ip("netns", "delete", ns, check=False)
