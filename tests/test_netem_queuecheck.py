"""Kernel queue against the relay: the figures (sans-IO, on made-up flights) and, where root and network namespaces
exist, paper-latency's congestion flown through a real tbf queue and through the relay with the same datagrams.

The real-time flights need root (``ip netns``, tc); elsewhere they skip with the exact reason
(:func:`netem_profiles.netns.netns_problem`). A flight that lost a datagram outside the queues (a full socket buffer)
is invalid and fails the test, it is not skipped.
"""

from __future__ import annotations

import json
import subprocess
import sys
import uuid

import pytest

from netem_profiles import load_profile, parse_netem
from netem_profiles.netns import delete_by_prefix, netns_problem
from netem_profiles.queuecheck import (
    DELAY_BOUND,
    DROP_BOUND,
    CheckConfig,
    Flight,
    agreement,
    check_profile,
    compare,
    congestion_phase,
    gating,
    markdown,
    replay,
    state_datagram_bytes,
    summarize,
)
from netem_profiles.spec import NetemSpec
from uavedge import wire


# ---------------------------------------------------------------------- the crosscheck's profile
def test_the_check_flies_the_queue_part_of_paper_latencys_congestion():
    prof, seg = check_profile(CheckConfig(lead_s=2.0, tail_s=3.0))
    src = congestion_phase(load_profile("paper-latency"))
    assert (src.start_s, src.end_s) == (18.5, 38.5) and src.state.uplink_bulk_kbit == 4000
    assert (seg.start_s, seg.end_s) == (2.0, 22.0) and prof.duration_s == 25.0
    phase = prof.at(10.0)
    assert phase.uplink == parse_netem("rate 2mbit limit 250") and phase.uplink_bulk_kbit == 4000
    assert prof.at(1.0).uplink == NetemSpec() and prof.at(1.0).uplink_bulk_kbit == 0  # idle before and after
    assert prof.at(23.0).uplink == NetemSpec()
    short, seg = check_profile(CheckConfig(congestion_s=6.0, lead_s=1.5, tail_s=2.5), bulk=False)
    assert (seg.start_s, seg.end_s, short.duration_s) == (1.5, 7.5, 10.0)
    assert short.at(3.0).uplink_bulk_kbit == 0 and short.at(3.0).uplink == phase.uplink


def test_a_profile_without_congestion_and_bad_settings_are_refused_by_name():
    with pytest.raises(ValueError, match="profile 'nominal': no phase with uplink_bulk_kbit"):
        check_profile(CheckConfig(profile="nominal"))
    for kw, field in (
        ({"lead_s": 0.1}, "lead_s"),
        ({"congestion_s": 0.5}, "congestion_s"),
        ({"probe_bytes": 4}, "probe_bytes"),
        ({"bulk_tick_s": 1.0}, "bulk_tick_s"),
        ({"prefix": "no spaces"}, "prefix"),
    ):
        with pytest.raises(ValueError, match=field):
            CheckConfig(**kw)


def test_the_probe_is_as_large_as_the_agents_state_datagram():
    body = {"x": wire.pack_state([1.0] * wire.NX), "t_capture": 12.5, "t_mission": 3.0, "offset": -0.01}
    assert state_datagram_bytes() == len(wire.Sealer(b"k" * 32, "uav-1").seal(wire.STATE, body, 99.0))


def test_only_paths_with_the_kernels_arrivals_are_held_to_the_bounds():
    _, seg = check_profile(CheckConfig())
    assert gating(CheckConfig(), seg) == ["engine", "relay"]  # the tc sidecar's 10 ms bursts
    assert gating(CheckConfig(bulk_tick_s=0.001), seg) == ["engine", "relay", "relay-modelled"]  # one per 2.8 ms


# ---------------------------------------------------------------------- the figures
def flight(variant, delays, *, dropped=(), idle=0.001, queue_drops=10):
    """Probes every 50 ms: 10 before the phase [1, 2) with ``idle`` delay, then ``delays`` (None: dropped)."""
    f = Flight(variant, (1.0, 2.0), queue_drops=queue_drops)
    seq = 0
    for k in range(10):
        f.sent[seq] = (0.5 + 0.05 * k, 100.0 + seq)
        f.received[seq] = 100.0 + seq + idle
        seq += 1
    for d in delays:
        f.sent[seq] = (1.0 + 0.05 * (seq - 10), 100.0 + seq)
        if d is not None:
            f.received[seq] = 100.0 + seq + idle + d
        seq += 1
    return f


def test_queueing_delay_is_the_delay_less_the_idle_paths_and_drops_are_counted():
    s = summarize(flight("kernel", [0.1, 0.2, None, 0.3, 1.0, None]))
    assert s["probes_sent"] == 6 and s["probes_received"] == 4 and s["probe_drops"] == 2
    assert s["base_delay_s"] == pytest.approx(0.001)
    assert s["median_s"] == pytest.approx(0.25) and s["max_s"] == pytest.approx(1.0)
    assert s["p95_s"] == pytest.approx(0.3 + 0.85 * 0.7)  # numpy's linear percentile of [0.1, 0.2, 0.3, 1.0]
    assert s["valid"] and s["queue_drops"] == 10


def test_a_flight_without_its_base_or_its_queue_count_is_invalid():
    f = flight("kernel", [0.1])
    f.received = {k: v for k, v in f.received.items() if f.sent[k][0] >= 1.0}
    s = summarize(f)
    assert not s["valid"] and "no probe got through before the phase" in s["problems"][0]
    s = summarize(flight("kernel", [0.1], queue_drops=None))
    assert not s["valid"] and "drop count is missing" in s["problems"][-1]
    f = flight("relay", [0.1])
    f.problems.append("receiving sockets dropped 3 datagrams")
    assert not summarize(f)["valid"]


def test_compare_holds_delays_to_15_and_drops_to_20_percent():
    k = summarize(flight("kernel", [1.0] * 8 + [None] * 10, queue_drops=100))
    close = summarize(flight("relay", [1.14] * 8 + [None] * 12, queue_drops=119))
    far = summarize(flight("relay", [1.16] * 7 + [None] * 13, queue_drops=121))
    assert DELAY_BOUND == 0.15 and DROP_BOUND == 0.20
    assert [r["within"] for r in compare(k, close)] == [True, True, True, True]
    assert [r["within"] for r in compare(k, far)] == [False, False, False, False]
    row = compare(k, close)[0]
    assert row["metric"] == "median_s" and row["rel_diff"] == pytest.approx(0.14) and row["relay"] == close["median_s"]
    none = summarize(flight("kernel", [1.0] * 8, queue_drops=0))
    assert compare(none, summarize(flight("relay", [1.0] * 8, queue_drops=0)))[3]["within"]
    assert not compare(none, summarize(flight("relay", [1.0] * 8, queue_drops=3)))[3]["within"]
    invalid = summarize(flight("relay", [1.0] * 8 + [None] * 10, queue_drops=None))
    assert not any(r["within"] for r in compare(k, invalid))


def test_markdown_marks_what_is_outside_and_what_had_other_arrivals():
    k = summarize(flight("kernel", [1.0] * 8 + [None] * 10, queue_drops=100))
    r = summarize(flight("relay", [1.16] * 8 + [None] * 10, queue_drops=100))
    m = summarize(flight("relay-modelled", [1.0] * 4 + [None] * 16, queue_drops=100))
    table = markdown({"kernel": k, "relay": r, "relay-modelled": m},
                     {"relay": compare(k, r), "relay-modelled": compare(k, m)}, ["relay"])  # fmt: skip
    lines = table.splitlines()
    assert lines[0] == "| | kernel | relay | relay-modelled (other arrivals) |"
    assert lines[2] == "| queueing delay, median | 1000 ms | 1160 ms (+16.0 %, outside) | 1000 ms (+0.0 %) |"
    assert lines[4] == "| probe drops | 10 | 10 (+0.0 %) | 16 (+60.0 %) |"  # not held: no "outside"


def test_the_engine_replay_queues_the_kernels_arrivals_as_the_relay_would():
    prof, seg = check_profile(CheckConfig(congestion_s=2.0, lead_s=1.0, tail_s=2.0), bulk=False)
    # 1400-byte datagrams at twice the rate during the phase, a 142-byte probe every 50 ms throughout
    bulk = [(1001.0 + k * 0.0028, 1400, -1) for k in range(int(2.0 / 0.0028))]
    probes = [(1000.0 + j * 0.05 + 0.001, 142, j) for j in range(int(prof.duration_s / 0.05))]
    arrivals = sorted(bulk + probes)
    f = Flight("engine", (seg.start_s, seg.end_s))
    f.sent = {s: (t - 1000.0, t) for t, size, s in arrivals if s >= 0}
    replay(prof, arrivals, 1000.0, f, seed=1)
    s = summarize(f)
    # the queue fills to 250 in ~1.4 s: the last probes of the phase wait ~250 x 5.6 ms, and some are dropped
    assert 1.2 < s["max_s"] < 1.45 and s["probe_drops"] > 0 and f.queue_drops > 100
    assert f.notes["engine"]["max_held"] == 250
    same = agreement(f, f)
    assert same["same_fate"] == same["of"] == s["probes_sent"] and same["median_abs_delay_diff_s"] == 0.0


# ---------------------------------------------------------------------- the real kernel against the relay
@pytest.fixture
def prefix():
    problem = netns_problem()
    if problem is not None:
        pytest.skip(problem)
    name = f"uavedge-qc{uuid.uuid4().hex[:4]}"
    yield name
    delete_by_prefix(name)  # a killed run's leftovers


def queuecheck(prefix: str, tmp_path, *args: str) -> dict:
    out = tmp_path / "qc.json"
    r = subprocess.run(
        [sys.executable, "-m", "netem_profiles.cli", "queuecheck", "--json", str(out), "--prefix", prefix, *args],
        capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert r.returncode in (0, 1), r.stderr
    result = json.loads(out.read_text())
    print(result["markdown"], result["agreement"], "load", result["loadavg_before"])
    return result


def assert_within(result: dict, variant: str) -> None:
    for s in result["summaries"].values():
        assert s["valid"], (s["variant"], s["problems"])
    rows = result["comparisons"][variant]
    assert all(r["within"] for r in rows), (variant, rows)


@pytest.mark.root
def test_paper_latency_congestion_queues_alike_in_the_kernel_and_the_relay(prefix, tmp_path):
    # the phase's queue and bulk, the tc sidecar's bulk sender (10 ms bursts), twice the phase's 20 s: a state's fate in
    # the full queue depends on where tbf's and netem's departure schedules happen to lie (5-25 % of the states differ,
    # as often one way as the other), so the state-drop counts differ by sampling noise, ~8 % at 20 s, ~6 % at 40 s
    result = queuecheck(prefix, tmp_path, "--congestion-s", "40", "--lead-s", "1.5", "--tail-s", "2")
    k = result["summaries"]["kernel"]
    # the kernel queue really filled: 250 places, ~1.3 s of queueing, thousands of bulk drops, some states dropped
    assert 1.0 < k["median_s"] < 1.5 and k["queue_drops"] > 5000 and k["probe_drops"] > 0
    assert_within(result, "engine")  # the relay's engine given the kernel's own arrivals
    assert_within(result, "relay")  # the real relay, the same datagrams sent into it at the same times
    assert result["ok"] and result["gating"] == ["engine", "relay"]
    modelled = {r["metric"]: r["within"] for r in result["comparisons"]["relay-modelled"]}
    assert modelled["median_s"] and modelled["p95_s"]  # its delays agree too; its state drops: the next test
    assert k["probe_drops"] < 0.4 * k["probes_sent"]  # behind 10 ms bursts a state often finds a place


@pytest.mark.root
def test_the_modelled_bulk_drops_the_states_a_kernel_drops_with_evenly_sent_bulk(prefix, tmp_path):
    # the relay's modelled bulk is a constant bit rate: a state finds a place in the full queue less often than
    # behind 10 ms bursts; sent as evenly (one datagram about every 2.8 ms) the kernel drops as many states
    result = queuecheck(prefix, tmp_path, "--bulk-tick-ms", "1", "--congestion-s", "10")
    assert result["gating"] == ["engine", "relay", "relay-modelled"]
    assert_within(result, "relay-modelled")
    assert_within(result, "engine")
    k = result["summaries"]["kernel"]
    assert k["probe_drops"] > 0.5 * k["probes_sent"]  # behind evenly sent bulk it seldom does
