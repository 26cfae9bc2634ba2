"""Two hosts on one machine: network namespaces joined by a veth pair (needs root).

Each host is a network namespace with only its loopback and one end of the veth pair;
the pair carries the only addresses, from TEST-NET-1 (192.0.2.0/24, RFC 5737: reserved
for documentation, never routed), so nothing sent inside can reach or come from the
machine's real networks. DDS discovery across the pair works as between two machines:
multicast (``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET``) or unicast to ``ROS_STATIC_PEERS``.
Taking one end of the pair down cuts the link for both hosts, like a pulled cable.

``TwoHosts`` is a context manager: leaving it kills whatever still runs in the
namespaces and deletes them (deleting a namespace deletes its veth end and so the pair),
whatever happened inside. Namespaces left by a test run that was killed outright are
removed by the next run (their names carry the creating process's id).
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import time
from collections.abc import Sequence

PREFIX = "shnet"
SUBNET = "192.0.2.0/24"  # TEST-NET-1 (RFC 5737)


def unavailable_reason() -> str | None:
    """Why namespaces cannot be made here (None when they can)."""
    ip = shutil.which("ip")
    if ip is None:
        return "the 'ip' command (iproute2) is not installed"
    if os.geteuid() != 0:
        return "creating network namespaces needs root (this test run is not root)"
    probe = f"{PREFIX}probe{os.getpid()}"
    made = subprocess.run([ip, "netns", "add", probe], capture_output=True, text=True)
    if made.returncode != 0:
        return f"'ip netns add' failed: {made.stderr.strip() or made.returncode}"
    subprocess.run([ip, "netns", "delete", probe], capture_output=True)
    return None


def across_link_env() -> dict[str, str]:
    """What a process on a host needs on top of the caller's environment: multicast DDS
    discovery across the link, whatever discovery settings the caller has."""
    env = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET", "ROS_STATIC_PEERS": ""}
    if "ROS_LOCALHOST_ONLY" in os.environ:
        env["ROS_LOCALHOST_ONLY"] = "0"
    return env


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    done = subprocess.run(["ip", *args], capture_output=True, text=True)
    if check and done.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {done.stderr.strip()}")
    return done


def _namespaces() -> list[str]:
    out = _ip("netns", "list", check=False).stdout
    return [line.split()[0] for line in out.splitlines() if line.strip()]


def _kill_inside(ns: str) -> None:
    """SIGKILL every process still running in namespace ``ns``."""
    pids = _ip("netns", "pids", ns, check=False).stdout.split()
    for pid in pids:
        try:
            os.kill(int(pid), signal.SIGKILL)
        except (ProcessLookupError, ValueError):
            pass


def remove_leftovers() -> None:
    """Delete this helper's namespaces whose creating process is gone."""
    for ns in _namespaces():
        m = re.fullmatch(rf"{PREFIX}(\d+)[ab]", ns)
        if m and not os.path.exists(f"/proc/{m.group(1)}"):
            _kill_inside(ns)
            _ip("netns", "delete", ns, check=False)


class Host:
    """One namespace: its name, its veth end and its address on the link."""

    def __init__(self, ns: str, dev: str, address: str) -> None:
        self.ns = ns
        self.dev = dev
        self.address = address

    def spec(self) -> str:
        """``ns,dev,address``: this host for another process (``Host.parse``)."""
        return f"{self.ns},{self.dev},{self.address}"

    @classmethod
    def parse(cls, spec: str) -> Host:
        """The host ``spec()`` wrote."""
        ns, dev, address = spec.split(",")
        return cls(ns, dev, address)

    def argv(self, argv: Sequence[str]) -> list[str]:
        """``argv`` run inside this host (environment passed through)."""
        return ["ip", "netns", "exec", self.ns, *argv]


class TwoHosts:
    """Hosts ``a`` (192.0.2.1) and ``b`` (192.0.2.2) joined by one veth pair."""

    def __init__(self) -> None:
        tag = str(os.getpid())
        self.a = Host(f"{PREFIX}{tag}a", f"{PREFIX}{tag}a"[-15:], "192.0.2.1")
        self.b = Host(f"{PREFIX}{tag}b", f"{PREFIX}{tag}b"[-15:], "192.0.2.2")
        self.link_is_up = False

    @classmethod
    def attach(cls, a: Host, b: Host) -> TwoHosts:
        """Hosts another process made and will delete (a bench re-run inside host b):
        this one only takes the link down and up."""
        made = cls.__new__(cls)
        made.a, made.b, made.link_is_up = a, b, True
        return made

    def __enter__(self) -> TwoHosts:
        remove_leftovers()
        try:
            for host in (self.a, self.b):
                _ip("netns", "add", host.ns)
                _ip("-n", host.ns, "link", "set", "lo", "up")
            _ip("link", "add", self.a.dev, "netns", self.a.ns, "type", "veth",
                "peer", "name", self.b.dev, "netns", self.b.ns)
            for host in (self.a, self.b):
                _ip("-n", host.ns, "addr", "add", f"{host.address}/24", "dev", host.dev)
                _ip("-n", host.ns, "link", "set", host.dev, "multicast", "on")
            self.link_up()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        """Kill what still runs inside and delete both namespaces (and so the pair)."""
        for host in (self.a, self.b):
            if host.ns in _namespaces():
                _kill_inside(host.ns)
        time.sleep(0.1)
        for host in (self.a, self.b):
            if host.ns in _namespaces():
                _ip("netns", "delete", host.ns, check=False)

    def link_down(self) -> float:
        """Cut the link (host a's end down); the wall-clock time it was cut."""
        _ip("-n", self.a.ns, "link", "set", self.a.dev, "down")
        self.link_is_up = False
        return time.time()

    def link_up(self) -> float:
        """Restore the link; the wall-clock time both ends were up again."""
        for host in (self.a, self.b):
            _ip("-n", host.ns, "link", "set", host.dev, "up")
            # No default route in a namespace: multicast (DDS discovery) goes over the
            # pair whatever interface a socket would pick. A route through a device goes
            # when the device goes down, so it is put back each time.
            _ip("-n", host.ns, "route", "replace", "224.0.0.0/4", "dev", host.dev)
        self.link_is_up = True
        return time.time()
