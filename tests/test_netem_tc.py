"""The tc backend: golden rendered commands for every shipped profile, their syntax checked by the real tc,
and the timeline runner (with a recording stand-in for tc).

Regenerate the golden file after an intended change with ``UPDATE_GOLDEN=1 pytest tests/test_netem_tc.py``.
"""

from __future__ import annotations

import asyncio
import os
import shutil
import socket
import subprocess
import time
import uuid
from pathlib import Path

import pytest
from typer.testing import CliRunner

from netem_profiles import list_profiles, load_profile, parse_netem
from netem_profiles.cli import app
from netem_profiles.spec import render_args
from netem_profiles.tc import render_timeline, run_apply
from uavedge.modem_feed import decode

DATA = Path(__file__).parent / "data"
GOLDEN = DATA / "netem_tc_golden.txt"
runner = CliRunner()


def tc_links():
    """(profile name, link) of every shipped profile's links that tc can apply (not the Mahimahi-driven ones)."""
    return [
        (name, link)
        for name, _ in list_profiles()
        for link in ("uplink", "downlink")
        if not load_profile(name).trace_driven(link)
    ]


def all_dry_runs() -> str:
    out = []
    for name, link in tc_links():
        r = runner.invoke(app, ["apply", "--profile", name, "--dev", "eth0", "--link", link, "--dry-run"])
        assert r.exit_code == 0, r.output
        out.append(r.output)
    return "\n".join(out)


def test_golden_tc_commands_for_every_shipped_profile():
    text = all_dry_runs()
    if os.environ.get("UPDATE_GOLDEN"):
        GOLDEN.write_text(text)
    assert text == GOLDEN.read_text(), "rendered tc commands changed; UPDATE_GOLDEN=1 if intended"


def test_every_phase_restates_the_full_parameter_set():
    for name, link in tc_links():
        for step in render_timeline(load_profile(name), "eth0", link):
            if "replace" in step.argv:
                args = step.argv[step.argv.index("netem") + 1 :]
                for word in ("delay", "loss", "duplicate", "reorder", "corrupt", "rate", "limit"):
                    assert word in args, (name, step.shell())
                assert parse_netem(" ".join(args)) == getattr(load_profile(name).at(step.t_s), link)


@pytest.mark.parametrize("link", ["uplink", "downlink"])
def test_apply_refuses_a_mahimahi_link_naming_the_field_and_the_relay(link):
    # tc netem has no trace-driven delivery: the shipped Mahimahi example is refused on both links, dry run or not
    assert load_profile("mahimahi-outage").trace_driven(link)
    for extra in (["--dry-run"], []):
        r = runner.invoke(app, ["apply", "--profile", "mahimahi-outage", "--dev", "eth0", "--link", link, *extra])
        assert r.exit_code == 2, r.output
        assert f"[mahimahi]: field '{link}'" in r.output and "netem relay" in r.output
    with pytest.raises(ValueError, match=r"\[mahimahi\]: field"):
        render_timeline(load_profile("mahimahi-outage"), "eth0", link)


def test_apply_keeps_the_netem_link_of_a_half_mahimahi_profile(tmp_path):
    (tmp_path / "up.trace").write_text("1\n")
    (tmp_path / "half.toml").write_text(
        'name="half"\ndescription="uplink by trace, downlink by netem"\nduration_s=10\n'
        '[default]\ndownlink="delay 7ms"\nsinr_db=20\n[mahimahi]\nuplink="up.trace"\n'
    )
    f = str(tmp_path / "half.toml")
    r = runner.invoke(app, ["apply", "--profile", f, "--dev", "eth0", "--link", "downlink", "--dry-run"])
    assert r.exit_code == 0 and "netem delay 7ms" in r.output, r.output
    r = runner.invoke(app, ["apply", "--profile", f, "--dev", "eth0", "--link", "uplink", "--dry-run"])
    assert r.exit_code == 2 and "[mahimahi]: field 'uplink'" in r.output


def test_dropping_a_distribution_deletes_the_qdisc_first():
    steps = render_timeline(load_profile("paper-latency"), "eth0", "downlink")
    shells = [(s.t_s, s.shell()) for s in steps]
    k = next(i for i, (t, _) in enumerate(shells) if t == 38.5)
    assert shells[k][1] == "tc qdisc del dev eth0 root" and "replace" in shells[k + 1][1]
    assert shells[-1] == (60.0, "tc qdisc del dev eth0 root")


def test_apply_rejects_bad_link():
    r = runner.invoke(app, ["apply", "--profile", "nominal", "--dev", "eth0", "--link", "sideways", "--dry-run"])
    assert r.exit_code != 0 and "--link" in r.output


# ---------------------------------------------------------------------- the real tc, in a namespace
EXTRA_SPECS = [
    "delay 10ms loss state 1% 2% 3% 4% 5%",
    "delay 10ms 2ms distribution paretonormal rate 1mbit 20 48 5",
    "delay 1ms loss 1% 10% ecn corrupt 1% 50% duplicate 2% 5%",
    "delay 100us 50us 10% reorder 1% gap 2",
]
KERNEL_MISSING = ("Specified qdisc kind is unknown", "Unknown qdisc", "qdisc kind is unknown")
PARSE_ERRORS = ("What is", "Illegal", "Usage:", "expected", "invalid", "No distribution data", "Unknown")


@pytest.fixture(scope="module")
def netns():
    tc, ip = shutil.which("tc") or "/usr/sbin/tc", shutil.which("ip") or "/usr/sbin/ip"
    if not (os.path.exists(tc) and os.path.exists(ip)):
        pytest.skip("tc/ip (iproute2) not installed")
    if os.geteuid() != 0:
        pytest.skip("needs root to create a network namespace for tc")
    name = f"uavedge-netem-{uuid.uuid4().hex[:8]}"
    r = subprocess.run([ip, "netns", "add", name], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot create a network namespace: {r.stderr.strip()}")
    subprocess.run([ip, "-n", name, "link", "set", "lo", "up"], capture_output=True)
    yield ip, tc, name
    subprocess.run([ip, "netns", "del", name], capture_output=True)


def run_tc(netns, args):
    ip, tc, name = netns
    return subprocess.run([ip, "netns", "exec", name, tc, *args], capture_output=True, text=True, timeout=10)


def classify(r) -> str:
    err = r.stderr.strip()
    if r.returncode == 0:
        return "ok"
    if any(m in err for m in KERNEL_MISSING):
        return "no-netem"
    return f"parse-error: {err}"


@pytest.mark.root
def test_real_tc_accepts_every_rendered_command(netns):
    cmds = set()
    for name, link in tc_links():
        for step in render_timeline(load_profile(name), "lo", link):
            if "replace" in step.argv:
                cmds.add(step.argv[1:])
    for text in EXTRA_SPECS:
        cmds.add(("qdisc", "replace", "dev", "lo", "root", "netem", *render_args(parse_netem(text))))
    results = {c: classify(run_tc(netns, list(c))) for c in sorted(cmds)}
    bad = {" ".join(c): r for c, r in results.items() if r.startswith("parse-error")}
    assert not bad, bad
    if set(results.values()) == {"no-netem"}:
        pytest.skip(
            f"all {len(cmds)} rendered commands parse; this kernel has no sch_netem, so they were not "
            "applied (parsing is complete before the kernel is asked)"
        )
    run_tc(netns, ["qdisc", "del", "dev", "lo", "root"])


@pytest.mark.root
def test_real_tc_check_can_fail(netns):
    # the classifier must tell a parse error from a missing kernel module, or the test above proves nothing
    assert classify(
        run_tc(netns, ["qdisc", "replace", "dev", "lo", "root", "netem", "delay", "10ms", "bogus"])
    ).startswith("parse-error")
    assert classify(
        run_tc(
            netns, ["qdisc", "replace", "dev", "lo", "root", "netem", "delay", "1ms", "1ms", "distribution", "uniform"]
        )
    ).startswith("parse-error")
    assert classify(run_tc(netns, ["qdisc", "replace", "dev", "lo", "root", "netem", "delay", "10ms"])) in (
        "ok",
        "no-netem",
    )


# ---------------------------------------------------------------------- the timeline runner
async def test_run_apply_runs_the_timeline_and_publishes_sinr(tmp_path):
    log = tmp_path / "tc.log"
    fake_tc = tmp_path / "tc"
    fake_tc.write_text(f'#!/bin/sh\necho "$(date +%s.%N) $*" >> {log}\n')
    fake_tc.chmod(0o755)
    prof = tmp_path / "short.toml"
    prof.write_text(
        'name="short"\ndescription="runner test"\nduration_s=1.0\n[default]\nuplink="delay 4ms"\n'
        'downlink="delay 4ms"\nsinr_db=20\n[[phase]]\nstart_s=0.2\nend_s=0.7\n'
        'uplink="delay 50ms loss 10%"\nsinr_db=1\nuplink_bulk_kbit=800\n'
    )
    loop = asyncio.get_running_loop()

    class Sink(asyncio.DatagramProtocol):
        def __init__(self):
            self.got = []

        def datagram_received(self, data, addr):
            self.got.append((loop.time(), data))

    kpi_tr, kpi = await loop.create_datagram_endpoint(Sink, local_addr=("127.0.0.1", 0), family=socket.AF_INET)
    bulk_tr, bulk = await loop.create_datagram_endpoint(Sink, local_addr=("127.0.0.1", 0), family=socket.AF_INET)
    origin = time.time()
    try:
        failures = await asyncio.wait_for(
            run_apply(
                load_profile(prof),
                "eth9",
                "uplink",
                tc=str(fake_tc),
                start_at=origin,
                kpi_to=kpi_tr.get_extra_info("sockname"),
                bulk_to=bulk_tr.get_extra_info("sockname"),
            ),
            10,
        )
    finally:
        kpi_tr.close()
        bulk_tr.close()
    assert failures == 0
    lines = [ln.split(" ", 1) for ln in log.read_text().splitlines()]
    rel = [(float(t) - origin, cmd) for t, cmd in lines]
    # wall-clock checks are causal only (a step never runs before its time) plus the order of the steps: a slow
    # host may run every step late, never early
    early = 0.005  # `date` in the fake tc and time.time() agree to a few ms at most
    assert rel[0][1].startswith("qdisc replace dev eth9 root netem delay 4ms")
    k = next(i for i, (_, c) in enumerate(rel) if "loss random 10%" in c)
    assert k == 1 and rel[k][0] >= 0.2 - early
    assert "delay 4ms" in rel[k + 1][1] and "loss random 0%" in rel[k + 1][1] and rel[k + 1][0] >= 0.7 - early
    assert rel[-2][1] == "qdisc del dev eth9 root" and rel[-2][0] >= 1.0 - early  # cleared at the end
    assert rel[-1][1] == "qdisc del dev eth9 root"  # and once more on exit
    assert [t for t, _ in rel] == sorted(t for t, _ in rel)
    sinrs = [decode(d) for _, d in kpi.got]
    assert 20.0 in sinrs and 1.0 in sinrs and len(sinrs) >= 3
    # bulk: 800 kbit/s of 1400-byte datagrams, paced by elapsed time while the runner sees the 0.5 s phase: at
    # most 800e3 / (8 * 1400) * 0.5 + 1 = 36.7 of them, however late the host is (and at least one)
    assert 1 <= len(bulk.got) <= 36 and all(len(d) == 1372 for _, d in bulk.got)
