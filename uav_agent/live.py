"""The live view (``uav fly --live [HOST:]PORT``): the flight served while it flies over Foxglove's WebSocket
protocol, by the official ``foxglove-sdk`` (``pip install 'uavedge[live]'``). In Foxglove: Open connection ->
Foxglove WebSocket -> ``ws://HOST:PORT``.

Channels: the MCAP log's, the very same layout (:data:`uav_agent.mcap_log.CHANNELS`: topics, JSON schemas, one
message per telemetry row, log time the row's ``unix_t``), plus ``/scene``, a ``foxglove.SceneUpdate`` for the 3D
panel (frame ``world``: x east, y north, z up) at :data:`SCENE_HZ`:

* ``vehicle``: a sphere at the position, coloured by mode (:data:`MODE_COLORS`: edge blue, onboard orange), with
  the mode and the switch's reason written above it; ``trail``: the last :data:`TRAIL_POINTS` positions, each
  coloured by the mode it was flown in, so a switch shows where it happened;
* ``reference``: a green sphere at p_ref;
* ``plan``: the edge's plan, the trajectory the newest command predicts (:mod:`uav_agent.plan`), predicted a few
  inputs per tick by a :class:`uav_agent.plan.PathFollower` (so at most horizon / 5 ticks old);
* ``zones``: the mission's keep-out zones as translucent red cylinders.

The control loop never waits for a viewer. The SDK runs its own server (a Rust runtime, its own threads, no GIL);
:meth:`LiveView.write` encodes a row only for the channels a client subscribed to (a channel nobody watches costs
one ``has_sinks()`` call) and hands each message to the SDK, which queues it per client, at most
:data:`BACKLOG_MESSAGES` of them (the SDK's ``message_backlog_size``; when a client does not read, the oldest are
dropped), so a slow or stalled client costs neither time nor memory. ``uavedge bench live`` measures it.
"""

from __future__ import annotations

import json
import logging
import threading
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

from uav_agent.mcap_log import CHANNELS, FRAME_ID, TIME_COLUMN, ChannelSpec, log_time_ns
from uav_agent.plan import PathFollower, Plan
from uavedge.missions import KeepOut
from uavedge.telemetry import Mode

if TYPE_CHECKING:
    import foxglove
    from foxglove.messages import Color, SceneEntity, SceneUpdate

log = logging.getLogger("uav_agent.live")

SCENE_TOPIC = "/scene"
SCENE_HZ = 10.0  # scene updates per second (the row channels go at the control rate)
BACKLOG_MESSAGES = 1024  # per client: ~1.8 s of every channel at 50 Hz; beyond it the SDK drops the oldest
TRAIL_POINTS = 300  # 30 s of trail at SCENE_HZ
RGBA = tuple[float, float, float, float]
MODE_COLORS: dict[str, RGBA] = {Mode.EDGE: (0.20, 0.55, 1.00, 1.0), Mode.ONBOARD: (1.00, 0.55, 0.10, 1.0)}
UNKNOWN_COLOR: RGBA = (0.6, 0.6, 0.6, 1.0)
REFERENCE_COLOR: RGBA = (0.20, 0.80, 0.30, 0.9)
ZONE_COLOR: RGBA = (0.90, 0.15, 0.15, 0.30)
VEHICLE_SIZE_M = 0.12
ZONE_HEIGHT_M = 3.0
CLOSE_WAIT_S = 1.0  # at most this long for the server to stop (see LiveView.close)


def missing() -> str | None:
    """Why the live view cannot run here (the SDK is not installed), or None."""
    import importlib.util

    if importlib.util.find_spec("foxglove") is None:
        return "the live view needs the foxglove-sdk package: pip install 'uavedge[live]'"
    return None


def url(host: str, port: int) -> str:
    """What a viewer opens: ``ws://HOST:PORT`` (an IPv6 host in brackets)."""
    return f"ws://[{host}]:{port}" if ":" in host else f"ws://{host}:{port}"


def _sdk_log_level() -> int:
    """The SDK's own log level: the agent's if it asked for INFO or DEBUG; otherwise off. (The SDK logs an error
    for every queued message of a client that vanished: on stderr, where the agent's JSON event lines go.)"""
    level = logging.getLogger().getEffectiveLevel()
    return level if level <= logging.INFO else logging.CRITICAL


class Scene:
    """The 3D scene of one row (a ``foxglove.SceneUpdate``): sans-IO, it only builds messages; the trail is kept
    at the scene's rate (:meth:`update` is called once per scene update)."""

    def __init__(self, zones: Sequence[KeepOut] = (), trail: int = TRAIL_POINTS) -> None:
        from foxglove.messages import CylinderPrimitive, Vector3

        self.trail: deque[tuple[float, float, float, str]] = deque(maxlen=trail)
        self.path: list[tuple[float, float, float]] = []  # the newest predicted plan's positions
        self.zones = [
            CylinderPrimitive(
                pose=_pose(z.x, z.y, ZONE_HEIGHT_M / 2),
                size=Vector3(x=2 * z.radius, y=2 * z.radius, z=ZONE_HEIGHT_M),
                bottom_scale=1.0,
                top_scale=1.0,
                color=_color(ZONE_COLOR),
            )
            for z in zones
        ]

    def set_path(self, plan: Plan) -> None:
        _, positions = plan.predicted()
        self.path = [(float(p[0]), float(p[1]), float(p[2])) for p in positions]

    def update(self, row: Mapping[str, Any], ns: int) -> SceneUpdate | None:
        """The scene at this row (None while the row has no position)."""
        from foxglove.messages import SceneUpdate

        p = _xyz(row, ("px", "py", "pz"))
        if p is None:
            return None
        mode = str(row.get("mode") or "")
        self.trail.append((*p, mode))
        entities = [self._vehicle(p, mode, str(row.get("reason") or ""), ns), self._trail(ns)]
        ref = _xyz(row, ("ref_x", "ref_y", "ref_z"))
        if ref is not None:
            entities.append(self._sphere("reference", ref, REFERENCE_COLOR, VEHICLE_SIZE_M / 2, ns))
        if self.path:
            entities.append(self._line("plan", self.path, [MODE_COLORS[Mode.EDGE]], ns))
        if self.zones:
            entities.append(_entity("zones", ns, cylinders=self.zones))
        return SceneUpdate(entities=entities)

    def _vehicle(self, p: tuple[float, float, float], mode: str, reason: str, ns: int) -> SceneEntity:
        from foxglove.messages import SpherePrimitive, TextPrimitive, Vector3

        color = _color(MODE_COLORS.get(mode, UNKNOWN_COLOR))
        s = VEHICLE_SIZE_M
        sphere = SpherePrimitive(pose=_pose(*p), size=Vector3(x=s, y=s, z=s), color=color)
        label = TextPrimitive(
            pose=_pose(p[0], p[1], p[2] + 2 * s),
            billboard=True,
            font_size=14.0,
            scale_invariant=True,
            color=color,
            text=f"{mode or '?'} ({reason})" if reason else (mode or "?"),
        )
        return _entity("vehicle", ns, spheres=[sphere], texts=[label])

    def _trail(self, ns: int) -> SceneEntity:
        points = [(x, y, z) for x, y, z, _ in self.trail]
        colors = [MODE_COLORS.get(m, UNKNOWN_COLOR) for *_, m in self.trail]
        return self._line("trail", points, colors, ns)

    @staticmethod
    def _sphere(name: str, p: tuple[float, float, float], rgba: RGBA, size: float, ns: int) -> SceneEntity:
        from foxglove.messages import SpherePrimitive, Vector3

        sphere = SpherePrimitive(pose=_pose(*p), size=Vector3(x=size, y=size, z=size), color=_color(rgba))
        return _entity(name, ns, spheres=[sphere])

    @staticmethod
    def _line(name: str, points: Sequence[tuple[float, float, float]], rgba: Sequence[RGBA], ns: int) -> SceneEntity:
        from foxglove.messages import LinePrimitive, LinePrimitiveLineType, Point3

        line = LinePrimitive(
            type=LinePrimitiveLineType.LineStrip,
            pose=_pose(0.0, 0.0, 0.0),
            thickness=3.0,
            scale_invariant=True,
            points=[Point3(x=x, y=y, z=z) for x, y, z in points],
            color=_color(rgba[0]),
            colors=[_color(c) for c in rgba] if len(rgba) == len(points) > 1 else None,
        )
        return _entity(name, ns, lines=[line])


def _xyz(row: Mapping[str, Any], cols: tuple[str, str, str]) -> tuple[float, float, float] | None:
    try:
        x, y, z = (float(row[c]) for c in cols)
    except (KeyError, TypeError, ValueError):
        return None
    return (x, y, z) if all(v == v for v in (x, y, z)) else None  # NaN is unknown


def _pose(x: float, y: float, z: float) -> Any:
    from foxglove.messages import Pose, Quaternion, Vector3

    return Pose(position=Vector3(x=x, y=y, z=z), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))


def _color(rgba: RGBA) -> Color:
    from foxglove.messages import Color

    return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def _entity(name: str, ns: int, **primitives: Any) -> SceneEntity:
    from foxglove.messages import SceneEntity, Timestamp

    stamp = Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)
    return SceneEntity(timestamp=stamp, frame_id=FRAME_ID, id=name, **primitives)


class LiveView:
    """A telemetry sink (the shell writes it every row, as the CSV and MCAP logs) that serves the flight over
    Foxglove's WebSocket protocol on ``host:port`` (port 0: any free port, see :attr:`port`). Starts the server at
    once (a ``RuntimeError`` naming the cause if it cannot listen); :meth:`close` stops it. :meth:`watch` gives it
    the agent's newest plan, for the scene's predicted path."""

    def __init__(
        self,
        host: str,
        port: int,
        *,
        zones: Sequence[KeepOut] = (),
        name: str = "uavedge",
        backlog: int = BACKLOG_MESSAGES,
        scene_hz: float = SCENE_HZ,
    ) -> None:
        import foxglove
        from foxglove.channels import SceneUpdateChannel

        foxglove.set_log_level(_sdk_log_level())
        self.host = host
        self._context = foxglove.Context()
        self.channels: list[tuple[ChannelSpec, foxglove.Channel]] = [
            (spec, foxglove.Channel(spec.topic, schema=spec.schema(), context=self._context)) for spec in CHANNELS
        ]
        self.scene_channel = SceneUpdateChannel(SCENE_TOPIC, context=self._context)
        self.server = foxglove.start_server(
            name=name, host=host, port=port, context=self._context, message_backlog_size=backlog
        )
        self.scene = Scene(zones)
        self.scene_period_ns = round(1e9 / scene_hz)
        self._next_scene_ns = 0
        self._plans: Callable[[], Plan | None] | None = None
        self._paths = PathFollower()
        self.rows = 0
        self.scenes = 0
        self._closed = False

    @property
    def port(self) -> int:
        return self.server.port

    @property
    def url(self) -> str:
        return url(self.host, self.port)

    def watch(self, plans: Callable[[], Plan | None]) -> None:
        """Where the agent's newest plan is (``lambda: core.plans.plan``), for the scene's predicted path."""
        self._plans = plans

    def write(self, row: Mapping[str, Any]) -> None:
        ns = log_time_ns(row.get(TIME_COLUMN))
        for spec, channel in self.channels:
            if channel.has_sinks():
                channel.log(json.dumps(spec.encode(row, ns), separators=(",", ":")).encode(), log_time=ns)
        if self.scene_channel.has_sinks():
            self._write_scene(row, ns)
        self.rows += 1

    def _write_scene(self, row: Mapping[str, Any], ns: int) -> None:
        if self._plans is not None:
            done = self._paths.step(self._plans())
            if done is not None:
                self.scene.set_path(done)
        if ns < self._next_scene_ns:
            return
        self._next_scene_ns = ns + self.scene_period_ns
        update = self.scene.update(row, ns)
        if update is not None:
            self.scene_channel.log(update, log_time=ns)
            self.scenes += 1

    def flush(self) -> None:
        """Nothing to flush: every message is the SDK's as soon as it is written."""

    def close(self) -> None:
        """Stop the server, waiting at most :data:`CLOSE_WAIT_S`: the SDK's stop waits for every client's writer,
        and a client that stopped reading holds one for tens of seconds (measured: ~50 s once its socket's buffer
        is full); the process's exit closes that connection instead."""
        if not self._closed:
            self._closed = True
            stopper = threading.Thread(target=self.server.stop, name="live-view-stop", daemon=True)
            stopper.start()
            stopper.join(CLOSE_WAIT_S)


__all__ = ["BACKLOG_MESSAGES", "MODE_COLORS", "SCENE_HZ", "SCENE_TOPIC", "LiveView", "Scene", "missing", "url"]
