"""The live view (`uav fly --live [HOST:]PORT`): a Foxglove WebSocket client (the `websockets` library, Foxglove's
subprotocol) subscribes to the channels of a real flight and receives every control tick's pose and mode with the
MCAP log's schemas; the 3D scene, decoded with the protobuf schema the server advertises, has the vehicle coloured
by mode, the zones as cylinders and the plan's path; the flags are checked (and refused in virtual time)."""

from __future__ import annotations

import asyncio
import base64
import json
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("foxglove")
pytest.importorskip("websockets")

import websockets
from test_mcap import agent_rows
from typer.testing import CliRunner

from uav_agent.live import MODE_COLORS, SCENE_TOPIC, ZONE_HEIGHT_M, LiveView
from uav_agent.mcap_log import CHANNELS, log_time_ns
from uav_agent.plan import Plan
from uavedge.missions import KeepOut
from uavedge.model import hover_state
from uavedge.params import CRAZYFLIE

UAVEDGE = str(Path(sys.executable).with_name("uavedge"))
# The Foxglove WebSocket protocol: foxglove-sdk names it foxglove.sdk.v1 (the same protocol as foxglove.websocket.v1,
# renamed); a client offers both, as Foxglove does, and the server picks the one it speaks.
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MESSAGE_DATA = 1  # the server's binary opcode of a message: opcode u8, subscription id u32, log time u64, payload


class Viewer:
    """A Foxglove WebSocket client: the advertised channels, subscriptions by topic, the messages received."""

    def __init__(self, ws):
        self.ws = ws
        self.channels: dict[str, dict] = {}
        self.topic_of: dict[int, str] = {}
        self.messages: dict[str, list[tuple[int, bytes]]] = {}

    @classmethod
    async def connect(cls, port: int, want: int, timeout: float = 20.0) -> Viewer:
        ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, open_timeout=timeout)
        viewer = cls(ws)
        while len(viewer.channels) < want:
            msg = json.loads(await asyncio.wait_for(ws.recv(), timeout))
            if msg["op"] == "advertise":
                viewer.channels.update({c["topic"]: c for c in msg["channels"]})
        return viewer

    async def subscribe(self, *topics: str) -> None:
        subs = [{"id": i, "channelId": self.channels[t]["id"]} for i, t in enumerate(topics)]
        self.topic_of.update(dict(enumerate(topics)))
        await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    async def receive(self, until, timeout: float = 20.0) -> None:
        """Read messages until ``until(self)`` holds (or fail after ``timeout`` s)."""
        async with asyncio.timeout(timeout):
            while not until(self):
                data = await self.ws.recv()
                if isinstance(data, bytes) and data[0] == MESSAGE_DATA:
                    _, sub, log_time = struct.unpack_from("<BIQ", data)
                    self.messages.setdefault(self.topic_of[sub], []).append((log_time, data[13:]))

    def json(self, topic: str) -> list[tuple[int, dict]]:
        return [(t, json.loads(d)) for t, d in self.messages.get(topic, [])]


def scene_class(channel: dict):
    """The foxglove.SceneUpdate message class built from the schema the server advertised (a FileDescriptorSet)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    assert channel["encoding"] == "protobuf" and channel["schemaEncoding"] == "protobuf"
    files = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for f in files.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


async def test_a_viewer_gets_each_rows_channels_with_the_logs_schemas_and_the_scene():
    pytest.importorskip("google.protobuf")
    rows = agent_rows()
    zone = KeepOut(1.0, 2.0, 0.5)
    view = LiveView("127.0.0.1", 0, zones=(zone,), scene_hz=1000.0)  # a scene every row
    climb = np.array(CRAZYFLIE.u_hover) + [1.0, 0.0, 0.02]
    plan = Plan(0.0, 0.05, np.tile(climb, (40, 1)), 3, x_start=hover_state((0.0, 0.0, 1.0)))
    view.watch(lambda: plan)
    try:
        viewer = await Viewer.connect(view.port, len(CHANNELS) + 1)
        assert viewer.ws.subprotocol == "foxglove.sdk.v1"
        for spec in CHANNELS:  # the MCAP log's layout: the same topics, schema names and JSON schemas
            ch = viewer.channels[spec.topic]
            assert (ch["schemaName"], ch["encoding"], ch["schemaEncoding"]) == (spec.schema_name, "json", "jsonschema")
            assert json.loads(ch["schema"]) == spec.schema()
        await viewer.subscribe("/pose", "/mode", SCENE_TOPIC)
        await asyncio.wait_for(_subscribed(view, "/pose", "/mode", SCENE_TOPIC), 10)
        for row in rows:
            view.write(row)
        await viewer.receive(lambda v: len(v.messages.get(SCENE_TOPIC, [])) >= len(rows))
    finally:
        view.close()
    poses, modes = viewer.json("/pose"), viewer.json("/mode")
    assert [t for t, _ in poses] == [t for t, _ in modes] == [log_time_ns(r["unix_t"]) for r in rows]
    for row, (_, pose), (_, mode) in zip(rows, poses, modes):
        assert pose["pose"]["position"] == {"x": row["px"], "y": row["py"], "z": row["pz"]}
        assert (mode["mode"], mode["reason"], mode["u_source"]) == (row["mode"], row["reason"], row["u_source"])
    assert view.rows == len(rows) and view.scenes == len(rows)
    SceneUpdate = scene_class(viewer.channels[SCENE_TOPIC])
    scenes = [SceneUpdate.FromString(d) for _, d in viewer.messages[SCENE_TOPIC]]
    by_mode = {}
    for row, scene in zip(rows, scenes):
        entities = {e.id: e for e in scene.entities}
        assert {"vehicle", "trail", "reference", "zones"} <= set(entities) and entities["vehicle"].frame_id == "world"
        sphere = entities["vehicle"].spheres[0]
        assert [sphere.pose.position.x, sphere.pose.position.y] == pytest.approx([row["px"], row["py"]])
        color = sphere.color
        by_mode[row["mode"]] = (color.r, color.g, color.b, color.a)
        assert row["mode"] in entities["vehicle"].texts[0].text
        (cyl,) = entities["zones"].cylinders
        assert (cyl.pose.position.x, cyl.pose.position.y, cyl.size.x, cyl.size.z) == (1.0, 2.0, 1.0, ZONE_HEIGHT_M)
    assert set(by_mode) == {"edge", "onboard"}
    for m, rgba in by_mode.items():
        assert rgba == pytest.approx(MODE_COLORS[m])  # coloured by mode (protobuf's float32)
    trail = {e.id: e for e in scenes[-1].entities}["trail"].lines[0]
    assert len(trail.points) == len(rows) and len(trail.colors) == len(rows)
    paths = [{e.id: e for e in s.entities}.get("plan") for s in scenes]
    first = next(i for i, p in enumerate(paths) if p is not None)
    assert first == 7  # the plan's 40 inputs, 5 a row: its whole path from the eighth row on
    _, positions = plan.predicted()
    line = paths[-1].lines[0]
    np.testing.assert_allclose([[p.x, p.y, p.z] for p in line.points], positions, rtol=0, atol=1e-12)


async def _subscribed(view: LiveView, *topics: str) -> None:
    """Until the server has every subscription (a channel with a subscriber has a sink)."""
    channels = {spec.topic: ch for spec, ch in view.channels} | {SCENE_TOPIC: view.scene_channel}
    while not all(channels[t].has_sinks() for t in topics):
        await asyncio.sleep(0.01)


def test_nothing_is_encoded_for_a_channel_nobody_watches():
    view = LiveView("127.0.0.1", 0)
    try:
        for row in agent_rows()[:5]:
            view.write(row)
        assert view.rows == 5 and view.scenes == 0
        assert not any(ch.has_sinks() for _, ch in view.channels)
    finally:
        view.close()


async def test_a_client_that_never_reads_gets_a_bounded_share_and_holds_nothing_up():
    """A stalled client (a small receive buffer; the client library stops reading at one waiting frame): the
    messages the server keeps for it are bounded (the socket's buffers, then the SDK's per-client backlog drops the
    oldest), and closing the view does not wait for it (the SDK's own stop would, ~50 s)."""
    from experiments.bench_live import _client, _drain

    view = LiveView("127.0.0.1", 0, backlog=64)
    ws, topics = await _client(view.port, stalled=True)
    pose = {spec.topic: ch for spec, ch in view.channels}["/pose"]
    await asyncio.wait_for(_subscribed(view, "/pose"), 10)
    sent, size = 20000, 1000
    for i in range(sent):  # 20 MB: more than any socket buffer holds (tcp_wmem's max is 4 MB by default)
        pose.log(json.dumps({"i": i, "pad": "x" * size}).encode(), log_time=i)
        if i % 500 == 0:
            await asyncio.sleep(0)  # let the client's library take its one frame
    closed = asyncio.get_running_loop().run_in_executor(None, view.close)
    await asyncio.wait_for(closed, 10)  # returns (after at most CLOSE_WAIT_S), stalled client or not
    got = await asyncio.wait_for(_drain(ws, topics), 60)
    wmem = int(Path("/proc/sys/net/ipv4/tcp_wmem").read_text().split()[2])
    rmem = int(Path("/proc/sys/net/ipv4/tcp_rmem").read_text().split()[2])
    assert 0 < got["messages"] < sent
    assert got["bytes"] <= wmem + rmem + 64 * (size + 100)  # the kernel's buffers and the backlog, no more


def test_a_port_in_use_is_an_error_naming_live(tmp_path):
    import socket

    from experiments.cli import app
    from uavedge.keys import write_key

    key = tmp_path / "key"
    write_key(key)
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        r = CliRunner().invoke(
            app, ["uav", "fly", "--edge", "127.0.0.1:9", "--key-file", str(key), "--live", str(port)]
        )
    assert r.exit_code == 1 and f"--live 127.0.0.1:{port}" in r.output and "in use" in r.output


def test_the_live_flags_are_checked(tmp_path):
    from experiments.cli import app
    from uav_agent.cli import live_flag
    from uavedge.keys import write_key

    assert live_flag("8765") == ("127.0.0.1", 8765) and live_flag("0.0.0.0:9000") == ("0.0.0.0", 9000)
    key = tmp_path / "key"
    write_key(key)
    bad = CliRunner().invoke(app, ["uav", "fly", "--edge", "127.0.0.1:9", "--key-file", str(key), "--live", "a:b"])
    assert bad.exit_code == 2 and "--live" in bad.output
    virtual = CliRunner().invoke(app, ["scenario", "run", "nominal", "--virtual", "--live", "8765"])
    assert virtual.exit_code == 2 and "--live" in virtual.output and "virtual time" in virtual.output
    arg = CliRunner().invoke(app, ["scenario", "run", "nominal", "--virtual", "--agent-arg", "--live 8765"])
    assert arg.exit_code == 2 and "--live" in arg.output


def test_scenario_run_hands_the_agent_its_live_port(tmp_path):
    from experiments.config import run_config
    from experiments.runner import uav_argv

    cfg = run_config("nominal", live="8765")
    u = uav_argv(cfg, "127.0.0.1:2", 3, 1.0, tmp_path / "t.csv", tmp_path / "k", tmp_path / "agent.json")
    assert u[u.index("--live") + 1] == "8765"
    plain = uav_argv(run_config("nominal"), "127.0.0.1:2", 3, 1.0, tmp_path / "t.csv", tmp_path / "k", tmp_path)
    assert "--live" not in plain


def test_the_uav_side_says_what_is_missing_without_the_sdk(monkeypatch, tmp_path):
    import importlib.util

    from experiments.cli import app
    from uavedge.keys import write_key

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "foxglove" else real(name, *a))
    key = tmp_path / "key"
    write_key(key)
    r = CliRunner().invoke(app, ["uav", "fly", "--edge", "127.0.0.1:9", "--key-file", str(key), "--live", "8765"])
    assert r.exit_code == 2 and "--live" in r.output and "uavedge[live]" in r.output


@pytest.mark.slow
async def test_a_flying_agent_serves_every_ticks_pose_and_mode_to_a_viewer(tmp_path):
    """A real `uav fly --live` process against a real edge: the viewer receives the pose and mode of every control
    tick (the very rows of the agent's CSV log, at its control rate) with the log's schemas."""
    pytest.importorskip("casadi")
    from test_uav_udp import Edge

    from experiments.summary import read_telemetry
    from uavedge.keys import load_key, write_key

    kf = tmp_path / "key"
    write_key(kf)
    csv_path = tmp_path / "fly.csv"
    edge = await Edge(key=load_key(kf)).start()
    proc = None
    try:
        await asyncio.wait_for(edge.server.warm_up(), 300)  # the NMPC built (compiled if the cache is cold) first
        proc = await asyncio.create_subprocess_exec(
            UAVEDGE, "uav", "fly", "--edge", f"127.0.0.1:{edge.port}", "--key-file", str(kf), "--mission", "circle",
            "--duration", "6", "--control-rate", "50", "--live", "127.0.0.1:0", "--log", str(csv_path),
            stderr=subprocess.PIPE,
        )  # fmt: skip
        live = await _event(proc.stderr, "live")
        viewer = await Viewer.connect(live["port"], len(CHANNELS) + 1)
        await viewer.subscribe("/pose", "/mode")
        await viewer.receive(lambda v: len(v.messages.get("/mode", [])) >= 100 and len(v.messages["/pose"]) >= 100)
        await viewer.ws.close()
        _, err = await asyncio.wait_for(proc.communicate(), 60)
    finally:
        if proc is not None and proc.returncode is None:
            proc.kill()
        await edge.stop()
    assert proc.returncode == 0, err.decode()
    assert viewer.channels["/pose"]["schemaName"] == "foxglove.PoseInFrame"
    assert viewer.channels["/mode"]["schemaName"] == "uavedge.Mode"
    tel = read_telemetry(csv_path)
    poses, modes = viewer.json("/pose"), viewer.json("/mode")
    assert [t for t, _ in poses][: len(modes)] == [t for t, _ in modes][: len(poses)]  # one log time per tick
    idx = [int(np.argmin(np.abs(tel["t"] - m["t"]))) for _, m in modes]  # the CSV row of each (t: 6 decimals)
    assert all(abs(tel["t"][i] - m["t"]) < 5e-7 for i, (_, m) in zip(idx, modes))
    assert idx == list(range(idx[0], idx[0] + len(idx)))  # every tick from the first one received: none missing
    for i, (ns, pose), (_, mode) in zip(idx, poses, modes):
        p = pose["pose"]["position"]
        assert [p["x"], p["y"], p["z"]] == pytest.approx([tel["px"][i], tel["py"][i], tel["pz"][i]], abs=5e-7)
        assert mode["mode"] == tel["mode"][i] and abs(ns / 1e9 - tel["unix_t"][i]) < 6e-4  # unix_t: to the ms
    assert "edge" in {m["mode"] for _, m in modes}
    ticks = np.diff([m["t"] for _, m in modes])
    assert np.median(ticks) == pytest.approx(1 / 50, rel=0.1)  # the control rate: one message a tick


async def _event(stream, want: str, timeout: float = 60.0) -> dict:
    from uavedge.events import parse_event

    async with asyncio.timeout(timeout):
        while True:
            line = await stream.readline()
            assert line, f"the agent's stderr ended before a {want!r} line"
            event = parse_event(line)
            if event is not None and event.get("event") == want:
                return event
