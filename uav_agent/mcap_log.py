"""MCAP telemetry (``uav fly --log run.mcap``): the same rows as the CSV, as Foxglove-ready channels.

Crash-safe: every :meth:`McapLog.flush` (the agent's shell calls it at least every 0.5 s,
:data:`uav_agent.telemetry.FLUSH_PERIOD_S`) closes the chunk in progress and writes it, so a SIGKILL loses at most
that; a file cut short (no summary section) is read as far as it goes
(:func:`experiments.mcap_telemetry.read_mcap`, or mcap's own ``NonSeekingReader``).

One message per telemetry row on every channel, JSON-encoded with a JSON schema; the log time (and publish
time) of each is the row's ``unix_t`` in ns, its sequence number the row's index, so a reader joins the
channels back into rows (:func:`experiments.mcap_telemetry.read_mcap`). The layout, :data:`CHANNELS`, is the
one definition both sides use: every column of the telemetry contract (:data:`uavedge.telemetry.ALL_COLUMNS`)
is on exactly one channel (``t``, the mission time, on every plain channel; ``unix_t`` is the log time).

* ``/pose``, ``/reference``, ``/target``: ``foxglove.PoseInFrame`` in frame ``world`` (ours: x east, y north,
  z up, as Foxglove's 3D panel expects); p, p_ref and the controller's target. A row has no attitude, so the
  orientation is the identity (the commanded attitude is on ``/input``).
* ``/velocity`` (vx, vy, vz), ``/input`` (thrust, roll, pitch: the applied u), ``/mode`` (mode, reason, the
  input's source and the command's verdict), ``/kpi`` (Eq. 8-10: l_c, l_d, l_loop, k, e_c, e_d, e, e_window,
  and e_short, e_pending, cmd_seq, offset, since_fresh), ``/plan`` (plan_deviation, plan_remaining), ``/sinr``
  (sinr_db), ``/tracking`` (error_m), ``/disturbance`` (the edge's estimate d_x, d_y, d_z, d_phi, d_theta): plain
  JSON-schema channels; unknown values are ``null``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import IO, Any

from uav_agent.telemetry import fsync_stream
from uavedge.params import DISTURBANCE_NAMES
from uavedge.telemetry import ALL_COLUMNS, TEXT_COLUMNS

FRAME_ID = "world"
LIBRARY = "uavedge"

_NUM = {"type": ["number", "null"]}
_TXT = {"type": ["string", "null"]}

DESCRIPTIONS = {
    "t": "mission time (s)",
    "vx": "velocity east (m/s)",
    "vy": "velocity north (m/s)",
    "vz": "velocity up (m/s)",
    "thrust": "applied mass-normalised thrust T (m/s^2; hover = g)",
    "roll": "applied roll reference phi_ref (rad)",
    "pitch": "applied pitch reference theta_ref (rad)",
    "mode": "who drives the low-level controller: edge | onboard",
    "reason": "why the switch policy chose the mode",
    "u_source": "where the applied input came from: mpc | plan | pid | pid_fill | hover",
    "edge": "which edge drove the tick (index in uav fly's --edge list; null when onboard control drove)",
    "verdict": "the verdict on the command received at this tick (fresh, stale, ...)",
    "l_c": "uplink latency l_c (s), Eq. 8",
    "l_d": "downlink latency l_d (s), Eq. 9",
    "l_loop": "loop age: uplink + edge + downlink (s)",
    "k": "dropped commands k, Eq. 8",
    "e_c": "error estimate e_c (m), Eq. 8",
    "e_d": "error estimate e_d (m), Eq. 9",
    "e": "error estimate e (m), Eq. 10",
    "e_window": "e averaged over the sliding window (m), compared with e_th",
    "e_short": "e over the short window (m)",
    "e_pending": "the error a late command would add (m)",
    "cmd_seq": "the edge's command sequence number",
    "offset": "time-sync estimate: edge clock - agent clock (s)",
    "since_fresh": "seconds since the last fresh command",
    "sinr_db": "SINR reported by the modem (dB)",
    "plan_deviation": "distance between the position and the newest plan's prediction at now (m)",
    "plan_remaining": "seconds of the newest plan's horizon left",
    "error_m": "tracking error |p - p_ref| (m)",
    "d_x": "the edge's disturbance estimate: acceleration bias east (m/s^2)",
    "d_y": "the edge's disturbance estimate: acceleration bias north (m/s^2)",
    "d_z": "the edge's disturbance estimate: acceleration bias up (m/s^2)",
    "d_phi": "the edge's disturbance estimate: offset of the roll reference (rad)",
    "d_theta": "the edge's disturbance estimate: offset of the pitch reference (rad)",
}

POSE_IN_FRAME_SCHEMA: dict[str, Any] = {
    "title": "foxglove.PoseInFrame",
    "description": "A timestamped pose for an object or reference frame in 3D space",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
            },
        },
        "frame_id": {"type": "string"},
        "pose": {
            "title": "foxglove.Pose",
            "type": "object",
            "properties": {
                "position": {
                    "title": "foxglove.Vector3",
                    "type": "object",
                    "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}},
                    "required": ["x", "y", "z"],
                },
                "orientation": {
                    "title": "foxglove.Quaternion",
                    "type": "object",
                    "properties": {k: {"type": "number"} for k in ("x", "y", "z", "w")},
                    "required": ["x", "y", "z", "w"],
                },
            },
            "required": ["position", "orientation"],
        },
    },
    "required": ["timestamp", "frame_id", "pose"],
}

TEXT_FIELDS = TEXT_COLUMNS
INTEGER_FIELDS = ("k", "cmd_seq")


POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"


@dataclass(frozen=True)
class ChannelSpec:
    """One MCAP channel: its topic, schema, and the telemetry columns it carries (a pose: x, y, z). ``ros2``: the
    standard ROS 2 message it is in the ``ros2`` profile (:mod:`uav_agent.ros2_log`; '': a message of its own)."""

    topic: str
    schema_name: str
    columns: tuple[str, ...]
    pose: bool = False
    ros2: str = ""

    def schema(self) -> dict[str, Any]:
        if self.pose:
            return POSE_IN_FRAME_SCHEMA
        return {
            "title": self.schema_name,
            "type": "object",
            "properties": {
                c: {**(_TXT if c in TEXT_FIELDS else _NUM), "description": DESCRIPTIONS.get(c, c)} for c in self.columns
            },
            "required": list(self.columns),
        }

    def encode(self, row: Mapping[str, Any], log_time_ns: int) -> dict[str, Any]:
        if self.pose:
            x, y, z = (_number(row.get(c)) for c in self.columns)
            position = {"x": x, "y": y, "z": z}
            return {
                "timestamp": {"sec": log_time_ns // 1_000_000_000, "nsec": log_time_ns % 1_000_000_000},
                "frame_id": FRAME_ID,
                "pose": {"position": position, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
            }
        return {c: _text(row.get(c)) if c in TEXT_FIELDS else _number(row.get(c)) for c in self.columns}

    def decode(self, message: Mapping[str, Any]) -> dict[str, Any]:
        """The columns of one message (the inverse of :meth:`encode`; ``null`` stays None)."""
        if self.pose:
            pos = message.get("pose", {}).get("position", {})
            return {c: pos.get(k) for c, k in zip(self.columns, ("x", "y", "z"))}
        return {c: message.get(c) for c in self.columns}


def _pose(topic: str, prefix: tuple[str, str, str]) -> ChannelSpec:
    return ChannelSpec(topic, "foxglove.PoseInFrame", prefix, pose=True, ros2=POSE_STAMPED)


CHANNELS: tuple[ChannelSpec, ...] = (
    _pose("/pose", ("px", "py", "pz")),
    _pose("/reference", ("ref_x", "ref_y", "ref_z")),
    _pose("/target", ("target_x", "target_y", "target_z")),
    ChannelSpec("/velocity", "uavedge.Velocity", ("t", "vx", "vy", "vz"), ros2=TWIST_STAMPED),
    ChannelSpec("/input", "uavedge.Input", ("t", "thrust", "roll", "pitch")),
    ChannelSpec("/mode", "uavedge.Mode", ("t", "mode", "reason", "u_source", "verdict", "edge")),
    ChannelSpec(
        "/kpi",
        "uavedge.Kpi",
        (
            "t",
            "l_c",
            "l_d",
            "l_loop",
            "k",
            "e_c",
            "e_d",
            "e",
            "e_window",
            "e_short",
            "e_pending",
            "cmd_seq",
            "offset",
            "since_fresh",
        ),
    ),
    ChannelSpec("/plan", "uavedge.Plan", ("t", "plan_deviation", "plan_remaining")),
    ChannelSpec("/sinr", "uavedge.Sinr", ("t", "sinr_db")),
    ChannelSpec("/tracking", "uavedge.Tracking", ("t", "error_m")),
    ChannelSpec("/disturbance", "uavedge.Disturbance", ("t", *DISTURBANCE_NAMES)),
)
TIME_COLUMN = "unix_t"  # carried as every message's log time


def covered_columns() -> set[str]:
    return {c for ch in CHANNELS for c in ch.columns} | {TIME_COLUMN}


def _number(v: Any) -> float | int | None:
    if v is None or isinstance(v, str):
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    if not math.isfinite(f):
        return None
    if isinstance(v, bool):
        return int(v)
    if f.is_integer() and hasattr(v, "__index__"):
        return int(f)
    return f


def _text(v: Any) -> str | None:
    return None if v is None else str(v)


def log_time_ns(unix_t: Any) -> int:
    t = _number(unix_t)
    return 0 if t is None else max(round(t * 1e9), 0)


def _compression() -> Any:
    from mcap.writer import CompressionType

    try:
        import zstandard  # noqa: F401
    except ImportError:
        try:
            import lz4  # noqa: F401
        except ImportError:
            return CompressionType.NONE
        return CompressionType.LZ4
    return CompressionType.ZSTD


class McapLog:
    """Writes telemetry rows (dicts keyed by the contract's columns) to an MCAP stream; :meth:`close` writes
    the summary (indexes, statistics) and must run once at the end (the CLI does it on every exit path)."""

    def __init__(self, stream: IO[bytes], metadata: Mapping[str, str] | None = None) -> None:
        from mcap.writer import Writer

        if not callable(getattr(Writer, "flush", None)):  # an install older than pyproject allows
            raise RuntimeError("MCAP telemetry needs mcap >= 1.5 (Writer.flush closes a chunk): pip install -U mcap")
        self.stream = stream
        self.writer = Writer(stream, compression=_compression())
        self.writer.start(profile="", library=LIBRARY)
        self.channels: list[tuple[ChannelSpec, int]] = []
        for spec in CHANNELS:
            schema_id = self.writer.register_schema(
                name=spec.schema_name, encoding="jsonschema", data=json.dumps(spec.schema()).encode()
            )
            channel_id = self.writer.register_channel(topic=spec.topic, message_encoding="json", schema_id=schema_id)
            self.channels.append((spec, channel_id))
        info = {"frame": "world: x east, y north, z up", "columns": ",".join(ALL_COLUMNS), **(metadata or {})}
        self.writer.add_metadata("uavedge.telemetry", info)
        self.rows = 0
        self._closed = False

    def write(self, row: Mapping[str, Any]) -> None:
        ns = log_time_ns(row.get(TIME_COLUMN))
        seq = self.rows & 0xFFFFFFFF
        for spec, channel_id in self.channels:
            data = json.dumps(spec.encode(row, ns), separators=(",", ":")).encode()
            self.writer.add_message(channel_id, log_time=ns, data=data, publish_time=ns, sequence=seq)
        self.rows += 1

    def flush(self) -> None:
        """Close the chunk so far and write it to the file (``Writer.flush``, public since mcap 1.5, the version
        pyproject requires), so a crash loses at most what came after the last flush."""
        if not self._closed:
            self.writer.flush()

    def sync(self) -> None:
        """What was flushed, to the disk (the shell calls it off its event loop)."""
        fsync_stream(self.stream)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.writer.finish()
            self.stream.flush()


__all__ = ["CHANNELS", "FRAME_ID", "ChannelSpec", "McapLog", "covered_columns", "log_time_ns"]
