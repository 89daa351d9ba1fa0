"""The Crazyflie adapter: the thrust mapping and the angle conventions, and the adapter with its driver against
cflib's own objects (a real ``cflib.crazyflie.Crazyflie``, its log subsystem and commander) over a fake link
that plays the firmware's side of the log protocol: no radio. Flying a real one needs hardware (see the skip)."""

from __future__ import annotations

import asyncio
import math
import os
import queue
import struct
import time

import numpy as np
import pytest

from uav_agent.vehicles.conventions import thrust_axis
from uav_agent.vehicles.crazyflie import (
    ATTITUDE_BLOCK,
    HOVER_THRUST,
    POSE_BLOCK,
    THRUST_MAX,
    THRUST_MIN,
    CrazyflieVehicle,
    attitude_from_cflib,
    setpoint_to_cflib,
)
from uav_agent.vehicles.drivers import VehicleSpec
from uavedge.params import CRAZYFLIE

G = CRAZYFLIE.g


# ------------------------------------------------------------------------------------------------
# The mapping (pure)
# ------------------------------------------------------------------------------------------------


def test_thrust_mapping_in_cflib_units():
    assert setpoint_to_cflib([G, 0, 0])[3] == HOVER_THRUST == 36000  # hover: the firmware's base thrust
    assert setpoint_to_cflib([1.2 * G, 0, 0])[3] == 43200  # linear through the hover point
    assert setpoint_to_cflib([0.3 * G, 0, 0])[3] == 10800
    assert setpoint_to_cflib([1.9 * G, 0, 0])[3] == THRUST_MAX == 60000  # 68400 clipped to cflib's maximum
    assert setpoint_to_cflib([0.01, 0, 0])[3] == THRUST_MIN == 10001
    assert setpoint_to_cflib([G, 0, 0], hover=40000)[3] == 40000
    assert isinstance(setpoint_to_cflib([1.234 * G, 0, 0])[3], int)


def test_angles_at_yaw_zero_are_ours_in_degrees():
    roll, pitch, yawrate, _ = setpoint_to_cflib([G, 0.1, -0.05])
    assert (roll, pitch, yawrate) == pytest.approx((math.degrees(0.1), math.degrees(-0.05), 0.0))
    # positive theta tilts our thrust to +x: cflib's pitch argument positive; cflib sends -pitch, the firmware's
    # legacy pitch (positive = nose up), so the vehicle pitches nose down and accelerates to +x
    assert setpoint_to_cflib([G, 0.0, 0.1])[1] > 0 and thrust_axis(0.0, 0.1)[0] > 0
    # positive phi tilts it to -y: cflib's roll positive = right side down (body y points left)
    assert setpoint_to_cflib([G, 0.1, 0.0])[0] > 0 and thrust_axis(0.1, 0.0)[1] < 0


def test_a_yawed_crazyflie_gets_the_tilt_in_its_heading():
    """Nose to world +y (yaw 90 deg): our +x thrust tilt is a right roll for it, no pitch."""
    roll, pitch, _, _ = setpoint_to_cflib([G, 0.0, 0.1], yaw=math.pi / 2)
    assert roll == pytest.approx(math.degrees(0.1)) and pitch == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("yaw_deg", [0.0, 35.0, -120.0])
@pytest.mark.parametrize(("phi", "theta"), [(0.0, 0.0), (0.1, -0.05), (-0.2, 0.25)])
def test_state_angles_invert_the_setpoint_angles(phi, theta, yaw_deg):
    """A Crazyflie that reached the attitude we asked for logs it back as our (phi, theta): cflib sends -pitch,
    the firmware holds that legacy pitch, stateEstimate.pitch reports it."""
    roll, pitch, _, _ = setpoint_to_cflib([G, phi, theta], yaw=math.radians(yaw_deg))
    legacy_pitch = -pitch  # what cflib puts on the wire, and what stateEstimate.pitch then reads
    assert attitude_from_cflib(roll, legacy_pitch, yaw_deg) == pytest.approx([phi, theta], abs=1e-12)


def test_the_adapter_holds_setpoints_until_a_state_then_unlocks_the_thrust():
    cfv = CrazyflieVehicle(0.0)
    cfv.setpoint(np.array([G, 0, 0]), 0.0)
    assert cfv.take_setpoints(0.0) == [] and cfv.stats["setpoints_held"] == 1
    cfv.on_log(
        ATTITUDE_BLOCK, 1000, {"stateEstimate.roll": 0.0, "stateEstimate.pitch": 0.0, "stateEstimate.yaw": 0.0}, 0
    )
    pose = {f"stateEstimate.{k}": v for k, v in zip(("x", "y", "z", "vx", "vy", "vz"), (1, 2, 0.5, 0.1, 0, 0))}
    cfv.on_log(POSE_BLOCK, 1002, pose, 0.01)
    assert cfv.odometry(0.01) == pytest.approx([1, 2, 0.5, 0.1, 0, 0, 0, 0])
    cfv.setpoint(np.array([G, 0, 0]), 0.02)
    cfv.setpoint(np.array([G, 0, 0]), 0.04)
    assert cfv.take_setpoints(0.04) == [(0.0, 0.0, 0.0, 0), (0.0, 0.0, 0.0, 36000), (0.0, 0.0, 0.0, 36000)]


def test_no_setpoint_from_a_frozen_state():
    cfv = CrazyflieVehicle(0.0)
    level = {"stateEstimate.roll": 0.0, "stateEstimate.pitch": 0.0, "stateEstimate.yaw": 0.0}
    cfv.on_log(ATTITUDE_BLOCK, 1000, level, 1.0)
    cfv.on_log(POSE_BLOCK, 1001, {f"stateEstimate.{k}": 0.0 for k in ("x", "y", "z", "vx", "vy", "vz")}, 1.0)
    cfv.setpoint(np.array([G, 0, 0]), 1.4)
    cfv.setpoint(np.array([G, 0, 0]), 1.6)  # the log fell silent 0.6 s ago
    assert cfv.stats["setpoints_tx"] == 1 and cfv.stats["setpoints_held"] == 1


def test_bad_log_records_are_counted_never_raised():
    cfv = CrazyflieVehicle(0.0)
    att = {"stateEstimate.roll": 1.0, "stateEstimate.pitch": 2.0, "stateEstimate.yaw": 3.0}
    cfv.on_log(ATTITUDE_BLOCK, 10, {"stateEstimate.roll": 1.0}, 0)  # a variable missing
    cfv.on_log(ATTITUDE_BLOCK, 10, {**att, "stateEstimate.yaw": math.nan}, 0)
    cfv.on_log(POSE_BLOCK, 10, {"stateEstimate.x": "x"}, 0)
    cfv.on_log("other", 10, {}, 0)
    assert cfv.stats["log_invalid"] == 3 and cfv.stats["log_unknown_block"] == 1
    cfv.on_log(ATTITUDE_BLOCK, 10, att, 0)
    pose = {f"stateEstimate.{k}": 0.0 for k in ("x", "y", "z", "vx", "vy", "vz")}
    cfv.on_log(POSE_BLOCK, 20, pose, 0)
    cfv.on_log(POSE_BLOCK, 15, pose, 0)  # older
    cfv.on_log(POSE_BLOCK, 20, pose, 0)  # repeated
    assert cfv.stats["log_stale"] == 2 and cfv.stats["odometry_rx"] == 1
    cfv.on_log(POSE_BLOCK, 5, pose, 0)  # the 24-bit ms clock wrapped: 5 comes after 2^24 - 1 ...
    assert cfv.stats["log_stale"] == 3  # ... only across the wrap; here it is simply older
    cfv._last_pose_ms = (1 << 24) - 3
    cfv._attitude = ((1 << 24) - 3, cfv._attitude[1])
    cfv.on_log(POSE_BLOCK, 5, pose, 0)
    assert cfv.stats["odometry_rx"] == 2


def test_hover_thrust_out_of_range_is_refused():
    with pytest.raises(ValueError, match="10001"):
        CrazyflieVehicle(0.0, hover_thrust=70000)


# ------------------------------------------------------------------------------------------------
# Against cflib's own API, no radio: a real Crazyflie object over a fake link playing the firmware
# ------------------------------------------------------------------------------------------------

cflib = pytest.importorskip("cflib")

from cflib.crazyflie import Crazyflie  # noqa: E402
from cflib.crazyflie.log import LogTocElement  # noqa: E402
from cflib.crazyflie.toc import Toc  # noqa: E402
from cflib.crtp.crtpstack import CRTPPacket, CRTPPort  # noqa: E402
from waiting import until  # noqa: E402

TOC = ["x", "y", "z", "vx", "vy", "vz", "roll", "pitch", "yaw"]  # stateEstimate.*, all floats


class FakeFirmware:
    """cflib's link interface (send_packet / receive_packet / close), answering the log protocol as the
    firmware does: CREATE_BLOCK and START_LOGGING acknowledged; it keeps every packet the host sent."""

    needs_resending = False

    def __init__(self) -> None:
        self.sent: list[CRTPPacket] = []
        self.inbox: queue.Queue[CRTPPacket] = queue.Queue()
        self.blocks: dict[int, list[int]] = {}  # block id -> TOC ids

    def send_packet(self, pk: CRTPPacket) -> None:
        self.sent.append(pk)
        data = bytes(pk.data)
        if pk.port == CRTPPort.LOGGING and pk.channel == 1 and data:
            cmd, block = data[0], data[1]
            if cmd == 0:  # CMD_CREATE_BLOCK: (storage|fetch type, TOC id) pairs
                self.blocks[block] = list(data[3::2])
            if cmd in (0, 3):  # create, start: acknowledged
                self.inbox.put(CRTPPacket(0x51, bytes([cmd, block, 0])))

    def receive_packet(self, wait: float = 0) -> CRTPPacket | None:
        try:
            return self.inbox.get(timeout=wait) if wait else self.inbox.get_nowait()
        except queue.Empty:
            return None

    def close(self) -> None:
        pass

    def log_data(self, block: int, timestamp_ms: int, values: dict[str, float]) -> None:
        """The firmware streams a block: [block id, 24-bit timestamp, values in the block's order]."""
        payload = bytes([block]) + struct.pack("<I", timestamp_ms)[:3]
        payload += b"".join(struct.pack("<f", values[TOC[i]]) for i in self.blocks[block])
        self.inbox.put(CRTPPacket(0x52, payload))

    def commander_setpoints(self) -> list[tuple[float, float, float, int]]:
        return [struct.unpack("<fffH", bytes(p.data)) for p in self.sent if p.port == CRTPPort.COMMANDER]


def fake_crazyflie() -> tuple[Crazyflie, FakeFirmware]:
    fw = FakeFirmware()
    cf = Crazyflie(link=fw)
    toc = Toc()
    for i, name in enumerate(TOC):
        toc.add_element(LogTocElement(i, bytes([0x07]) + f"stateEstimate\0{name}\0".encode()))
    cf.log.toc = toc
    return cf, fw


async def test_driver_against_cflib_log_and_commander_without_a_radio():
    from uav_agent.vehicles.drivers import CrazyflieDriver

    driver = CrazyflieDriver(VehicleSpec("crazyflie", "radio://0/80/2M"), time.time, np.zeros(8), 50.0)
    cf, fw = fake_crazyflie()
    driver.attach(cf)
    try:
        await until(lambda: len(fw.blocks) == 2, 5, "both log blocks created on the (fake) Crazyflie")
        ids = {tuple(TOC[i] for i in v): k for k, v in fw.blocks.items()}
        pose_id, att_id = ids[("x", "y", "z", "vx", "vy", "vz")], ids[("roll", "pitch", "yaw")]
        await until(lambda: all(b.started for b in cf.log.log_blocks), 5, "both blocks started")
        assert {b.period_in_ms for b in cf.log.log_blocks} == {20}  # 50 Hz
        # a Crazyflie 0.5 m up, moving +x, pitched nose down by 3 deg (legacy pitch -3), yawed 0
        state = {"x": 0.5, "y": -0.25, "z": 0.5, "vx": 0.2, "vy": 0.0, "vz": -0.05, "roll": 2.0, "pitch": -3.0}
        fw.log_data(att_id, 1000, {**state, "yaw": 0.0})
        fw.log_data(pose_id, 1001, state)
        veh = driver.vehicle
        await until(lambda: veh.have_state, 5, "the state through cflib's log decoding")
        x = veh.odometry(time.time())
        assert x[:6] == pytest.approx([0.5, -0.25, 0.5, 0.2, 0.0, -0.05], abs=1e-6)
        assert x[6:] == pytest.approx([math.radians(2.0), math.radians(3.0)], abs=1e-6)  # theta = -legacy pitch
        veh.setpoint(np.array([1.1 * G, 0.05, 0.1]), time.time())
        driver.flush(time.time())
        unlock, sp = fw.commander_setpoints()
        assert unlock == (0.0, 0.0, 0.0, 0)  # the legacy commander's thrust lock opens on thrust 0
        roll, wire_pitch, yawrate, thrust = sp
        assert roll == pytest.approx(math.degrees(0.05), abs=1e-4)
        assert wire_pitch == pytest.approx(-math.degrees(0.1), abs=1e-4)  # the firmware's legacy pitch: nose down
        assert yawrate == 0.0 and thrust == round(1.1 * HOVER_THRUST)
        veh.external_pose([0.5, -0.25, 0.5], [0.0, 0.0, 0.0, 1.0])
        driver.flush(time.time())
        (extpose,) = [p for p in fw.sent if p.port == CRTPPort.LOCALIZATION]
        assert struct.unpack("<Bfffffff", bytes(extpose.data))[1:] == pytest.approx((0.5, -0.25, 0.5, 0, 0, 0, 1))
        assert driver.stats()["log_callbacks"] >= 2 and driver.stats()["setpoints_tx"] == 1
    finally:
        await driver.close()
    # closing hands the commander over (notify setpoint stop), then cflib's close_link sends its zero setpoint
    assert any(p.port == CRTPPort.COMMANDER_GENERIC for p in fw.sent)
    assert fw.commander_setpoints()[-1] == (0.0, 0.0, 0.0, 0)


async def test_no_radio_is_a_clear_error_not_a_crash():
    from uav_agent.vehicles.drivers import CrazyflieDriver, VehicleError

    driver = CrazyflieDriver(VehicleSpec("crazyflie", "usb://7"), time.time, np.zeros(8), 50.0)
    with pytest.raises(VehicleError, match=r"--vehicle crazyflie:usb://7: cannot connect"):
        await asyncio.wait_for(driver.start(), 30)


HARDWARE_URI = os.environ.get("UAVEDGE_CRAZYFLIE_URI")


@pytest.mark.skipif(
    not HARDWARE_URI,
    reason="needs a Crazyflie 2.x (firmware with the Kalman estimator and a positioning deck or motion capture) "
    "and a Crazyradio PA on USB: set UAVEDGE_CRAZYFLIE_URI, e.g. radio://0/80/2M/E7E7E7E7E7 (the test only "
    "reads stateEstimate; it sends no thrust)",
)
async def test_a_real_crazyflie_reports_its_state():
    from uav_agent.vehicles.drivers import CrazyflieDriver

    driver = CrazyflieDriver(VehicleSpec("crazyflie", HARDWARE_URI or ""), time.time, np.zeros(8), 50.0)
    await driver.start()
    try:
        await until(lambda: driver.vehicle.stats["odometry_rx"] >= 25, 10, "half a second of stateEstimate")
        assert np.all(np.isfinite(driver.vehicle.truth()))
    finally:
        await driver.close()
