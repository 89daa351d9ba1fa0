"""How far the virtual-time lab can be trusted: the same seeds flown for real (three processes over loopback UDP,
real time) and in virtual time, side by side, with the difference of the medians per metric.

Fidelity bounds (the lab is trusted for a metric when its median is within them of the real one): onset to
switch within 60 ms, RMSE and max error within 15 %, the growth of the lag behind the reference within 10 ms.
The lag's growth (the lag over the flight's last window minus over its first, from each run's telemetry,
:func:`experiments.summary.lag_metrics`) has a bound of its own in real time too: the real runs' median may not
grow by more than 10 ms, or their commands land later and later behind the times they were solved for (issue 23).
It is the median because one run's lag is only known to +-10 ms (figure8) or +-25 ms (obstacles, slower): the
gusts move the flight along its path as a lag would. A real run and a virtual one of the same seed see the same
gusts, so their difference, seed by seed (``paired_max_abs``), is the sharper test of a drift of real time's own.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from experiments.solve_time import DEFAULT_SOLVE_S
from experiments.summary import stalls_text
from experiments.sweep import LABELS, METRICS, metrics_of
from uavedge import atomic

ABS_BOUND = {"onset_to_switch_s": (0.060, "60 ms"), "lag_growth_ms": (10.0, "10 ms")}  # |virtual - real|
REL_BOUND = {"rmse_m": 0.15, "max_error_m": 0.15}
LAG_GROWTH_BOUND_MS = 10.0  # the real runs' median |lag at the end - lag at the start|
LAG_METRICS = ("lag_start_ms", "lag_end_ms", "lag_growth_ms")
CROSS_METRICS = (*METRICS, "lag_growth_ms")
LAG_LABELS = {"lag_start_ms": "lag at start (ms)", "lag_end_ms": "lag at end (ms)", "lag_growth_ms": "lag growth (ms)"}


def run_metrics(summary: dict[str, Any]) -> dict[str, Any]:
    """One run's metrics for the crosscheck: the sweep's, and the lag behind the reference (the summary's)."""
    tr = summary.get("tracking", {})
    return {**metrics_of(summary), **{name: tr.get(name) for name in LAG_METRICS}}


def _label(name: str) -> str:
    return LAG_LABELS.get(name) or LABELS[name]


def _median(vals: list[float | None]) -> float | None:
    xs = [float(v) for v in vals if v is not None and math.isfinite(float(v))]
    return float(np.median(xs)) if xs else None


def compare(real: list[dict[str, Any]], virtual: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per metric: the medians, their difference, and the verdict against the fidelity bounds; for the
    lag's growth also whether the real runs' median keeps within its own bound, the largest of the real runs'
    and the largest difference real - virtual of one seed."""
    out = []
    for name in CROSS_METRICS:
        r = _median([m[name] for m in real])
        v = _median([m[name] for m in virtual])
        diff = None if r is None or v is None else v - r
        rel = None if diff is None or not r else diff / abs(r)
        row: dict[str, Any] = {"metric": name, "real_median": r, "virtual_median": v, "diff": diff, "rel_diff": rel}
        if r is None and v is None:
            pass  # neither side has the metric (a flight without an impairment has no onset): nothing to judge
        elif name in ABS_BOUND:
            bound, text = ABS_BOUND[name]
            row["bound"] = f"within {text}"
            row["within"] = diff is not None and abs(diff) <= bound
        elif name in REL_BOUND:
            row["bound"] = f"within {100 * REL_BOUND[name]:.0f} %"
            row["within"] = rel is not None and abs(rel) <= REL_BOUND[name]
        if name == "lag_growth_ms":
            growths = [abs(float(m[name])) for m in real if m.get(name) is not None]
            by_seed = {m["seed"]: m[name] for m in virtual if m.get(name) is not None}
            paired = [
                abs(m[name] - by_seed[m["seed"]]) for m in real if m.get(name) is not None and m["seed"] in by_seed
            ]
            row["real_max_abs"] = max(growths) if growths else None
            row["paired_max_abs"] = max(paired) if paired else None
            row["real_bound"] = f"real median within {LAG_GROWTH_BOUND_MS:g} ms"
            row["real_within"] = r is not None and abs(r) <= LAG_GROWTH_BOUND_MS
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
        real.append({"seed": seed, "ok": s["ok"], **run_metrics(s), "loop": s.get("loop") or {}})
        if on_run is not None:
            on_run("real", seed, s)
        v = run_virtual(cfg.replace(out_dir=out_dir / f"virtual-s{seed}", solve_time=solve_time))
        virtual.append({"seed": seed, "ok": v["ok"], **run_metrics(v)})
        if on_run is not None:
            on_run("virtual", seed, v)
    result = {
        "profile": profile,
        "policy": policy,
        "mission": mission,
        "seeds": seeds,
        "solve_time": solve_time,  # the virtual runs'; they charge the real-time stack's costs too (lab.HOP_S, ...)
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
    if name in LAG_METRICS:
        return f"{v:+.1f}"
    return f"{v:.3f}" if name not in ("switches_to_onboard", "switches_to_edge", "flaps") else f"{v:g}"


def to_markdown(result: dict[str, Any]) -> str:
    lines = [
        f"# Crosscheck: {result['profile']} / {result['policy']} / {result['mission']}, seeds 1-{result['seeds']}",
        "",
        "| mission | metric | real (median) | virtual (median) | virtual - real | relative | bound | within |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in result["metrics"]:
        rel = "" if r["rel_diff"] is None or r["metric"] in LAG_METRICS else f"{100 * r['rel_diff']:+.1f} %"
        within = "" if "within" not in r else ("yes" if r["within"] else "NO")
        lines.append(
            f"| {result['mission']} | {_label(r['metric'])} | {_f(r['real_median'], r['metric'])} | "
            f"{_f(r['virtual_median'], r['metric'])} | {_f(r['diff'], r['metric'])} | {rel} | "
            f"{r.get('bound', '')} | {within} |"
        )
    lines += [
        "",
        "Per seed (real / virtual):",
        "",
        "| seed | RMSE (m) | lag at start (ms) | lag at end (ms) | lag growth (ms) |",
    ]
    lines.append("|---|---|---|---|---|")
    for r, v in zip(result["real"], result["virtual"], strict=False):
        cells = [f"{_f(r.get(n), n)} / {_f(v.get(n), n)}" for n in ("rmse_m", *LAG_METRICS)]
        lines.append(f"| {r['seed']} | " + " | ".join(cells) + " |")
    stalled = [r for r in result["real"] if (r.get("loop") or {}).get("stalls")]
    if stalled:  # the real run's figures are the host's there (experiments.summary.loop_metrics), not the link's
        lines += [
            "",
            "The real runs' control loop stalled (the agent's process was stopped: a loaded or paused host; their "
            "figures measure the machine, not the lab's fidelity: rerun them on a quiet one):",
            "",
        ]
        lines += [f"- seed {r['seed']}: {stalls_text(r['loop'])}" for r in stalled]
    lag = next((r for r in result["metrics"] if r["metric"] == "lag_growth_ms"), None)
    if lag is not None and lag.get("real_max_abs") is not None:
        verdict = "yes" if lag["real_within"] else "NO"
        med = lag["real_median"]
        paired = "-" if lag.get("paired_max_abs") is None else f"{lag['paired_max_abs']:.1f} ms"
        lines += [
            "",
            f"Lag growth in real time: median {med:+.1f} ms ({lag['real_bound']}: {verdict}); largest of one run "
            f"{lag['real_max_abs']:.1f} ms; largest real - virtual of one seed {paired}.",
        ]
    return "\n".join(lines) + "\n"


def table_row(result: dict[str, Any]) -> str:
    """One line of a table of crosschecks (the README's): profile, mission, policy, seeds, then real / virtual
    medians of RMSE, max error and lag growth, the RMSE's relative difference, and the largest difference of lag
    growth real - virtual of one seed."""
    m = {r["metric"]: r for r in result["metrics"]}

    def pair(name: str) -> str:
        r = m[name]
        return f"{_f(r['real_median'], name)} / {_f(r['virtual_median'], name)}"

    rel = m["rmse_m"]["rel_diff"]
    paired = m["lag_growth_ms"].get("paired_max_abs")
    return (
        f"| {result['profile']} | {result['mission']} | {result['policy']} | {result['seeds']} | {pair('rmse_m')} "
        f"({'-' if rel is None else f'{100 * rel:+.1f} %'}) | {pair('max_error_m')} | {pair('lag_growth_ms')} | "
        f"{'-' if paired is None else f'{paired:.1f}'} |"
    )


TABLE_HEADER = (
    "| profile | mission | policy | seeds | RMSE (m), real / virtual | max err (m) | lag growth (ms) | "
    "lag growth, real - virtual, worst seed (ms) |\n|---|---|---|---|---|---|---|---|"
)


def regret_groups(results: list[dict[str, Any]], side: str) -> list[dict[str, Any]]:
    """The regret of each policy in its cell (:mod:`experiments.regret`) among the crosschecks' ``side`` runs
    (``"real"`` or ``"virtual"``): one group per (profile, policy, mission) with its ``"regret"``, as the sweep's."""
    from experiments import regret

    runs = [
        {"profile": r["profile"], "policy": r["policy"], "mission": r["mission"], **run}
        for r in results
        for run in r[side]
    ]
    return [
        {"profile": profile, "policy": policy, "mission": mission, "regret": reg}
        for (profile, policy, mission), reg in sorted(regret.regret(runs).items())
    ]


def regret_markdown(results: list[dict[str, Any]]) -> str:
    """The real-time regret table of several policies' crosschecks beside the same seeds' in virtual time."""
    from experiments import regret

    seeds = min(r["seeds"] for r in results)
    parts = [f"# Regret in real time and in the lab, the same seeds (1-{seeds})", ""]
    for side, title in (("real", "Real time (three processes over loopback UDP)"), ("virtual", "Virtual time")):
        parts += [f"## {title}", "", regret.to_markdown(regret_groups(results, side))]
    return "\n".join(parts)
