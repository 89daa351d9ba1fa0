"""End to end: the shipped scenarios, shortened, asserted on their summary.json.

One flies for real, through the real edge, relay and agent processes over loopback UDP
(:func:`experiments.runner.run_scenario`, the code of `uavedge scenario run`): what only real time shows, the
processes, the relay's loss and a switch through real sockets. The others are about control and switching, so
they fly the same configs in virtual time (:func:`experiments.lab.run_virtual`, `scenario run --virtual`) on the
same cores. A broken command line fails the real one (it is checked first, with the command's own error).
"""

from __future__ import annotations

import asyncio
import functools
import json
import subprocess
import sys

import pytest

from experiments.config import run_config
from experiments.runner import run_scenario

pytestmark = pytest.mark.slow


@functools.cache
def _broken_command() -> str | None:
    for cmd in (["edge", "serve"], ["netem", "relay"], ["uav", "fly"]):
        res = subprocess.run(
            [sys.executable, "-m", "experiments.cli", *cmd, "--help"], capture_output=True, text=True, timeout=120
        )
        if res.returncode != 0:
            return f"`uavedge {' '.join(cmd)} --help` exited {res.returncode}: {res.stderr.strip()[-500:]}"
    return None


@pytest.fixture()
def need_commands():
    broken = _broken_command()
    if broken:
        pytest.fail(broken)


async def _fly(tmp_path, profile, policy, duration):
    cfg = run_config(
        profile,
        policy=policy,
        mission="circle",
        duration_s=duration,
        seed=1,
        out_dir=tmp_path / f"{profile}-{policy}",
        plots=False,
    )
    summary = await asyncio.wait_for(run_scenario(cfg, progress=False), duration + 150)
    on_disk = json.loads((tmp_path / f"{profile}-{policy}" / "summary.json").read_text())
    assert on_disk["switches"] == summary["switches"]
    assert summary["ok"], summary["errors"]
    assert set(summary["counters"]) == {"edge", "relay", "uav"}
    return summary


def _virtual(tmp_path, profile, policy, duration):
    pytest.importorskip("casadi")
    from experiments.lab import run_virtual

    out = tmp_path / f"{profile}-{policy}"
    summary = run_virtual(run_config(profile, policy=policy, duration_s=duration, seed=1, out_dir=out, plots=False))
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["switches"] == summary["switches"] and on_disk["clock"] == "virtual"
    assert summary["ok"], summary["errors"]
    return summary


def test_nominal_no_switch_and_tight_tracking(tmp_path):
    s = _virtual(tmp_path, "nominal", "resilient", 15.0)
    assert s["switches"] == [], s["switches"]
    assert s["initial_mode"] == "edge"
    assert s["tracking"]["rmse_m"] is not None and s["tracking"]["rmse_m"] <= 0.05, s["tracking"]
    assert s["rows"] >= 15.0 * 20 * 0.9  # one row per control tick at 20 Hz


async def test_blackout_goes_onboard_fast_and_stays_bounded(tmp_path, need_commands):
    s = await _fly(tmp_path, "blackout", "resilient", 20.0)
    (loss,) = s["impairments"]
    assert loss["t_start"] == 10 and loss["delay_s"] is not None and loss["delay_s"] <= 0.2, loss
    assert s["switches"][0]["to"] == "onboard"
    assert any(sw["to"] == "edge" and sw["t"] >= 13.0 for sw in s["switches"]), s["switches"]
    assert s["tracking"]["max_error_m"] <= 0.5, s["tracking"]


def test_paper_sinr_switches_on_each_dip(tmp_path):
    s = _virtual(tmp_path, "paper-sinr", "resilient", 30.0)
    dips = s["impairments"]
    assert [d["t_start"] for d in dips] == [10, 24]
    for d in dips:
        assert d["delay_s"] is not None and d["delay_s"] <= 0.5, dips
    assert s["switches_to_onboard"] == 2 and s["switches_to_edge"] == 2, s["switches"]
    for d in dips:  # back to the edge after each dip ends, before the next one
        assert any(sw["to"] == "edge" and d["t_end"] <= sw["t"] <= d["t_end"] + 5 for sw in s["switches"]), s
