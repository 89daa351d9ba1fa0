"""scripts/soak: the 1-minute version of the documented 30-minute soak (5 UAVs through bursty-loss against one
edge with its default workers); it must find no growth, no death and no uncounted datagram. Also its pieces."""

import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from experiments.soak import growth, looped_profile

ROOT = Path(__file__).resolve().parents[1]


def _soak(*args, timeout=600):
    env = {**os.environ, "UAVEDGE_NO_SETUP": "1", "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}"}
    env.pop("UAVEDGE_KEY", None)
    return subprocess.run(
        [str(ROOT / "scripts" / "soak"), *args], capture_output=True, text=True, timeout=timeout, env=env, cwd=ROOT
    )


@pytest.mark.slow
def test_a_one_minute_soak_finds_no_leak_no_death_and_no_uncounted_datagram(tmp_path):
    pytest.importorskip("casadi")
    # rebinding on, and often: after 0.3 s without a datagram from the edge (bursty-loss's longer bursts), each UAV
    # moves to a fresh source port, a new source to the relay, which forgets the old one after 5 s of idleness.
    # One minute (the whole suite's longest test; the 30-minute soak is documented, not in CI): samples every
    # second, the growth judged on the 40 s after a 20 s warm-up
    args = ("--minutes", "1", "--uavs", "5", "--sample", "1", "--warmup", "20", "--rebind-after", "0.3")
    args = (*args, "--out", str(tmp_path))
    r = _soak(*args, "--json")
    report = json.loads(r.stdout.strip().splitlines()[-1])
    assert r.returncode == 0 and report["ok"], (report.get("failures"), r.stderr[-3000:])
    src, relay = report["sources"], report["relay"]
    assert report["fleet"]["rebinds"] >= 5 and relay["uavs"] == 5 + report["fleet"]["rebinds"]  # rebinds happened
    assert relay["sources_forgotten"] > 0 and relay["rejected_sources"] == 0  # old ports forgotten, none refused
    assert src["samples"] >= 35 and src["table_max"] <= src["allowed_at_max"]
    assert {"edge", "relay", "fleet"} <= set(report["processes"])
    d = report["datagrams"]
    assert d["edge_datagrams_rx"] > 5 * 50 * 30  # five UAVs' states for a minute, less the bursts
    assert d["relay_uplink_forwarded"] == d["edge_datagrams_rx"] == d["edge_accepted_plus_rejected"]
    assert d["edge_datagrams_tx"] == d["relay_downlink_submitted"]
    saved = json.loads((tmp_path / "soak.json").read_text())
    assert saved["samples"] and saved["ok"]


def test_the_soak_profile_repeats_the_bursts_over_the_whole_soak(tmp_path):
    p = looped_profile("bursty-loss", 300.0, tmp_path)
    data = tomllib.loads(p.read_text())
    starts = [ph["start_s"] for ph in data["phase"]]
    assert data["duration_s"] == 360 and starts == [10, 70, 130, 190, 250, 310]
    assert all(ph["uplink"] == data["phase"][0]["uplink"] for ph in data["phase"])


def test_growth_compares_the_medians_of_the_first_and_last_samples():
    base, final, g = growth([100, 101, 99, 100, 100, 104, 105, 106], 3)
    assert (base, final) == (100, 105) and g == pytest.approx(0.05)


def test_soak_flags_are_checked_by_name():
    for args, flag in (
        (["--minutes", "0"], "--minutes"),
        (["--uavs", "0"], "--uavs"),
        (["--profile", "nope"], "--profile"),
        (["--minutes", "0.6", "--sample", "10"], "--minutes"),
    ):
        r = _soak(*args, timeout=60)
        assert r.returncode == 2 and flag in r.stderr, (args, r.stderr)
