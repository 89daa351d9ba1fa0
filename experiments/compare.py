"""Policy comparison: every (profile, policy, seed) run one after another, then a Markdown and a CSV table.

Columns: max and RMS tracking error (after the lead-in), time onboard, switches, the delay from each
impairment onset (SINR below s_th, or a degrading link phase; see :func:`experiments.catalog.profile_impairments`)
to the switch to onboard, and whether the run met the issue's targets (:func:`experiments.catalog.check_targets`).
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from experiments.summary import stalls_text
from uavedge import atomic

COLUMNS = (
    "profile",
    "policy",
    "seed",
    "ok",
    "duration_s",
    "max_error_m",
    "rmse_m",
    "p95_error_m",
    "time_onboard_s",
    "switches_to_onboard",
    "switches_to_edge",
    "onset_delay_s",
    "onset_delays_s",
    "l_d_p99_ms",
    "targets",
    "run_dir",
)


def _targets_cell(checks: list[dict[str, Any]], missed: list[str]) -> str:
    """The targets cell: "all met" only where a target applies. A run whose one check is its processes' clean
    exit (``ok``, as a baseline's is) has no target, "-", unless that exit failed."""
    if missed:
        return "missed: " + "; ".join(missed)
    if any(c["name"] != "ok" for c in checks):
        return "all met"
    return "-" if checks else ""


def row_from_summary(s: dict[str, Any]) -> dict[str, Any]:
    tr = s.get("tracking", {})
    delays = [d.get("delay_s") for d in s.get("impairments", [])]
    checks = s.get("checks", [])
    missed = [c["name"] for c in checks if not c["passed"]]
    return {
        "profile": s.get("profile"),
        "policy": s.get("policy"),
        "seed": s.get("seed"),
        "ok": bool(s.get("ok")),
        "duration_s": s.get("duration_s"),
        "max_error_m": tr.get("max_error_m"),
        "rmse_m": tr.get("rmse_m"),
        "p95_error_m": tr.get("p95_error_m"),
        "time_onboard_s": s.get("time_onboard_s"),
        "switches_to_onboard": s.get("switches_to_onboard"),
        "switches_to_edge": s.get("switches_to_edge"),
        "onset_delay_s": delays[0] if delays else None,
        "onset_delays_s": ";".join("never" if d is None else f"{d:.2f}" for d in delays),
        "l_d_p99_ms": s.get("latency", {}).get("l_d_p99_ms"),
        "targets": _targets_cell(checks, missed),
        "run_dir": s.get("run_dir", ""),
        "checks": checks,
        "loop": s.get("loop") or {},
    }


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return "" if not math.isfinite(v) else f"{v:.3f}"
    return str(v)


def to_csv(rows: Iterable[dict[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n", extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in COLUMNS})
    return buf.getvalue()


MD_COLUMNS = (
    ("profile", "profile"),
    ("policy", "policy"),
    ("seed", "seed"),
    ("ok", "ok"),
    ("max_error_m", "max err (m)"),
    ("rmse_m", "RMS err (m)"),
    ("time_onboard_s", "onboard (s)"),
    ("switches_to_onboard", "to onboard"),
    ("switches_to_edge", "to edge"),
    ("onset_delays_s", "onset -> switch (s)"),
    ("targets", "targets"),
)


def ratios(rows: list[dict[str, Any]], baseline: str = "edge-only") -> list[str]:
    """Per profile: the baseline policy's mean max error divided by each other policy's."""
    out = []
    for prof in sorted({r["profile"] for r in rows}):

        def mean_max(policy: str, prof: str = prof) -> float | None:
            v = [
                r["max_error_m"]
                for r in rows
                if r["profile"] == prof and r["policy"] == policy and r["max_error_m"] is not None
            ]
            return sum(v) / len(v) if v else None

        base = mean_max(baseline)
        if base is None:
            continue
        for pol in sorted({r["policy"] for r in rows if r["profile"] == prof} - {baseline}):
            other = mean_max(pol)
            if other:
                out.append(
                    f"{prof}: max error {baseline} {base:.3f} m / {pol} {other:.3f} m = "
                    f"{base / other:.2f} (target for resilient: >= 2)"
                )
    return out


def to_markdown(rows: list[dict[str, Any]]) -> str:
    lines = ["| " + " | ".join(h for _, h in MD_COLUMNS) + " |", "|" + "|".join("---" for _ in MD_COLUMNS) + "|"]
    for r in rows:
        lines.append("| " + " | ".join(_fmt(r.get(k)).replace("|", "/") for k, _ in MD_COLUMNS) + " |")
    extra = ratios(rows)
    if extra:
        lines += ["", *("- " + e for e in extra)]
    missed = [
        f"- {r['profile']} / {r['policy']} / seed {r['seed']}: {c['name']}: {c['detail']}"
        for r in rows
        for c in r.get("checks") or []
        if not c["passed"]
    ]
    if missed:
        lines += ["", "Targets missed:", "", *missed]
    stalled = [
        f"- {r['profile']} / {r['policy']} / seed {r['seed']}: {stalls_text(r['loop'])}"
        for r in rows
        if (r.get("loop") or {}).get("stalls")
    ]
    if stalled:
        lines += [
            "",
            "The agent's control loop stalled (its process was stopped: a loaded or paused host, not the link; "
            "these runs measured the machine, rerun them on a quiet one):",
            "",
            *stalled,
        ]
    return "\n".join(lines) + "\n"


def write_tables(rows: list[dict[str, Any]], out_dir: str | Path, stem: str = "compare") -> tuple[Path, Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    md, cs = out / f"{stem}.md", out / f"{stem}.csv"
    atomic.write_text(md, "# Policy comparison\n\n" + to_markdown(rows))
    atomic.write_text(cs, to_csv(rows))
    return md, cs


def combinations(
    profiles: list[str], policies: list[str], scenarios: tuple[str, ...] | list[str] = ()
) -> list[tuple[str, str]]:
    """(profile, policy) pairs: each named scenario's profile with its policies, then profiles x policies."""
    from experiments.catalog import SCENARIOS

    out: list[tuple[str, str]] = []
    for name in scenarios:
        sc = SCENARIOS[name]
        out += [(sc.profile, pol) for pol in sc.policies]
    out += [(prof, pol) for prof in profiles for pol in policies]
    return list(dict.fromkeys(out))  # first occurrence of each, in order


def run_compare(
    combos: list[tuple[str, str]],
    seeds: int,
    out_dir: str | Path,
    *,
    progress: bool = True,
    on_result: Callable[[dict[str, Any]], None] | None = None,
    **flags: Any,
) -> list[dict[str, Any]]:
    """Run every (profile, policy) for seeds 1..N one after another, rewriting the tables after each run."""
    from experiments.config import run_config
    from experiments.runner import run_sync

    out = Path(out_dir)
    rows: list[dict[str, Any]] = []
    for prof, pol in combos:
        for seed in range(1, seeds + 1):
            run_dir = out / f"{Path(prof).stem}-{pol}-s{seed}"
            cfg = run_config(prof, policy=pol, seed=seed, out_dir=run_dir, **flags)
            summary = run_sync(cfg, progress=progress)
            rows.append(row_from_summary(summary))
            write_tables(rows, out)
            if on_result is not None:
                on_result(summary)
            if summary.get("interrupted"):
                return rows
    return rows
