"""MAVLink autopilots (PX4 offboard, ArduPilot guided) behind :class:`~uav_agent.vehicles.interface.VehicleIO`, sans-IO.

Three parts, none of which touches a socket or a clock (the driver, :class:`uav_agent.vehicles.drivers.MavlinkDriver`,
moves the bytes and passes the time):

* **Frames**, written once. Our frame is x east, y north, z up; the body frame's x axis points east (yaw 0 in
  our frame, Eq. 1 has no yaw). MAVLink's local frame is NED and its body frame FRD, so
  p_ned = (p_y, p_x, -p_z) (the same permutation back), the vehicle's heading in NED is +90 deg (east), and
  the attitude is the ZYX (yaw, pitch, roll) rotation with yaw = pi/2, FRD roll = phi, FRD pitch = -theta
  (positive theta tilts our thrust to +x = east = the nose: nose down, a negative FRD pitch; positive phi
  tilts it to -y = south = the right wing: right wing down, a positive FRD roll). The way back reads the
  thrust axis (body -z) of the quaternion and inverts Eq. 1's rotation with :func:`uavedge.model.tilt_for`,
  so it holds at any heading.
* **Endpoints**: ``udpin:HOST:PORT`` / ``udpout:HOST:PORT`` as pymavlink's mavutil writes them (pure parsing).
* **MavlinkVehicle**: the agent's adapter. Buffers: the newest odometry (ODOMETRY, or LOCAL_POSITION_NED +
  ATTITUDE) and the SET_ATTITUDE_TARGET setpoints to send; heartbeats at 1 Hz; parameter reads for the hover
  thrust (MPC_THR_HOVER on PX4, MOT_THST_HOVER on ArduPilot) and, on ArduPilot, GUID_OPTIONS; MAVLink 2
  signing; TIMESYNC with the autopilot (below). Malformed, unsigned and badly signed messages are counted,
  never raised.

Measurement time (what the agent stamps a state's ``t_capture`` with, so the loop age the switch judges includes
the sensor-to-agent latency): the autopilot stamps its estimate (ODOMETRY ``time_usec``, LOCAL_POSITION_NED
``time_boot_ms``) on its own clock, the time since it booted. The adapter asks for that clock with MAVLink's
TIMESYNC (protocol v1: a request carries ``tc1 = 0`` and ``ts1`` = the sender's time in ns; the autopilot answers
``tc1`` = its time in ns at receipt, ``ts1`` echoed; PX4's ``mavlink_timesync.cpp`` and ArduPilot's
``GCS_MAVLINK::handle_timesync`` both answer with the time since boot, the base of their odometry stamps).
One exchange is an NTP sample with t2 = t3 = tc1, and :class:`uavedge.clock.TimeSyncFilter` keeps the
minimum-RTT sample, as the agent does with the edge (a 10 s window: a local link's round trips are steady,
and a short window keeps crystal drift, tens of ppm, under a millisecond). A reply is matched to its
request by ``ts1`` (TIMESYNC is broadcast: a reply to someone else's request is counted, never used).
Until :data:`SYNC_MIN_SAMPLES` exchanges have been answered (requests go at 10 Hz until then, 1 Hz after),
an odometry is stamped with its **arrival** time (``odometry_arrival_stamped``): the sensor-to-agent latency is
then missing, as it was before, and :attr:`MavlinkVehicle.time_source` says so. Once synced, the autopilot's
stamp mapped to the agent's clock (``odometry_autopilot_stamped``), never later than the arrival: one after
it by at most half the best round trip (the mapping's error bound) is clamped to it (``odometry_time_clamped``);
one further after, or more than :data:`MAX_SENSOR_AGE_S` before, is not believed and the arrival is used
(``odometry_time_implausible``: a stamp on another time base, e.g. Unix time). The autopilot's own TIMESYNC
requests are answered with the agent's clock (as MAVROS and MAVSDK answer PX4's).

Setpoint conventions (``docs/vehicles.md`` has the sources): SET_ATTITUDE_TARGET with ``type_mask`` = 7
(ignore the three body rates; attitude and thrust used), ``q`` = the attitude above, ``thrust`` =
``hover * T / g`` clipped to 0..1 (:func:`uav_agent.vehicles.drivers.thrust_command`). PX4 reads ``thrust`` as the
normalised collective thrust (multicopters: thrust_body[2] = -thrust) in offboard mode and leaves offboard if
setpoints stop for COM_OF_LOSS_T; ArduPilot Copter reads it as thrust only with GUID_OPTIONS bit 3 (8,
"SetAttitudeTarget interprets Thrust As Thrust"), else as a climb rate (0.5 = hold altitude), so the adapter
reads GUID_OPTIONS and sends nothing while that bit is clear.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np

from uav_agent.vehicles.conventions import thrust_command
from uavedge.arrays import ArrayLike, Vec
from uavedge.clock import TimeSyncFilter
from uavedge.model import hover_state, tilt_for
from uavedge.netaddr import parse_hostport
from uavedge.params import CRAZYFLIE, NX, VehicleParams

try:  # the optional extra: pip install 'uavedge[mavlink]'
    from pymavlink.dialects.v20 import common as mav2
except ImportError:  # pragma: no cover - the test extra installs it
    mav2 = None

# ------------------------------------------------------------------------------------------------
# Frames (written once)
# ------------------------------------------------------------------------------------------------

_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # its own inverse
HEADING_NED = math.pi / 2  # the yaw, in NED, of our body x axis (east)


def enu_to_ned(v: ArrayLike) -> Vec:
    """A vector in our frame (x east, y north, z up) -> NED (north, east, down)."""
    out: Vec = _ENU_NED @ np.asarray(v, dtype=float)
    return out


def ned_to_enu(v: ArrayLike) -> Vec:
    """A NED vector -> our frame (the same axis permutation)."""
    out: Vec = _ENU_NED @ np.asarray(v, dtype=float)
    return out


def quat_multiply(a: ArrayLike, b: ArrayLike) -> Vec:
    """Hamilton product of quaternions (w, x, y, z)."""
    w1, x1, y1, z1 = np.asarray(a, dtype=float)
    w2, x2, y2, z2 = np.asarray(b, dtype=float)
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def quat_from_euler(roll: float, pitch: float, yaw: float) -> Vec:
    """The ZYX (yaw, then pitch, then roll) Tait-Bryan attitude of MAVLink/PX4/ArduPilot as (w, x, y, z)."""
    qx = np.array([math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0])
    qy = np.array([math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0])
    qz = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
    return quat_multiply(quat_multiply(qz, qy), qx)


def quat_to_matrix(q: ArrayLike) -> Vec:
    """The body-to-local rotation matrix of a (w, x, y, z) quaternion (normalised first)."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def attitude_to_quaternion(phi: float, theta: float) -> Vec:
    """Our roll/pitch -> MAVLink's attitude quaternion (w, x, y, z; body FRD -> local NED): heading east,
    FRD roll = phi, FRD pitch = -theta (see the module docstring)."""
    return quat_from_euler(phi, -theta, HEADING_NED)


def quaternion_to_attitude(q: ArrayLike) -> tuple[float, float]:
    """MAVLink's attitude quaternion -> our (phi, theta), at any heading: the thrust axis (FRD -z) in our frame,
    through the inverse of Eq. 1's rotation."""
    up = ned_to_enu(-quat_to_matrix(q)[:, 2])
    _, phi, theta = tilt_for(up)
    return float(phi), float(theta)


def state_from_ned(p_ned: ArrayLike, v_ned: ArrayLike, q: ArrayLike) -> Vec:
    """Position and velocity in NED and the attitude quaternion -> our state x = [p, v, phi, theta]."""
    x = np.zeros(NX)
    x[:3] = ned_to_enu(p_ned)
    x[3:6] = ned_to_enu(v_ned)
    x[6], x[7] = quaternion_to_attitude(q)
    return x


def ned_from_state(x: ArrayLike) -> tuple[Vec, Vec, Vec]:
    """Our state -> (p_ned, v_ned, q): what an autopilot reports for it."""
    xs = np.asarray(x, dtype=float)
    return enu_to_ned(xs[:3]), enu_to_ned(xs[3:6]), attitude_to_quaternion(float(xs[6]), float(xs[7]))


# ------------------------------------------------------------------------------------------------
# Endpoints (pure parsing)
# ------------------------------------------------------------------------------------------------

ENDPOINT_MODES = {"udpin": "udpin", "udp": "udpin", "udpout": "udpout"}
ENDPOINT_HELP = "udpin:HOST:PORT (listen) or udpout:HOST:PORT (send to), as pymavlink's mavutil writes them"


@dataclass(frozen=True)
class Endpoint:
    mode: str  # "udpin" | "udpout"
    host: str
    port: int

    def __str__(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.mode}:{host}:{self.port}"


def parse_endpoint(text: str) -> Endpoint:
    """``udpin:0.0.0.0:14540`` / ``udpout:127.0.0.1:14540`` (``udp:`` = ``udpin:``) -> :class:`Endpoint`;
    ``ValueError`` saying what was expected."""
    mode, sep, rest = text.partition(":")
    if mode not in ENDPOINT_MODES or not sep:
        raise ValueError(f"MAVLink endpoint: expected {ENDPOINT_HELP}, got {text!r}")
    host, port = parse_hostport(rest, field=f"MAVLink endpoint {mode}")
    mode = ENDPOINT_MODES[mode]
    if mode == "udpout" and port == 0:
        raise ValueError("MAVLink endpoint udpout: needs the peer's port, got 0")
    return Endpoint(mode, host, port)


# ------------------------------------------------------------------------------------------------
# The codec: pymavlink's generated MAVLink class as a sans-IO encoder/decoder, with signing
# ------------------------------------------------------------------------------------------------

SIGNING_EPOCH_UNIX = 1420070400.0  # 2015-01-01 00:00 UTC
SIGNING_KEY_BYTES = 32


def signing_time(unix_s: float) -> int:
    """A MAVLink 2 signing timestamp: 10 us units since 2015-01-01 (the MAVLink signing specification), in its
    48 bits (a clock before 2015, e.g. a virtual one, gives 0)."""
    return min(max(int((unix_s - SIGNING_EPOCH_UNIX) * 1e5), 0), (1 << 48) - 1)


def require_pymavlink() -> Any:
    if mav2 is None:
        raise ImportError("MAVLink vehicles need pymavlink: pip install 'uavedge[mavlink]'")
    return mav2


class _Outbox:
    """The ``file`` pymavlink's ``MAVLink.send`` writes to: collects the encoded frames."""

    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, data: bytes) -> None:
        self.frames.append(bytes(data))


CODEC_COUNTERS = ("mav_rx", "mav_malformed", "mav_unsigned", "mav_bad_signature", "mav_unknown", "mav_tx")


class MavlinkCodec:
    """MAVLink 2 in and out, one datagram at a time; never raises on what arrives.

    With a ``signing_key`` every outgoing frame is signed (link id 0) and every incoming frame must carry a
    valid signature with a timestamp newer than the last one of its stream (pymavlink checks both): unsigned
    and badly signed frames are dropped and counted.
    """

    def __init__(
        self,
        system: int,
        component: int,
        stats: Counter[str],
        signing_key: bytes | None = None,
        signing_timestamp: int = 0,
    ) -> None:
        m = require_pymavlink()
        self.outbox = _Outbox()
        self.mav = m.MAVLink(self.outbox, srcSystem=system, srcComponent=component)
        self.mav.robust_parsing = True  # bad bytes become MAVLink_bad_data, not exceptions
        self.stats = stats
        for c in CODEC_COUNTERS:
            stats[c] += 0
        if signing_key is not None:
            if len(signing_key) != SIGNING_KEY_BYTES:
                raise ValueError(f"a MAVLink 2 signing key has {SIGNING_KEY_BYTES} bytes, got {len(signing_key)}")
            self.mav.signing.secret_key = bytes(signing_key)
            self.mav.signing.link_id = 0
            self.mav.signing.timestamp = signing_timestamp
            self.mav.signing.sign_outgoing = True
            self.mav.signing.allow_unsigned_callback = None  # unsigned frames are rejected

    @property
    def signing(self) -> bool:
        return self.mav.signing.secret_key is not None

    def clock(self, timestamp: int) -> None:
        """Keep the signing timestamp at least at the wall clock (it also grows by one per signed frame)."""
        if self.signing:
            self.mav.signing.timestamp = max(self.mav.signing.timestamp, timestamp)

    def _reset_parser(self) -> None:
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        self.mav.expected_length = require_pymavlink().HEADER_LEN_V1 + 2
        self.mav.have_prefix_error = False

    def decode(self, data: bytes) -> list[Any]:
        """The good messages of one datagram (a datagram holds whole frames; a partial one is malformed)."""
        out: list[Any] = []
        try:
            msgs = self.mav.parse_buffer(data) or []
            leftover = self.mav.buf_len() > 0
        except Exception:  # pymavlink should not raise with robust parsing; count it if it does
            msgs, leftover = [], True
        if leftover:
            self.stats["mav_malformed"] += 1
            self._reset_parser()
        for m in msgs:
            kind = m.get_type()
            if kind == "BAD_DATA":
                self._count_bad(m)
            elif kind.startswith("UNKNOWN"):
                self.stats["mav_unknown"] += 1
            else:
                self.stats["mav_rx"] += 1
                out.append(m)
        return out

    def _count_bad(self, m: Any) -> None:
        reason = str(getattr(m, "reason", ""))
        if "signature" not in reason.lower():
            self.stats["mav_malformed"] += 1
            return
        raw = bytes(getattr(m, "data", b"") or b"")
        signed = len(raw) > 2 and raw[0] == 0xFD and raw[2] & 0x01
        self.stats["mav_bad_signature" if signed else "mav_unsigned"] += 1

    def encode(self, msg: Any) -> bytes:
        self.mav.send(msg)
        self.stats["mav_tx"] += 1
        return self.outbox.frames.pop()


# ------------------------------------------------------------------------------------------------
# The agent's adapter
# ------------------------------------------------------------------------------------------------

TYPE_MASK_ATTITUDE_THRUST = 0b0000_0111  # ignore body roll, pitch and yaw rates: attitude + thrust
HOVER_PARAMS = {"px4": "MPC_THR_HOVER", "ardupilot": "MOT_THST_HOVER"}
GUIDED_OPTIONS_PARAM = "GUID_OPTIONS"
GUIDED_THRUST_AS_THRUST = 1 << 3  # ArduPilot GUID_OPTIONS bit 3: SetAttitudeTarget interprets Thrust As Thrust

VEHICLE_COUNTERS = (
    "heartbeats_rx",
    "heartbeats_tx",
    "odometry_rx",
    "odometry_stale",
    "odometry_bad_frame",
    "odometry_invalid",
    "local_position_rx",
    "attitude_rx",
    "other_system",
    "params_rx",
    "params_invalid",
    "param_requests_tx",
    "commands_tx",
    "command_acks_rx",
    "setpoints_tx",
    "setpoints_held",
    "timesync_tx",
    "timesync_rx",
    "timesync_unmatched",
    "timesync_requests_rx",
    "odometry_arrival_stamped",
    "odometry_autopilot_stamped",
    "odometry_time_clamped",
    "odometry_time_implausible",
)
SYNC_MIN_SAMPLES = 5  # answered TIMESYNC exchanges before the autopilot's stamps are used (the minimum-RTT one)
SYNC_WINDOW_S = 10.0  # the time-sync filter's window on the autopilot link
SYNC_FAST_PERIOD_S = 0.1  # TIMESYNC requests until synced (as MAVROS's 10 Hz)
SYNC_PERIOD_S = 1.0  # and after
SYNC_PENDING = 64  # unanswered requests remembered (their ts1)
STAMP_RESOLUTION_S = 1e-6  # ODOMETRY's time_usec: a mapped stamp this far after the arrival is a rounding
MAX_SENSOR_AGE_S = 1.0  # a mapped stamp older than this on arrival is not believed (another time base)


def _param_name(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).rstrip("\x00")


class MavlinkVehicle:
    """The agent's side of a MAVLink autopilot (sans-IO VehicleIO).

    ``receive(data, now)`` takes a datagram, ``outgoing(now)`` returns the datagrams to send. A setpoint is
    sent only once the autopilot is known (its HEARTBEAT: system, component, PX4 or ArduPilot), its hover
    thrust is known (``hover_thrust``, else its parameter), on ArduPilot GUID_OPTIONS has bit 3 set, and a
    state has arrived within :attr:`STATE_TIMEOUT_S` (never command from a frozen state: the autopilot's own
    failsafe takes over when the stream stops); until then setpoints are held and counted (:attr:`blocked` says
    why). ``truth()`` is
    the newest measurement: with a real vehicle, the log holds the measured state.
    """

    HEARTBEAT_PERIOD_S = 1.0  # PX4 and ArduPilot expect a companion's heartbeat at 1 Hz
    STATE_TIMEOUT_S = 0.5  # no odometry for this long: stop commanding (the autopilot's failsafe takes over)
    REQUEST_PERIOD_S = 1.0  # parameter reads are repeated until answered
    ATTITUDE_MATCH_MS = 100  # LOCAL_POSITION_NED pairs with an ATTITUDE at most this far apart

    def __init__(
        self,
        now: float,
        *,
        x0: ArrayLike | None = None,
        autopilot: str = "auto",
        hover_thrust: float | None = None,
        params: VehicleParams = CRAZYFLIE,
        signing_key: bytes | None = None,
        clock_offset: float = 0.0,
        odometry_rate: float = 50.0,
        system: int = 255,
        component: int = 191,  # MAV_COMP_ID_ONBOARD_COMPUTER
    ) -> None:
        m = require_pymavlink()
        if autopilot not in ("auto", *HOVER_PARAMS):
            raise ValueError(f"autopilot: expected auto, px4 or ardupilot, got {autopilot!r}")
        if hover_thrust is not None and not 0 < hover_thrust <= 1:
            raise ValueError(f"hover thrust: a normalised thrust in (0, 1], got {hover_thrust}")
        self.m = m
        self.stats: Counter[str] = Counter(dict.fromkeys(VEHICLE_COUNTERS, 0))
        self.clock_offset = clock_offset
        self.codec = MavlinkCodec(system, component, self.stats, signing_key, signing_time(now - clock_offset))
        self.params = params
        self.t0 = now
        self.x: Vec = hover_state() if x0 is None else np.array(x0, dtype=float)
        self._fresh: Vec | None = None
        self.autopilot_option = autopilot
        self.kind: str | None = None if autopilot == "auto" else autopilot
        self.target: tuple[int, int] | None = None
        self.hover = hover_thrust
        self.thrust_as_thrust: bool | None = None  # ArduPilot's GUID_OPTIONS bit 3, once read
        self.odometry_period_us = int(1e6 / odometry_rate)
        self.have_state = False
        self._state_t = -math.inf  # when the newest state arrived (agent clock)
        self._now = now  # the newest time the adapter has been told
        self._odometry_seen = False
        self._last_odom_us = -1
        self._last_lpn_ms = -1
        self._attitude: tuple[int, Vec] | None = None
        self._queue: list[bytes] = []
        self._next_heartbeat = now
        self._next_request = now
        self._intervals_sent = False
        self.sync = TimeSyncFilter(max_age=SYNC_WINDOW_S)  # the autopilot's clock - the agent's (seconds)
        self._sync_pending: dict[int, float] = {}  # ts1 (ns) of each unanswered TIMESYNC request -> its send time
        self._next_sync = now
        self._measured_at = now  # the agent-clock time of the newest state's measurement

    # -- VehicleIO ------------------------------------------------------------------------------------
    def advance(self, now: float) -> None:
        """A real vehicle advances by itself."""

    def odometry(self, now: float) -> Vec | None:
        x, self._fresh = self._fresh, None
        return x

    def measured_at(self, now: float) -> float:
        """When the newest state was measured, on the agent's clock: the autopilot's stamp through TIMESYNC once
        synced, else its arrival (:attr:`time_source`)."""
        return self._measured_at

    def setpoint(self, u: Vec, now: float) -> None:
        self._now = max(self._now, now)
        if self.blocked is not None:
            self.stats["setpoints_held"] += 1
            return
        assert self.target is not None and self.hover is not None
        q = attitude_to_quaternion(float(u[1]), float(u[2]))
        thrust = min(max(thrust_command(float(u[0]), self.hover, self.params.g), 0.0), 1.0)
        msg = self.m.MAVLink_set_attitude_target_message(
            self._boot_ms(now), *self.target, TYPE_MASK_ATTITUDE_THRUST, [float(v) for v in q], 0.0, 0.0, 0.0, thrust
        )
        self._queue.append(self.codec.encode(msg))
        self.stats["setpoints_tx"] += 1

    def truth(self) -> Vec:
        return self.x

    # -- state -----------------------------------------------------------------------------------------
    @property
    def misconfigured(self) -> bool:
        """The vehicle answered, but with a configuration the adapter will not command (an operator must fix it)."""
        return self.kind == "ardupilot" and self.thrust_as_thrust is False

    @property
    def blocked(self) -> str | None:
        """None when setpoints go out, else why they are held."""
        if self.target is None or self.kind is None:
            return "waiting for the autopilot's HEARTBEAT"
        if self.hover is None:
            return f"waiting for the hover thrust ({HOVER_PARAMS[self.kind]}; or give --hover-thrust)"
        if self.kind == "ardupilot" and not self.thrust_as_thrust:
            if self.thrust_as_thrust is None:
                return f"waiting for ArduPilot's {GUIDED_OPTIONS_PARAM}"
            return (
                f"ArduPilot {GUIDED_OPTIONS_PARAM} bit 3 (8) is clear: SET_ATTITUDE_TARGET's thrust would be read as "
                f"a climb rate; set {GUIDED_OPTIONS_PARAM} |= 8"
            )
        if not self.have_state:
            return "waiting for the first odometry"
        if self._now - self._state_t > self.STATE_TIMEOUT_S:
            return f"no odometry for more than {self.STATE_TIMEOUT_S:g} s"
        return None

    def _boot_ms(self, now: float) -> int:
        return int((now - self.t0) * 1000) & 0xFFFFFFFF

    @property
    def synced(self) -> bool:
        """Whether the autopilot's stamps are used (:data:`SYNC_MIN_SAMPLES` TIMESYNC exchanges answered)."""
        return self.sync.n_samples >= SYNC_MIN_SAMPLES

    @property
    def time_source(self) -> str:
        """What a state's measurement time is, in words (the driver logs it when it changes)."""
        best = self.sync.best(self._now)
        if not self.synced or best is None:
            n = self.sync.n_samples
            return (
                f"the arrival time (TIMESYNC with the autopilot: {n} of {SYNC_MIN_SAMPLES} exchanges answered; "
                "the sensor-to-agent latency is not in the loop age yet)"
            )
        return (
            f"the autopilot's stamp through TIMESYNC (offset {best.offset:+.6f} s, "
            f"+-{best.rtt / 2 * 1e3:.2f} ms: half the best round trip)"
        )

    def _stamp(self, t_autopilot: float, now: float) -> None:
        """The measurement time of a state the autopilot stamped ``t_autopilot`` (its clock, s), arrived at ``now``."""
        best = self.sync.best(now) if self.synced else None
        if best is None:
            self.stats["odometry_arrival_stamped"] += 1
            self._measured_at = now
            return
        t = t_autopilot - best.offset
        if now - MAX_SENSOR_AGE_S <= t <= now + STAMP_RESOLUTION_S:
            self.stats["odometry_autopilot_stamped"] += 1  # (a microsecond after the arrival: the stamps' rounding)
        elif now < t <= now + best.rtt / 2 + STAMP_RESOLUTION_S:
            self.stats["odometry_time_clamped"] += 1  # within the mapping's error: causality bounds it
        else:
            self.stats["odometry_time_implausible"] += 1  # far outside: another time base (e.g. Unix time)
            t = now
        self._measured_at = min(t, now)

    def _timesync_request(self, now: float) -> bytes:
        ts1 = int(now * 1e9)
        self._sync_pending[ts1] = now
        while len(self._sync_pending) > SYNC_PENDING:
            del self._sync_pending[next(iter(self._sync_pending))]
        self.stats["timesync_tx"] += 1
        return self.codec.encode(self.m.MAVLink_timesync_message(0, ts1))

    # -- outbound --------------------------------------------------------------------------------------
    def outgoing(self, now: float) -> list[bytes]:
        """The datagrams to send as of ``now``: setpoints queued since the last call, a heartbeat when due,
        parameter reads and stream-rate requests while they are needed."""
        m = self.m
        self._now = max(self._now, now)
        self.codec.clock(signing_time(now - self.clock_offset))
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + self.HEARTBEAT_PERIOD_S
            hb = m.MAVLink_heartbeat_message(
                m.MAV_TYPE_ONBOARD_CONTROLLER, m.MAV_AUTOPILOT_INVALID, 0, 0, m.MAV_STATE_ACTIVE, 3
            )
            self._queue.append(self.codec.encode(hb))
            self.stats["heartbeats_tx"] += 1
        if self.target is not None and self.kind is not None:
            if now >= self._next_sync:
                self._next_sync = now + (SYNC_PERIOD_S if self.synced else SYNC_FAST_PERIOD_S)
                self._queue.append(self._timesync_request(now))
            if not self._intervals_sent:
                self._intervals_sent = True
                wanted = [m.MAVLINK_MSG_ID_ODOMETRY] if self.kind == "px4" else []
                wanted += [m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, m.MAVLINK_MSG_ID_ATTITUDE] if self.kind != "px4" else []
                for msg_id in wanted:
                    cmd = m.MAVLink_command_long_message(
                        *self.target, m.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, self.odometry_period_us, 0, 0, 0, 0, 0
                    )
                    self._queue.append(self.codec.encode(cmd))
                    self.stats["commands_tx"] += 1
            if now >= self._next_request:
                names = []
                if self.hover is None:
                    names.append(HOVER_PARAMS[self.kind])
                if self.kind == "ardupilot" and self.thrust_as_thrust is None:
                    names.append(GUIDED_OPTIONS_PARAM)
                if names:
                    self._next_request = now + self.REQUEST_PERIOD_S
                for name in names:
                    req = m.MAVLink_param_request_read_message(*self.target, name.encode(), -1)
                    self._queue.append(self.codec.encode(req))
                    self.stats["param_requests_tx"] += 1
        out, self._queue = self._queue, []
        return out

    # -- inbound ---------------------------------------------------------------------------------------
    def receive(self, data: bytes, now: float) -> bool:
        """One datagram from the autopilot (never raises; rejects are counted). True if it held a good message
        from the autopilot (a ``udpin`` link answers only such a sender)."""
        self._now = max(self._now, now)
        accepted = False
        for msg in self.codec.decode(data):
            accepted = self._dispatch(msg, now) or accepted
        return accepted

    def _dispatch(self, msg: Any, now: float) -> bool:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            return self._on_heartbeat(msg)
        if self.target is not None and msg.get_srcSystem() != self.target[0]:
            self.stats["other_system"] += 1
            return False
        if kind == "ODOMETRY":
            self._on_odometry(msg)
        elif kind == "LOCAL_POSITION_NED":
            self._on_local_position(msg)
        elif kind == "ATTITUDE":
            self._on_attitude(msg)
        elif kind == "PARAM_VALUE":
            self._on_param(msg)
        elif kind == "COMMAND_ACK":
            self.stats["command_acks_rx"] += 1
        elif kind == "TIMESYNC":
            self._on_timesync(msg, now)
        return self.target is not None

    def _on_timesync(self, msg: Any, now: float) -> None:
        if msg.tc1 == 0:  # the autopilot's own request (PX4 sends them at 10 Hz to an onboard link): our clock
            self.stats["timesync_requests_rx"] += 1
            self._queue.append(self.codec.encode(self.m.MAVLink_timesync_message(int(now * 1e9), msg.ts1)))
            return
        t1 = self._sync_pending.pop(msg.ts1, None)
        if t1 is None:
            self.stats["timesync_unmatched"] += 1  # a reply to another system's request, or a repeat
            return
        self.stats["timesync_rx"] += 1
        t_ap = msg.tc1 * 1e-9
        self.sync.add(t1, t_ap, t_ap, now)

    def _on_heartbeat(self, msg: Any) -> bool:
        m = self.m
        if msg.autopilot == m.MAV_AUTOPILOT_INVALID or msg.type in (m.MAV_TYPE_GCS, m.MAV_TYPE_ONBOARD_CONTROLLER):
            return False  # a ground station or another companion, not the autopilot
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if self.target is not None and src[0] != self.target[0]:
            self.stats["other_system"] += 1
            return False
        self.stats["heartbeats_rx"] += 1
        self.target = src
        if self.kind is None:  # --autopilot auto: the conventions of whoever answers
            self.kind = "ardupilot" if msg.autopilot == m.MAV_AUTOPILOT_ARDUPILOTMEGA else "px4"
        return True

    def _accept(self, x: Vec) -> bool:
        if not np.all(np.isfinite(x)):
            self.stats["odometry_invalid"] += 1
            return False
        self.x = x
        self._fresh = x
        self.have_state = True
        self._state_t = self._now
        return True

    def _on_odometry(self, msg: Any) -> None:
        m = self.m
        self.stats["odometry_rx"] += 1
        self._odometry_seen = True
        if msg.frame_id != m.MAV_FRAME_LOCAL_NED or msg.child_frame_id not in (
            m.MAV_FRAME_BODY_FRD,
            m.MAV_FRAME_LOCAL_NED,
        ):
            self.stats["odometry_bad_frame"] += 1
            return
        if msg.time_usec <= self._last_odom_us:
            self.stats["odometry_stale"] += 1  # reordered or repeated: never go back in time
            return
        q = np.array(msg.q, dtype=float)
        n = float(np.linalg.norm(q)) if np.all(np.isfinite(q)) else 0.0
        if not 0.9 < n < 1.1:
            self.stats["odometry_invalid"] += 1
            return
        v = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
        if msg.child_frame_id == m.MAV_FRAME_BODY_FRD:  # velocity in the body frame (PX4 before v1.14)
            v = quat_to_matrix(q) @ v
        self._last_odom_us = msg.time_usec
        if self._accept(state_from_ned([msg.x, msg.y, msg.z], v, q)):
            self._stamp(msg.time_usec * 1e-6, self._now)

    def _on_attitude(self, msg: Any) -> None:
        self.stats["attitude_rx"] += 1
        self._attitude = (msg.time_boot_ms, quat_from_euler(msg.roll, msg.pitch, msg.yaw))

    def _on_local_position(self, msg: Any) -> None:
        self.stats["local_position_rx"] += 1
        if self._odometry_seen:
            return  # ODOMETRY carries both in one message: prefer it
        att = self._attitude
        if att is None or abs(msg.time_boot_ms - att[0]) > self.ATTITUDE_MATCH_MS:
            return
        if msg.time_boot_ms <= self._last_lpn_ms:
            self.stats["odometry_stale"] += 1
            return
        self._last_lpn_ms = msg.time_boot_ms
        if self._accept(state_from_ned([msg.x, msg.y, msg.z], [msg.vx, msg.vy, msg.vz], att[1])):
            self._stamp(msg.time_boot_ms * 1e-3, self._now)

    def _on_param(self, msg: Any) -> None:
        self.stats["params_rx"] += 1
        name, value = _param_name(msg.param_id), float(msg.param_value)
        if not math.isfinite(value):
            self.stats["params_invalid"] += 1
            return
        if self.kind is not None and name == HOVER_PARAMS[self.kind] and self.hover is None:
            if 0 < value <= 1:
                self.hover = value
            else:
                self.stats["params_invalid"] += 1
        elif name == GUIDED_OPTIONS_PARAM:
            # ArduPilot sends integer parameters as their float value (a C cast)
            self.thrust_as_thrust = bool(round(value) & GUIDED_THRUST_AS_THRUST)


__all__ = [
    "HEADING_NED",
    "SYNC_MIN_SAMPLES",
    "TYPE_MASK_ATTITUDE_THRUST",
    "Endpoint",
    "MavlinkCodec",
    "MavlinkVehicle",
    "attitude_to_quaternion",
    "enu_to_ned",
    "ned_from_state",
    "ned_to_enu",
    "parse_endpoint",
    "quat_from_euler",
    "quat_to_matrix",
    "quaternion_to_attitude",
    "signing_time",
    "state_from_ned",
]
