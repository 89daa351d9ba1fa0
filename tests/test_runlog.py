"""A sweep's run log (experiments/runlog.py): each run written as it ends, a stopped sweep resumed or extended
flying only what is missing, and the same tables as a sweep flown whole; other code's log refused."""

import json
import re

import pytest
from typer.testing import CliRunner

from experiments.cli import app
from experiments.runlog import LOG_NAME, RunLog, RunLogError, fingerprint, run_key
from experiments.sweep import run_sweep, specs_for


def _specs(seeds):
    return specs_for(["nominal"], ["onboard-only"], ["hover"], seeds, duration_s=2.0)


def _rows(result):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in result["runs"]]


def test_a_resumed_sweep_flies_only_the_missing_runs_and_gives_the_whole_sweeps_tables(tmp_path):
    pytest.importorskip("casadi")
    first = run_sweep(_specs(2), log=RunLog.open(tmp_path, resume=False))
    assert first["resumed"] == 0 and len(first["runs"]) == 2
    lines = (tmp_path / LOG_NAME).read_text().splitlines()
    assert len(lines) == 3 and json.loads(lines[0])["runlog"] == 1  # the header, then one line per run

    flown = []
    log = RunLog.open(tmp_path, resume=True)
    assert len(log.done) == 2
    more = run_sweep(_specs(3), log=log, on_run=lambda r, done, total: flown.append((r["seed"], done, total)))
    assert flown == [(3, 1, 1)] and more["resumed"] == 2  # seeds 1 and 2 from the log, seed 3 flown
    whole = run_sweep(_specs(3))
    assert _rows(more) == _rows(whole) and more["groups"] == whole["groups"]
    assert all(json.loads(json.dumps(r)) == r for r in whole["runs"])  # a flown row is as its logged one
    assert len((tmp_path / LOG_NAME).read_text().splitlines()) == 4


def test_a_log_of_other_code_or_not_a_log_is_refused(tmp_path):
    (tmp_path / LOG_NAME).write_text(json.dumps({"runlog": 1, "code": "0123456789abcdef"}) + "\n")
    with pytest.raises(RunLogError, match="other code"):
        RunLog.open(tmp_path, resume=True, code="fedcba9876543210")
    (tmp_path / LOG_NAME).write_text("profile,policy\n")
    with pytest.raises(RunLogError, match="not a sweep's run log"):
        RunLog.open(tmp_path, resume=True, code="fedcba9876543210")
    RunLog.open(tmp_path, resume=False, code="fedcba9876543210").close()  # without --resume: a new log
    assert json.loads((tmp_path / LOG_NAME).read_text())["code"] == "fedcba9876543210"


def test_a_second_sweep_on_the_same_folder_is_refused_while_the_first_writes(tmp_path):
    first = RunLog.open(tmp_path, resume=False, code="c0de")
    with pytest.raises(RunLogError, match="another sweep"):
        RunLog.open(tmp_path, resume=True, code="c0de")
    with pytest.raises(RunLogError, match="another sweep"):
        RunLog.open(tmp_path, resume=False, code="c0de")  # nor is the log it writes emptied
    first.add("k", {"seed": 1, "error": None})
    first.close()
    assert set(RunLog.open(tmp_path, resume=True, code="c0de").done) == {"k"}


def test_a_torn_last_line_is_skipped_and_a_failed_run_flown_again(tmp_path):
    a, b, c = (run_key(s) for s in _specs(3))
    log = RunLog.open(tmp_path, resume=False, code="c0de")
    log.add(a, {"seed": 1, "error": None})
    log.add(b, {"seed": 2, "error": "RuntimeError: the machine"})
    log.close()
    with open(tmp_path / LOG_NAME, "a") as fh:
        fh.write('{"key": "' + c[:40])  # killed mid-write
    log = RunLog.open(tmp_path, resume=True, code="c0de")
    assert set(log.done) == {a} and log.torn == 1  # the failed run is not held: it flies again
    log.add(c, {"seed": 3, "error": None})
    log.close()
    again = RunLog.open(tmp_path, resume=True, code="c0de")
    assert set(again.done) == {a, c} and again.torn == 1  # the new run on a line of its own


def test_the_fingerprint_follows_the_sources_and_not_the_caches(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "__pycache__").mkdir(parents=True)
    (pkg / "m.py").write_text("X = 1\n")
    (pkg / "p.toml").write_text("a = 1\n")
    base = fingerprint({"pkg": pkg})
    (pkg / "__pycache__" / "m.cpython-311.pyc").write_bytes(b"\0")
    (pkg / "notes.txt").write_text("not a source\n")
    assert fingerprint({"pkg": pkg}) == base
    (pkg / "p.toml").write_text("a = 2\n")
    assert fingerprint({"pkg": pkg}) != base


def test_resume_needs_out_and_refuses_other_codes_log_by_name(tmp_path):
    args = ["scenario", "sweep", "--profile", "nominal", "--policy", "onboard-only", "--seeds", "1", "--quiet"]
    r = CliRunner().invoke(app, [*args, "--resume"])
    assert r.exit_code == 2 and "--resume" in r.stderr and "--out" in r.stderr
    (tmp_path / LOG_NAME).write_text(json.dumps({"runlog": 1, "code": "0"}) + "\n")
    r = CliRunner().invoke(app, [*args, "--resume", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "--resume" in r.stderr and "other code" in r.stderr


@pytest.mark.slow
def test_a_sweep_stopped_by_sigterm_keeps_its_runs_and_resume_flies_the_rest(tmp_path):
    pytest.importorskip("casadi")
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    uavedge = str(Path(sys.executable).with_name("uavedge"))
    args = [uavedge, "scenario", "sweep", "--profile", "nominal", "--policy", "onboard-only", "--mission", "hover"]
    args += ["--seeds", "12", "--duration", "3", "--jobs", "1", "--out", str(tmp_path), "--quiet", "--no-plots"]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = tmp_path / LOG_NAME
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and (not log.exists() or len(log.read_text().splitlines()) < 3):
        time.sleep(0.1)  # two runs logged
    os.kill(proc.pid, signal.SIGTERM)
    out, err = proc.communicate(timeout=60)
    kept = sum(1 for line in log.read_text().splitlines()[1:] if line.endswith("}"))  # whole lines
    said = re.search(r"stopped: (\d+) runs kept", out)
    assert proc.returncode == 130 and said, (out, err[-2000:])
    # (a SIGTERM between a run's synced line and its count leaves the line one more than the message says)
    assert int(said[1]) in (kept, kept - 1) and 2 <= kept < 12 and not (tmp_path / "sweep.json").exists()
    r = subprocess.run([*args, "--resume"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    result = json.loads((tmp_path / "sweep.json").read_text())
    assert result["resumed"] == kept and sorted(x["seed"] for x in result["runs"]) == list(range(1, 13))


@pytest.mark.slow
@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
def test_a_signal_to_the_whole_process_group_stops_a_pooled_sweep_without_worker_tracebacks(tmp_path, sig):
    """Ctrl-C in a terminal (SIGINT) and a service manager's stop (SIGTERM) reach the pool's workers too: the sweep
    stops as with a signal to it alone, and no worker prints a KeyboardInterrupt traceback of its own."""
    pytest.importorskip("casadi")
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    uavedge = str(Path(sys.executable).with_name("uavedge"))
    args = [uavedge, "scenario", "sweep", "--profile", "nominal", "--policy", "onboard-only", "--mission", "hover"]
    args += ["--seeds", "40", "--duration", "3", "--jobs", "2", "--out", str(tmp_path), "--quiet", "--no-plots"]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    log = tmp_path / LOG_NAME
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and (not log.exists() or len(log.read_text().splitlines()) < 3):
        time.sleep(0.1)  # two runs logged: both workers are up
    os.killpg(proc.pid, getattr(signal, sig))
    # No event marks the window from outside: it is the pool's shutdown, before the sweep prints "stopped" (a
    # second signal sent after that line passed on the old code, which hung when it came 0.3 s after the first)
    time.sleep(0.3)
    os.kill(proc.pid, getattr(signal, sig))  # impatient: a second signal while it stops
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "runs kept" in out, (out, err[-2000:])
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err[-3000:]
