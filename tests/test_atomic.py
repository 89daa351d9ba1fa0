"""Atomic result files (uavedge/atomic.py; issue 20, finding 3): a reader or a crash sees the old file or the new one,
never a part; every result writer of the orchestration goes through the one helper."""

from __future__ import annotations

import ast
import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest

from experiments.summary import write_summary
from uavedge import atomic

ROOT = Path(__file__).resolve().parents[1]


def test_replace_file_writes_text_and_bytes_and_leaves_no_temporary_file(tmp_path):
    p = tmp_path / "out.json"
    atomic.write_json(p, {"a": 1})
    assert json.loads(p.read_text()) == {"a": 1} and p.read_text().endswith("\n")
    atomic.write_bytes(tmp_path / "b.bin", b"\x00\xff")
    assert (tmp_path / "b.bin").read_bytes() == b"\x00\xff"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["b.bin", "out.json"]


def test_a_failed_write_leaves_the_old_file_and_no_temporary_file(tmp_path):
    p = tmp_path / "summary.json"
    p.write_text('{"old": true}\n')
    with pytest.raises(RuntimeError), atomic.replace_file(p) as fh:
        fh.write('{"new": ')
        raise RuntimeError("the disk is full")
    assert p.read_text() == '{"old": true}\n' and [x.name for x in tmp_path.iterdir()] == ["summary.json"]
    with pytest.raises(TypeError):  # not serialisable: found before the file is touched
        atomic.write_json(p, {"x": object()})
    assert p.read_text() == '{"old": true}\n'


def test_permissions_are_kept_or_follow_the_umask(tmp_path):
    p = tmp_path / "kept"
    p.write_text("x")
    p.chmod(0o640)
    atomic.write_text(p, "y")
    assert stat.S_IMODE(p.stat().st_mode) == 0o640
    old = os.umask(0o027)
    try:
        atomic.write_text(tmp_path / "new", "z")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "new").stat().st_mode) == 0o640  # 0666 & ~027, not mkstemp's 0600


WRITER = """
import sys
from experiments.summary import write_summary
big = {"runs": [{"seed": i, "rmse_m": i * 1e-3, "note": "x" * 200} for i in range(4000)]}
print("ready", flush=True)
n = 0
while True:
    n += 1
    big["n"] = n
    write_summary(big, sys.argv[1])
"""


def test_a_summary_killed_mid_write_or_read_while_written_is_whole(tmp_path):
    """A process rewrites a 1 MB summary.json in a loop; this one reads it all along and then SIGKILLs the writer:
    every read, and the file left behind, is complete JSON. (On b8ae20a, ``write_text`` truncates first: readers
    see an empty or cut file.)"""
    p = tmp_path / "summary.json"
    write_summary({"n": 0}, p)
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(p)], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
        seen: set[int] = set()
        bad = []
        deadline = time.monotonic() + 20.0
        while len(seen) < 30 and time.monotonic() < deadline:
            text = p.read_text()
            try:
                seen.add(json.loads(text)["n"])
            except ValueError:
                bad.append(len(text))
        assert len(seen) >= 30, f"the writer wrote only {len(seen)} versions in 20 s"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    assert not bad, f"{len(bad)} reads saw a partial summary (lengths {bad[:5]})"
    last = json.loads(p.read_text())
    assert len(last["runs"]) == 4000
    leftovers = [x.name for x in tmp_path.iterdir() if x.name != "summary.json"]
    assert all(x.startswith(".summary.json.") and x.endswith(".tmp") for x in leftovers)  # at most the one killed


# ---------------------------------------------------------------------- every writer uses the helper
# (file, a piece of the call) of writes that are not results: streams that must be readable while they grow
STREAMS = {
    ("experiments/lab.py", '"telemetry.csv"'),  # the telemetry log
    ("experiments/children.py", "self.log_path"),  # a child process's stdout and stderr log
    ("experiments/runlog.py", "open(log.path"),  # a sweep's run log: a synced line a run, appended
}


def _writes(path: Path) -> list[tuple[int, str]]:
    """Calls that write a file other than through uavedge.atomic: write_text/write_bytes, savefig(path), json.dump,
    open(..., "w"/"a"/"x")."""
    tree = ast.parse(path.read_text())
    out = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        f = node.func
        name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""
        owner = f.value.id if isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name) else ""
        if name in ("write_text", "write_bytes"):
            hit = owner != "atomic"
        elif name == "dump":
            hit = owner == "json"
        elif name == "savefig":
            hit = not any(k.arg == "format" for k in node.keywords)  # a handle from atomic.replace_file
        elif name == "open":
            modes = [a.value for a in node.args if isinstance(a, ast.Constant) and isinstance(a.value, str)]
            modes += [k.value.value for k in node.keywords if k.arg == "mode" and isinstance(k.value, ast.Constant)]
            hit = any(set(m) & set("wax") for m in modes)
        else:
            hit = False
        if hit:
            out.append((node.lineno, ast.get_source_segment(path.read_text(), node) or name))
    return out


def test_every_result_writer_goes_through_the_atomic_helper():
    found = []
    for folder in ("experiments", "netem_profiles"):
        for py in sorted((ROOT / folder).glob("*.py")):
            rel = f"{folder}/{py.name}"
            for line, text in _writes(py):
                if not any(rel == f and piece in text for f, piece in STREAMS):
                    found.append(f"{rel}:{line}: {text}")
    assert not found, "writes that bypass uavedge.atomic:\n" + "\n".join(found)
