"""Hosts of their own for the partition tests: Linux network namespaces joined to this machine by veth pairs.

A ``Host`` is a namespace with two links to this machine, each a veth pair on a /30 of its
own in 10.77.0.0/16: ``db`` (to PostgreSQL and the MLflow server) and ``broker`` (to Redis).
Those servers listen on 127.0.0.1 only, so each link has ``TcpProxy``s bound on its
machine-side address forwarding to them; inside the namespace nothing else is reachable.
``cut(link)`` sets the namespace's end of the link down: packets stop, established TCP
connections stall (they are not reset) and new ones fail; ``restore(link)`` sets it up again.
Two links let a test cut the broker alone. (``tc netem`` would drop instead of unroute, but
this kernel has no sch_netem.)

Names carry the test process's pid, so that pytest-xdist processes never collide, and a
namespace whose process is gone (a test process killed outright) is deleted by the next one.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import urlsplit

import pytest

from tests.reliability.servers import TcpProxy

LINKS = ("db", "broker")
PREFIX = "pf"
_LOCK = Path("/tmp/prefeval-netns.lock")  # one test process picks addresses at a time


def ip(*args: str, namespace: str | None = None, check: bool = True) -> subprocess.CompletedProcess:
    argv = ["ip", *(["netns", "exec", namespace, "ip"] if namespace else []), *args]
    result = subprocess.run(argv, capture_output=True, text=True, timeout=30)
    if check and result.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)}: {result.stderr.strip()}")
    return result


def unavailable_reason() -> str | None:
    """Why namespaces cannot be made here, or None."""
    if shutil.which("ip") is None:
        return "the ip command (iproute2) is not installed"
    if os.geteuid() != 0:
        return "network namespaces need root"
    return None


def require_namespaces() -> None:
    """Skip where namespaces cannot be made; in CI, fail (CI must be able to)."""
    reason = unavailable_reason()
    if reason is None:
        return
    if os.environ.get("CI"):
        pytest.fail(f"partition tests: {reason} (CI runs them as root)")
    pytest.skip(f"partition tests: {reason}")


class Host:
    """A network namespace reaching this machine's servers only through its two links."""

    def __init__(self, name: str, subnet: int):
        self.name = name
        self.subnet = subnet
        self.proxies: list[TcpProxy] = []
        self._made = False

    def here(self, link: str) -> str:
        """The machine-side address of ``link``, where its proxies listen."""
        return f"10.77.{self.subnet}.{4 * LINKS.index(link) + 1}"

    def there(self, link: str) -> str:
        """The namespace's address on ``link``."""
        return f"10.77.{self.subnet}.{4 * LINKS.index(link) + 2}"

    def veth(self, link: str, side: str) -> str:
        return f"{self.name}{link[0]}{side}"  # at most 15 characters: pf + pid + x + n + d/b + h/n

    def make(self) -> Host:
        ip("netns", "add", self.name)
        self._made = True
        ip("link", "set", "lo", "up", namespace=self.name)
        for link in LINKS:
            outside, inside = self.veth(link, "h"), self.veth(link, "n")
            ip("link", "add", outside, "type", "veth", "peer", "name", inside, "netns", self.name)
            ip("addr", "add", f"{self.here(link)}/30", "dev", outside)
            ip("link", "set", outside, "up")
            ip("addr", "add", f"{self.there(link)}/30", "dev", inside, namespace=self.name)
            ip("link", "set", inside, "up", namespace=self.name)
        return self

    def proxy(self, link: str, target: tuple[str, int], **start) -> TcpProxy:
        """A proxy on ``link``'s machine side forwarding to ``target``, started with ``start``."""
        proxy = TcpProxy(target, host=self.here(link)).start(**start)
        self.proxies.append(proxy)
        return proxy

    def url_to(self, link: str, url: str, **start) -> str:
        """``url`` as the namespace reaches it: through a new proxy on ``link`` to its host and port."""
        parts = urlsplit(url)
        proxy = self.proxy(link, (parts.hostname or "127.0.0.1", parts.port or 80), **start)
        netloc = parts.netloc.rpartition("@")[0] + "@" if "@" in parts.netloc else ""
        return parts._replace(netloc=f"{netloc}{proxy.host}:{proxy.port}").geturl()

    def prefix(self) -> list[str]:
        """What runs a command inside the namespace."""
        return ["ip", "netns", "exec", self.name]

    def cut(self, link: str) -> None:
        ip("link", "set", self.veth(link, "n"), "down", namespace=self.name)

    def restore(self, link: str) -> None:
        ip("link", "set", self.veth(link, "n"), "up", namespace=self.name)

    def remove(self) -> None:
        for proxy in self.proxies:
            proxy.stop()
        if self._made:  # deleting the namespace deletes its veth ends, and their peers with them
            ip("netns", "delete", self.name, check=False)
            for link in LINKS:
                ip("link", "delete", self.veth(link, "h"), check=False)


def _used_subnets() -> set[int]:
    out = ip("-o", "-4", "addr", "show").stdout
    return {int(n) for n in re.findall(r"inet 10\.77\.(\d+)\.", out)}


def _remove_orphans() -> None:
    """Namespaces of test processes that are gone."""
    for line in ip("netns", "list").stdout.splitlines():
        match = re.match(rf"({PREFIX}(\d+)x\d+)\b", line)
        if match and not Path(f"/proc/{match[2]}").exists():
            orphan = Host(match[1], 0)
            orphan._made = True
            orphan.remove()


@contextlib.contextmanager
def hosts() -> Iterator:
    """``make()`` gives a new Host; every one is removed at the end, whatever happened."""
    require_namespaces()
    made: list[Host] = []

    def make() -> Host:
        with _LOCK.open("a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            _remove_orphans()
            subnet = min(set(range(1, 250)) - _used_subnets())
            host = Host(f"{PREFIX}{os.getpid()}x{len(made)}", subnet)
            made.append(host)
            return host.make()

    try:
        yield make
    finally:
        for host in made:
            host.remove()
