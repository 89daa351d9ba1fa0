"""The tc backend (docker compose): render a profile's timeline as ``tc qdisc`` commands and run it.

Each segment of the timeline becomes ``tc qdisc replace dev IFACE root netem <all parameters>``, restating
every parameter (see :func:`netem_profiles.spec.render_args`): ``replace`` on an existing netem qdisc is a
change, and the kernel keeps (rate, reorder, corrupt, correlations, distribution table) or resets (loss
model) what the command does not say. A distribution table cannot be removed by a change (iproute2 has no
``uniform`` table), so when a segment drops a distribution the runner first deletes the qdisc. At the end of
the profile the qdisc is deleted (``tc qdisc del dev IFACE root``).

When the runner shares the UAV's network namespace (compose sidecar) it also publishes the profile's SINR on
the modem KPI feed and really sends the UAV's bulk uplink traffic (UDP, 1400-byte datagrams, to a discard
target given by ``--bulk-to``) so that the kernel's rate-limited queue fills as in the paper. The sender is paced
by :class:`BulkPacer` (a token bucket): every 10 ms it sends the rate's share of the time elapsed, at most
:data:`BULK_BURST_S` of it at once, so a stalled event loop never makes it send a backlog in one tight loop (what a
stall missed is skipped and counted); the rate itself is bounded (:data:`netem_profiles.bounds.BULK_KBIT`).

tc netem has no trace-driven delivery: a link that the profile's ``[mahimahi]`` table drives by a Mahimahi trace is
refused (:func:`check_tc_link`, a :class:`ProfileError` naming the field and pointing to the relay).

Backends: ``netem`` (the above), ``tbf`` (:mod:`netem_profiles.tbf`: only the rate and queue parts of each phase, a
token bucket with a packet FIFO, for kernels without ``sch_netem``; every step says what it applied and what it
could not) and ``auto`` (netem if the kernel accepts a netem qdisc on the device, else tbf; the choice and the
kernel's answer are printed). With ``netns`` every tc command runs in that network namespace (``tc -n NAME``) and
the runner's sockets (bulk, KPI feed) are made in it.

Time: the profile's origin is ``--start-at`` (unix time, shared by the compose services) or the launch; the runner maps
it once onto its event loop's monotonic clock (:func:`loop_origin`, as the relay does), so the steps, the bulk phases
and the KPI feed keep their times however the wall clock is stepped or slewed during the run.

The bulk sender's socket can hold a full kernel queue (:data:`BULK_SNDBUF_BYTES`; with the default 208 KiB send
buffer a 1400-byte datagram queued in a qdisc is charged ~2.3 KiB, so the socket, not the qdisc, would stop the
sender at ~90 queued packets, and a buffering sender would carry the congestion on after the phase). It never
buffers: a datagram the socket refuses is dropped and counted (``refused``), as what a stall missed is (``skipped``).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import shlex
import socket
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from netem_profiles.constants import BULK_PACKET_BYTES, DIRECTIONS
from netem_profiles.engine import check_bulk_kbit
from netem_profiles.errors import ProfileError
from netem_profiles.netns import udp_socket
from netem_profiles.profile import Profile
from netem_profiles.spec import render_args
from netem_profiles.tbf import ETH_HEADER_BYTES, drain_s, fifo_args, split_spec, tbf_args
from uavedge.modem_feed import FEED_PERIOD_S, encode

BULK_TICK_S = 0.01  # the bulk sender's pacing period (event-loop timers are coarse)
BULK_BURST_S = 0.05  # at most this much of the rate is sent at one wake-up
BULK_SNDBUF_BYTES = 4 * 1024 * 1024  # the bulk socket's send buffer: ~1800 queued 1400-byte datagrams
BACKENDS = ("netem", "tbf", "auto")
KERNEL_MISSING = ("Specified qdisc kind is unknown", "Unknown qdisc", "qdisc kind is unknown")
DRAIN_POLL_S = 0.01
SO_SNDBUFFORCE = getattr(socket, "SO_SNDBUFFORCE", 32)
Event = dict[str, Any]


class BulkPacer:
    """How many bulk datagrams are due at each wake-up of the sender (sans-IO: every call takes ``now``).

    A token bucket filled at the rate (``kbit`` / 8 / ``packet_bytes`` datagrams per second) and holding at most
    :data:`BULK_BURST_S` of it (at least one datagram): a late wake-up sends at most that, and what a longer stall
    would have sent is dropped from the bucket and counted (``skipped``). A new rate starts with one datagram due.
    """

    def __init__(self, packet_bytes: int = BULK_PACKET_BYTES, burst_s: float = BULK_BURST_S) -> None:
        self.packet_bytes = packet_bytes
        self.burst_s = burst_s
        self.kbit = 0.0
        self.tokens = 0.0
        self.last = 0.0
        self.sent = 0
        self.skipped = 0

    def due(self, kbit: float, now: float) -> int:
        """The datagrams to send now at ``kbit`` (0: none); counts them as sent."""
        kbit = check_bulk_kbit(kbit)
        if kbit != self.kbit:
            self.kbit, self.tokens, self.last = kbit, 1.0 if kbit > 0 else 0.0, now
        if kbit <= 0:
            return 0
        rate = kbit * 1000.0 / (8.0 * self.packet_bytes)
        cap = max(1.0, rate * self.burst_s)
        self.tokens += max(0.0, now - self.last) * rate
        self.last = now
        if self.tokens > cap:
            self.skipped += int(self.tokens - cap)
            self.tokens = cap
        n = int(self.tokens)
        self.tokens -= n
        self.sent += n
        return n


@dataclass(frozen=True)
class TcStep:
    """One command at profile time ``t_s`` (an empty ``argv``: nothing to run, the step only reports ``applied`` and
    ``not_applied``)."""

    t_s: float
    argv: tuple[str, ...]
    label: str
    may_fail: bool = False  # a `del` of a qdisc that may not exist
    drain_s: float = 0.0  # tbf: first wait (at most this long) until the qdisc's queue is empty
    query: tuple[str, ...] = ()  # tbf: the `tc -s -j qdisc show` that tells the queue's length
    applied: str | None = None  # tbf: what of the segment's netem string this backend applies ...
    not_applied: str | None = None  # ... and what it cannot (needs netem or the relay)

    def shell(self) -> str:
        return shlex.join(self.argv) if self.argv else "(no command)"

    def note(self) -> str:
        """The dry run's comment: the label, and for tbf what is applied and what is not."""
        out = self.label
        if self.drain_s:
            out += f", once the queue has drained (at most {self.drain_s:.3g} s)"
        if self.applied is not None:
            out += f"; applied: {self.applied or 'nothing'}"
        if self.not_applied:
            out += f"; not applied (needs netem or the relay): {self.not_applied}"
        return out


def tc_prefix(tc: str = "tc", netns: str | None = None) -> tuple[str, ...]:
    """The tc binary, with ``-n NETNS`` to run in that network namespace."""
    return (tc, "-n", netns) if netns else (tc,)


def check_tc_link(profile: Profile, link: str) -> None:
    """Refuse a link that tc netem cannot apply (a Mahimahi trace): :class:`ProfileError` naming the field."""
    if profile.trace_driven(link):
        raise ProfileError(
            f"{profile.source}: [mahimahi]: field {link!r}: the {link} is driven by a Mahimahi trace, which tc netem "
            "cannot apply (it has no trace-driven delivery); run this profile through the userspace relay instead: "
            "`uavedge netem relay` (relay mode of docker compose: docker/compose.relay.yml) or `uavedge scenario run`"
        )


def render_timeline(
    profile: Profile,
    dev: str,
    link: str,
    tc: str = "tc",
    *,
    backend: str = "netem",
    netns: str | None = None,
    header_bytes: int = ETH_HEADER_BYTES,
) -> list[TcStep]:
    """The tc commands of ``profile`` for one link (``uplink``/``downlink``) on ``dev``, with their times.

    ``backend``: ``netem`` (every parameter) or ``tbf`` (the rate and queue parts, :mod:`netem_profiles.tbf`;
    ``header_bytes``: what of each packet the qdisc sees the rate should not count)."""
    if link not in DIRECTIONS:
        raise ValueError(f"--link: expected uplink or downlink, got {link!r}")
    if backend not in ("netem", "tbf"):
        raise ValueError(f"--backend: expected netem or tbf to render, got {backend!r}")
    check_tc_link(profile, link)
    q = (*tc_prefix(tc, netns), "qdisc")
    if backend == "tbf":
        return _render_tbf(profile, dev, link, q, header_bytes)
    steps: list[TcStep] = []
    prev_dist = None
    for seg in profile.timeline():
        spec = getattr(seg.state, link)
        if prev_dist and not spec.distribution:
            steps.append(TcStep(seg.start_s, (*q, "del", "dev", dev, "root"), seg.state.label, True))
        netem = (*q, "replace", "dev", dev, "root", "netem", *render_args(spec))
        steps.append(TcStep(seg.start_s, netem, seg.state.label))
        prev_dist = spec.distribution
    steps.append(TcStep(profile.duration_s, (*q, "del", "dev", dev, "root"), "end", True))
    return steps


def _render_tbf(profile: Profile, dev: str, link: str, q: tuple[str, ...], header_bytes: int) -> list[TcStep]:
    """tbf: a clean start, then per segment a tbf + pfifo (created or changed), a drain and delete, or a note."""
    segs = profile.timeline()
    steps = [TcStep(segs[0].start_s if segs else 0.0, (*q, "del", "dev", dev, "root"), "clear", True)]
    held = None  # the spec the tbf holds (None: no tbf)
    query = (*q[:-1], "-s", "-j", "qdisc", "show", "dev", dev)
    for i, seg in enumerate(segs):
        parts = split_spec(getattr(seg.state, link))
        t, label, ap, na = seg.start_s, seg.state.label, parts.applied, parts.not_applied
        if parts.has_queue:
            tbf = tbf_args(parts.queue, create=held is None, header_bytes=header_bytes)
            steps.append(TcStep(t, (*q, "replace", "dev", dev, *tbf), label, applied=ap, not_applied=na))
            steps.append(
                TcStep(t, (*q, "replace", "dev", dev, *fifo_args(parts.queue)), label, applied=ap, not_applied=na)
            )
            held = parts.queue
        elif held is not None:
            until = segs[i + 1].start_s if i + 1 < len(segs) else profile.duration_s
            wait = min(drain_s(held), until - t)
            steps.append(TcStep(t, (*q, "del", "dev", dev, "root"), label, True, wait, query, ap, na))
            held = None
        else:
            steps.append(TcStep(t, (), label, applied=ap, not_applied=na))
    steps.append(TcStep(profile.duration_s, (*q, "del", "dev", dev, "root"), "end", True))
    return steps


def dry_run_text(
    profile: Profile,
    dev: str,
    link: str,
    *,
    backend: str = "netem",
    netns: str | None = None,
    header_bytes: int = ETH_HEADER_BYTES,
) -> str:
    if backend == "auto":
        return "\n".join(
            f"# backend auto: {b} {why}\n" + dry_run_text(profile, dev, link, backend=b, netns=netns,
                                                        header_bytes=header_bytes)
            for b, why in (("netem", "if the kernel accepts a netem qdisc on the device:"), ("tbf", "otherwise:"))
        )  # fmt: skip
    what = "" if backend == "netem" else ", backend tbf (the rate and queue parts only)"
    lines = [f"# profile {profile.name} ({profile.duration_s:g} s), link {link}, dev {dev}{what}"]
    for st in render_timeline(profile, dev, link, backend=backend, netns=netns, header_bytes=header_bytes):
        lines.append(f"t={st.t_s:8.3f}s  {st.shell()}    # {st.note() if backend == 'tbf' else st.label}")
    return "\n".join(lines) + "\n"


async def _run_argv(argv: Sequence[str]) -> dict[str, Any]:
    proc = await asyncio.create_subprocess_exec(*argv, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
    out, err = await proc.communicate()
    text = err.decode(errors="replace").strip()
    return {"rc": proc.returncode, "stderr": text, "stdout": out.decode(errors="replace")}


async def _run_cmd(step: TcStep) -> dict[str, Any]:
    res = await _run_argv(step.argv)
    res.pop("stdout")
    return res


def loop_origin(origin: float) -> float:
    """The event loop's clock at the profile's origin (``origin``: unix time), fixed once, as the relay does: every
    wait and every phase decision is then on the loop's monotonic clock, so a step or a slew of the wall clock during
    the run does not move the phases (this host's wall clock has been seen slewing 5 % against the monotonic one)."""
    return asyncio.get_running_loop().time() - (time.time() - origin)


def _now() -> float:
    return asyncio.get_running_loop().time()


async def _wait_until(origin: float, t: float, stop: asyncio.Event) -> bool:
    """Wait for loop time ``origin + t``; False if stopped first."""
    delay = origin + t - _now()
    if delay <= 0:
        return not stop.is_set()
    try:
        await asyncio.wait_for(stop.wait(), timeout=delay)
        return False
    except TimeoutError:
        return True


def _family(addr: tuple[str, int]) -> int:
    return socket.AF_INET6 if ":" in addr[0] else socket.AF_INET


def raise_sndbuf(sock: socket.socket, nbytes: int = BULK_SNDBUF_BYTES) -> int:
    """Give ``sock`` a send buffer of ``nbytes`` (beyond ``net.core.wmem_max`` where allowed: ``SO_SNDBUFFORCE``
    needs CAP_NET_ADMIN); returns what the kernel granted (it reports twice the request, its bookkeeping)."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_SNDBUFFORCE, nbytes)
    except OSError:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, nbytes)
    return sock.getsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF)


def bulk_socket(addr: tuple[str, int], netns: str | None = None) -> socket.socket:
    """A non-blocking UDP socket connected to ``addr`` (made in namespace ``netns``) whose send buffer can hold a full
    kernel queue (see the module docstring)."""
    sock = udp_socket(_family(addr), netns)
    try:
        raise_sndbuf(sock)
        sock.setblocking(False)
        sock.connect(addr)
    except OSError:
        sock.close()
        raise
    return sock


class Sender(Protocol):
    """What :func:`send_bulk` sends on: a connected, non-blocking socket (or anything that sends like one)."""

    def send(self, data: bytes, /) -> int: ...


@dataclass
class BulkCounts:
    """What the bulk sender did: the pacer's ``sent`` and ``skipped``, and what the socket ``refused`` (buffer
    full) or failed to send (``errors``, e.g. an ICMP unreachable reported on the connected socket)."""

    sent: int = 0
    skipped: int = 0
    refused: int = 0
    errors: int = 0


async def send_bulk(
    profile: Profile,
    origin: float,
    sock: Sender,
    stop: asyncio.Event,
    *,
    payload: bytes = bytes(BULK_PACKET_BYTES - 28),
    packet_bytes: int = BULK_PACKET_BYTES,
    counts: BulkCounts | None = None,
    tick_s: float = BULK_TICK_S,
) -> BulkCounts:
    """Send the profile's ``uplink_bulk_kbit`` on ``sock`` (non-blocking, connected) until ``stop``: ``payload``
    datagrams paced by :class:`BulkPacer` as ``packet_bytes`` each (by default 1400 on the wire: 1372 + IPv4 + UDP),
    never buffered; the sender wakes every ``tick_s``. ``origin``: the profile's origin, unix time."""
    loop = asyncio.get_running_loop()
    start = loop_origin(origin)
    pacer = BulkPacer(packet_bytes=packet_bytes)
    c = counts if counts is not None else BulkCounts()
    while not stop.is_set():
        kbit = profile.at(loop.time() - start).uplink_bulk_kbit
        for _ in range(pacer.due(kbit, loop.time())):
            try:
                sock.send(payload)
            except BlockingIOError:
                c.refused += 1
            except OSError:
                c.errors += 1
        c.sent, c.skipped = pacer.sent, pacer.skipped
        if not await _wait_until(loop.time(), tick_s if kbit > 0 else 0.05, stop):
            break
    return c


async def _kpi(
    profile: Profile, origin: float, addr: tuple[str, int], stop: asyncio.Event, netns: str | None = None
) -> None:
    """The profile's SINR on the modem KPI feed every FEED_PERIOD_S (``origin``: profile time 0 on the loop)."""
    loop = asyncio.get_running_loop()
    sock = udp_socket(_family(addr), netns)
    sock.setblocking(False)
    sock.connect(addr)
    tr, _ = await loop.create_datagram_endpoint(asyncio.DatagramProtocol, sock=sock)
    try:
        while True:
            with contextlib.suppress(OSError):
                tr.sendto(encode(profile.at(loop.time() - origin).sinr_db, time.time(), "netem-apply"))
            if not await _wait_until(loop.time(), FEED_PERIOD_S, stop):
                return
    finally:
        tr.close()


async def _bulk(
    profile: Profile, origin: float, sock: socket.socket, stop: asyncio.Event, emit: Callable[[Event], None]
) -> None:
    """Really send the UAV's bulk uplink traffic (uplink_bulk_kbit) to a discard target (``origin``: unix time)."""
    counts = BulkCounts()
    try:
        await send_bulk(profile, origin, sock, stop, counts=counts)
    finally:
        sock.close()
        if counts.sent or counts.skipped:
            emit({"event": "bulk", **counts.__dict__})


def _print_event(event: Event) -> None:
    print(json.dumps(event), file=sys.stderr, flush=True)


async def choose_backend(dev: str, tc: str = "tc", netns: str | None = None) -> tuple[str, str]:
    """``auto``: netem if the kernel accepts a netem qdisc on ``dev`` (a plain FIFO, ``netem limit 1000``, which the
    timeline's first step replaces), else tbf when the kernel says it has no such qdisc kind; ``(backend, why)``."""
    res = await _run_argv((*tc_prefix(tc, netns), "qdisc", "replace", "dev", dev, "root", "netem", "limit", "1000"))
    if res["rc"] == 0:
        return "netem", "the kernel accepted a netem qdisc"
    if any(m in res["stderr"] for m in KERNEL_MISSING):
        return "tbf", f"the kernel refused netem: {res['stderr']}"
    return "netem", f"kept netem: the probe failed for another reason: {res['stderr']}"


def _queue(stdout: str) -> dict[str, Any] | None:
    """The root qdisc's counters from `tc -s -j qdisc show` (None: no root qdisc or unreadable)."""
    try:
        rows = json.loads(stdout or "[]")
    except json.JSONDecodeError:
        return None
    root = next((r for r in rows if isinstance(r, dict) and r.get("root")), None)
    if root is None:
        return None
    return {k: root.get(k) for k in ("kind", "packets", "bytes", "drops", "overlimits", "backlog", "qlen")}


async def _drain(step: TcStep, stop: asyncio.Event) -> Event:
    """Wait (at most ``step.drain_s``) until the qdisc's queue is empty: the root's counters when the wait began
    (``queue_before``) and when it ended (``qdisc``)."""
    deadline = _now() + step.drain_s
    first = last = None
    while True:
        last = _queue((await _run_argv(step.query))["stdout"])
        first = first or last
        if last is None or not last.get("qlen") or _now() >= deadline:
            break
        if not await _wait_until(_now(), DRAIN_POLL_S, stop):
            break
    return {"drained": last is None or not last.get("qlen"), "queue_before": first, "qdisc": last}


async def _timeline(steps: list[TcStep], origin: float, stop: asyncio.Event, emit: Callable[[Event], None]) -> int:
    failures = 0
    for step in steps:
        if not await _wait_until(origin, step.t_s, stop):
            break
        event: Event = {"event": "tc", "t": 0.0, "cmd": step.shell(), "label": step.label}
        if step.applied is not None:
            event.update(applied=step.applied, not_applied=step.not_applied)
        if step.drain_s and step.query:
            event.update(await _drain(step, stop))
        if step.argv:
            res = await _run_cmd(step)
            failures += 0 if res["rc"] == 0 or step.may_fail else 1
            event.update(rc=res["rc"], stderr=res["stderr"])
        event["t"] = round(_now() - origin, 3)
        emit(event)
    return failures


async def run_apply(
    profile: Profile,
    dev: str,
    link: str,
    *,
    tc: str = "tc",
    start_at: float | None = None,
    kpi_to: tuple[str, int] | None = None,
    bulk_to: tuple[str, int] | None = None,
    stop_event: asyncio.Event | None = None,
    backend: str = "netem",
    netns: str | None = None,
    header_bytes: int = ETH_HEADER_BYTES,
    on_event: Callable[[Event], None] | None = None,
    quiet: bool = False,
) -> int:
    """Run the timeline for real; returns the number of failed tc commands. Clears the qdisc on exit.

    ``on_event``: also given every JSON event the runner prints (``quiet``: printed nowhere else)."""
    if backend not in BACKENDS:
        raise ValueError(f"--backend: expected one of {', '.join(BACKENDS)}, got {backend!r}")

    def emit(event: Event) -> None:
        if not quiet:
            _print_event(event)
        if on_event is not None:
            on_event(event)

    stop = stop_event or asyncio.Event()
    unix = float(start_at) if start_at is not None else time.time()
    origin = loop_origin(unix)  # profile time 0 on the loop's clock
    if backend == "auto":
        backend, why = await choose_backend(dev, tc, netns)
        emit({"event": "backend", "backend": backend, "reason": why})
    steps = render_timeline(profile, dev, link, tc, backend=backend, netns=netns, header_bytes=header_bytes)
    failures = 0
    async with asyncio.TaskGroup() as tg:
        if kpi_to is not None:
            tg.create_task(_kpi(profile, origin, kpi_to, stop, netns))
        if bulk_to is not None and link == "uplink":
            tg.create_task(_bulk(profile, unix, bulk_socket(bulk_to, netns), stop, emit))
        try:
            failures = await _timeline(steps, origin, stop, emit)
        finally:
            stop.set()
    clear = await _run_cmd(TcStep(0, (*tc_prefix(tc, netns), "qdisc", "del", "dev", dev, "root"), "clear", True))
    emit({"event": "done", "failures": failures, "clear_rc": clear["rc"]})
    return failures
