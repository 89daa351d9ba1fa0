"""The edge's protocol, sans-IO: :class:`EdgeCore` driven with datagrams and times, a stub controller, no
socket, no thread, no CasADi."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge_service.control import Solution, hover_solution
from edge_service.core import CoreConfig, EdgeCore, SetupJob, SolveJob
from edge_service.session import SkipReason
from uavedge.configs import ConfigError
from uavedge.missions import by_name
from uavedge.params import CRAZYFLIE, P_HOME
from uavedge.stats import BASE_COUNTERS
from uavedge.wire import EDGE_TO_UAV, REJECT_REASONS, Opener, Sealer, pack_input, pack_state

KEY = bytes(range(32, 64))
ADDR = ("10.0.0.7", 4242)


class Stub:
    """A controller that answers a level hover (or fails on demand) and records what it was asked."""

    def __init__(self, fail=False):
        self.params, self.horizon, self.fail, self.calls = CRAZYFLIE, 40, fail, []

    def solve(self, x0, u_prev, refs):
        self.calls.append((np.array(x0), np.array(u_prev), refs))
        if self.fail:
            return hover_solution(self.params, self.horizon)
        u = np.array(CRAZYFLIE.u_hover)
        return Solution(u, np.tile(u, (self.horizon, 1)), ok=True)


def uav(uav_id="uav-1", epoch=None):
    return Sealer(KEY, uav_id, epoch)


def opened(sends):
    o = Opener(KEY, EDGE_TO_UAV)
    return [o.open(s.data) for s in sends]


def state_body(t, x=None, t_mission=0.0, offset=0.0):
    return {"x": pack_state(x if x is not None else [*P_HOME, 0, 0, 0, 0, 0]), "t_capture": t, "t_mission": t_mission,
            "offset": offset}  # fmt: skip


def welcomed(core, u, now=0.0, stub=None):
    """hello -> setup job -> run it with ``stub`` -> the welcome."""
    assert core.on_datagram(u.seal("hello", {"mission": by_name("circle").spec()}, now), ADDR, now) == []
    jobs = core.due(now)
    assert len(jobs) == 1 and isinstance(jobs[0], SetupJob)
    controller, cold = jobs[0].run(lambda period, zones: stub or Stub())
    assert cold.ok != controller.fail
    sends = core.on_setup(jobs[0], controller, now + 0.1)
    [w] = opened(sends)
    assert w.type == "welcome" and w.body["echo"] == u.epoch and sends[0].addr == ADDR
    assert w.body["horizon_s"] == pytest.approx(controller.horizon * 0.05)  # the seconds of plan it will send
    return controller


def test_hello_setup_welcome_then_ticks_at_the_rate():
    core, u = EdgeCore(KEY, CoreConfig(rate_hz=20.0), now=0.0), uav()
    welcomed(core, u)
    assert core.next_wakeup() == pytest.approx(0.15)  # the first tick, one period after the welcome
    core.on_datagram(u.seal("state", state_body(0.12), 0.12), ADDR, 0.12)
    assert core.due(0.14) == []  # not yet
    [job] = core.due(0.15)
    assert isinstance(job, SolveJob) and job.state_seq == 2
    [cmd] = opened(core.on_solution(job, job.run(), 1.2, 0.151))
    assert cmd.type == "command" and cmd.body["cmd_seq"] == 1 and cmd.body["status"] == "ok"
    assert cmd.body["echo"] == u.epoch and cmd.body["t_capture"] == 0.12 and len(cmd.body["plan"]) == 40
    assert core.next_wakeup() == pytest.approx(0.20)
    assert core.stats["commands_tx"] == 1 and core.stats["solves_ok"] == 1


def test_skipped_ticks_say_why():
    core, u = EdgeCore(KEY, CoreConfig(rate_hz=20.0, max_state_age_s=0.5), now=0.0), uav()
    welcomed(core, u)
    assert core.due(0.15) == [] and core.skipped[-1].reason == SkipReason.NO_STATE
    core.on_datagram(u.seal("state", state_body(0.16), 0.16), ADDR, 0.16)
    [job] = core.due(0.20)
    assert core.due(0.25) == [] and core.skipped[-1].reason == SkipReason.BUSY  # never queued
    core.on_solution(job, job.run(), 1.0, 0.26)
    assert core.due(0.70) == [] and core.skipped[-1].reason == SkipReason.STATE_TOO_OLD
    s = core.stats
    assert s["ticks_no_state"] == 1 and s["ticks_skipped_busy"] == 1 and s["ticks_state_too_old"] == 1


def test_a_late_loop_re_anchors_instead_of_bursting():
    core, u = EdgeCore(KEY, CoreConfig(rate_hz=20.0), now=0.0), uav()
    welcomed(core, u)
    core.due(5.0)  # the shell was stalled for ~5 s: one tick now ...
    assert core.next_wakeup() == pytest.approx(5.0)  # ... one catch-up ...
    core.due(5.0)
    assert core.next_wakeup() == pytest.approx(5.05)  # ... then the period again, no burst of 100 ticks
    assert core.stats["ticks"] == 2


@pytest.mark.parametrize(
    "solve_ms, fail, status", [(1.0, False, "ok"), (80.0, False, "overrun"), (1.0, True, "failed")]
)
def test_command_status_comes_from_the_measured_time_and_the_solution(solve_ms, fail, status):
    core, u = EdgeCore(KEY, now=0.0), uav()
    welcomed(core, u, stub=Stub(fail=fail))
    core.on_datagram(u.seal("state", state_body(0.12), 0.12), ADDR, 0.12)
    [job] = core.due(0.15)
    [cmd] = opened(core.on_solution(job, job.run(), solve_ms, 0.2))
    assert cmd.body["status"] == status and cmd.body["solve_ms"] == solve_ms
    assert core.stats[f"solves_{status}"] == 1
    # a failed solve is never "the last command sent" for the estimator
    expected_last = CRAZYFLIE.u_hover
    np.testing.assert_allclose(job.session.estimator.last_input, expected_last)


def test_repeat_replace_ignore_and_bye():
    core = EdgeCore(KEY, now=0.0)
    old, new = uav(epoch=100), uav(epoch=200)
    welcomed(core, old)
    [w] = opened(core.on_datagram(old.seal("hello", {"mission": {"kind": "hover"}}, 1.0), ADDR, 1.0))
    assert w.type == "welcome" and w.body["horizon_s"] == pytest.approx(2.0)  # a repeated hello is answered again
    assert core.on_datagram(new.seal("hello", {"mission": {"kind": "hover"}}, 2.0), ADDR, 2.0) == []
    [setup] = core.due(2.0)
    assert core.table.get("uav-1").epoch == 200 and setup.session.epoch == 200
    stale = uav(epoch=50)
    assert core.on_datagram(stale.seal("hello", {"mission": {"kind": "hover"}}, 3.0), ADDR, 3.0) == []
    core.on_datagram(new.seal("bye", {}, 4.0), ADDR, 4.0)
    assert len(core.table) == 0
    s = core.stats
    assert s["sessions_opened"] == 1 and s["sessions_replaced"] == 1 and s["hello_repeat"] == 1
    assert s["rejected_replay"] == 1 and s["sessions_closed"] == 1  # the old epoch never gets past the wire
    assert core.on_setup(setup, Stub(), 4.1) == []  # the closed session's setup finishing late sends nothing


def test_idle_sessions_expire_and_time_sync_keeps_them_alive():
    core = EdgeCore(KEY, CoreConfig(idle_timeout_s=1.0), now=0.0)
    a, b = uav("a"), uav("b")
    welcomed(core, a)
    welcomed(core, b)
    for i in range(1, 30):  # b asks for the time every 0.1 s, a says nothing
        t = 0.1 * i
        [reply] = opened(core.on_datagram(b.seal("time_sync", {"t1": t}, t), ADDR, t))
        assert reply.body["t1"] == t and reply.body["t2"] == t == reply.body["t3"]
        core.due(t)
    assert core.table.get("a") is None and core.table.get("b") is not None
    assert core.stats["sessions_expired"] == 1


def test_state_without_session_and_bad_mission_are_counted():
    core, u = EdgeCore(KEY, now=0.0), uav()
    assert core.on_datagram(u.seal("state", state_body(1.0), 1.0), ADDR, 1.0) == []
    assert core.on_datagram(u.seal("hello", {"mission": {"kind": "warp"}}, 1.0), ADDR, 1.0) == []
    assert core.due(1.0) == []
    s = core.stats
    assert s["states_no_session"] == 1 and s["hello_bad_mission"] == 1 and s["sessions_opened"] == 0
    assert "warp" in core.errors[-1]


def test_shutdown_says_bye_to_every_welcomed_session():
    core = EdgeCore(KEY, now=0.0)
    welcomed(core, uav("a"))
    welcomed(core, uav("b"))
    core.on_datagram(uav("c").seal("hello", {"mission": {"kind": "hover"}}, 1.0), ADDR, 1.0)  # not welcomed yet
    byes = opened(core.shutdown(2.0))
    assert sorted(m.uav_id for m in byes) == ["a", "b"] and core.stats["bye_tx"] == 2


def test_a_failed_setup_closes_the_session_and_a_failed_solve_frees_it():
    core, u = EdgeCore(KEY, now=0.0), uav(epoch=1)
    core.on_datagram(u.seal("hello", {"mission": {"kind": "hover"}}, 0.0), ADDR, 0.0)
    [setup] = core.due(0.0)
    core.on_job_failed(setup, 0.1, "boom")
    assert len(core.table) == 0 and core.stats["solver_errors"] == 1
    again = uav(epoch=2)  # the UAV restarted (a newer epoch)
    welcomed(core, again)
    s = core.table.get("uav-1")
    core.on_datagram(again.seal("state", state_body(1.0), 1.0), ADDR, 1.0)
    [job] = core.due(1.0)
    core.on_job_failed(job, 1.01, "boom")
    assert not s.busy and core.stats["solver_errors"] == 2


@settings(max_examples=300, deadline=None)
@given(st.lists(st.binary(max_size=300), max_size=8))
def test_fuzzed_datagrams_are_counted_never_raise(datagrams):
    core = EdgeCore(KEY, now=0.0)
    good = Sealer(KEY, "u", epoch=1)
    replayed = good.seal("bye", {}, 0.0)
    for d in [*datagrams, replayed, replayed]:
        core.on_datagram(d, ADDR, 0.0)
        core.due(0.0)
    s = core.stats
    rejected = sum(s[f"rejected_{r}"] for r in REJECT_REASONS)
    assert s["datagrams_rx"] == len(datagrams) + 2
    assert s["accepted"] + rejected == s["datagrams_rx"]
    assert s["rejected_replay"] >= 1
    assert set(BASE_COUNTERS) <= set(s.counters)


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 10_000), st.integers(0, 7))
def test_tampered_datagrams_rejected_and_counted(pos, bit):
    core = EdgeCore(KEY, now=0.0)
    data = bytearray(uav("u", 1).seal("state", state_body(1.0), 0.0))
    data[pos % len(data)] ^= 1 << bit
    core.on_datagram(bytes(data), ADDR, 0.0)
    assert core.stats["accepted"] == 0
    assert core.stats["rejected_auth"] + core.stats["rejected_malformed"] + core.stats["rejected_version"] == 1


# -- admission --------------------------------------------------------------------------------------
HOVER = {"mission": {"kind": "hover"}}


def test_hellos_are_rate_limited_per_source_address():
    core = EdgeCore(KEY, CoreConfig(hello_rate_hz=2.0, hello_burst=5, max_sessions=100), now=0.0)
    for i in range(20):  # a flood of distinct ids from one source: its burst, no more
        core.on_datagram(uav(f"flood-{i}").seal("hello", HOVER, 0.0), ADDR, 0.0)
    assert core.stats["sessions_opened"] == 5 and core.stats["hello_rate_limited"] == 15
    core.on_datagram(uav("real").seal("hello", HOVER, 0.0), ("10.0.0.8", 4242), 0.0)  # another source
    assert core.table.get("real") is not None
    for i in range(3):  # one second later: two more tokens
        core.on_datagram(uav(f"late-{i}").seal("hello", HOVER, 1.0), ADDR, 1.0)
    assert core.stats["sessions_opened"] == 8 and core.stats["hello_rate_limited"] == 16


def test_only_allowed_ids_get_a_session():
    core = EdgeCore(KEY, CoreConfig(allow=frozenset({"uav-1"})), now=0.0)
    core.on_datagram(uav("intruder").seal("hello", HOVER, 0.0), ADDR, 0.0)
    welcomed(core, uav("uav-1"))
    assert core.stats["hello_not_allowed"] == 1 and core.table.get("intruder") is None
    [reply] = opened(core.on_datagram(uav("intruder").seal("time_sync", {"t1": 1.0}, 1.0), ADDR, 1.0))
    assert reply.type == "time_sync"  # the probes' time sync needs no session


def test_the_cap_refuses_and_only_sessions_that_never_sent_a_state_give_way():
    core = EdgeCore(KEY, CoreConfig(max_sessions=2, max_sessions_per_address=2, rate_hz=20.0), now=0.0)
    flying, idle = uav("flying"), uav("idle")
    welcomed(core, flying)
    welcomed(core, idle)
    core.on_datagram(flying.seal("state", state_body(0.05), 0.05), ADDR, 0.05)
    newcomer = uav("newcomer")
    assert core.on_datagram(newcomer.seal("hello", HOVER, 0.5), ("10.0.0.9", 1), 0.5) == []
    assert core.stats["hello_rejected_cap"] == 1 and len(core.table) == 2  # "idle" is too young to give way
    core.on_datagram(newcomer.seal("hello", HOVER, 1.5), ("10.0.0.9", 1), 1.5)
    assert core.table.get("idle") is None and core.table.get("newcomer") is not None
    assert core.table.get("flying") is not None and core.stats["sessions_preempted"] == 1
    third = uav("third")
    core.on_datagram(third.seal("hello", HOVER, 9.0), ("10.0.0.10", 1), 9.0)
    core.on_datagram(newcomer.seal("state", state_body(9.0), 9.0), ("10.0.0.9", 1), 9.0)
    assert core.table.get("third") is not None  # newcomer had not sent a state by then: it gave way ...
    fourth = uav("fourth")
    core.on_datagram(fourth.seal("hello", HOVER, 9.1), ("10.0.0.11", 1), 9.1)
    assert core.table.get("fourth") is None and core.stats["hello_rejected_cap"] == 2  # ... a flying UAV never


def test_with_a_fleet_secret_a_uav_key_speaks_for_its_own_id_only():
    from uavedge.keys import FleetKeys

    ring = FleetKeys(bytes(range(32)))
    core = EdgeCore(ring, now=0.0)
    a = Sealer(ring.key_for("uav-a"), "uav-a")
    core.on_datagram(Sealer(ring.key_for("uav-a"), "uav-b").seal("hello", HOVER, 0.0), ADDR, 0.0)  # A as B
    assert core.stats["rejected_auth"] == 1 and core.table.get("uav-b") is None
    core.on_datagram(a.seal("hello", HOVER, 0.0), ADDR, 0.0)
    [setup] = core.due(0.0)
    controller, _ = setup.run(lambda period, zones: Stub())
    [send] = core.on_setup(setup, controller, 0.1)
    welcome = Opener(ring.key_for("uav-a"), EDGE_TO_UAV).open(send.data)  # sealed with A's own key
    assert welcome.type == "welcome" and welcome.uav_id == "uav-a"


def test_forged_and_old_version_datagrams_are_counted_and_leave_the_key_cache_alone():
    """Issue 20, finding 4, at the edge: forged datagrams claiming fresh ids are `rejected_auth` and never cached;
    a version 2 datagram (the uav_id inside msgpack) is `rejected_version`."""
    import hashlib
    import hmac
    import os

    import msgpack

    from uavedge.keys import FleetKeys

    ring = FleetKeys(bytes(range(32)), cache=16)
    core = EdgeCore(ring, now=0.0)
    a = Sealer(ring.key_for("uav-a"), "uav-a")
    core.on_datagram(a.seal("hello", HOVER, 0.0), ADDR, 0.0)
    for i in range(500):
        raw = f"forged-{i}".encode()
        core.on_datagram(b"UE\x03" + bytes([len(raw)]) + raw + os.urandom(200), ADDR, 0.1)
    head = b"UE\x02" + msgpack.packb(["bye", "uav-a", a.epoch, 99, 0.0, {}])
    core.on_datagram(head + hmac.new(ring.key_for("uav-a"), head, hashlib.sha256).digest()[:16], ADDR, 0.2)
    assert core.stats["rejected_auth"] == 500 and core.stats["rejected_version"] == 1
    assert core.stats["accepted"] == 1 and core.stats["rejected_malformed"] == 0 and len(ring) == 1


def hello_accounting(st):
    """Every hello has one fate."""
    fates = ("hello_not_allowed", "hello_rate_limited", "hello_over_budget", "hello_rejected_address_cap",
             "hello_rejected_cap", "hello_bad_mission", "hello_ignored", "hello_repeat", "sessions_opened",
             "sessions_replaced")  # fmt: skip
    return sum(st[k] for k in fates) == st["hello_rx"]


def flying_hello(core, u, addr, now):
    """What a UAV sends at its first step: a state, then its hello."""
    core.on_datagram(u.seal("state", state_body(now), now), addr, now)
    core.on_datagram(u.seal("hello", HOVER, now), addr, now)


# Issue 20, finding 5: admission per source address, not per (host, port); a budget per second on top; a cap per
# address. (On main at b8ae20a a flood that changed its source port got a fresh bucket on every port.)
def test_a_flood_that_changes_its_source_port_gets_one_address_burst():
    core = EdgeCore(KEY, CoreConfig(hello_rate_hz=2.0, hello_burst=5, max_sessions=100), now=0.0)
    for i in range(3000):  # one address, a fresh port for every hello, within 0.3 s
        t = i * 1e-4
        core.on_datagram(uav(f"flood-{i}").seal("hello", HOVER, t), ("10.0.0.7", 10000 + i), t)
    assert core.stats["sessions_opened"] == 5 and core.stats["hello_rate_limited"] == 2995
    assert len(core.admission.rate) == 1 and hello_accounting(core.stats)


def test_ipv6_sources_are_their_64_and_mapped_ipv4_is_ipv4():
    from edge_service.session import source_of

    assert source_of(("2001:db8:1:2::1", 5, 0, 0)) == source_of(("2001:db8:1:2:ffff::9", 6, 0, 0))
    assert source_of(("2001:db8:1:2::1", 5, 0, 0)) == "2001:db8:1:2::/64"
    assert source_of(("2001:db8:1:3::1", 5, 0, 0)) != source_of(("2001:db8:1:2::1", 5, 0, 0))
    assert source_of(("fe80::1%eth0", 5, 0, 2)) == "fe80::/64"
    assert source_of(("::ffff:10.0.0.7", 5, 0, 0)) == source_of(("10.0.0.7", 9)) == "10.0.0.7"
    core = EdgeCore(KEY, CoreConfig(hello_burst=5, max_sessions=100), now=0.0)
    for i in range(20):  # twenty addresses of one /64: one bucket
        core.on_datagram(uav(f"v6-{i}").seal("hello", HOVER, 0.0), (f"2001:db8:1:2::{i + 1:x}", 4000, 0, 0), 0.0)
    assert core.stats["sessions_opened"] == 5 and core.stats["hello_rate_limited"] == 15


def test_a_flood_from_many_addresses_meets_the_budget_and_a_flying_uav_still_gets_in_at_once():
    core = EdgeCore(KEY, CoreConfig(max_sessions=32, hello_budget_hz=20.0, rate_hz=20.0), now=0.0)
    for i in range(3000):  # 3,000 addresses, one hello each, within 0.3 s
        t = i * 1e-4
        core.on_datagram(uav(f"flood-{i}").seal("hello", HOVER, t), (f"10.1.{i // 250}.{i % 250}", 9), t)
    st = core.stats
    assert st["hello_rate_limited"] == 0 and st["sessions_opened"] == 25  # 20 at once, then 20/s for 0.2999 s
    assert st["hello_over_budget"] == 3000 - 25 and len(core.table) == 25 and hello_accounting(st)
    core.on_datagram(uav("hello-only").seal("hello", HOVER, 0.3), ("10.9.9.8", 4000), 0.3)
    assert core.table.get("hello-only") is None and st["hello_over_budget"] == 2976  # the budget is spent ...
    flying_hello(core, uav("real"), ("10.9.9.9", 4000), 0.3)
    assert core.table.get("real") is not None and st["hello_over_budget"] == 2976  # ... but not for a flying UAV
    assert hello_accounting(st)


def test_a_full_table_of_young_flood_sessions_gives_way_to_a_flying_uav_and_a_flying_uav_to_nobody():
    core = EdgeCore(KEY, CoreConfig(max_sessions=32, hello_budget_hz=1e6, rate_hz=20.0), now=0.0)
    for i in range(3000):  # a budget this big does not stop the flood: the cap does
        t = i * 1e-4
        core.on_datagram(uav(f"flood-{i}").seal("hello", HOVER, t), (f"10.1.{i // 250}.{i % 250}", 9), t)
    assert len(core.table) == 32 and core.stats["hello_rejected_cap"] == 2968
    core.on_datagram(uav("hello-only").seal("hello", HOVER, 0.3), ("10.9.9.8", 4000), 0.3)
    assert core.table.get("hello-only") is None  # the flood's sessions are too young to give way to a hello ...
    fliers = [uav(f"fly-{k}") for k in range(32)]
    for k, f in enumerate(fliers):  # ... but each gives way to a UAV that sends states
        flying_hello(core, f, (f"10.7.0.{k}", 1), 0.31)
    assert all(core.table.get(f.uav_id) is not None for f in fliers) and core.stats["sessions_preempted"] == 32
    flying_hello(core, uav("late"), ("10.9.9.10", 4000), 0.32)  # none of those, though none sent a state since
    assert core.table.get("late") is None and core.stats["hello_rejected_cap"] == 2970 and hello_accounting(core.stats)


def test_a_flying_uav_s_cold_start_never_queues_behind_a_flood_s():
    core = EdgeCore(KEY, CoreConfig(max_sessions=64, hello_budget_hz=1e6, rate_hz=20.0), now=0.0)
    for i in range(30):  # thirty sessions nobody flies, waiting for their cold starts
        core.on_datagram(uav(f"flood-{i}").seal("hello", HOVER, 0.0), (f"10.1.0.{i}", 9), 0.0)
    first = core.due(0.0)
    assert [j.session.uav_id for j in first] == ["flood-0"]  # one cold start out for them, no more
    assert core.due(0.01) == [] and core.next_wakeup() != float("-inf")  # (the shell does not spin on them)
    real = uav("real")
    flying_hello(core, real, ("10.9.9.9", 4000), 0.02)
    assert core.next_wakeup() == float("-inf")
    [setup] = core.due(0.02)
    assert setup.session.uav_id == "real"  # at once, ahead of 29 waiting: the other place is kept for it
    controller, _ = setup.run(lambda period, zones: Stub())
    assert [m.type for m in opened(core.on_setup(setup, controller, 0.05))] == ["welcome"]
    assert core.stats_extra()["setups_waiting"] == 29
    flood_setup = first[0]
    core.on_setup(flood_setup, flood_setup.run(lambda period, zones: Stub())[0], 0.1)
    assert [j.session.uav_id for j in core.due(0.1)] == ["flood-1"]  # the next, one at a time


def test_sessions_per_address_are_capped_and_an_address_only_preempts_its_own():
    core = EdgeCore(KEY, CoreConfig(max_sessions=8, max_sessions_per_address=3, hello_burst=50), now=0.0)
    nat, u = "192.0.2.1", {f"nat-{i}": uav(f"nat-{i}") for i in range(10)}
    for i in range(5):  # five UAVs behind one NAT address, each its own port: three places
        core.on_datagram(u[f"nat-{i}"].seal("hello", HOVER, 0.0), (nat, 1000 + i), 0.0)
    assert len(core.table) == 3 and core.stats["hello_rejected_address_cap"] == 2
    assert core.table.per_source[nat] == 3 and core.stats_extra()["max_sessions_per_address"] == 3
    core.on_datagram(uav("elsewhere").seal("hello", HOVER, 0.0), ("198.51.100.7", 1), 0.0)
    assert core.table.get("elsewhere") is not None  # other addresses are not held back
    core.on_datagram(u["nat-0"].seal("state", state_body(0.1), 0.1), (nat, 1000), 0.1)  # nat-0 flies
    core.on_datagram(u["nat-8"].seal("hello", HOVER, 2.0), (nat, 1008), 2.0)  # a second on: the oldest idle one
    assert core.table.get("nat-8") is not None and core.table.get("nat-1") is None and core.table.get("nat-0")
    assert core.stats["sessions_preempted"] == 1 and core.table.get("elsewhere") is not None  # never another's
    for i in (0, 2, 8):
        core.on_datagram(u[f"nat-{i}"].seal("state", state_body(2.1), 2.1), (nat, 1000 + i), 2.1)
    core.on_datagram(u["nat-9"].seal("hello", HOVER, 4.0), (nat, 1009), 4.0)
    assert core.table.get("nat-9") is None and core.stats["hello_rejected_address_cap"] == 3  # all three fly
    assert core.table.per_source[nat] == 3 and hello_accounting(core.stats)
    core.on_datagram(u["nat-2"].seal("bye", {}, 4.1), (nat, 1002), 4.1)
    assert core.table.per_source[nat] == 2
    default = EdgeCore(KEY, CoreConfig(max_sessions=32), now=0.0)
    assert default.admission.cfg.per_address_cap == 16  # 0: half of the table
    with pytest.raises(ConfigError) as e:
        CoreConfig(max_sessions=4, max_sessions_per_address=5)
    assert e.value.field == "max_sessions_per_address"
    with pytest.raises(ConfigError) as e:
        CoreConfig(hello_budget_hz=0.0)
    assert e.value.field == "hello_budget_hz"


def test_offset_free_the_command_carries_d_and_an_outage_resets_it():
    """A level UAV that accelerates east at a constant 0.5 m/s^2 (a gale): its states feed the session's
    disturbance observer, the solve is asked with the estimate (in the references) and the command carries it;
    two seconds without a state reset it, counted; a new session of the UAV starts from d = 0."""
    core, u = EdgeCore(KEY, CoreConfig(rate_hz=20.0), now=0.0), uav()
    stub = welcomed(core, u)
    hover = [*CRAZYFLIE.u_hover]
    x = np.array([*P_HOME, 0, 0, 0, 0, 0], dtype=float)
    t, sent = 0.1, 0
    for k in range(100):  # 2 s of states at 50 Hz, each 5 ms on the way
        t = 0.1 + 0.02 * k
        x[0], x[3] = P_HOME[0] + 0.25 * (t - 0.1) ** 2, 0.5 * (t - 0.1)
        body = {**state_body(t, x), "u": pack_input(hover)}
        core.on_datagram(u.seal("state", body, t), ADDR, t + 0.005)
        for job in core.due(t + 0.005):
            [cmd] = opened(core.on_solution(job, job.run(), 1.0, t + 0.006))
            sent += 1
    assert sent > 30 and cmd.body["d"][0] == pytest.approx(0.5 + CRAZYFLIE.a_x * x[3], abs=0.02)  # + Eq. 1's drag
    refs = stub.calls[-1][2]
    assert refs.d is not None and refs.d[0] == pytest.approx(cmd.body["d"][0], abs=1e-6)
    assert core.stats["disturbance_resets"] == 0
    t += 2.0  # an outage: no state for 2 s
    core.on_datagram(u.seal("state", {**state_body(t, x), "u": pack_input(hover)}, t), ADDR, t + 0.005)
    [job] = core.due(t + 0.005)
    [cmd] = opened(core.on_solution(job, job.run(), 1.0, t + 0.006))
    assert cmd.body["d"] == [0.0] * 5 and core.stats["disturbance_resets"] == 1
    # a new incarnation of the UAV: a new session, a fresh observer
    old = core.table.get("uav-1")
    assert old is not None and old.estimator.observer is not None and old.estimator.observer.updates > 0
    u2 = uav(epoch=u.epoch + 1)
    welcomed(core, u2, now=t + 0.1)
    new = core.table.get("uav-1")
    assert new is not old and new.estimator.observer is not None and new.estimator.observer.updates == 0
    assert np.all(new.estimator.d == 0.0) and core.stats_extra()["offset_free"] is True


def test_offset_free_off_sends_no_d():
    core, u = EdgeCore(KEY, CoreConfig(rate_hz=20.0, offset_free=False), now=0.0), uav()
    stub = welcomed(core, u)
    core.on_datagram(u.seal("state", state_body(0.12), 0.12), ADDR, 0.12)
    [job] = core.due(0.15)
    [cmd] = opened(core.on_solution(job, job.run(), 1.2, 0.151))
    assert "d" not in cmd.body and stub.calls[-1][2].d is None and core.stats_extra()["offset_free"] is False
