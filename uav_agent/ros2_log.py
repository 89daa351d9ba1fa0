"""ROS 2 telemetry (``uav fly --log run.mcap --mcap-profile ros2``): the MCAP log's channels as ROS 2 messages.

The layout is the MCAP log's (:data:`uav_agent.mcap_log.CHANNELS`: the same topics, one message per telemetry row
on every channel, the row's ``unix_t`` as log time and header stamp, the row's index as sequence), encoded in CDR
by ``mcap-ros2-support`` (``pip install 'uavedge[ros2]'``) in an MCAP file of profile ``ros2`` with every message
definition in the file (schema encoding ``ros2msg``), so ``ros2 bag``, rosbags and Foxglove read it without us:

* ``/pose``, ``/reference``, ``/target``: ``geometry_msgs/msg/PoseStamped`` in frame ``world`` (x east, y north,
  z up); a row has no attitude, so the orientation is the identity;
* ``/velocity``: ``geometry_msgs/msg/TwistStamped``, the linear velocity (the angular one is unknown: NaN);
* ``/input``, ``/mode``, ``/kpi``, ``/plan``, ``/sinr``, ``/tracking``: ``uavedge_msgs/msg/<Name>`` (the JSON
  profile's schema name), a ``std_msgs/Header`` then the channel's columns: ``float64`` (NaN for unknown) or
  ``string`` ('' for unknown), each commented with its meaning;
* ``/plan/path``: ``nav_msgs/msg/Path``, the edge's plan: the trajectory the newest command predicts
  (:class:`uav_agent.plan.PathFollower`, a few inputs per tick), each pose stamped with its own time; one message
  per predicted plan, not per row.

:func:`decode` is the inverse for one channel: :func:`experiments.mcap_telemetry.read_mcap` reads either profile.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import IO, Any

from uav_agent.mcap_log import (
    CHANNELS,
    DESCRIPTIONS,
    FRAME_ID,
    POSE_STAMPED,
    TEXT_FIELDS,
    TIME_COLUMN,
    TWIST_STAMPED,
    ChannelSpec,
    _compression,
    _number,
    log_time_ns,
)
from uav_agent.plan import PathFollower, Plan
from uav_agent.telemetry import fsync_stream
from uavedge.telemetry import ALL_COLUMNS

PROFILE = "ros2"
PATH = "nav_msgs/msg/Path"
PATH_TOPIC = "/plan/path"
PACKAGE = "uavedge_msgs"  # the package of the messages of our own
SEPARATOR = "=" * 80 + "\n"

# The standard messages used, as ROS 2's common_interfaces define them (comments left out).
STANDARD = {
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec\n",
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id\n",
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    "geometry_msgs/Pose": "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n",
    "geometry_msgs/PoseStamped": "std_msgs/Header header\ngeometry_msgs/Pose pose\n",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Twist": "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular\n",
    "geometry_msgs/TwistStamped": "std_msgs/Header header\ngeometry_msgs/Twist twist\n",
    "nav_msgs/Path": "std_msgs/Header header\ngeometry_msgs/PoseStamped[] poses\n",
}
_IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
_UNKNOWN3 = {"x": math.nan, "y": math.nan, "z": math.nan}


def datatype(spec: ChannelSpec) -> str:
    """The ROS 2 type of a channel: its standard message, or ``uavedge_msgs/msg/<Name>``."""
    return spec.ros2 or f"{PACKAGE}/msg/{spec.schema_name.rpartition('.')[2]}"


def _short(name: str) -> str:
    """``pkg/msg/Name`` -> ``pkg/Name`` (the form of a .msg file's field types and of ``MSG:`` lines)."""
    pkg, _, rest = name.partition("/")
    return f"{pkg}/{rest.rpartition('/')[2]}"


def own_definition(spec: ChannelSpec) -> str:
    """The .msg text of a channel of its own: a header, then its columns, each with its meaning."""
    lines = ["std_msgs/Header header  # stamp: the row's unix time; frame_id: world"]
    for c in spec.columns:
        kind = "string" if c in TEXT_FIELDS else "float64"
        unknown = "'' if unknown" if kind == "string" else "NaN if unknown"
        lines.append(f"{kind} {c}  # {DESCRIPTIONS.get(c, c)}; {unknown}")
    return "\n".join(lines) + "\n"


def _dependencies(text: str, seen: set[str]) -> list[str]:
    out: list[str] = []
    for line in text.splitlines():
        field = line.split("#", 1)[0].split()
        typ = field[0].split("[", 1)[0] if field else ""
        if "/" in typ and typ not in seen:
            seen.add(typ)
            out += [typ, *_dependencies(STANDARD[typ], seen)]
    return out


def definition(name: str, text: str | None = None) -> str:
    """The full ``ros2msg`` definition of type ``name`` (``pkg/msg/Name``): its own text, then every message it
    uses, each after a line of 80 '=' and ``MSG: pkg/Name``, as rosbag2 writes them."""
    own = STANDARD[_short(name)] if text is None else text
    return own + "".join(f"{SEPARATOR}MSG: {d}\n{STANDARD[d]}" for d in _dependencies(own, set()))


def _float(v: Any) -> float:
    n = _number(v)
    return math.nan if n is None else float(n)


def _stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def _header(ns: int) -> dict[str, Any]:
    return {"stamp": _stamp(ns), "frame_id": FRAME_ID}


def _vector_columns(spec: ChannelSpec) -> tuple[str, ...]:
    return tuple(c for c in spec.columns if c != "t")


def encode(spec: ChannelSpec, row: Mapping[str, Any], ns: int) -> dict[str, Any]:
    """One row's message on one channel (a dict, as mcap-ros2-support encodes it)."""
    if spec.ros2 == POSE_STAMPED:
        x, y, z = (_float(row.get(c)) for c in spec.columns)
        return {"header": _header(ns), "pose": {"position": {"x": x, "y": y, "z": z}, "orientation": _IDENTITY}}
    if spec.ros2 == TWIST_STAMPED:
        x, y, z = (_float(row.get(c)) for c in _vector_columns(spec))
        return {"header": _header(ns), "twist": {"linear": {"x": x, "y": y, "z": z}, "angular": _UNKNOWN3}}
    out: dict[str, Any] = {"header": _header(ns)}
    for c in spec.columns:
        v = row.get(c)
        out[c] = ("" if v is None else str(v)) if c in TEXT_FIELDS else _float(v)
    return out


def decode(spec: ChannelSpec, message: Any) -> dict[str, Any]:
    """The columns of one decoded message (any reader's: attributes as in the definition); NaN and '' are
    unknown (None)."""
    if spec.ros2 == POSE_STAMPED:
        pos = message.pose.position
        values: list[Any] = [pos.x, pos.y, pos.z]
        cols = spec.columns
    elif spec.ros2 == TWIST_STAMPED:
        lin = message.twist.linear
        values, cols = [lin.x, lin.y, lin.z], _vector_columns(spec)
    else:
        cols = spec.columns
        values = [getattr(message, c) for c in cols]
    return {c: _known(v) for c, v in zip(cols, values)}


def _known(v: Any) -> Any:
    if isinstance(v, float) and math.isnan(v):
        return None
    return None if v == "" else v


def path_message(plan: Plan, row: Mapping[str, Any], ns: int) -> dict[str, Any]:
    """The plan's predicted path as a ``nav_msgs/msg/Path``, each pose stamped with the unix time of its mission
    time (the row's ``unix_t`` + (tau - the row's ``t``))."""
    offset_ns = ns - round(_float(row.get("t")) * 1e9)
    times, positions = plan.predicted()
    poses = [
        {
            "header": _header(max(offset_ns + round(tau * 1e9), 0)),
            "pose": {"position": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}, "orientation": _IDENTITY},
        }
        for tau, p in zip(times, positions)
    ]
    return {"header": _header(ns), "poses": poses}


class Ros2McapLog:
    """Writes telemetry rows to an MCAP stream of profile ``ros2`` (the sink of ``--mcap-profile ros2``); crash-safe
    as :class:`uav_agent.mcap_log.McapLog` (each :meth:`flush` writes the chunk so far); :meth:`close` writes the
    summary and must run once at the end. :meth:`watch` gives it the agent's newest plan, for ``/plan/path``."""

    def __init__(self, stream: IO[bytes], metadata: Mapping[str, str] | None = None) -> None:
        from mcap_ros2.writer import Writer

        self.stream = stream
        self.writer = Writer(stream, compression=_compression())
        self._mcap = getattr(self.writer, "_writer", None)  # its mcap Writer, to close a chunk at each flush
        if not callable(getattr(self._mcap, "flush", None)):
            raise RuntimeError("ROS 2 telemetry needs mcap-ros2-support 0.5-0.6: pip install 'uavedge[ros2]'")
        self.schemas = [(spec, self._register(datatype(spec), spec)) for spec in CHANNELS]
        self.path_schema = self._register(PATH)
        info = {"frame": "world: x east, y north, z up", "columns": ",".join(ALL_COLUMNS), **(metadata or {})}
        self.writer.add_metadata("uavedge.telemetry", info)
        self._plans: Callable[[], Plan | None] | None = None
        self._paths = PathFollower()
        self.rows = 0
        self.paths = 0
        self._closed = False

    def _register(self, name: str, own: ChannelSpec | None = None) -> Any:
        text = None if own is None or own.ros2 else own_definition(own)
        return self.writer.register_msgdef(name, definition(name, text))

    def watch(self, plans: Callable[[], Plan | None]) -> None:
        """Where the agent's newest plan is (``lambda: core.plans.plan``), for ``/plan/path``."""
        self._plans = plans

    def write(self, row: Mapping[str, Any]) -> None:
        ns = log_time_ns(row.get(TIME_COLUMN))
        seq = self.rows & 0xFFFFFFFF
        write = self.writer.write_message
        for spec, schema in self.schemas:
            write(spec.topic, schema, encode(spec, row, ns), log_time=ns, publish_time=ns, sequence=seq)
        if self._plans is not None:
            done = self._paths.step(self._plans())
            if done is not None:
                msg = path_message(done, row, ns)
                write(PATH_TOPIC, self.path_schema, msg, log_time=ns, publish_time=ns, sequence=self.paths)
                self.paths += 1
        self.rows += 1

    def flush(self) -> None:
        """Close the chunk so far and write it (mcap's ``Writer.flush``), as :meth:`McapLog.flush`."""
        if not self._closed and self._mcap is not None:
            self._mcap.flush()

    def sync(self) -> None:
        fsync_stream(self.stream)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.writer.finish()
            self.stream.flush()


__all__ = ["PATH", "PATH_TOPIC", "PROFILE", "Ros2McapLog", "datatype", "decode", "definition", "encode"]
