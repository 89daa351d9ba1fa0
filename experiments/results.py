"""A run's results folder, written the same way by every runner (the process runner, docker compose, the
virtual-time lab): ``summary.json`` with the target checks, and the plots.

Inputs: the telemetry CSV in the run folder, and each service's exit and stats line. For compose, those come
from files its wrappers leave (:func:`collect_service_logs`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from experiments.catalog import check_targets
from experiments.impairments import profile_impairments
from experiments.summary import Telemetry, last_stats, parse_telemetry, read_telemetry, summarize, write_summary
from netem_profiles.profile import Profile
from uavedge.missions import Mission


def write_run_summary(
    run_dir: Path,
    *,
    profile: Profile,
    profile_name: str,
    policy: str,
    mission: str,
    mission_obj: Mission | None,
    duration: float,
    seed: int | None,
    counters: dict[str, Any],
    exits: dict[str, Any],
    errors: list[str],
    extra: dict[str, Any] | None = None,
    plots: bool = True,
    telemetry: Telemetry | None = None,
    write: bool = True,
    impairments: list[dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """Summarise ``run_dir/telemetry.csv`` (or ``telemetry``, already in memory); ``ok`` when there are no errors,
    every service exited 0 (and was not killed) and the log has rows. Writes ``summary.json`` (and ``plots/``)
    unless ``write`` is False, and returns the summary. ``impairments``: windows beyond the profile's (an edge
    outage the run staged), measured like the profile's."""
    ok = not errors and all(e is not None and e["code"] == 0 and not e.get("killed") for e in exits.values())
    tel_path = run_dir / "telemetry.csv"
    if telemetry is not None:
        tel = telemetry
    else:
        tel = read_telemetry(tel_path) if tel_path.is_file() else parse_telemetry("")
    if not len(tel):
        errors.append("no telemetry rows")
        ok = False
    summary = summarize(
        tel,
        profile=profile_name,
        policy=policy,
        mission=mission_obj,
        mission_name=mission,
        duration_s=duration,
        seed=seed,
        impairments=sorted(
            profile_impairments(profile, duration) + list(impairments or []), key=lambda w: w["t_start"]
        ),
        counters=counters,
        exits=exits,
        ok=ok,
        errors=errors,
    )
    summary["run_dir"] = str(run_dir)
    summary.update(extra or {})
    summary["checks"] = [c.as_dict() for c in check_targets(summary)]
    if write and plots and len(tel):
        try:
            from experiments.report import make_plots

            make_plots(tel, run_dir / "plots", summary)
        except Exception as exc:  # a plot failure must not lose the summary
            summary["errors"].append(f"plots: {type(exc).__name__}: {exc}")
    if write:
        write_summary(summary, run_dir / "summary.json")
    return summary


def collect_service_logs(
    run_dir: Path, exits_dir: Path | None, services: tuple[str, ...]
) -> tuple[dict[str, Any], dict[str, Any], list[str]]:
    """(exits, counters, errors) of the services that left ``run_dir/NAME.log`` (their stderr, whose last
    ``{"event": "stats"}`` line is the counters) or ``exits_dir/NAME`` (their exit code)."""
    exits: dict[str, Any] = {}
    counters: dict[str, Any] = {}
    errors: list[str] = []
    for name in services:
        log = run_dir / f"{name}.log"
        code_file = exits_dir / name if exits_dir else None
        if not log.is_file() and not (code_file and code_file.is_file()):
            continue
        text = log.read_text(errors="replace") if log.is_file() else ""
        stats = last_stats(text)
        if stats is not None:
            counters[name] = stats
        code = None
        if code_file and code_file.is_file():
            try:
                code = int(code_file.read_text().strip())
            except ValueError:
                code = None
        exits[name] = {"code": code, "killed": False}
        if code is None:
            errors.append(f"{name} did not report an exit code (still running?)")
        elif code != 0:
            tail = " | ".join(text.strip().splitlines()[-3:])
            errors.append(f"{name} exited with code {code}: {tail}")
    return exits, counters, errors
