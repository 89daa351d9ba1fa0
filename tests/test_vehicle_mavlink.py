"""MAVLink vehicles: the frame conversion both ways, the adapter against a simulated autopilot (sans-IO, then
over loopback UDP), the conventions of PX4 and ArduPilot, signing, bad input, the flags, and the whole loop
flown end to end: `uav fly --vehicle mavlink:...` against `uav sim-autopilot` and a real edge, with real
MAVLink messages in between. Nothing sleeps to wait for something: every wait is on its condition."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from uavedge.missions import by_name

pytest.importorskip("pymavlink")

from pymavlink.dialects.v20 import common as mav2
from waiting import until

from uav_agent.config import AgentConfig
from uav_agent.pid import PositionPid
from uav_agent.vehicles.conventions import thrust_axis, thrust_command, thrust_from_command
from uav_agent.vehicles.drivers import MavlinkDriver, VehicleSpec, parse_vehicle
from uav_agent.vehicles.mavlink import (
    HEADING_NED,
    TYPE_MASK_ATTITUDE_THRUST,
    MavlinkCodec,
    MavlinkVehicle,
    attitude_to_quaternion,
    enu_to_ned,
    ned_from_state,
    ned_to_enu,
    parse_endpoint,
    quat_from_euler,
    quat_to_matrix,
    quaternion_to_attitude,
    state_from_ned,
)
from uav_agent.vehicles.sim_autopilot import SimAutopilot, build, run_sim_autopilot
from uavedge.keys import write_key
from uavedge.missions import Hover, Reference
from uavedge.model import hover_state
from uavedge.params import CRAZYFLIE

UAVEDGE = str(Path(sys.executable).with_name("uavedge"))
G = CRAZYFLIE.g
KEY_A, KEY_B = b"a" * 32, b"b" * 32
ANGLES = [(0.0, 0.0), (0.1, 0.0), (0.0, 0.1), (-0.2, 0.15), (0.26, -0.26), (-0.05, -0.2)]


# ------------------------------------------------------------------------------------------------
# Frames
# ------------------------------------------------------------------------------------------------


def test_enu_ned_axes():
    assert enu_to_ned([1, 0, 0]) == pytest.approx([0, 1, 0])  # our x = east = NED y
    assert enu_to_ned([0, 1, 0]) == pytest.approx([1, 0, 0])  # our y = north = NED x
    assert enu_to_ned([0, 0, 1]) == pytest.approx([0, 0, -1])  # up = -down
    v = np.array([0.3, -1.2, 2.5])
    assert ned_to_enu(enu_to_ned(v)) == pytest.approx(v)


@pytest.mark.parametrize(("phi", "theta"), ANGLES)
def test_attitude_quaternion_both_ways(phi, theta):
    q = attitude_to_quaternion(phi, theta)
    assert np.linalg.norm(q) == pytest.approx(1.0)
    assert quaternion_to_attitude(q) == pytest.approx((phi, theta), abs=1e-12)
    # the thrust axis (FRD -z) in NED is Eq. 1's thrust direction, evaluated from the model, in NED
    up_ned = -quat_to_matrix(q)[:, 2]
    assert up_ned == pytest.approx(enu_to_ned(thrust_axis(phi, theta)), abs=1e-12)


def test_attitude_signs_and_heading():
    # level: the body x axis (the nose) points east, yaw +90 deg in NED
    r = quat_to_matrix(attitude_to_quaternion(0.0, 0.0))
    assert r[:, 0] == pytest.approx([0, 1, 0]) and pytest.approx(math.pi / 2) == HEADING_NED
    # positive theta tilts the thrust to +x (east): nose down, a negative FRD pitch
    assert attitude_to_quaternion(0.0, 0.1) == pytest.approx(quat_from_euler(0.0, -0.1, math.pi / 2))
    assert thrust_axis(0.0, 0.1)[0] > 0
    # positive phi tilts it to -y (south, the right wing): a positive FRD roll
    assert attitude_to_quaternion(0.1, 0.0) == pytest.approx(quat_from_euler(0.1, 0.0, math.pi / 2))
    assert thrust_axis(0.1, 0.0)[1] < 0


def test_attitude_back_at_any_heading_keeps_the_thrust_direction():
    """An autopilot that is not heading east: our (phi, theta) are the tilt of its thrust axis in our frame."""
    for yaw in (0.0, 0.5, -2.0, math.pi):
        for roll, pitch in ((0.1, 0.05), (-0.15, 0.2)):
            q = quat_from_euler(roll, pitch, yaw)
            phi, theta = quaternion_to_attitude(q)
            assert enu_to_ned(thrust_axis(phi, theta)) == pytest.approx(-quat_to_matrix(q)[:, 2], abs=1e-12)


def test_state_both_ways():
    x = np.array([1.5, -2.0, 0.8, 0.4, -0.3, 0.1, 0.12, -0.07])
    p, v, q = ned_from_state(x)
    assert p == pytest.approx([-2.0, 1.5, -0.8]) and v == pytest.approx([-0.3, 0.4, -0.1])
    assert state_from_ned(p, v, q) == pytest.approx(x, abs=1e-12)


def test_thrust_mapping_is_linear_through_the_hover_point():
    assert thrust_command(G, 0.5) == pytest.approx(0.5)
    assert thrust_command(1.9 * G, 0.5) == pytest.approx(0.95)
    assert thrust_command(0.3 * G, 0.35) == pytest.approx(0.105)
    for t in (0.3 * G, G, 1.9 * G):
        assert thrust_from_command(thrust_command(t, 0.42), 0.42) == pytest.approx(t)


# ------------------------------------------------------------------------------------------------
# The adapter against the simulated autopilot, sans-IO (virtual time)
# ------------------------------------------------------------------------------------------------


def pair(now=1000.0, *, kind="px4", adapter_kw=None, autopilot_kw=None, cfg=None):
    cfg = cfg or AgentConfig(mission=Hover(), seed=1)
    ap = build(now, cfg=cfg, kind=kind, **(autopilot_kw or {}))
    veh = MavlinkVehicle(now, x0=hover_state(Hover().point), **(adapter_kw or {}))
    return ap, veh


def exchange(ap: SimAutopilot, veh: MavlinkVehicle, t: float, u=None):
    for d in ap.step(t):
        veh.receive(d, t)
    if u is not None:
        veh.setpoint(np.asarray(u, dtype=float), t)
    for d in veh.outgoing(t):
        ap.receive(d, t)


def fly_pid(ap, veh, target, seconds, now=1000.0, dt=0.02):
    pid = PositionPid()
    ref = Reference(np.asarray(target, dtype=float), np.zeros(3), np.zeros(3))
    for i in range(int(seconds / dt)):
        t = now + i * dt
        exchange(ap, veh, t)
        veh.odometry(t)
        veh.setpoint(pid.update(dt, veh.truth(), ref), t)
        for d in veh.outgoing(t):
            ap.receive(d, t)
    return now + seconds


def test_the_loop_flies_through_mavlink_messages():
    ap, veh = pair()
    fly_pid(ap, veh, [0.5, 4.3, 1.1], 20.0)
    assert ap.vehicle.truth()[:3] == pytest.approx([0.5, 4.3, 1.1], abs=0.02)
    assert veh.truth()[:3] == pytest.approx(ap.vehicle.truth()[:3], abs=0.02)  # the measurement, in our frame
    assert veh.stats["setpoints_tx"] == ap.stats["setpoints_rx"] == ap.stats["setpoints_applied"] > 900
    assert veh.stats["mav_malformed"] == ap.stats["mav_malformed"] == 0
    assert ap.stats["setpoints_rejected"] == ap.stats["setpoints_stale"] == 0
    assert veh.stats["heartbeats_rx"] >= 19 and ap.stats["heartbeats_rx"] >= 19
    assert veh.hover == 0.5 and veh.kind == "px4"  # MPC_THR_HOVER read over MAVLink
    assert ap.stats["commands_rx"] == veh.stats["command_acks_rx"] == 1  # SET_MESSAGE_INTERVAL(ODOMETRY)


def test_odometry_through_the_wire_is_the_state():
    """The autopilot's ODOMETRY (NED pose, body-frame velocity, float32 on the wire) back to our x."""
    cfg = AgentConfig(mission=Hover(), pos_noise=0, vel_noise=0, att_noise=0)
    ap, veh = pair(cfg=cfg)
    x = np.array([0.2, 3.9, 0.9, 0.31, -0.22, 0.05, 0.1, -0.12])
    ap.vehicle.vehicle.x = x.copy()
    exchange(ap, veh, 1000.0)
    assert veh.odometry(1000.0) == pytest.approx(x, abs=1e-6)


def test_setpoint_on_the_wire_follows_the_px4_conventions():
    ap, veh = pair()
    exchange(ap, veh, 1000.0)
    exchange(ap, veh, 1000.02)
    assert veh.blocked is None
    sent = []
    veh.setpoint(np.array([1.2 * G, 0.1, -0.05]), 1000.04)
    codec = MavlinkCodec(9, 9, Counter())
    for d in veh.outgoing(1000.04):
        sent += [m for m in codec.decode(d) if m.get_type() == "SET_ATTITUDE_TARGET"]
    (m,) = sent
    assert m.type_mask == TYPE_MASK_ATTITUDE_THRUST == 7  # body rates ignored; attitude and thrust used
    assert (m.target_system, m.target_component) == (1, 1)
    assert m.thrust == pytest.approx(0.6, abs=1e-6)  # MPC_THR_HOVER 0.5 * 1.2
    assert quaternion_to_attitude(m.q) == pytest.approx((0.1, -0.05), abs=1e-6)
    assert m.body_roll_rate == m.body_pitch_rate == m.body_yaw_rate == 0
    # the thrust is clipped to the normalised range
    veh.setpoint(np.array([5 * G, 0.0, 0.0]), 1000.06)
    (m,) = [m for d in veh.outgoing(1000.06) for m in codec.decode(d) if m.get_type() == "SET_ATTITUDE_TARGET"]
    assert m.thrust == pytest.approx(1.0)


def test_setpoints_are_held_until_the_autopilot_and_a_state_are_known():
    ap, veh = pair(adapter_kw={"hover_thrust": 0.4})
    veh.setpoint(np.array([G, 0, 0]), 1000.0)
    assert "HEARTBEAT" in veh.blocked and veh.stats["setpoints_held"] == 1
    exchange(ap, veh, 1000.0)  # heartbeat and the first odometry arrive
    assert veh.blocked is None and veh.hover == 0.4  # --hover-thrust: no parameter read
    assert veh.stats["param_requests_tx"] == 0
    veh.setpoint(np.array([G, 0, 0]), 1000.02)
    for d in veh.outgoing(1000.02):
        ap.receive(d, 1000.02)
    assert ap.stats["setpoints_rx"] == 1


def test_ardupilot_conventions_guid_options_and_local_position():
    ap, veh = pair(kind="ardupilot")
    fly_pid(ap, veh, [0.2, 4.1, 0.9], 10.0)
    assert veh.kind == "ardupilot" and veh.hover == pytest.approx(0.35)  # MOT_THST_HOVER
    assert veh.thrust_as_thrust is True and veh.blocked is None
    assert veh.stats["local_position_rx"] > 400 and veh.stats["odometry_rx"] == 0  # LOCAL_POSITION_NED + ATTITUDE
    assert ap.vehicle.truth()[:3] == pytest.approx([0.2, 4.1, 0.9], abs=0.03)
    assert veh.stats["setpoints_tx"] == ap.stats["setpoints_applied"] > 400


def test_ardupilot_without_thrust_as_thrust_is_never_commanded():
    """GUID_OPTIONS bit 3 clear: ArduPilot would read the thrust as a climb rate; nothing is sent."""
    ap, veh = pair(kind="ardupilot")
    ap.guided_options = 0
    for i in range(150):
        exchange(ap, veh, 1000.0 + 0.02 * i, u=[G, 0.0, 0.0])
    assert veh.misconfigured and "GUID_OPTIONS" in veh.blocked
    assert ap.stats["setpoints_rx"] == veh.stats["setpoints_tx"] == 0 and veh.stats["setpoints_held"] == 150


def test_explicit_autopilot_overrides_the_heartbeat():
    ap, veh = pair(adapter_kw={"autopilot": "px4"}, kind="ardupilot")
    ap.hover = 0.3  # the ArduPilot sim answers MOT_THST_HOVER only; the PX4 adapter asks for MPC_THR_HOVER
    for i in range(60):
        exchange(ap, veh, 1000.0 + 0.02 * i)
    assert veh.kind == "px4" and veh.hover is None and "MPC_THR_HOVER" in veh.blocked
    assert ap.stats["params_unknown"] >= 1


def test_no_setpoint_from_a_frozen_state():
    """Odometry stops while the link lives (an estimator failure): after STATE_TIMEOUT_S the agent stops
    commanding, and the autopilot's failsafe (here the sim's hold, after COM_OF_LOSS_T) takes over."""
    ap, veh = pair()
    t = fly_pid(ap, veh, [0.0, 4.0, 0.9], 3.0)
    tx = veh.stats["setpoints_tx"]
    ap.vehicle._next_sample = math.inf  # the odometry source falls silent; heartbeats go on
    for i in range(100):
        exchange(ap, veh, t + 0.02 * i, u=[G, 0.0, 0.0])
    ticks = MavlinkVehicle.STATE_TIMEOUT_S / 0.02  # setpoints still sent: those within the timeout
    assert ticks - 1 <= veh.stats["setpoints_tx"] - tx <= ticks + 1
    assert "no odometry" in veh.blocked and veh.stats["heartbeats_rx"] >= 4
    assert ap.stats["failsafe_holds"] == 1 and not ap.offboard


def test_the_sim_autopilot_holds_position_when_setpoints_stop():
    ap, veh = pair()
    t = fly_pid(ap, veh, [0.4, 4.0, 1.0], 6.0)
    held = ap.vehicle.truth()[:3].copy()
    for i in range(150):  # 3 s without a setpoint: the failsafe hold after COM_OF_LOSS_T = 1 s
        exchange(ap, veh, t + 0.02 * i)
    assert ap.stats["failsafe_holds"] == 1 and not ap.offboard
    assert ap.vehicle.truth()[:3] == pytest.approx(held, abs=0.05)


# ------------------------------------------------------------------------------------------------
# Bad input: counted, never raised
# ------------------------------------------------------------------------------------------------


def _frame(msg, system=1, component=1, key=None):
    codec = MavlinkCodec(system, component, Counter(), key, 10**12)
    return codec.encode(msg)


def test_malformed_datagrams_are_counted():
    ap, veh = pair()
    exchange(ap, veh, 1000.0)
    hb = _frame(mav2.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3))
    bad_crc = bytearray(hb)
    bad_crc[-1] ^= 0xFF
    for junk in (b"", b"\x00\x01garbage", hb[:7], bytes(bad_crc), b"\xfd" + bytes(40)):
        veh.receive(junk, 1000.01)
        ap.receive(junk, 1000.01)
    assert veh.stats["mav_malformed"] >= 4 and ap.stats["mav_malformed"] >= 4
    veh.receive(hb, 1000.02)  # the parser is not left confused: a good frame still decodes
    assert veh.stats["heartbeats_rx"] == 2


def test_bad_odometry_is_dropped_and_counted():
    ap, veh = pair()
    exchange(ap, veh, 1000.0)
    veh.odometry(1000.0)
    cov = [math.nan] + [0.0] * 20

    def odom(t_us, q=(1, 0, 0, 0), frame=mav2.MAV_FRAME_LOCAL_NED, child=mav2.MAV_FRAME_BODY_FRD, x=0.0):
        return _frame(mav2.MAVLink_odometry_message(t_us, frame, child, x, 0, 0, q, 0, 0, 0, 0, 0, 0, cov, cov))

    veh.receive(odom(10**12, x=7.0), 1000.01)
    assert veh.odometry(1000.01)[1] == pytest.approx(7.0)  # NED x (north) is our y
    veh.receive(odom(2 * 10**12, q=(math.nan, 0, 0, 0)), 1000.02)
    veh.receive(odom(2 * 10**12, q=(3, 0, 0, 0)), 1000.02)
    veh.receive(odom(2 * 10**12, frame=mav2.MAV_FRAME_LOCAL_FRD), 1000.02)
    veh.receive(odom(10**12 - 1), 1000.02)  # older than the newest: stale
    assert veh.stats["odometry_invalid"] == 2 and veh.stats["odometry_bad_frame"] == 1
    assert veh.stats["odometry_stale"] == 1 and veh.odometry(1000.02) is None
    assert veh.truth()[1] == pytest.approx(7.0)
    # another autopilot on the same link, and its odometry: ignored
    veh.receive(_frame(mav2.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3), system=42), 1000.03)
    other = mav2.MAVLink_odometry_message(
        2 * 10**12, mav2.MAV_FRAME_LOCAL_NED, mav2.MAV_FRAME_BODY_FRD, 9, 9, 9, (1, 0, 0, 0), 0, 0, 0, 0, 0, 0, cov, cov
    )
    veh.receive(_frame(other, system=42), 1000.03)
    assert veh.stats["other_system"] == 2 and veh.odometry(1000.03) is None


def test_bad_setpoints_are_rejected_by_the_sim_autopilot():
    ap, veh = pair()
    exchange(ap, veh, 1000.0)
    q = list(attitude_to_quaternion(0.0, 0.0))

    def sp(ms, mask=7, qq=q, thrust=0.5, target=1):
        return _frame(mav2.MAVLink_set_attitude_target_message(ms, target, 1, mask, qq, 0, 0, 0, thrust), 255, 191)

    ap.receive(sp(100, mask=0), 1000.01)  # body rates used: not what we fly
    ap.receive(sp(100, mask=7 | 128), 1000.01)  # attitude ignored
    ap.receive(sp(100, qq=[2.0, 0, 0, 0]), 1000.01)  # not a unit quaternion
    ap.receive(sp(100, thrust=math.nan), 1000.01)
    ap.receive(sp(100, target=7), 1000.01)  # another system's
    assert ap.stats["setpoints_rx"] == 5 and ap.stats["setpoints_rejected"] == 4
    assert ap.stats["setpoints_not_for_us"] == 1 and ap.stats["setpoints_applied"] == 0
    ap.receive(sp(200), 1000.02)
    ap.receive(sp(150, thrust=0.9), 1000.03)  # reordered, older: never applied after a newer one
    assert ap.stats["setpoints_applied"] == 1 and ap.stats["setpoints_stale"] == 1
    assert ap.vehicle.u[0] == pytest.approx(G)


# ------------------------------------------------------------------------------------------------
# MAVLink 2 signing
# ------------------------------------------------------------------------------------------------


def test_signed_link_flies_and_unsigned_or_wrongly_signed_frames_are_dropped():
    ap, veh = pair(adapter_kw={"signing_key": KEY_A}, autopilot_kw={"signing_key": KEY_A})
    fly_pid(ap, veh, [0.1, 4.1, 0.9], 4.0)
    assert ap.stats["setpoints_applied"] > 150 and veh.stats["odometry_rx"] > 150
    assert ap.stats["mav_unsigned"] == ap.stats["mav_bad_signature"] == veh.stats["mav_unsigned"] == 0
    before = ap.stats["setpoints_applied"]
    q = list(attitude_to_quaternion(0.0, 0.0))
    forged = mav2.MAVLink_set_attitude_target_message(10**6, 1, 1, 7, q, 0, 0, 0, 0.1)
    ap.receive(_frame(forged, 255, 191), 1004.0)  # unsigned
    ap.receive(_frame(forged, 255, 191, key=KEY_B), 1004.0)  # signed with another key
    assert ap.stats["mav_unsigned"] == 1 and ap.stats["mav_bad_signature"] == 1
    assert ap.stats["setpoints_applied"] == before
    # a recorded signed frame played again is refused (its timestamp is not newer)
    veh.setpoint(np.array([G, 0, 0]), 1004.02)
    recorded = veh.outgoing(1004.02)
    for d in recorded:
        ap.receive(d, 1004.02)
    applied = ap.stats["setpoints_applied"]
    for d in recorded:
        ap.receive(d, 1004.03)
    assert ap.stats["setpoints_applied"] == applied and ap.stats["mav_bad_signature"] >= 2


def test_an_unsigned_autopilot_is_not_heard_by_a_signing_agent():
    ap, veh = pair(adapter_kw={"signing_key": KEY_A})
    for i in range(10):
        exchange(ap, veh, 1000.0 + 0.02 * i, u=[G, 0, 0])
    assert veh.stats["mav_unsigned"] > 0 and veh.stats["heartbeats_rx"] == 0 and veh.blocked is not None


def test_a_signing_key_must_have_32_bytes():
    with pytest.raises(ValueError, match="32 bytes"):
        MavlinkVehicle(0.0, signing_key=b"short")


# ------------------------------------------------------------------------------------------------
# Measurement time: the autopilot's stamps on the agent's clock through TIMESYNC
# ------------------------------------------------------------------------------------------------

SKEW = 5000.0  # the agent's clock - the autopilot's simulation clock (its boot clock is that minus its boot time)


def fly_skewed(ap, veh, t0, seconds, *, dt=0.01, up=0.0, down=0.0, on_state=None, tick=None):
    """The autopilot's clock is t, the agent's t + SKEW. A datagram from the autopilot arrives ``up`` later, one
    to it ``down`` later; replies go out at once (:meth:`SimAutopilot.outgoing`), as an autopilot answers from
    its receive thread. ``on_state(arrival, measured_at)`` sees each state the agent reads; or ``tick(now)``
    reads them (an agent core stepping at the agent's time ``now``)."""
    to_agent: list[tuple[float, bytes]] = []
    to_ap: list[tuple[float, bytes]] = []
    t = t0
    while t < t0 + seconds - 1e-9:
        to_agent += [(t + up, d) for d in ap.step(t)]
        to_ap += [(t + down, d) for d in veh.outgoing(t + SKEW)]
        while due := [q for q in to_agent + to_ap if q[0] <= t + 1e-9]:
            for item in due:
                if item in to_ap:
                    to_ap.remove(item)
                    ap.receive(item[1], t)
                    to_agent += [(t + up, r) for r in ap.outgoing()]
                else:
                    to_agent.remove(item)
                    veh.receive(item[1], t + SKEW)
                    to_ap += [(t + down, d) for d in veh.outgoing(t + SKEW)]
        if tick is not None:
            tick(t + SKEW)
        elif veh.odometry(t + SKEW) is not None and on_state is not None:
            on_state(t + SKEW, veh.measured_at(t + SKEW))
        t = round(t + dt, 9)


def test_odometry_is_stamped_on_arrival_until_timesync_converges_then_with_the_autopilots_time():
    cfg = AgentConfig(mission=Hover(), seed=1)
    ap = build(1000.0, cfg=cfg, latency=0.04)
    veh = MavlinkVehicle(1000.0 + SKEW, x0=hover_state(Hover().point))
    seen: list[tuple[float, float]] = []
    said: list[str] = []
    fly_skewed(ap, veh, 1000.0, 3.0, on_state=lambda a, m: (seen.append((a, m)), said.append(veh.time_source)))
    n_arrival = veh.stats["odometry_arrival_stamped"]
    before, after = seen[:n_arrival], seen[n_arrival:]  # the first states, until TIMESYNC converged
    assert before and all(m == a for a, m in before)  # arrival time: the latency is missing, and it says so
    assert "the arrival time" in said[0] and "of 5 exchanges answered" in said[0]
    assert len(after) > 100 and veh.stats["odometry_autopilot_stamped"] == len(after)
    for a, m in after:
        assert a - m == pytest.approx(0.04, abs=1.5e-6)  # the autopilot's 40 ms lag, to the microsecond stamp
        phase = (m - SKEW - 1000.0) / ap.vehicle.sensor_period  # on the autopilot's sampling grid
        assert phase == pytest.approx(round(phase), abs=1e-4)
    assert "autopilot's stamp" in veh.time_source and veh.stats["timesync_unmatched"] == 0
    assert veh.stats["timesync_rx"] >= 5 and ap.stats["timesync_replies_tx"] == veh.stats["timesync_rx"]
    assert veh.stats["odometry_time_clamped"] == veh.stats["odometry_time_implausible"] == 0


def _loop_ages(latency: float) -> list[float]:
    """The agent core flying a MAVLink autopilot whose odometry lags ``latency`` (virtual time), against a
    hand-driven edge that answers each state 10 ms later: the loop age of each command after TIMESYNC converged."""
    from uav_agent.agent import AgentCore
    from uavedge import wire

    key = b"k" * 32
    cfg = AgentConfig(mission=Hover(), seed=1, policy="resilient", pos_noise=0.0, vel_noise=0.0, att_noise=0.0)
    ap = build(1000.0, cfg=cfg, latency=latency)
    veh = MavlinkVehicle(1000.0 + SKEW, x0=hover_state(Hover().point))
    core = AgentCore(cfg, key, 1000.0 + SKEW, vehicle=veh)
    opener, sealer = wire.Opener(key, wire.UAV_TO_EDGE), wire.Sealer(key, "edge")
    replies: list[tuple[float, bytes]] = []
    ages: list[float] = []
    seq = [0]

    def tick(now: float) -> None:
        for item in [r for r in replies if r[0] <= now + 1e-9]:
            replies.remove(item)
            core.on_datagram(item[1], now)
        out, row = core.step(now)
        if row is not None and row["l_loop"] is not None and veh.stats["odometry_autopilot_stamped"] > 10:
            ages.append(row["l_loop"])
        for _, d in out:
            msg = opener.open(d)
            echo = {"echo": msg.epoch}
            if msg.type == wire.HELLO:
                welcome = sealer.seal(wire.WELCOME, {**echo, "rate_hz": 20.0}, now, uav_id=cfg.uav_id)
                replies.append((now + 0.01, welcome))
            elif msg.type == wire.STATE:
                seq[0] += 1
                body = {"u": list(cfg.vehicle.u_hover), "cmd_seq": seq[0], "t_gen": now, "state_seq": msg.seq,
                        "t_capture": msg.body["t_capture"], **echo, "solve_ms": 1.0, "status": "ok"}  # fmt: skip
                replies.append((now + 0.01, sealer.seal(wire.COMMAND, body, now, uav_id=cfg.uav_id)))

    fly_skewed(ap, veh, 1000.0, 3.0, tick=tick)
    return ages


def test_the_agents_loop_age_includes_the_autopilots_latency():
    """The agent core stamps each state with its measurement time (the autopilot's, through TIMESYNC), so the
    loop age of the commands that answer it rises by exactly the autopilot's latency (virtual time)."""
    base, lagged = _loop_ages(0.0), _loop_ages(0.04)
    assert len(base) > 50 and len(lagged) > 50
    assert np.mean(base) == pytest.approx(0.01, abs=1e-5)  # the hand edge's 10 ms
    assert np.mean(lagged) - np.mean(base) == pytest.approx(0.04, abs=1e-5)


def test_timesync_error_is_within_half_the_best_round_trip():
    """An asymmetric link (30 ms up from the autopilot, 10 ms down to it): the offset is off by half the
    asymmetry at most, and the measurement time is never after the arrival."""
    cfg = AgentConfig(mission=Hover(), seed=1)
    ap = build(1000.0, cfg=cfg)
    veh = MavlinkVehicle(1000.0 + SKEW, x0=hover_state(Hover().point))
    ages: list[float] = []

    def on_state(arrival: float, measured: float) -> None:
        if veh.synced:
            ages.append(arrival - measured)

    fly_skewed(ap, veh, 1000.0, 3.0, up=0.03, down=0.01, on_state=on_state)
    best = veh.sync.best()
    assert best is not None and best.rtt == pytest.approx(0.04, abs=1e-6)
    true_offset = -(SKEW + 1000.0)  # the autopilot's boot clock - the agent's clock
    assert abs(best.offset - true_offset) <= best.rtt / 2 + 1e-6
    assert ages and all(0.0 <= age <= 0.03 + 1e-6 for age in ages)  # the 30 ms uplink, less the sync's error
    assert np.mean(ages) == pytest.approx(0.03 - 0.01, abs=1e-5)  # (30 - 10) / 2 ms of the asymmetry is unseen


def test_timesync_replies_are_matched_and_the_autopilots_requests_answered():
    ap, veh = pair()
    exchange(ap, veh, 1000.0)  # the heartbeat: the autopilot is known, the first request goes out
    assert veh.stats["timesync_tx"] == 1
    # a reply to someone else's request (TIMESYNC is broadcast), and a repeat of ours: never used
    veh.receive(_frame(mav2.MAVLink_timesync_message(10**9, 12345)), 1000.01)
    assert veh.stats["timesync_unmatched"] == 1 and veh.sync.n_samples == 0
    # the autopilot's own request: answered with the agent's clock, its ts1 echoed
    veh.receive(_frame(mav2.MAVLink_timesync_message(0, 777)), 1000.02)
    codec = MavlinkCodec(1, 1, Counter())
    [reply] = [m for d in veh.outgoing(1000.02) for m in codec.decode(d) if m.get_type() == "TIMESYNC"]
    assert reply.ts1 == 777 and reply.tc1 == pytest.approx(1000.02e9, abs=1e3)
    assert veh.stats["timesync_requests_rx"] == 1


def test_stamps_after_the_arrival_or_on_another_time_base_are_not_believed():
    ap, veh = pair()
    fly_skewed(ap, veh, 1000.0, 1.0, up=0.01, down=0.01)  # converged: the best round trip is 20 ms
    assert veh.synced and veh.sync.best().rtt == pytest.approx(0.02, abs=1e-6)
    cov = [math.nan] + [0.0] * 20
    now = 1001.0 + SKEW

    def odom(t_us):
        return _frame(mav2.MAVLink_odometry_message(t_us, 1, 12, 0, 4, -1, (1, 0, 0, 0), 0, 0, 0, 0, 0, 0, cov, cov))

    boot_us = round((1001.0 - ap.t0) * 1e6)
    veh.receive(odom(boot_us + 5_000), now)  # 5 ms after the arrival: within the mapping's 10 ms error bound
    assert veh.measured_at(now) == now and veh.stats["odometry_time_clamped"] == 1
    veh.receive(odom(boot_us + 30_000), now + 0.01)  # 20 ms after it: beyond the bound
    assert veh.measured_at(now + 0.01) == now + 0.01 and veh.stats["odometry_time_implausible"] == 1
    veh.receive(odom(boot_us + 250_000), now + 0.3)  # 50 ms before its arrival: believed
    assert veh.measured_at(now + 0.3) == pytest.approx(now + 0.25, abs=1e-5)
    veh.receive(odom(boot_us + 260_000), now + 1.5)  # 1.24 s before: not a live estimate
    assert veh.measured_at(now + 1.5) == now + 1.5 and veh.stats["odometry_time_implausible"] == 2
    veh.receive(odom(int(1.7e15)), now + 1.52)  # a Unix-time stamp: not on the TIMESYNC clock
    assert veh.measured_at(now + 1.52) == now + 1.52 and veh.stats["odometry_time_implausible"] == 3
    assert veh.stats["odometry_autopilot_stamped"] > 0 and veh.stats["odometry_time_clamped"] == 1


def test_the_sim_autopilot_lags_its_odometry_and_keeps_its_stamps():
    cfg = AgentConfig(mission=Hover(), seed=1)
    ap = build(1000.0, cfg=cfg, latency=0.05)
    sent: list[tuple[float, int]] = []
    codec = MavlinkCodec(255, 191, Counter())
    t = 1000.0
    while t < 1001.0:
        for d in ap.step(t):
            sent += [(t, m.time_usec) for m in codec.decode(d) if m.get_type() == "ODOMETRY"]
        due = ap.next_due()
        t = round(min(t + 0.013, due if due is not None and due > t else math.inf), 9)  # off the sensor's grid
    assert len(sent) >= 45
    for t_sent, us in sent:
        assert t_sent - (1000.0 + us * 1e-6) == pytest.approx(0.05, abs=1e-6)
    assert ap.stats["odometry_lag_us"] / ap.stats["odometry_tx"] == pytest.approx(50_000, abs=1)
    with pytest.raises(ValueError, match="latency"):
        build(1000.0, cfg=cfg, latency=-0.01)


# ------------------------------------------------------------------------------------------------
# Specs and flags
# ------------------------------------------------------------------------------------------------


def test_endpoints_and_vehicle_specs():
    assert str(parse_endpoint("udpin:0.0.0.0:14540")) == "udpin:0.0.0.0:14540"
    assert parse_endpoint("udp:127.0.0.1:0").mode == "udpin"
    assert parse_endpoint("udpout:[::1]:14550").host == "::1"
    for bad in ("tcp:1.2.3.4:5760", "udpin", "udpin:nohost", "udpout:127.0.0.1:0", "/dev/ttyACM0", "udpin:h:99999"):
        with pytest.raises(ValueError, match="MAVLink endpoint"):
            parse_endpoint(bad)
    assert parse_vehicle("sim") == VehicleSpec()
    assert str(parse_vehicle("mavlink:udpin:0.0.0.0:14540")) == "mavlink:udpin:0.0.0.0:14540"
    for bad, what in (("px4", "unknown vehicle"), ("mavlink:", "needs an address"), ("sim:x", "no address")):
        with pytest.raises(ValueError, match=what):
            parse_vehicle(bad)


def test_cli_refuses_bad_vehicle_flags(tmp_path):
    from typer.testing import CliRunner

    from experiments.cli import app

    kf = tmp_path / "k"
    write_key(kf)
    runner = CliRunner()
    base = ["uav", "fly", "--edge", "127.0.0.1:9", "--key-file", str(kf)]
    for args, flag in (
        (["--vehicle", "px4:udpin:0.0.0.0:1"], "--vehicle"),
        (["--vehicle", "mavlink:tcp:1.2.3.4:5760"], "--vehicle"),
        (["--vehicle", "mavlink:udpin:0.0.0.0:1", "--hover-thrust", "2"], "--hover-thrust"),
        (["--hover-thrust", "0.5"], "--hover-thrust"),
        (["--signing-key", str(kf)], "--signing-key"),
        (["--vehicle", "mavlink:udpin:0.0.0.0:1", "--signing-key", str(tmp_path / "none")], "--signing-key"),
        (["--vehicle", "mavlink:udpin:0.0.0.0:1", "--autopilot", "betaflight"], "--autopilot"),
        (["--autopilot", "px4"], "--autopilot"),
        (["--log", str(tmp_path / "t.txt")], "--log"),
        (["--log", "-", "--log", "-"], "--log"),
    ):
        r = runner.invoke(app, [*base, *args])
        assert r.exit_code == 2 and flag in r.output, (args, r.output)
    for args, flag in (
        (["--mavlink", "tcp:1.2.3.4:1"], "--mavlink"),
        (["--mavlink", "udpout:127.0.0.1:1", "--autopilot", "auto"], "--autopilot"),
        (["--mavlink", "udpout:127.0.0.1:1", "--odometry", "gps"], "--odometry"),
        (["--mavlink", "udpout:127.0.0.1:1", "--rate", "0"], "--rate"),
        (["--mavlink", "udpout:127.0.0.1:1", "--latency-ms", "-1"], "--latency-ms"),
        (["--mavlink", "udpout:127.0.0.1:1", "--latency-ms", "5000"], "--latency-ms"),
    ):
        r = runner.invoke(app, ["uav", "sim-autopilot", *args])
        assert r.exit_code == 2 and flag in r.output, (args, r.output)


# ------------------------------------------------------------------------------------------------
# Over loopback UDP: the driver and the autopilot's shell (in this process)
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("signed", [False, True])
async def test_driver_and_sim_autopilot_over_loopback(signed):
    key = KEY_A if signed else None
    spec = VehicleSpec("mavlink", "udpin:127.0.0.1:0", signing_key=key)
    driver = MavlinkDriver(spec, time.time, hover_state(Hover().point), 50.0, 0.0)
    await driver.start()
    port = int(driver.info()["vehicle_bind"].rsplit(":", 1)[1])
    core = build(time.time(), cfg=AgentConfig(mission=Hover(), seed=3), signing_key=key)
    stop = asyncio.Event()
    ap_task = asyncio.create_task(
        run_sim_autopilot(core, parse_endpoint(f"udpout:127.0.0.1:{port}"), stop=stop, install_signals=False)
    )
    veh = driver.vehicle
    pid = PositionPid()
    ref = Reference(np.array([0.0, 4.0, 1.0]), np.zeros(3), np.zeros(3))
    try:

        async def control():
            while not stop.is_set():
                now = time.time()
                veh.odometry(now)
                veh.setpoint(pid.update(0.02, veh.truth(), ref), now)
                driver.flush(now)
                await asyncio.sleep(0.02)

        ctl = asyncio.create_task(control())
        await until(lambda: core.stats["setpoints_applied"] >= 50, 15, "50 setpoints applied over UDP")
        # a stray sender (garbage; an unsigned heartbeat when signing is on) does not take the link over
        peer = driver.link.peer
        stray, _ = await asyncio.get_running_loop().create_datagram_endpoint(
            asyncio.DatagramProtocol, remote_addr=("127.0.0.1", port)
        )
        malformed, unsigned = veh.stats["mav_malformed"], veh.stats["mav_unsigned"]
        stray.sendto(b"\xfe\x00garbage")
        if signed:
            stray.sendto(_frame(mav2.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3)))
        await until(
            lambda: veh.stats["mav_malformed"] > malformed and veh.stats["mav_unsigned"] >= unsigned + signed,
            5,
            "the stray datagrams to be refused",
        )
        stray.close()
        assert driver.link.peer == peer
        applied = core.stats["setpoints_applied"]
        await until(lambda: core.stats["setpoints_applied"] >= applied + 10, 5, "setpoints still flowing")
        stop.set()
        await asyncio.wait_for(ctl, 5)
        stats = await asyncio.wait_for(ap_task, 5)
    finally:
        stop.set()
        await driver.close()
    assert stats["event"] == "stats" and stats["service"] == "sim-autopilot"
    assert stats["setpoints_applied"] >= 50 and stats["mav_malformed"] == stats["mav_unsigned"] == 0
    assert veh.stats["odometry_rx"] > 0 and veh.kind == "px4" and veh.hover == 0.5
    assert driver.stats()["link_datagrams_rx"] > 0


# ------------------------------------------------------------------------------------------------
# End to end: uav fly --vehicle mavlink:... against uav sim-autopilot and a real edge
# ------------------------------------------------------------------------------------------------


class Proc:
    """A child process whose stderr is read line by line in the background (JSON events kept)."""

    def __init__(self, proc: asyncio.subprocess.Process) -> None:
        self.proc = proc
        self.lines: list[str] = []
        self.events: list[dict] = []
        self.reader = asyncio.create_task(self._read())

    @classmethod
    async def start(cls, *argv: str) -> Proc:
        return cls(await asyncio.create_subprocess_exec(*argv, stderr=subprocess.PIPE))

    async def _read(self) -> None:
        assert self.proc.stderr is not None
        while line := await self.proc.stderr.readline():
            text = line.decode(errors="replace").strip()
            self.lines.append(text)
            if text.startswith("{"):
                with contextlib.suppress(ValueError):
                    self.events.append(json.loads(text))

    def event(self, name: str) -> dict | None:
        return next((e for e in reversed(self.events) if e.get("event") == name), None)

    async def wait_event(self, name: str, timeout: float) -> dict:
        await until(lambda: self.event(name) is not None or self.reader.done(), timeout, f"a {name!r} line")
        ev = self.event(name)
        if ev is None:
            raise AssertionError(f"no {name!r} line; stderr:\n" + "\n".join(self.lines[-20:]))
        return ev

    async def stop(self, timeout: float = 10.0) -> int | None:
        if self.proc.returncode is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                await asyncio.wait_for(self.proc.wait(), timeout)
            except TimeoutError:
                self.proc.kill()
                await self.proc.wait()
        await asyncio.wait_for(self.reader, timeout)
        return self.proc.returncode


def _edge_can_serve() -> bool:
    try:
        import casadi  # noqa: F401
    except ImportError:
        return False
    return True


@pytest.mark.slow
async def test_a_nominal_flight_through_mavlink_meets_the_simulator_targets(tmp_path):
    """15 s of the nominal circle with the vehicle behind MAVLink (our simulator in `uav sim-autopilot`, same
    seed): no switch, RMSE <= 0.05 m, and the autopilot received every setpoint the agent sent."""
    if not _edge_can_serve():
        pytest.skip("the edge needs CasADi: pip install 'uavedge[edge]'")
    from experiments.summary import read_telemetry, summarize

    kf = tmp_path / "key"
    write_key(kf)
    csv, mcap = tmp_path / "telemetry.csv", tmp_path / "telemetry.mcap"
    edge = await Proc.start(UAVEDGE, "edge", "serve", "--bind", "127.0.0.1:0", "--key-file", str(kf))
    procs = [edge]
    try:
        ready = await edge.wait_event("ready", 60)
        t0 = time.time() + 4.0  # both processes are up before the mission starts
        agent = await Proc.start(
            UAVEDGE,
            "uav",
            "fly",
            "--edge",
            ready["bind"],
            "--key-file",
            str(kf),
            "--vehicle",
            "mavlink:udpin:127.0.0.1:0",
            "--mission",
            "circle",
            "--duration",
            "15",
            "--start-at",
            f"{t0:.6f}",
            "--seed",
            "1",
            "--log",
            str(csv),
            "--log",
            str(mcap),
        )
        procs.append(agent)
        bind = (await agent.wait_event("ready", 30))["vehicle_bind"]
        autopilot = await Proc.start(
            UAVEDGE,
            "uav",
            "sim-autopilot",
            "--mavlink",
            f"udpout:{bind}",
            "--seed",
            "1",
            "--mission",
            "circle",
            "--start-at",
            f"{t0:.6f}",  # the same mission clock: the same noise as the simulator flight of this seed
        )
        procs.append(autopilot)
        await autopilot.wait_event("ready", 30)
        stats = await agent.wait_event("stats", 60)
        assert await asyncio.wait_for(agent.proc.wait(), 10) == 0
        assert await autopilot.stop() == 0
        ap_stats = await autopilot.wait_event("stats", 5)
    finally:
        for p in procs:
            await p.stop()
    assert stats["vehicle"] == "mavlink:udpin:127.0.0.1:0"
    assert stats["switches_to_onboard"] == 0 and stats["mode"] == "edge", (stats, ap_stats, agent.lines[-10:])
    assert stats["rmse_m"] is not None and stats["rmse_m"] <= 0.05, stats["rmse_m"]
    # every setpoint the agent sent was received, and applied
    assert ap_stats["setpoints_rx"] == stats["setpoints_tx"] > 700
    assert ap_stats["setpoints_applied"] == ap_stats["setpoints_rx"]
    assert ap_stats["mav_malformed"] == ap_stats["setpoints_rejected"] == ap_stats["failsafe_holds"] == 0
    assert ap_stats["signal"] is True
    summary = summarize(read_telemetry(csv), mission=by_name("circle"), duration_s=15.0)
    assert summary["switches_to_onboard"] == 0 and summary["tracking"]["rmse_m"] <= 0.05
    from_mcap = summarize(read_telemetry(mcap), mission=by_name("circle"), duration_s=15.0)
    assert from_mcap["rows"] == summary["rows"] == stats["rows"]
    assert from_mcap["tracking"]["rmse_m"] == pytest.approx(summary["tracking"]["rmse_m"], abs=1e-5)
    print(
        f"\nMAVLink flight: RMSE {stats['rmse_m']:.4f} m, max {stats['max_error_m']:.4f} m, "
        f"{stats['setpoints_tx']} setpoints sent, {ap_stats['setpoints_rx']} received"
    )


SETTLED_S = 2.0  # mission seconds before the loop age is read


@pytest.mark.slow
@pytest.mark.timing  # the difference of two real-time flights' loop ages, to 5 ms: not beside another worker
async def test_sim_autopilot_latency_shows_in_the_agents_loop_age(tmp_path):
    """`uav sim-autopilot --latency-ms 40` against `--latency-ms 0`, flown side by side against one real edge
    (same load for both): the agent's loop age (telemetry l_loop) rises by 40 ms +- 5 ms, because the agent
    stamps each state with the autopilot's measurement time, mapped through TIMESYNC.

    The autopilots send at 53 Hz, the agents tick (and send their states) at 47 Hz and the edge at 20 Hz: the
    rates are incommensurate (as a real autopilot's crystal and the companion's clock are), so the phase of an
    odometry's arrival against the agent's tick, and of a state against the edge's tick, sweeps over the flight
    and the mean loop age does not depend on where the processes happened to start. (With the agents at 50 Hz,
    a multiple of the edge's 20 Hz, each agent's states met the edge's ticks at a phase fixed by its start, up to
    a state period apart: the rise then came out at 41 to 48 ms, run to run; at 47 Hz, 39.1 to 40.9 ms in five.)
    The rise is held against the delay the simulators measured they gave (40.5 ms quiet, up to 41.9 ms with four
    CPU hogs beside), over 12 s flights, from 5 ms below it to 10 ms above: in 16 runs it came out 39.0 to 47.8 ms.
    The excess is not the stamps' mapping (TIMESYNC's best round trip is 1-2 ms); the delayed flight's agent
    sometimes sends fewer states (511 to 563 in 12 s, against 562 to 563 without the delay: the delayed odometry
    bunches, and a tick without a new one sends none), which leaves the edge's newest state older: a likely
    part of it, not proven.
    The loop age is read from SETTLED_S on (TIMESYNC converges within 0.5 s of the first heartbeat; the edge
    engages within a second)."""
    if not _edge_can_serve():
        pytest.skip("the edge needs CasADi: pip install 'uavedge[edge]'")
    from uav_agent.telemetry import read_csv

    kf = tmp_path / "key"
    write_key(kf)
    edge = await Proc.start(UAVEDGE, "edge", "serve", "--bind", "127.0.0.1:0", "--key-file", str(kf))
    procs = [edge]
    latencies = (0, 40)
    try:
        autopilots = []
        for ms in latencies:  # listening; each answers the agent that speaks to it
            argv = ["uav", "sim-autopilot", "--mavlink", "udpin:127.0.0.1:0", "--latency-ms", str(ms), "--rate", "53"]
            autopilots.append(await Proc.start(UAVEDGE, *argv, "--mission", "hover", "--seed", "1"))
            procs.append(autopilots[-1])
        ready = await edge.wait_event("ready", 60)
        binds = []
        for ms, ap in zip(latencies, autopilots, strict=True):
            ap_ready = await ap.wait_event("ready", 30)
            assert ap_ready["latency_ms"] == ms
            binds.append(ap_ready["bind"])
        agents = []
        for ms, bind in zip(latencies, binds, strict=True):
            argv = ["uav", "fly", "--edge", ready["bind"], "--key-file", str(kf), "--uav-id", f"lat-{ms}"]
            argv += ["--vehicle", f"mavlink:udpout:{bind}", "--mission", "hover", "--duration", "12", "--seed", "1"]
            argv += ["--sensor-rate", "47", "--control-rate", "47"]
            agents.append(await Proc.start(UAVEDGE, *argv, "--log", str(tmp_path / f"lat-{ms}.csv")))
            procs.append(agents[-1])
        stats = [await agent.wait_event("stats", 60) for agent in agents]
        for agent in agents:
            assert await asyncio.wait_for(agent.proc.wait(), 10) == 0
    finally:
        for p in procs:
            await p.stop()
    ap_stats = [await ap.wait_event("stats", 5) for ap in autopilots]
    lags = [a["odometry_lag_us"] / a["odometry_tx"] / 1e3 for a in ap_stats]  # the simulators' mean delays, ms
    means = {}
    for ms, st in zip(latencies, stats, strict=True):
        vs = st["vehicle_stats"]
        assert vs["odometry_autopilot_stamped"] > 6 * 40 and vs["timesync_rx"] >= 5, vs
        # the stamps' error is at most half the best round trip: within the tolerance below
        assert vs["odometry_time_implausible"] == 0 and vs["timesync_rtt_us"] / 2 < 5000, vs
        rows = read_csv(tmp_path / f"lat-{ms}.csv")
        ages = [float(r["l_loop"]) for r in rows if r["l_loop"] and float(r["t"]) >= SETTLED_S]
        assert len(ages) > 100, (ms, len(ages), st)
        means[ms] = float(np.mean(ages))
    rise = means[40] - means[0]
    print(
        f"\nloop age: {means[0] * 1e3:.1f} ms (--latency-ms 0), {means[40] * 1e3:.1f} ms (--latency-ms 40): "
        f"rise {rise * 1e3:.1f} ms; the autopilots' mean odometry delay {lags[0]:.1f} and {lags[1]:.1f} ms; "
        f"states sent {[st['states_tx'] for st in stats]}; "
        f"load {os.getloadavg()[0]:.2f}"
    )
    # against the delay the simulators measured they gave (on a loaded machine their delay queue adds 1-2 ms); up
    # to 10 ms more (see the docstring: the delayed flight's states are sometimes fewer)
    assert lags[1] == pytest.approx(40.0, abs=2.5)
    excess = rise - (lags[1] - lags[0]) / 1e3
    assert -0.005 <= excess <= 0.010, (excess, [st["states_tx"] for st in stats])
