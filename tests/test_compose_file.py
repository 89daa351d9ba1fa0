"""The compose files and their container helpers, checked without Docker.

- docker-compose.yml and the override files in docker/ validate against the compose-spec schema (the copy
  bundled with check-jsonschema);
- our own rules: a service with ``network_mode`` has no ``networks`` or ``ports``; the tc sidecars share the
  UAV's / the edge's namespace with NET_ADMIN; the relay override parks them; the host-net override leaves
  no service on a bridge network and no sidecar in the host's namespace;
- every ``uavedge ...`` command the compose files run (directly or through the docker/*.sh wrappers)
  exists in the CLI with every flag it is given, checked by running it with ``--help``;
- the helpers work: the tc sidecar names the relay mode where the kernel lacks sch_netem, the edge
  healthcheck answers only a live, keyed edge, and `uavedge scenario summarize` writes summary.json.
"""

from __future__ import annotations

import asyncio
import copy
import json
import os
import re
import shlex
import stat
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from experiments.summary import format_telemetry
from uavedge import wire
from uavedge.keys import write_key

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
BASE_FILE = ROOT / "docker-compose.yml"
RELAY_FILE = DOCKER / "compose.relay.yml"
HOSTNET_FILE = DOCKER / "compose.host-net.yml"
COMPOSE_FILES = [BASE_FILE, RELAY_FILE, HOSTNET_FILE]
IN_IMAGE = "/opt/uavedge/docker/"


def _load(path: Path) -> dict:
    with open(path) as fh:
        return yaml.safe_load(fh)


def _merge(base: dict, override: dict) -> dict:
    """Compose's override merge, as far as these files use it: mappings merge key by key, the rest replaces."""
    out = copy.deepcopy(base)
    for k, v in override.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _config(*paths: Path) -> dict:
    cfg: dict = {}
    for p in paths:
        cfg = _merge(cfg, _load(p))
    return cfg


def _active(cfg: dict) -> dict:
    """The services that start without --profile."""
    return {n: s for n, s in cfg["services"].items() if not s.get("profiles")}


MODES = {
    "netem": (BASE_FILE,),
    "relay": (BASE_FILE, RELAY_FILE),
    "relay+host-net": (BASE_FILE, RELAY_FILE, HOSTNET_FILE),
}


# ------------------------------------------------------------------------------------------------
# schema and structure
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("path", COMPOSE_FILES, ids=lambda p: p.name)
def test_validates_against_the_compose_spec(path):
    res = subprocess.run(
        [sys.executable, "-m", "check_jsonschema", "--builtin-schema", "vendor.compose-spec", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 0, res.stdout + res.stderr


def test_schema_check_can_fail(tmp_path):
    bad = tmp_path / "bad.yml"
    bad.write_text("services:\n  x:\n    image: a\n    network_mode: [not, a, string]\n    bogus_key: 1\n")
    res = subprocess.run(
        [sys.executable, "-m", "check_jsonschema", "--builtin-schema", "vendor.compose-spec", str(bad)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode != 0


@pytest.mark.parametrize("mode", MODES)
def test_network_mode_services_have_no_networks_or_ports(mode):
    cfg = _config(*MODES[mode])
    for name, svc in cfg["services"].items():
        if "network_mode" in svc:
            assert "networks" not in svc and "ports" not in svc, f"{mode}: {name} has network_mode and networks/ports"


@pytest.mark.parametrize("mode", MODES)
def test_dependencies_exist_and_are_active(mode):
    cfg = _config(*MODES[mode])
    active = _active(cfg)
    for name, svc in active.items():
        deps = svc.get("depends_on", {})
        for dep in deps:
            assert dep in active, f"{mode}: {name} depends on {dep}, which does not start"
        nm = svc.get("network_mode", "")
        if nm.startswith("service:"):
            assert nm.split(":", 1)[1] in deps, f"{mode}: {name} shares {nm} but does not depend on it"


def test_netem_mode_has_the_tc_sidecars():
    active = _active(_config(BASE_FILE))
    assert set(active) == {"keygen", "edge", "uav", "netem-uav", "netem-edge"}
    assert active["netem-uav"]["network_mode"] == "service:uav"
    assert active["netem-edge"]["network_mode"] == "service:edge"
    for side, link in (("netem-uav", "uplink"), ("netem-edge", "downlink")):
        assert active[side]["cap_add"] == ["NET_ADMIN"]
        assert active[side]["command"] == [IN_IMAGE + "netem-sidecar.sh", link]
    assert active["edge"]["depends_on"]["keygen"]["condition"] == "service_completed_successfully"
    assert active["uav"]["depends_on"]["edge"]["condition"] == "service_healthy"
    assert "healthcheck" in active["edge"] and "healthcheck" in active["uav"]
    assert active["uav"]["environment"]["EDGE_ADDR"].startswith("edge:")


def test_relay_mode_replaces_the_sidecars_with_the_relay():
    active = _active(_config(BASE_FILE, RELAY_FILE))
    assert set(active) == {"keygen", "edge", "uav", "relay"}
    relay = active["relay"]
    assert "cap_add" not in relay
    port = relay["environment"]["RELAY_LISTEN"].split(":", 1)[1]
    assert active["uav"]["environment"]["EDGE_ADDR"] == f"127.0.0.1:{port}"
    assert relay["network_mode"] == "service:uav"


def test_host_net_override_keeps_everything_off_bridges_and_out_of_the_host_tc():
    cfg = _config(BASE_FILE, RELAY_FILE, HOSTNET_FILE)
    for name, svc in _active(cfg).items():
        assert svc.get("network_mode") in ("host", "none"), f"{name} would use a bridge network"
        for key in ("EDGE_BIND", "EDGE_ADDR", "RELAY_LISTEN", "KPI_TO"):
            if key in svc.get("environment", {}):
                assert svc["environment"][key].startswith("127.0.0.1:"), (name, key)
    for side in ("netem-uav", "netem-edge"):  # if started anyway (--profile tc): an empty namespace
        assert cfg["services"][side]["network_mode"] == "none"


def test_images_come_from_the_repo_dockerfiles_and_uav_side_has_no_casadi():
    cfg = _config(BASE_FILE, RELAY_FILE)
    for name, svc in cfg["services"].items():
        build = svc["build"]
        assert (ROOT / build["context"] / build["dockerfile"]).is_file(), name
        want = "edge" if name == "edge" else "uav"
        assert build["dockerfile"] == f"docker/{want}.Dockerfile" and f"-{want}:" in svc["image"], name
    for df in ("edge", "uav"):
        text = (DOCKER / f"{df}.Dockerfile").read_text()
        assert re.search(r"^ARG BASE=python:3\.11-slim$", text, re.M), df
        assert "PIP_NO_INDEX" in text
    uav = (DOCKER / "uav.Dockerfile").read_text()
    assert "casadi" not in uav.replace('import casadi"', "")  # only the check that it is absent
    assert "uavedge[edge]" in (DOCKER / "edge.Dockerfile").read_text()


# Issue 20, finding 9: the images run as a non-root user, the uid Kubernetes forces; compose gives it the key
# (mode 0400). (On main at b8ae20a the images had no USER: every container ran as root.)
SERVICE_UID = 10001


def _final_stage(dockerfile: Path) -> str:
    text = dockerfile.read_text().replace("\\\n", " ")
    return text[text.rindex("\nFROM ") :]


def test_the_images_run_as_the_uid_kubernetes_forces():
    deployment = _load(ROOT / "deploy" / "k8s" / "base" / "edge" / "deployment.yaml")
    pod = deployment["spec"]["template"]["spec"]["securityContext"]
    assert (pod["runAsUser"], pod["runAsGroup"]) == (SERVICE_UID, SERVICE_UID)
    for df in ("edge", "uav"):
        final = _final_stage(DOCKER / f"{df}.Dockerfile")
        users = re.findall(r"^USER\s+(\S+)\s*$", final, re.M)
        assert users == [f"{SERVICE_UID}:{SERVICE_UID}"], f"{df}: USER {users} (numeric, so runAsNonRoot can check it)"
        assert re.search(rf"groupadd .*--gid {SERVICE_UID} uavedge", final), df
        assert re.search(rf"useradd .*--uid {SERVICE_UID} --gid {SERVICE_UID} .*uavedge", final), df
        assert re.search(rf"chown {SERVICE_UID}:{SERVICE_UID} /shared /runs", final), df
        after = final[final.index("USER ") :]
        assert not re.search(r"^RUN ", after, re.M), f"{df}: nothing runs as root after USER"


def test_the_tc_sidecars_get_net_admin_from_tc_s_file_capability():
    """A non-root tc needs CAP_NET_ADMIN: the uav image writes the xattr `setcap cap_net_admin+ep` would."""
    final = _final_stage(DOCKER / "uav.Dockerfile")
    m = re.search(r"os\.setxattr\(os\.path\.realpath\(shutil\.which\('tc'\)\),\s*'security\.capability',\s*"
                  r"struct\.pack\('<5I', (0x[0-9a-f]+), 1 << (\d+), 0, 0, 0\)\)", final)  # fmt: skip
    assert m, "uav.Dockerfile sets no file capability on tc"
    vfs_cap_revision_2, vfs_cap_flags_effective, cap_net_admin = 0x02000000, 0x000001, 12  # linux/capability.h
    assert int(m.group(1), 16) == vfs_cap_revision_2 | vfs_cap_flags_effective and int(m.group(2)) == cap_net_admin
    for mode, files in MODES.items():
        for name, svc in _active(_config(*files)).items():
            if name.startswith("netem-"):
                assert svc.get("cap_add") == ["NET_ADMIN"] and "user" not in svc, (mode, name)


@pytest.mark.parametrize("mode", MODES)
def test_only_the_keygen_one_shot_runs_as_root_and_it_has_no_network(mode):
    for name, svc in _config(*MODES[mode])["services"].items():
        if name == "keygen":
            assert svc["user"] == "0:0" and svc["network_mode"] == "none" and not svc.get("cap_add"), mode
            assert svc["command"] == [IN_IMAGE + "keygen.sh"]
        else:
            assert "user" not in svc, f"{mode}: {name} overrides the images' user"


def test_keygen_gives_the_key_to_the_services_user_with_mode_0400(tmp_path):
    """docker/keygen.sh as compose runs it (as root: the key and the run folder handed to the user), or, where
    the test is not root, as the user itself (the key, mode 0400); twice, as a second `compose up` does."""
    import pwd

    as_root = os.geteuid() == 0
    user = pwd.getpwnam("nobody") if as_root else pwd.getpwuid(os.geteuid())
    env = {
        **os.environ,
        "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}",
        "SHARED": str(tmp_path / "shared"),
        "RUNS_DIR": str(tmp_path / "runs"),
        "PROFILE": "nominal",
        "UAVEDGE_USER": user.pw_name,
    }
    env.pop("RUN", None)
    (tmp_path / "shared" / "running").mkdir(parents=True)  # an earlier run's state
    keys_seen = []
    for _ in range(2):
        res = subprocess.run(["bash", str(DOCKER / "keygen.sh")], env=env, capture_output=True, text=True, timeout=60)
        assert res.returncode == 0, res.stderr
        key = tmp_path / "shared" / "uav.key"
        st = key.stat()
        assert stat.S_IMODE(st.st_mode) == 0o400 and st.st_uid == user.pw_uid, res.stderr
        keys_seen.append(key.read_text())
        assert not (tmp_path / "shared" / "running").exists()
        run_dir = tmp_path / "runs" / "compose-nominal"
        if as_root:
            assert (tmp_path / "shared").stat().st_uid == user.pw_uid and run_dir.stat().st_uid == user.pw_uid
    assert keys_seen[0] != keys_seen[1]  # a fresh key every run


def test_every_helper_the_compose_files_name_is_in_docker():
    named = set()
    for p in COMPOSE_FILES:
        named |= set(re.findall(re.escape(IN_IMAGE) + r"([\w.-]+)", p.read_text()))
    assert named, "no helper found"
    for f in named:
        path = DOCKER / f
        assert path.is_file(), f
        if f.endswith(".sh"):
            assert path.stat().st_mode & stat.S_IXUSR, f"{f} is not executable"


# ------------------------------------------------------------------------------------------------
# every uavedge command the containers run exists, with its flags
# ------------------------------------------------------------------------------------------------


def _wrapper_invocations(script: Path) -> list[list[str]]:
    """The ``uavedge ...`` command lines in a wrapper (continuation lines joined), as tokens."""
    text = script.read_text().replace("\\\n", " ")
    # Optional flags collected in an array (extra+=(--flag "$X")) belong to the command that expands it.
    optional = re.findall(r"extra\+=\((--[a-z-]+)", text)
    out = []
    for line in text.splitlines():
        line = line.split(" #", 1)[0].strip()
        m = re.search(r"(?:^|\s|exec\s+)(uavedge\s.*)$", line)
        if m and not line.startswith("#"):
            cmd = re.split(r"\s(?:\|\||&&|\||2>|>|<)", m.group(1))[0]
            out.append(shlex.split(cmd.replace('"', "")) + (optional if "extra[@]" in cmd else []))
    return out


def _compose_invocations() -> list[list[str]]:
    cmds = []
    for p in COMPOSE_FILES:
        for svc in _load(p)["services"].values():
            cmd = svc.get("command")
            if not cmd:
                continue
            if cmd[0] == "uavedge":
                cmds.append(list(cmd))
            elif cmd[0].startswith(IN_IMAGE):
                cmds.extend(_wrapper_invocations(DOCKER / cmd[0][len(IN_IMAGE) :]))
    return cmds


def _subcommand_and_flags(tokens: list[str]) -> tuple[list[str], list[str]]:
    sub, flags = [], []
    for tok in tokens[1:]:
        if tok.startswith("--"):
            flags.append(tok.split("=", 1)[0])
        elif not flags and re.fullmatch(r"[a-z][a-z-]*", tok):
            sub.append(tok)
    return sub, flags


def _options(sub: tuple[str, ...]) -> set[str] | None:
    """The options (long and short, with their --no- halves) of ``uavedge SUB...``, read from the CLI's own
    command tree (the click group typer builds, with typer's own click; no help is rendered, no process started),
    or None if there is no such command."""
    import typer.main

    from experiments.cli import app

    cmd = typer.main.get_command(app)
    for name in sub:
        group = cmd if isinstance(cmd, typer.core.TyperGroup) else None
        found = group.get_command(typer.Context(group), name) if group is not None else None
        if found is None:
            return None
        cmd = found
    return {o for p in cmd.params for o in (*p.opts, *p.secondary_opts)}


def test_the_wrappers_run_the_expected_commands():
    subs = {tuple(_subcommand_and_flags(c)[0]) for c in _compose_invocations()}
    assert subs == {
        ("keygen",),
        ("edge", "serve"),
        ("uav", "fly"),
        ("netem", "apply"),
        ("netem", "relay"),
        ("scenario", "summarize"),
    }


@pytest.mark.parametrize("tokens", _compose_invocations(), ids=lambda t: " ".join(t[:3]))
def test_every_command_exists_with_its_flags(tokens):
    sub, flags = _subcommand_and_flags(tokens)
    opts = _options(tuple(sub))
    assert opts is not None, f"`uavedge {' '.join(sub)}` does not exist in the CLI"
    for flag in flags:
        assert flag in opts, f"`uavedge {' '.join(sub)}` has no {flag} option"


# ------------------------------------------------------------------------------------------------
# the helpers themselves
# ------------------------------------------------------------------------------------------------


def _fake_tc(tmp_path: Path, stderr: str, rc: int) -> dict:
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    tc = bin_dir / "tc"
    tc.write_text(f"#!/bin/sh\necho {shlex.quote(stderr)} >&2\nexit {rc}\n")
    tc.chmod(0o755)
    env = {
        **os.environ,
        "PATH": f"{bin_dir}:{os.environ['PATH']}",
        "SHARED": str(tmp_path / "shared"),
        "RUNS_DIR": str(tmp_path / "runs"),
        "PROFILE": "nominal",
    }
    env.pop("RUN", None)
    return env


def test_tc_sidecar_without_sch_netem_names_the_relay_mode(tmp_path):
    env = _fake_tc(tmp_path, "Error: Specified qdisc kind is unknown.", 2)
    res = subprocess.run(
        ["bash", str(DOCKER / "netem-sidecar.sh"), "uplink"], env=env, capture_output=True, text=True, timeout=30
    )
    assert res.returncode == 3
    assert "sch_netem" in res.stderr and "relay mode" in res.stderr and "compose.relay.yml" in res.stderr
    # ... and leaves its exit code and message where `uavedge scenario summarize` reports them
    assert (tmp_path / "shared" / "exit" / "netem-uplink").read_text().strip() == "3"
    assert "relay mode" in (tmp_path / "runs" / "compose-nominal" / "netem-uplink.log").read_text()


def test_tc_sidecar_without_net_admin_says_so(tmp_path):
    env = _fake_tc(tmp_path, "RTNETLINK answers: Operation not permitted", 2)
    res = subprocess.run(
        ["bash", str(DOCKER / "netem-sidecar.sh"), "downlink"], env=env, capture_output=True, text=True, timeout=30
    )
    assert res.returncode == 4 and "NET_ADMIN" in res.stderr


async def _fake_edge(key: bytes, answer: bool):
    """A UDP endpoint on 127.0.0.1 that answers time_sync like the edge (or stays silent)."""
    loop = asyncio.get_running_loop()
    opener, sealer = wire.Opener(key, accept=wire.UAV_TO_EDGE), wire.Sealer(key, "edge")

    class Proto(asyncio.DatagramProtocol):
        def connection_made(self, transport):
            self.transport = transport

        def datagram_received(self, data, addr):
            try:
                msg = opener.open(data)
            except wire.Rejected:
                return
            if answer and msg.type == wire.TIME_SYNC:
                now = loop.time()
                body = {"t1": msg.body["t1"], "t2": now, "t3": now}
                self.transport.sendto(sealer.seal(wire.TIME_SYNC, body, ts=now, uav_id=msg.uav_id), addr)

    transport, _ = await loop.create_datagram_endpoint(Proto, local_addr=("127.0.0.1", 0))
    return transport


async def _probe(port: int, key_file: Path, timeout: float = 2.0) -> tuple[int, str]:
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        str(DOCKER / "healthcheck.py"),
        f"127.0.0.1:{port}",
        str(key_file),
        "--timeout",
        str(timeout),
        stderr=asyncio.subprocess.PIPE,
    )
    _, err = await asyncio.wait_for(proc.communicate(), 30)
    return proc.returncode, err.decode()


@pytest.mark.parametrize(
    "answer, key_matches, healthy", [(True, True, True), (False, True, False), (True, False, False)]
)
async def test_edge_healthcheck(tmp_path, answer, key_matches, healthy):
    key_file = write_key(tmp_path / "k.key")
    edge_key = bytes.fromhex(key_file.read_text().strip())
    if not key_matches:
        edge_key = bytes(32)
    transport = await _fake_edge(edge_key, answer)
    try:
        port = transport.get_extra_info("sockname")[1]
        rc, err = await _probe(port, key_file, timeout=2.0 if healthy else 0.5)
    finally:
        transport.close()
    assert (rc == 0) is healthy, err


def test_summarize_writes_the_summary(tmp_path):
    run = tmp_path / "run"
    exits = tmp_path / "exit"
    run.mkdir()
    exits.mkdir()
    rows = [
        {
            "t": round(0.02 * i, 3),
            "px": 0.0,
            "py": 0.0,
            "pz": 1.0,
            "ref_x": 0.0,
            "ref_y": 0.0,
            "ref_z": 1.0,
            "mode": "edge",
            "reason": "",
            "error_m": 0.0,
        }
        for i in range(200)
    ]
    (run / "telemetry.csv").write_text(format_telemetry(rows))
    (run / "uav.log").write_text('{"event": "stats", "service": "uav", "commands_rx": 5}\n')
    (run / "edge.log").write_text("starting\n")
    (exits / "uav").write_text("0\n")
    (exits / "edge").write_text("0\n")
    cmd = [
        sys.executable,
        "-m",
        "experiments",
        "scenario",
        "summarize",
        str(run),
        "--profile",
        "nominal",
        "--policy",
        "resilient",
        "--mission",
        "hover",
        "--duration",
        "3.9",
        "--seed",
        "1",
        "--exits",
        str(exits),
    ]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    s = json.loads((run / "summary.json").read_text())
    assert s["ok"] is True and s["switches"] == [] and s["counters"]["uav"]["commands_rx"] == 5
    assert s["exits"]["edge"]["code"] == 0 and s["runner"] == "docker compose"

    (exits / "edge").write_text("1\n")  # a failed service makes the run not ok
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    s = json.loads((run / "summary.json").read_text())
    assert res.returncode == 1 and s["ok"] is False and any("edge exited with code 1" in e for e in s["errors"])


@pytest.mark.parametrize("mode", MODES)
def test_compose_itself_accepts_each_mode(mode):
    """Where a compose is installed (no engine needed), it resolves each mode's file set."""
    import shutil

    if shutil.which("docker-compose"):
        cmd = ["docker-compose"]
    elif (
        shutil.which("docker")
        and subprocess.run(["docker", "compose", "version"], capture_output=True, timeout=30).returncode == 0
    ):
        cmd = ["docker", "compose"]
    else:
        pytest.skip("no docker compose / docker-compose installed")
    files = [a for f in MODES[mode] for a in ("-f", str(f))]
    res = subprocess.run([*cmd, *files, "config"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    resolved = yaml.safe_load(res.stdout)
    assert set(_active(resolved)) == set(_active(_config(*MODES[mode])))
