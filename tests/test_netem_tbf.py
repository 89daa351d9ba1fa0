"""The tbf backend (the rate and queue parts of a profile, for kernels without sch_netem): what it applies and what it
says it cannot, golden rendered commands for every shipped profile, every command applied by the real kernel in a
network namespace with the live qdisc read back after each phase, the automatic choice, and the bulk sender filling
a kernel queue to its limit.

Regenerate the golden file after an intended change with ``UPDATE_GOLDEN=1 pytest tests/test_netem_tbf.py``.
"""

from __future__ import annotations

import asyncio
import json
import os
import socket
import subprocess
import time
import tomllib
import uuid
from pathlib import Path

import pytest
from typer.testing import CliRunner

from netem_profiles import list_profiles, load_profile, parse_netem
from netem_profiles.cli import app
from netem_profiles.netns import delete_by_prefix, inside, netns_problem, veth_pair
from netem_profiles.profile import parse_profile
from netem_profiles.tbf import (
    BURST_FRAMES,
    MAX_FRAME_BYTES,
    burst_bytes,
    drain_s,
    fifo_args,
    split_spec,
    tbf_args,
)
from netem_profiles.tc import BulkCounts, choose_backend, render_timeline, run_apply, send_bulk

DATA = Path(__file__).parent / "data"
GOLDEN = DATA / "netem_tbf_golden.txt"
runner = CliRunner()


def tc_links():
    return [
        (name, link)
        for name, _ in list_profiles()
        for link in ("uplink", "downlink")
        if not load_profile(name).trace_driven(link)
    ]


# ---------------------------------------------------------------------- what is applied, what is not
def test_paper_latency_congestion_is_split_into_the_queue_and_the_rest():
    up = load_profile("paper-latency").at(20.0).uplink
    parts = split_spec(up)
    assert parts.applied == "rate 2mbit limit 250" and parts.not_applied == "delay 4ms 1ms"
    assert parts.queue == parse_netem("rate 2mbit limit 250") and parts.has_queue
    idle = split_spec(load_profile("paper-latency").at(1.0).uplink)
    assert idle.applied == "" and idle.not_applied == "delay 4ms 1ms" and not idle.has_queue


SPECS = [
    "delay 10ms loss state 1% 2% 3% 4% 5% rate 1mbit limit 20",
    "delay 10ms 2ms 25% distribution paretonormal rate 1mbit 20",
    "delay 1ms loss 1% 10% ecn corrupt 1% 50% duplicate 2% 5%",
    "delay 100us 50us 10% reorder 1% gap 2 rate 3mbit -10 limit 7",
    "loss gemodel 1% 20% 70% 0.1%",
    "limit 50",
    "rate 5mbit",
]


@pytest.mark.parametrize("text", SPECS)
def test_applied_and_not_applied_together_are_the_spec_again(text):
    spec = parse_netem(text)
    parts = split_spec(spec)
    assert parse_netem(f"{parts.not_applied} {parts.applied}") == spec
    assert parts.has_queue == (spec.rate_bps > 0)
    for word in ("delay", "loss", "duplicate", "reorder", "corrupt", "ecn"):
        assert word not in parts.applied.split()


def test_shipped_specs_round_trip_through_the_split():
    for name, link in tc_links():
        prof = load_profile(name)
        for seg in prof.timeline():
            spec = getattr(seg.state, link)
            parts = split_spec(spec)
            assert parse_netem(f"{parts.not_applied} {parts.applied}") == spec, (name, link, seg.state.label)


def test_cells_have_no_tbf_equivalent_and_are_reported():
    parts = split_spec(parse_netem("rate 1mbit 20 48 5"))
    assert parts.applied == "rate 1mbit 20 limit 1000"
    assert parts.not_applied == "cellsize 48 celloverhead 5"


def test_tbf_commands_count_the_limit_in_packets_and_the_ip_bytes():
    spec = parse_netem("rate 2mbit limit 250")
    create = tbf_args(spec, create=True)
    change = tbf_args(spec, create=False)
    # created: tbf's own byte FIFO holds `limit` full frames until the pfifo is grafted; changed: tbf hands its limit to
    # the pfifo child, which counts packets
    assert create[-2:] == ["limit", str(250 * MAX_FRAME_BYTES)] and change[-2:] == ["limit", "250"]
    assert create[:6] == ["root", "handle", "1:", "stab", "overhead", "-14"]
    assert fifo_args(spec) == ["parent", "1:1", "handle", "10:", "pfifo", "limit", "250"]
    assert "stab" not in tbf_args(spec, create=False, header_bytes=0)
    assert tbf_args(parse_netem("rate 2mbit 20"), create=False, header_bytes=14)[3:6] == ["stab", "overhead", "6"]
    with pytest.raises(ValueError, match="no rate"):
        tbf_args(parse_netem("delay 5ms"), create=True)


def test_the_bucket_passes_two_frames_and_a_few_ms_of_a_fast_rate():
    assert burst_bytes(2e6) == BURST_FRAMES * MAX_FRAME_BYTES  # 12 ms of 2 Mbit/s
    assert burst_bytes(1e9) == 500_000  # 4 ms of 1 Gbit/s
    assert drain_s(parse_netem("rate 2mbit limit 250")) == pytest.approx(250 * 1514 * 8 / 2e6)


# ---------------------------------------------------------------------- rendering
def all_dry_runs() -> str:
    out = []
    for name, link in tc_links():
        args = ["apply", "--profile", name, "--dev", "eth0", "--link", link, "--dry-run", "--backend", "tbf"]
        r = runner.invoke(app, args)
        assert r.exit_code == 0, r.output
        out.append(r.output)
    return "\n".join(out)


def test_golden_tbf_commands_for_every_shipped_profile():
    text = all_dry_runs()
    if os.environ.get("UPDATE_GOLDEN"):
        GOLDEN.write_text(text)
    assert text == GOLDEN.read_text(), "rendered tbf commands changed; UPDATE_GOLDEN=1 if intended"


def test_paper_latency_timeline_creates_then_drains_then_deletes():
    steps = render_timeline(load_profile("paper-latency"), "eth0", "uplink", backend="tbf")
    shells = [(s.t_s, s.shell(), s.drain_s) for s in steps]
    assert shells[0] == (0.0, "tc qdisc del dev eth0 root", 0.0)  # a clean start
    assert shells[1] == (0.0, "(no command)", 0.0) and steps[1].not_applied == "delay 4ms 1ms"
    assert shells[2][:2] == (18.5, "tc qdisc replace dev eth0 root handle 1: stab overhead -14 tbf rate 2mbit burst "
                                   "3028 limit 378500")  # fmt: skip
    assert shells[3][:2] == (18.5, "tc qdisc replace dev eth0 parent 1:1 handle 10: pfifo limit 250")
    assert shells[4][:2] == (38.5, "tc qdisc del dev eth0 root") and shells[4][2] == pytest.approx(250 * 1514 * 8 / 2e6)
    assert steps[4].query == ("tc", "-s", "-j", "qdisc", "show", "dev", "eth0")
    assert shells[-1] == (60.0, "tc qdisc del dev eth0 root", 0.0)


def test_a_rate_change_changes_the_tbf_in_place_and_a_drain_never_passes_the_next_change(tmp_path):
    f = tmp_path / "steps.toml"
    f.write_text(
        'name="steps"\ndescription="rate steps"\nduration_s=10\n[default]\nuplink="delay 4ms"\n'
        '[[phase]]\nstart_s=1\nend_s=2\nuplink="rate 1mbit limit 100"\n'
        '[[phase]]\nstart_s=2\nend_s=3\nuplink="rate 3mbit limit 400"\n'
        '[[phase]]\nstart_s=3\nend_s=3.5\nuplink="loss 100%"\n'
        '[[phase]]\nstart_s=3.5\nend_s=4\nuplink="rate 1mbit"\n'
    )
    steps = render_timeline(load_profile(f), "eth0", "uplink", backend="tbf", netns="uav")
    tbf = [s for s in steps if "tbf" in s.argv]
    assert [s.argv[-1] for s in tbf] == [str(100 * MAX_FRAME_BYTES), "400", str(1000 * MAX_FRAME_BYTES)]
    assert all(s.argv[:3] == ("tc", "-n", "uav") for s in steps if s.argv)
    drains = [s for s in steps if s.drain_s]
    # a full queue of 400 frames takes 1.6 s at 3 Mbit/s, but the next change is at 3.5 s; the last one ends the profile
    assert [(s.t_s, s.drain_s) for s in drains] == [(3.0, 0.5), (4.0, 6.0)]
    assert drains[0].not_applied == "loss 100%"


def test_apply_cli_refuses_an_unknown_backend_and_shows_both_for_auto():
    base = ["apply", "--profile", "paper-latency", "--dev", "eth0", "--link", "uplink", "--dry-run"]
    r = runner.invoke(app, [*base, "--backend", "htb"])
    assert r.exit_code == 2 and "--backend" in r.output and "htb" in r.output
    r = runner.invoke(app, [*base, "--backend", "auto"])
    assert r.exit_code == 0 and "backend auto: netem" in r.output and "backend auto: tbf otherwise" in r.output
    assert "netem delay 4ms 1ms" in r.output and "pfifo limit 250" in r.output
    r = runner.invoke(app, [*base, "--backend", "tbf", "--header-bytes", "500"])
    assert r.exit_code == 2 and "--header-bytes" in r.output


async def test_run_apply_tbf_reports_what_it_applied_and_what_not(tmp_path):
    log = tmp_path / "tc.log"
    fake_tc = tmp_path / "tc"
    fake_tc.write_text(f'#!/bin/sh\necho "$*" >> {log}\n')
    fake_tc.chmod(0o755)
    prof = tmp_path / "short.toml"
    prof.write_text(
        'name="short"\ndescription="runner"\nduration_s=0.6\n[default]\nuplink="delay 4ms"\n'
        '[[phase]]\nstart_s=0.1\nend_s=0.3\nuplink="delay 9ms rate 1mbit limit 30"\n'
    )
    events = []
    failures = await asyncio.wait_for(
        run_apply(load_profile(prof), "eth9", "uplink", tc=str(fake_tc), backend="tbf", on_event=events.append), 10
    )
    assert failures == 0
    tcs = [e for e in events if e["event"] == "tc"]
    assert [e["cmd"].split(" ", 1)[1] if e["cmd"] != "(no command)" else e["cmd"] for e in tcs] == [
        "qdisc del dev eth9 root",
        "(no command)",
        f"qdisc replace dev eth9 root handle 1: stab overhead -14 tbf rate 1mbit burst 3028 limit {30 * 1514}",
        "qdisc replace dev eth9 parent 1:1 handle 10: pfifo limit 30",
        "qdisc del dev eth9 root",
        "qdisc del dev eth9 root",
    ]
    assert tcs[2]["applied"] == "rate 1mbit limit 30" and tcs[2]["not_applied"] == "delay 9ms"
    assert tcs[1]["not_applied"] == "delay 4ms" and tcs[4]["drained"] is True  # the fake tc shows no qdisc
    assert log.read_text().splitlines()[-1] == "qdisc del dev eth9 root"  # cleared on exit
    assert events[-1] == {"event": "done", "failures": 0, "clear_rc": 0}


async def test_the_bulk_sender_counts_what_the_socket_refuses_and_never_buffers():
    class Full:
        sent = 0

        def send(self, data: bytes, /) -> int:
            self.sent += 1
            if self.sent % 2:
                raise BlockingIOError
            return len(data)

    prof_text = 'name="b"\ndescription="bulk"\nduration_s=5\n[default]\nuplink_bulk_kbit=1120\n'
    prof = parse_profile(tomllib.loads(prof_text), "b.toml")
    stop = asyncio.Event()
    sock = Full()
    counts = BulkCounts()
    task = asyncio.create_task(send_bulk(prof, time.time(), sock, stop, counts=counts))
    while sock.sent < 6:
        await asyncio.sleep(0.01)
    stop.set()
    await asyncio.wait_for(task, 5)
    assert counts.refused == (sock.sent + 1) // 2 and counts.sent == sock.sent


# ---------------------------------------------------------------------- the real kernel, in namespaces
@pytest.fixture(scope="module")
def pair():
    problem = netns_problem()
    if problem is not None:
        pytest.skip(problem)
    prefix = f"uavedge-tbf{uuid.uuid4().hex[:4]}"
    try:
        with veth_pair(prefix) as p:
            yield p
    finally:
        delete_by_prefix(prefix)


def tc_in(pair, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["tc", "-n", pair.uav_ns, *args], capture_output=True, text=True, timeout=10)


def live(pair) -> dict[str, dict]:
    rows = json.loads(tc_in(pair, "-d", "-j", "qdisc", "show", "dev", pair.uav_dev).stdout)
    return {r["kind"]: r for r in rows}


@pytest.mark.root
def test_every_rendered_tbf_command_is_applied_by_the_kernel_and_holds_the_phase(pair):
    checked = 0
    for name, link in tc_links():
        steps = render_timeline(load_profile(name), pair.uav_dev, link, backend="tbf", netns=pair.uav_ns)
        for k, step in enumerate(steps):
            if not step.argv:
                continue
            r = subprocess.run(step.argv, capture_output=True, text=True, timeout=10)
            assert r.returncode == 0 or step.may_fail, (name, link, step.shell(), r.stderr)
            if k + 1 < len(steps) and steps[k + 1].t_s == step.t_s and steps[k + 1].argv:
                continue  # the segment's next command follows at once
            spec = getattr(load_profile(name).at(step.t_s), link) if step.label != "end" else None
            q = live(pair)
            if spec is not None and spec.rate_bps:
                # tc parses "1.035mbit" as a double: 129374.99 B/s, kept as 129374
                assert abs(q["tbf"]["options"]["rate"] - spec.rate_bps / 8) <= 1, (name, step.shell())
                assert q["tbf"]["stab"]["overhead"] == spec.packet_overhead - 14
                assert q["pfifo"]["parent"] == "1:1" and q["pfifo"]["options"]["limit"] == spec.limit
                checked += 1
            else:
                assert "tbf" not in q, (name, step.shell(), q)
    assert checked >= 10  # paper-latency's congestion and sinr-fade's rate steps on both links


@pytest.mark.root
def test_the_kernel_hands_tbf_limit_to_its_pfifo_which_is_why_a_change_restates_it_in_packets(pair):
    spec = parse_netem("rate 2mbit limit 250")
    for args in (tbf_args(spec, create=True), fifo_args(spec)):
        assert tc_in(pair, "qdisc", "replace", "dev", pair.uav_dev, *args).returncode == 0
    assert live(pair)["pfifo"]["options"]["limit"] == 250
    # a change that gave tbf's byte limit again would make the pfifo hold 378500 packets
    assert tc_in(pair, "qdisc", "replace", "dev", pair.uav_dev, *tbf_args(spec, create=True)).returncode == 0
    assert live(pair)["pfifo"]["options"]["limit"] == 250 * MAX_FRAME_BYTES
    assert tc_in(pair, "qdisc", "replace", "dev", pair.uav_dev, *tbf_args(spec, create=False)).returncode == 0
    assert live(pair)["pfifo"]["options"]["limit"] == 250
    # and the check can fail: tc refuses a bad pfifo
    bad = tc_in(pair, "qdisc", "replace", "dev", pair.uav_dev, "parent", "1:1", "handle", "10:", "pfifo", "limit", "-1")
    assert bad.returncode != 0 and "limit" in bad.stderr
    tc_in(pair, "qdisc", "del", "dev", pair.uav_dev, "root")


@pytest.mark.root
async def test_auto_takes_tbf_exactly_when_the_kernel_refuses_netem(pair):
    probe = tc_in(pair, "qdisc", "add", "dev", pair.uav_dev, "root", "netem", "delay", "1ms")
    tc_in(pair, "qdisc", "del", "dev", pair.uav_dev, "root")
    backend, why = await choose_backend(pair.uav_dev, netns=pair.uav_ns)
    tc_in(pair, "qdisc", "del", "dev", pair.uav_dev, "root")
    if probe.returncode == 0:
        assert backend == "netem", why
    else:
        assert "qdisc kind is unknown" in probe.stderr, probe.stderr
        assert backend == "tbf" and "refused netem" in why and probe.stderr.strip() in why


@pytest.mark.root
async def test_the_bulk_sender_fills_a_kernel_queue_to_its_limit(pair, tmp_path):
    # twice the rate into `limit 250`: with its large send buffer the sender keeps the kernel queue full; a socket
    # with the default 208 KiB buffer stops at ~90 queued datagrams (each is charged ~2.3 KiB while it waits)
    prof = tmp_path / "fill.toml"
    prof.write_text(
        'name="fill"\ndescription="fill"\nduration_s=4.4\n[default]\nuplink_bulk_kbit=0\n'
        '[[phase]]\nstart_s=0.2\nend_s=2.6\nuplink="rate 2mbit limit 250"\nuplink_bulk_kbit=4000\n'
    )  # the queue fills in 1.4 s and drains in 1.4 s, before the end
    with inside(pair.edge_ns):
        sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind((pair.edge_addr, 9))
    try:
        events = []
        failures = await asyncio.wait_for(
            run_apply(
                load_profile(prof), pair.uav_dev, "uplink", backend="tbf", netns=pair.uav_ns,
                bulk_to=(pair.edge_addr, 9), on_event=events.append, quiet=True,
            ),
            20,
        )  # fmt: skip
    finally:
        sink.close()
    assert failures == 0
    drain = next(e for e in events if "queue_before" in e)
    bulk = next(e for e in events if e["event"] == "bulk")
    assert bulk["refused"] == 0 and bulk["sent"] > 700, bulk
    assert drain["queue_before"]["qlen"] >= 240 and drain["queue_before"]["drops"] > 100, drain
    assert drain["drained"] and drain["qdisc"]["qlen"] == 0


@pytest.mark.root
async def test_a_default_send_buffer_would_hold_the_queue_below_its_limit(pair, tmp_path):
    # the contrast that makes the test above able to fail: the same traffic on a socket with the default send buffer
    prof = tmp_path / "fill.toml"
    prof.write_text(
        'name="fill"\ndescription="fill"\nduration_s=3.2\n[default]\nuplink_bulk_kbit=0\n'
        '[[phase]]\nstart_s=0.2\nend_s=2.6\nuplink="rate 2mbit limit 250"\nuplink_bulk_kbit=4000\n'
    )
    profile = load_profile(prof)
    with inside(pair.edge_ns):
        sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    with inside(pair.uav_ns):
        plain = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind((pair.edge_addr, 9))
    plain.setblocking(False)
    plain.connect((pair.edge_addr, 9))
    events, counts, stop = [], BulkCounts(), asyncio.Event()
    origin = time.time()
    try:
        async with asyncio.TaskGroup() as tg:
            tg.create_task(send_bulk(profile, origin, plain, stop, counts=counts))
            await run_apply(
                profile, pair.uav_dev, "uplink", backend="tbf", netns=pair.uav_ns, start_at=origin, stop_event=stop,
                on_event=events.append, quiet=True,
            )  # fmt: skip
    finally:
        sink.close()
        plain.close()
    drain = next(e for e in events if "queue_before" in e)
    assert counts.refused > 100 and drain["queue_before"]["qlen"] < 150, (counts, drain)
