"""scripts/fuzz runs the coverage-guided fuzzer and reports what it tried (a 2 s run; the documented one is 60 s)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _fuzz(*args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "UAVEDGE_NO_SETUP": "1", "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}"}
    return subprocess.run(
        [str(ROOT / "scripts" / "fuzz"), *args], capture_output=True, text=True, timeout=120, env=env, cwd=ROOT
    )


def test_fuzz_reports_executions_and_no_crash():
    pytest.importorskip("atheris")
    r = _fuzz("--seconds", "2", "--json")
    assert r.returncode == 0, r.stdout + r.stderr
    report = json.loads(r.stdout.strip().splitlines()[-1])
    assert report["target"] == "wire" and report["crashes"] == 0 and report["executions"] > 100


def test_fuzz_rejects_a_bad_duration():
    r = _fuzz("--seconds", "soon")
    assert r.returncode == 2 and "--seconds" in r.stderr
