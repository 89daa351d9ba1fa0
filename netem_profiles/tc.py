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
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import shlex
import socket
import sys
import time
from dataclasses import dataclass
from typing import Any

from netem_profiles.constants import BULK_PACKET_BYTES, DIRECTIONS
from netem_profiles.engine import check_bulk_kbit
from netem_profiles.errors import ProfileError
from netem_profiles.profile import Profile
from netem_profiles.spec import render_args
from uavedge.modem_feed import FEED_PERIOD_S, encode

BULK_TICK_S = 0.01  # the bulk sender's pacing period (event-loop timers are coarse)
BULK_BURST_S = 0.05  # at most this much of the rate is sent at one wake-up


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
    t_s: float
    argv: tuple[str, ...]
    label: str
    may_fail: bool = False  # a `del` of a qdisc that may not exist

    def shell(self) -> str:
        return shlex.join(self.argv)


def check_tc_link(profile: Profile, link: str) -> None:
    """Refuse a link that tc netem cannot apply (a Mahimahi trace): :class:`ProfileError` naming the field."""
    if profile.trace_driven(link):
        raise ProfileError(
            f"{profile.source}: [mahimahi]: field {link!r}: the {link} is driven by a Mahimahi trace, which tc netem "
            "cannot apply (it has no trace-driven delivery); run this profile through the userspace relay instead: "
            "`uavedge netem relay` (relay mode of docker compose: docker/compose.relay.yml) or `uavedge scenario run`"
        )


def render_timeline(profile: Profile, dev: str, link: str, tc: str = "tc") -> list[TcStep]:
    """The tc commands of ``profile`` for one link (``uplink``/``downlink``) on ``dev``, with their times."""
    if link not in DIRECTIONS:
        raise ValueError(f"--link: expected uplink or downlink, got {link!r}")
    check_tc_link(profile, link)
    steps: list[TcStep] = []
    prev_dist = None
    for seg in profile.timeline():
        spec = getattr(seg.state, link)
        if prev_dist and not spec.distribution:
            steps.append(TcStep(seg.start_s, (tc, "qdisc", "del", "dev", dev, "root"), seg.state.label, True))
        steps.append(
            TcStep(
                seg.start_s, (tc, "qdisc", "replace", "dev", dev, "root", "netem", *render_args(spec)), seg.state.label
            )
        )
        prev_dist = spec.distribution
    steps.append(TcStep(profile.duration_s, (tc, "qdisc", "del", "dev", dev, "root"), "end", True))
    return steps


def dry_run_text(profile: Profile, dev: str, link: str) -> str:
    lines = [f"# profile {profile.name} ({profile.duration_s:g} s), link {link}, dev {dev}"]
    for st in render_timeline(profile, dev, link):
        lines.append(f"t={st.t_s:8.3f}s  {st.shell()}    # {st.label}")
    return "\n".join(lines) + "\n"


async def _run_cmd(step: TcStep) -> dict[str, Any]:
    proc = await asyncio.create_subprocess_exec(
        *step.argv, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE
    )
    _out, err = await proc.communicate()
    return {"rc": proc.returncode, "stderr": err.decode(errors="replace").strip()}


async def _wait_until(origin: float, t: float, stop: asyncio.Event) -> bool:
    """Wait for mission time ``t``; False if stopped first."""
    delay = origin + t - time.time()
    if delay <= 0:
        return not stop.is_set()
    try:
        await asyncio.wait_for(stop.wait(), timeout=delay)
        return False
    except TimeoutError:
        return True


async def _kpi(profile: Profile, origin: float, addr: tuple[str, int], stop: asyncio.Event) -> None:
    loop = asyncio.get_running_loop()
    fam = socket.AF_INET6 if ":" in addr[0] else socket.AF_INET
    tr, _ = await loop.create_datagram_endpoint(asyncio.DatagramProtocol, remote_addr=addr, family=fam)
    try:
        while True:
            with contextlib.suppress(OSError):
                tr.sendto(encode(profile.at(time.time() - origin).sinr_db, time.time(), "netem-apply"))
            if not await _wait_until(time.time(), FEED_PERIOD_S, stop):
                return
    finally:
        tr.close()


async def _bulk(profile: Profile, origin: float, addr: tuple[str, int], stop: asyncio.Event) -> None:
    """Really send the UAV's bulk uplink traffic (uplink_bulk_kbit) to a discard target."""
    loop = asyncio.get_running_loop()
    fam = socket.AF_INET6 if ":" in addr[0] else socket.AF_INET
    tr, _ = await loop.create_datagram_endpoint(asyncio.DatagramProtocol, remote_addr=addr, family=fam)
    payload = bytes(BULK_PACKET_BYTES - 28)  # IP + UDP headers make it 1400 bytes on the wire
    pacer = BulkPacer()
    try:
        while not stop.is_set():
            kbit = profile.at(time.time() - origin).uplink_bulk_kbit
            for _ in range(pacer.due(kbit, loop.time())):
                with contextlib.suppress(OSError):
                    tr.sendto(payload)
            if not await _wait_until(time.time(), BULK_TICK_S if kbit > 0 else 0.05, stop):
                return
    finally:
        tr.close()
        if pacer.sent or pacer.skipped:
            print(
                json.dumps({"event": "bulk", "sent": pacer.sent, "skipped": pacer.skipped}), file=sys.stderr, flush=True
            )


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
) -> int:
    """Run the timeline for real; returns the number of failed tc commands. Clears the qdisc on exit."""
    stop = stop_event or asyncio.Event()
    origin = float(start_at) if start_at is not None else time.time()
    steps = render_timeline(profile, dev, link, tc)
    failures = 0
    async with asyncio.TaskGroup() as tg:
        helpers = []
        if kpi_to is not None:
            helpers.append(tg.create_task(_kpi(profile, origin, kpi_to, stop)))
        if bulk_to is not None and link == "uplink":
            helpers.append(tg.create_task(_bulk(profile, origin, bulk_to, stop)))
        try:
            for step in steps:
                if not await _wait_until(origin, step.t_s, stop):
                    break
                res = await _run_cmd(step)
                ok = res["rc"] == 0 or step.may_fail
                failures += 0 if ok else 1
                print(
                    json.dumps(
                        {
                            "event": "tc",
                            "t": round(time.time() - origin, 3),
                            "cmd": step.shell(),
                            "rc": res["rc"],
                            "stderr": res["stderr"],
                            "label": step.label,
                        }
                    ),
                    file=sys.stderr,
                    flush=True,
                )
        finally:
            stop.set()
    clear = await _run_cmd(TcStep(0, (tc, "qdisc", "del", "dev", dev, "root"), "clear", True))
    print(json.dumps({"event": "done", "failures": failures, "clear_rc": clear["rc"]}), file=sys.stderr, flush=True)
    return failures
