"""How far the virtual-time lab can be trusted: the same seeds flown for real (three processes over loopback UDP,
real time) and in virtual time, side by side, with the difference of the medians per metric.

Fidelity bounds (the lab is trusted for a metric when its median is within them of the real one): onset to
switch within 60 ms, RMSE and max error within 15 %.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from experiments.solve_time import DEFAULT_SOLVE_S
from experiments.sweep import LABELS, METRICS, metrics_of
from uavedge import atomic

ABS_BOUND_S = {"onset_to_switch_s": 0.060}
REL_BOUND = {"rmse_m": 0.15, "max_error_m": 0.15}


def _median(vals: list[float | None]) -> float | None:
    xs = [float(v) for v in vals if v is not None and math.isfinite(float(v))]
    return float(np.median(xs)) if xs else None


def compare(real: list[dict[str, Any]], virtual: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per metric: the medians, their difference, and the verdict against the fidelity bounds."""
    out = []
    for name in METRICS:
        r = _median([m[name] for m in real])
        v = _median([m[name] for m in virtual])
        diff = None if r is None or v is None else v - r
        rel = None if diff is None or not r else diff / abs(r)
        row: dict[str, Any] = {"metric": name, "real_median": r, "virtual_median": v, "diff": diff, "rel_diff": rel}
        if name in ABS_BOUND_S:
            row["bound"] = f"within {1e3 * ABS_BOUND_S[name]:.0f} ms"
            row["within"] = diff is not None and abs(diff) <= ABS_BOUND_S[name]
        elif name in REL_BOUND:
            row["bound"] = f"within {100 * REL_BOUND[name]:.0f} %"
            row["within"] = rel is not None and abs(rel) <= REL_BOUND[name]
        out.append(row)
    return out


def run_crosscheck(
    profile: str,
    policy: str,
    seeds: int,
    out_dir: Path,
    *,
    mission: str = "circle",
    duration_s: float | None = None,
    plant: str = "realistic",
    solve_time: float | str = DEFAULT_SOLVE_S,
    progress: bool = True,
    on_run: Callable[[str, int, dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """K real runs then K virtual runs of seeds 1..K (each into ``out_dir/{real,virtual}-sN``)."""
    from experiments.config import run_config
    from experiments.lab import run_virtual
    from experiments.runner import run_sync

    real, virtual = [], []
    for seed in range(1, seeds + 1):
        cfg = run_config(
            profile, policy=policy, mission=mission, duration_s=duration_s, seed=seed, plant=plant, plots=False
        )
        s = run_sync(cfg.replace(out_dir=out_dir / f"real-s{seed}"), progress=progress)
        real.append({"seed": seed, "ok": s["ok"], **metrics_of(s)})
        if on_run is not None:
            on_run("real", seed, s)
        v = run_virtual(cfg.replace(out_dir=out_dir / f"virtual-s{seed}", solve_time=solve_time))
        virtual.append({"seed": seed, "ok": v["ok"], **metrics_of(v)})
        if on_run is not None:
            on_run("virtual", seed, v)
    result = {
        "profile": profile,
        "policy": policy,
        "mission": mission,
        "seeds": seeds,
        "real": real,
        "virtual": virtual,
        "metrics": compare(real, virtual),
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic.write_json(out_dir / "crosscheck.json", result, indent=1)
    atomic.write_text(out_dir / "crosscheck.md", to_markdown(result))
    return result


def _f(v: float | None, name: str) -> str:
    if v is None:
        return "-"
    return f"{v:.3f}" if name not in ("switches_to_onboard", "switches_to_edge", "flaps") else f"{v:g}"


def to_markdown(result: dict[str, Any]) -> str:
    lines = [
        f"# Crosscheck: {result['profile']} / {result['policy']} / {result['mission']}, seeds 1-{result['seeds']}",
        "",
        "| metric | real (median) | virtual (median) | virtual - real | relative | bound | within |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in result["metrics"]:
        rel = "" if r["rel_diff"] is None else f"{100 * r['rel_diff']:+.1f} %"
        within = "" if "within" not in r else ("yes" if r["within"] else "NO")
        lines.append(
            f"| {LABELS[r['metric']]} | {_f(r['real_median'], r['metric'])} | "
            f"{_f(r['virtual_median'], r['metric'])} | {_f(r['diff'], r['metric'])} | {rel} | "
            f"{r.get('bound', '')} | {within} |"
        )
    return "\n".join(lines) + "\n"
