"""Network namespaces for the kernel queue: make them, put sockets in them, and always remove them.

* :func:`netns_problem`: ``None`` where this process can create namespaces, veth pairs and a tbf qdisc, else the
  exact reason (not root, no ``ip``/``tc``, ``ip netns add`` refused, no tbf in the kernel); tests skip with it.
* :func:`veth_pair`: two fresh namespaces (the UAV's and the edge's) joined by a veth pair, addressed, loopback up;
  :func:`namespace`: one fresh namespace with its loopback up. Both are context managers that delete what they made
  on exit, on an exception too (deleting a namespace deletes its veth end, and with it the pair).
* :func:`udp_socket`: a UDP socket that lives in a given namespace. The calling thread joins the namespace with
  ``setns(2)`` only while it creates the socket (a socket stays in the namespace it was made in), then goes back:
  the rest of the process, its event loop and its children keep the namespace they had.

The names are ``PREFIX-XXXXXXXX-uav`` / ``-edge`` (8 random hex digits), so runs in parallel never meet, and a caller
that is killed can remove its leftovers by prefix (:func:`delete_by_prefix`).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os
import shutil
import socket
import subprocess
import uuid
from collections.abc import Iterator
from dataclasses import dataclass

CLONE_NEWNET = 0x40000000
NETNS_DIR = "/run/netns"
THREAD_NETNS = "/proc/thread-self/ns/net"
UAV_DEV, EDGE_DEV = "uav0", "edge0"
UAV_ADDR, EDGE_ADDR = "10.77.0.1", "10.77.0.2"
PREFIX_LEN = 30
_TIMEOUT_S = 10.0


class NetnsError(RuntimeError):
    """A namespace, veth or socket could not be made (the message has the command and its stderr)."""


def _tool(name: str) -> str | None:
    return shutil.which(name) or next((p for p in (f"/usr/sbin/{name}", f"/sbin/{name}") if os.path.exists(p)), None)


def _run(argv: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(argv, capture_output=True, text=True, timeout=_TIMEOUT_S, check=False)


def _must(argv: list[str]) -> None:
    r = _run(argv)
    if r.returncode != 0:
        raise NetnsError(f"`{' '.join(argv)}` failed (rc {r.returncode}): {r.stderr.strip()}")


def ip_bin() -> str:
    path = _tool("ip")
    if path is None:
        raise NetnsError("`ip` (iproute2) is not installed")
    return path


def netns_problem() -> str | None:
    """Why this process cannot build the kernel queue here (``None``: it can): checked by really doing it."""
    if not hasattr(os, "geteuid") or os.geteuid() != 0:
        return "needs root (CAP_SYS_ADMIN for `ip netns add`, CAP_NET_ADMIN for tc)"
    if _tool("ip") is None or _tool("tc") is None:
        return "needs iproute2 (`ip` and `tc`)"
    try:
        with veth_pair("uavedge-probe") as pair:
            tc = _tool("tc")
            assert tc is not None
            r = _run([tc, "-n", pair.uav_ns, "qdisc", "add", "dev", UAV_DEV, "root", "tbf", "rate", "1mbit", "burst",
                      "32kbit", "latency", "400ms"])  # fmt: skip
            if r.returncode != 0:
                return f"the kernel refuses a tbf qdisc: {r.stderr.strip()}"
    except (NetnsError, OSError, subprocess.SubprocessError) as exc:
        return f"cannot create a network namespace with a veth pair: {exc}"
    return None


def check_prefix(prefix: str) -> str:
    """``prefix`` if it can start a namespace name (a ``ValueError`` naming it otherwise)."""
    if not prefix or len(prefix) > PREFIX_LEN or not all(c.isalnum() or c in "-_" for c in prefix):
        raise ValueError(f"prefix: expected up to {PREFIX_LEN} letters, digits, '-' or '_', got {prefix!r}")
    return prefix


def _name(prefix: str) -> str:
    return f"{check_prefix(prefix)}-{uuid.uuid4().hex[:8]}"


def delete_netns(name: str) -> None:
    """Delete namespace ``name`` if it exists (its veth ends go with it)."""
    if os.path.exists(os.path.join(NETNS_DIR, name)):
        _run([ip_bin(), "netns", "del", name])


def delete_by_prefix(prefix: str) -> list[str]:
    """Delete every namespace whose name starts with ``prefix-`` (a killed run's leftovers); their names."""
    if not os.path.isdir(NETNS_DIR):
        return []
    gone = [n for n in sorted(os.listdir(NETNS_DIR)) if n.startswith(prefix + "-")]
    for n in gone:
        delete_netns(n)
    return gone


def _add_netns(name: str) -> None:
    ip = ip_bin()
    _must([ip, "netns", "add", name])
    _must([ip, "-n", name, "link", "set", "lo", "up"])


@contextlib.contextmanager
def namespace(prefix: str) -> Iterator[str]:
    """A fresh namespace (loopback up) named ``PREFIX-XXXXXXXX``; deleted on exit."""
    name = _name(prefix)
    try:
        _add_netns(name)
        yield name
    finally:
        delete_netns(name)


@dataclass(frozen=True)
class VethPair:
    """Two namespaces joined by a veth pair: ``uav_dev`` (``uav_addr``) in ``uav_ns``, ``edge_dev`` in ``edge_ns``."""

    uav_ns: str
    edge_ns: str
    uav_dev: str = UAV_DEV
    edge_dev: str = EDGE_DEV
    uav_addr: str = UAV_ADDR
    edge_addr: str = EDGE_ADDR


@contextlib.contextmanager
def veth_pair(prefix: str) -> Iterator[VethPair]:
    """Namespaces ``PREFIX-XXXXXXXX-uav`` and ``-edge`` joined by a veth pair (made inside them, so no name is taken
    in the caller's namespace); both deleted on exit, on an exception too."""
    base = _name(prefix)
    pair = VethPair(f"{base}-uav", f"{base}-edge")
    ip = ip_bin()
    try:
        _add_netns(pair.uav_ns)
        _add_netns(pair.edge_ns)
        _must([ip, "link", "add", pair.uav_dev, "netns", pair.uav_ns, "type", "veth", "peer", "name", pair.edge_dev,
               "netns", pair.edge_ns])  # fmt: skip
        ends = ((pair.uav_ns, pair.uav_dev, pair.uav_addr), (pair.edge_ns, pair.edge_dev, pair.edge_addr))
        for ns, dev, addr in ends:
            _must([ip, "-n", ns, "addr", "add", f"{addr}/30", "dev", dev])
            _must([ip, "-n", ns, "link", "set", dev, "up"])
        yield pair
    finally:
        delete_netns(pair.uav_ns)
        delete_netns(pair.edge_ns)


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)


def _setns(fd: int) -> None:
    if _libc().setns(fd, CLONE_NEWNET) != 0:
        err = ctypes.get_errno()
        raise NetnsError(f"setns: {os.strerror(err)}")


@contextlib.contextmanager
def inside(name: str | None) -> Iterator[None]:
    """Run the body with the calling thread in namespace ``name`` (``None``: where it is); back on exit."""
    if name is None:
        yield
        return
    path = os.path.join(NETNS_DIR, name)
    if not os.path.exists(path):
        raise NetnsError(f"no network namespace {name!r} ({path} does not exist)")
    home = os.open(THREAD_NETNS, os.O_RDONLY)  # this thread's namespace, to come back to
    target = os.open(path, os.O_RDONLY)
    try:
        _setns(target)
        try:
            yield
        finally:
            _setns(home)
    finally:
        os.close(target)
        os.close(home)


def udp_socket(family: int = socket.AF_INET, netns: str | None = None) -> socket.socket:
    """A UDP socket in namespace ``netns`` (``None``: this thread's)."""
    with inside(netns):
        return socket.socket(family, socket.SOCK_DGRAM)
