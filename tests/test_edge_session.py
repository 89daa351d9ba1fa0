"""Sans-IO session decisions: hello classification, state ordering, ticks, commands, expiry."""

import numpy as np
import pytest

from edge_service.control import Solution
from edge_service.session import (
    IGNORE,
    OPEN,
    REPEAT,
    REPLACE,
    SessionTable,
    SkipReason,
    SolveJob,
    TickSkipped,
    cold_start_state,
)
from uavedge.missions import Circle, Hover
from uavedge.params import CRAZYFLIE, P_HOME
from uavedge.wire import EDGE_TO_UAV, STATUS_FAILED, STATUS_OK, Message, Opener, Sealer

KEY = b"k" * 32


def hello(epoch, mission=None, rate=None, uav="uav-1"):
    body = {"mission": mission or {"kind": "circle"}}
    if rate is not None:
        body["rate_hz"] = rate
    return Message("hello", uav, epoch, 1, 0.0, body)


def state(epoch, seq, x=None, t_capture=10.0, t_mission=1.0, offset=0.0, uav="uav-1"):
    body = {"x": list(x if x is not None else [*P_HOME, 0, 0, 0, 0, 0]), "t_capture": t_capture, "t_mission": t_mission}
    if offset is not None:
        body["offset"] = offset
    return Message("state", uav, epoch, seq, t_capture, body)


def sol(u=(9.81, 0.0, 0.0), ok=True):
    return Solution(np.array(u), np.tile(u, (40, 1)), ok)


def test_hello_classification():
    t = SessionTable()
    assert t.classify_hello(hello(5)) == OPEN
    t.open(hello(5), ("127.0.0.1", 1), 0.0)
    assert t.classify_hello(hello(5)) == REPEAT
    assert t.classify_hello(hello(6)) == REPLACE
    assert t.classify_hello(hello(4)) == IGNORE
    assert t.classify_hello(hello(1, uav="uav-2")) == OPEN


def test_replace_closes_the_old_session():
    t = SessionTable()
    old = t.open(hello(5), None, 0.0)
    new = t.open(hello(6), None, 1.0)
    assert old.closed and not new.closed and t.get("uav-1") is new and len(t) == 1


def test_mission_and_rate_from_hello():
    t = SessionTable(rate_hz=20.0)
    s = t.open(hello(1, {"kind": "hover", "point": [1, 2, 3]}, rate=500.0), None, 0.0)
    assert isinstance(s.mission, Hover) and s.mission.point == (1.0, 2.0, 3.0)
    assert s.rate_hz == 100.0  # clamped
    assert t.open(hello(2), None, 0.0).rate_hz == 20.0
    with pytest.raises(ValueError, match="mission"):
        t.open(hello(3, {"kind": "loop"}), None, 0.0)


def test_state_ordering_keeps_the_newest():
    t = SessionTable()
    s = t.open(hello(5), None, 0.0)
    assert s.on_state(state(5, 10), "a", 1.0)
    assert not s.on_state(state(5, 9), "b", 1.1)  # reordered: older
    assert not s.on_state(state(5, 10), "b", 1.1)  # duplicate
    assert not s.on_state(state(4, 11), "b", 1.1)  # another epoch
    assert s.on_state(state(5, 12), "c", 1.2)
    assert s.state.seq == 12 and s.state_addr == "c" and s.last_seen == pytest.approx(1.2)


def test_tick_needs_ready_and_a_recent_state():
    t = SessionTable()
    s = t.open(hello(5), None, 0.0)
    s.ready = True
    assert s.tick(0.5) == TickSkipped("uav-1", SkipReason.NO_STATE)
    s.ready = False
    s.on_state(state(5, 1), "a", 1.0)
    assert s.tick(1.01) == TickSkipped("uav-1", SkipReason.NOT_READY)  # the cold start is not done
    s.ready = True
    assert s.tick(2.5, max_state_age_s=1.0) == TickSkipped("uav-1", SkipReason.STATE_TOO_OLD)
    assert s.counters["no_state"] == 1 and s.counters["not_ready"] == 1 and s.counters["state_too_old"] == 1
    job = s.tick(1.05)
    assert isinstance(job, SolveJob) and s.busy


def test_busy_session_skips_the_tick():
    t = SessionTable()
    s = t.open(hello(5), None, 0.0)
    s.ready = True
    s.on_state(state(5, 1), "a", 1.0)
    job = s.tick(1.0)
    assert s.tick(1.05) == TickSkipped("uav-1", SkipReason.BUSY) and s.counters["busy"] == 1
    s.command_body(job, sol(), STATUS_OK, 1.0, 1.06)
    assert not s.busy and isinstance(s.tick(1.1), SolveJob)


def test_tick_delay_compensates_with_the_state_offset():
    t = SessionTable(estimator_method="taylor")
    s = t.open(hello(5), None, 0.0)
    s.ready = True
    x = [0, 0, 1, 1.0, 0, 0, 0, 0]
    s.on_state(state(5, 1, x=x, t_capture=100.0, t_mission=2.0, offset=50.0), "a", 150.2)
    job = s.tick(150.2)
    assert job.estimate.l_u == pytest.approx(0.2)
    assert job.x0[0] == pytest.approx(0.2) and job.t_mission == pytest.approx(2.2)
    assert job.state_seq == 1 and job.t_capture == 100.0
    np.testing.assert_allclose(job.u_prev, CRAZYFLIE.u_hover)


def test_command_body_fits_the_wire_schema_and_counts():
    t = SessionTable()
    s = t.open(hello(77), None, 0.0)
    s.ready = True
    s.on_state(state(77, 3, t_capture=9.0), "a", 9.02)
    job = s.tick(9.02)
    body = s.command_body(job, sol((10.0, 0.01, -0.02)), STATUS_OK, 1.5, 9.025)
    m = Opener(KEY, EDGE_TO_UAV).open(Sealer(KEY, "edge").seal("command", body, 9.025, uav_id="uav-1"))
    assert m.body["cmd_seq"] == 1 and m.body["echo"] == 77 and m.body["state_seq"] == 3
    assert m.body["t_capture"] == 9.0 and m.body["t_gen"] == 9.025 and m.body["status"] == STATUS_OK
    assert len(m.body["plan"]) == 40
    np.testing.assert_allclose(s.estimator.last_input, [10.0, 0.01, -0.02])
    job2 = s.tick(9.07)
    body2 = s.command_body(job2, sol((1.0, 0.1, 0.1), ok=False), STATUS_FAILED, 1.5, 9.08, send_plan=False)
    assert body2["cmd_seq"] == 2 and "plan" not in body2 and body2["status"] == STATUS_FAILED
    np.testing.assert_allclose(s.estimator.last_input, [10.0, 0.01, -0.02])  # failed: never applied


def test_expiry():
    t = SessionTable()
    s = t.open(hello(1), None, 0.0)
    t.open(hello(1, uav="uav-2"), None, 5.0)
    assert t.expired(9.0, 8.0) == ["uav-1"]
    s.on_state(state(1, 1), "a", 8.5)
    assert t.expired(9.0, 8.0) == []
    assert t.close("uav-1") is s and s.closed and t.close("uav-1") is None


def test_cold_start_state_is_the_mission_start():
    np.testing.assert_allclose(cold_start_state(Circle())[:3], P_HOME)


@pytest.mark.parametrize(
    "spec",
    [
        {"kind": "circle", "radius": float("nan")},
        {"kind": "hover", "point": [0, float("inf"), 0]},
        {"kind": "circle", "radius": 1e300},
    ],
)
def test_non_finite_missions_refused(spec):
    with pytest.raises(ValueError, match="mission"):
        SessionTable().open(hello(1, spec), None, 0.0)
