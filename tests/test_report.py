"""report.py: every plot is written from a synthetic run folder, and `uavedge report` regenerates them."""

from __future__ import annotations

import json

from test_summary import synth_rows
from typer.testing import CliRunner

from experiments.cli import app
from experiments.report import PLOTS, report_run
from experiments.summary import format_telemetry


def _run_dir(tmp_path, rows=None):
    run = tmp_path / "run"
    run.mkdir()
    (run / "telemetry.csv").write_text(format_telemetry(rows if rows is not None else synth_rows(duration=15.0)))
    (run / "summary.json").write_text(json.dumps({"profile": "paper-sinr", "policy": "resilient"}))
    return run


def test_report_writes_every_plot(tmp_path):
    run = _run_dir(tmp_path)
    paths = report_run(run)
    assert sorted(p.name for p in paths) == sorted(PLOTS)
    for p in paths:
        assert p.is_file() and p.stat().st_size > 1000
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_report_survives_unknown_columns(tmp_path):
    rows = synth_rows(duration=5.0, dips=())
    for r in rows:
        r.update(l_c=None, l_d=None, e=None, e_window=None, sinr_db=None, e_c=None, e_d=None)
    paths = report_run(_run_dir(tmp_path, rows))
    assert len(paths) == len(PLOTS)


def test_report_cli(tmp_path):
    run = _run_dir(tmp_path)
    res = CliRunner().invoke(app, ["report", str(run)])
    assert res.exit_code == 0, res.output
    assert all((run / "plots" / name).is_file() for name in PLOTS)
    res = CliRunner().invoke(app, ["report", str(tmp_path / "nope")])
    assert res.exit_code != 0
    assert "telemetry.csv" in res.output
