"""`uavedge edge serve` as a real subprocess: ready line, UDP service, SIGTERM, stats line; CLI errors."""

import asyncio
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from experiments.cli import app
from uavedge.keys import load_key, write_key
from uavedge.missions import by_name
from uavedge.wire import EDGE_TO_UAV, Opener, Sealer

UAVEDGE = str(Path(sys.executable).with_name("uavedge"))
TIMEOUT = 30.0


def _env(**extra):
    env = {k: v for k, v in os.environ.items() if k != "UAVEDGE_KEY"}
    env.update(extra)
    return env


async def _read_json_line(stream, event):
    while True:
        line = await stream.readline()
        if not line:
            raise AssertionError(f"stderr closed before a {event!r} line")
        try:
            obj = json.loads(line)
        except ValueError:
            continue
        if obj.get("event") == event:
            return obj


async def test_serve_subprocess_answers_and_stops_on_sigterm(tmp_path):
    pytest.importorskip("casadi")
    key_file = write_key(tmp_path / "k.key")
    key = load_key(key_file)
    proc = await asyncio.create_subprocess_exec(
        UAVEDGE,
        "edge",
        "serve",
        "--bind",
        "127.0.0.1:0",
        "--key-file",
        str(key_file),
        "--horizon",
        "20",
        stderr=asyncio.subprocess.PIPE,
        env=_env(),
    )
    try:
        ready = await asyncio.wait_for(_read_json_line(proc.stderr, "ready"), TIMEOUT)
        host, port = ready["bind"].rsplit(":", 1)
        assert host == "127.0.0.1" and int(port) > 0

        loop = asyncio.get_running_loop()
        inbox: asyncio.Queue = asyncio.Queue()

        class P(asyncio.DatagramProtocol):
            def datagram_received(self, data, addr):
                inbox.put_nowait(data)

        tr, _ = await loop.create_datagram_endpoint(P, remote_addr=("127.0.0.1", int(port)))
        sealer, opener = Sealer(key, "uav-x"), Opener(key, EDGE_TO_UAV)
        tr.sendto(b"garbage")
        tr.sendto(sealer.seal("hello", {"mission": by_name("hover").spec()}, time.time()))
        welcome = opener.open(await asyncio.wait_for(inbox.get(), TIMEOUT))
        assert welcome.type == "welcome" and welcome.body["echo"] == sealer.epoch
        tr.close()
    finally:
        proc.send_signal(signal.SIGTERM)
    stats = await asyncio.wait_for(_read_json_line(proc.stderr, "stats"), TIMEOUT)
    rc = await asyncio.wait_for(proc.wait(), TIMEOUT)
    assert rc == 0
    assert stats["service"] == "edge"
    assert stats["datagrams_rx"] == 2 and stats["accepted"] == 1 and stats["rejected_malformed"] == 1
    assert stats["sessions_opened"] == 1
    for name in ("rejected_auth", "rejected_replay"):
        assert stats[name] == 0


def test_serve_refuses_to_start_without_a_key():
    r = subprocess.run(
        [UAVEDGE, "edge", "serve", "--bind", "127.0.0.1:0"], capture_output=True, text=True, env=_env(), timeout=TIMEOUT
    )
    assert r.returncode != 0
    assert "uavedge keygen" in r.stderr


@pytest.mark.parametrize(
    "args, flag",
    [
        (["--bind", "nonsense"], "--bind"),
        (["--solver", "magic"], "--solver"),
        (["--horizon", "1"], "--horizon"),
        (["--rate", "0"], "--rate"),
    ],
)
def test_bad_flags_are_named(tmp_path, monkeypatch, args, flag):
    """In-process (typer's CliRunner): refused by the flags, before anything serves (serving fails the test);
    the real entry point refuses likewise (test_serve_refuses_to_start_without_a_key, test_edge_workers.py)."""
    import edge_service.cli

    def must_not_serve(*_args, **_kwargs):
        raise AssertionError("a refused flag reached serving")

    monkeypatch.setattr(edge_service.cli, "_serve", must_not_serve)
    key_file = write_key(tmp_path / "k.key")
    r = CliRunner().invoke(app, ["edge", "serve", "--key-file", str(key_file), *args])
    assert r.exit_code == 2 and flag in r.stderr, r.stderr


def test_cli_module_does_not_import_casadi():
    code = "import sys, edge_service.cli; print('casadi' in sys.modules)"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=TIMEOUT)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "False"
