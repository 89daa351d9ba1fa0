"""Write ``summary.json`` for a compose run, as the scenario runner does for a loopback run.

    python3 /opt/uavedge/docker/summarize.py RUN_DIR --profile P --policy X --mission M --duration S
                                             [--seed N] [--exits DIR] [--interrupted]

Inputs left by the services' wrappers: ``RUN_DIR/telemetry.csv`` (the agent's log), ``RUN_DIR/NAME.log``
(each service's stderr, whose last ``{"event": "stats"}`` line is quoted under ``counters``) and
``DIR/NAME`` (each service's exit code). The tracking/switch metrics and the experiment targets are the
scenario runner's own (:func:`uavedge.summary.summarize`, :func:`uavedge.scenario.check_targets`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from uavedge.scenario import check_targets, load_profile, profile_impairments
from uavedge.summary import last_stats, parse_telemetry, read_telemetry, summarize, write_summary

SERVICES = ("edge", "relay", "netem-uplink", "netem-downlink", "uav")


def collect(run_dir: Path, exits_dir: Path | None) -> tuple[dict, dict, list[str]]:
    """(exits, counters, errors) of the services that ran."""
    exits: dict = {}
    counters: dict = {}
    errors: list[str] = []
    for name in SERVICES:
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--profile", required=True)
    ap.add_argument("--policy", required=True)
    ap.add_argument("--mission", default="circle")
    ap.add_argument("--duration", type=float, required=True)
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--exits", type=Path, default=None, help="folder of NAME files holding exit codes")
    ap.add_argument("--interrupted", action="store_true", help="the flight was stopped before --duration")
    args = ap.parse_args(argv)

    exits, counters, errors = collect(args.run_dir, args.exits)
    ok = not errors and all(e["code"] == 0 for e in exits.values())
    tel_path = args.run_dir / "telemetry.csv"
    tel = read_telemetry(tel_path) if tel_path.is_file() else parse_telemetry("")
    if not len(tel):
        errors.append("no telemetry rows")
        ok = False
    profile = load_profile(args.profile)
    summary = summarize(
        tel,
        profile=args.profile,
        policy=args.policy,
        mission=args.mission,
        duration_s=args.duration,
        seed=args.seed,
        impairments=profile_impairments(profile, args.duration),
        counters=counters,
        exits=exits,
        ok=ok,
        errors=errors,
    )
    summary["run_dir"] = str(args.run_dir)
    summary["runner"] = "docker compose"
    summary["interrupted"] = args.interrupted
    summary["checks"] = [c.as_dict() for c in check_targets(summary)]
    write_summary(summary, args.run_dir / "summary.json")
    failed = [c["name"] for c in summary["checks"] if not c["passed"]]
    print(
        f"summary: {args.run_dir / 'summary.json'}: ok={summary['ok']}, "
        f"rmse {summary['tracking'].get('rmse_m')} m, {len(summary['switches'])} switches"
        + (f"; failed checks: {', '.join(failed)}" if failed else "; all checks passed"),
        file=sys.stderr,
    )
    return 0 if summary["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
