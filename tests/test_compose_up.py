"""`docker compose up`, for real: build the images offline, fly a short nominal run in relay mode, check the
outputs left in the mounted runs folder, tear everything down (also when the test fails).

Every packet stays on loopback: the containers run with host networking (docker/compose.host-net.yml) on
ports picked free for this test, and dockerd is expected to run with --bridge=none --iptables=false
(scripts/ci-docker-setup starts it so). Skipped, with the reason, where there is no Docker engine, no
compose, or no root. Progress of the slow steps (base image, wheelhouse, builds) is printed as it happens.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TAG = "compose-test"
FILES = ["docker-compose.yml", "docker/compose.relay.yml", "docker/compose.host-net.yml"]
DURATION_S = 12  # 6 s lead-in spiral + 6 s on the circle
NOMINAL_RMSE_M = 0.05  # the nominal bound (experiments.catalog.NOMINAL_RMSE_M)
UP_TIMEOUT_S = 300

pytestmark = pytest.mark.compose


def _run(cmd: list[str], timeout: float = 60, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, **kw)


def _compose_cmd() -> list[str] | None:
    for cmd in (["docker", "compose"], ["docker-compose"]):
        if shutil.which(cmd[0]) is None:
            continue
        try:
            if _run([*cmd, "version"], timeout=30).returncode == 0:
                return cmd
        except (OSError, subprocess.TimeoutExpired):
            continue
    return None


def _skip_reason() -> str | None:
    if shutil.which("docker") is None:
        return "no docker CLI on PATH (scripts/ci-docker-setup installs docker.io and starts dockerd)"
    try:
        res = _run(["docker", "version", "--format", "{{.Server.Version}}"], timeout=30)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"the Docker engine does not answer ({exc})"
    if res.returncode != 0:
        return f"no Docker engine answers (start one with scripts/ci-docker-setup): {res.stderr.strip()[-200:]}"
    if os.geteuid() != 0:
        return "needs root (the offline base image is made with debootstrap)"
    if _compose_cmd() is None:
        return "neither `docker compose` nor `docker-compose` is installed"
    return None


def _free_udp_ports(n: int) -> list[int]:
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _step(capsys, name: str, t0: float) -> None:
    with capsys.disabled():
        print(f"compose test: {name} took {time.monotonic() - t0:.1f} s", file=sys.stderr, flush=True)


def test_compose_up_relay_mode_nominal(tmp_path, capsys):
    reason = _skip_reason()
    if reason:
        pytest.skip(reason)
    compose = _compose_cmd()
    t_all = time.monotonic()

    # 1. images, offline (progress printed live, past pytest's capture)
    t0 = time.monotonic()
    with capsys.disabled():
        print(file=sys.stderr)
        res = subprocess.run(
            [str(ROOT / "scripts" / "build-images"), "--offline", "--tag", TAG], cwd=ROOT, timeout=1200
        )
    _step(capsys, "scripts/build-images", t0)
    assert res.returncode == 0, "scripts/build-images failed (its output is above)"
    probe = _run(["docker", "run", "--rm", "--network", "none", f"uavedge-uav:{TAG}", "python3", "-c", "import casadi"])
    assert probe.returncode != 0 and "casadi" in probe.stderr, "the UAV image must not have CasADi"

    # 2. docker compose up, relay mode, host networking on free loopback ports
    runs = tmp_path / "runs"
    runs.mkdir()
    project = f"uavedge-test-{os.getpid()}"
    edge_port, relay_port, kpi_port = _free_udp_ports(3)
    env = {
        **os.environ,
        "PROFILE": "nominal",
        "DURATION": str(DURATION_S),
        "RUN": "nominal",
        "UAVEDGE_RUNS": str(runs),
        "UAVEDGE_TAG": TAG,
        "UAVEDGE_EDGE_PORT": str(edge_port),
        "UAVEDGE_RELAY_PORT": str(relay_port),
        "UAVEDGE_KPI_PORT": str(kpi_port),
        "START_DELAY": "4",
        "COMPOSE_PROJECT_NAME": project,
    }
    for k in ("COMPOSE_FILE", "COMPOSE_PROFILES", "POLICY", "FALLBACK", "MISSION", "EDGE_ARGS", "SEED"):
        env.pop(k, None)
    base = [*compose, "-p", project, *[a for f in FILES for a in ("-f", str(ROOT / f))]]
    up_log = ""
    t0 = time.monotonic()
    try:
        try:
            up = subprocess.run(
                [*base, "up", "--no-build", "--no-color"],
                cwd=ROOT,
                env=env,
                capture_output=True,
                text=True,
                timeout=UP_TIMEOUT_S,
            )
            up_log = up.stdout + up.stderr
        except subprocess.TimeoutExpired as exc:
            out = exc.stdout or b""
            up_log = out.decode(errors="replace") if isinstance(out, bytes) else out
            pytest.fail(f"docker compose up did not finish within {UP_TIMEOUT_S} s:\n{up_log[-4000:]}")
        _step(capsys, f"docker compose up ({DURATION_S} s flight)", t0)
        networks = _run(["docker", "network", "ls", "-q", "--filter", f"label=com.docker.compose.project={project}"])
        assert networks.stdout.strip() == "", "the test must not create any network (host networking only)"
        if up.returncode != 0:  # what each container printed, keygen's included (up shows only the exit code)
            logs = _run([*base, "logs", "--no-color"], cwd=ROOT, env=env, timeout=60)
            pytest.fail(f"docker compose up failed:\n{up_log[-2000:]}\ncontainer logs:\n{logs.stdout[-4000:]}")

        # 3. the outputs in the mounted runs folder
        run_dir = runs / "nominal"
        summary_p = run_dir / "summary.json"
        assert summary_p.is_file(), f"no summary.json in {run_dir}:\n{up_log[-4000:]}"
        s = json.loads(summary_p.read_text())
        detail = json.dumps(
            {k: s.get(k) for k in ("ok", "errors", "tracking", "switches", "exits", "checks")}, indent=1
        )
        assert s["ok"] is True, detail
        assert s["switches"] == [] and s["switches_to_onboard"] == 0, detail
        assert s["tracking"]["rmse_m"] is not None and s["tracking"]["rmse_m"] <= NOMINAL_RMSE_M, detail
        assert all(c["passed"] for c in s["checks"]), detail
        assert s["rows"] >= 10 * DURATION_S, detail
        assert {n: e["code"] for n, e in s["exits"].items()} == {"edge": 0, "relay": 0, "uav": 0}, detail
        assert {"edge", "relay", "uav"} <= set(s["counters"]), "every service's stats line is in the summary"
        assert s["counters"]["edge"]["commands_tx"] > 0 and s["counters"]["relay"]["forwarded"] > 0
        assert (run_dir / "telemetry.csv").stat().st_size > 0
    finally:
        t0 = time.monotonic()
        down = _run([*base, "down", "-v", "--remove-orphans", "--timeout", "10"], cwd=ROOT, env=env, timeout=180)
        _step(capsys, "docker compose down -v", t0)
        _step(capsys, "total", t_all)
    left = _run(["docker", "ps", "-aq", "--filter", f"label=com.docker.compose.project={project}"])
    assert down.returncode == 0 and left.stdout.strip() == "", down.stdout + down.stderr
