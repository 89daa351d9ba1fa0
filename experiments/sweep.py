"""Sweeps in the virtual-time lab: every profile x policy x mission for N seeds, in parallel, with statistics.

Each run is :func:`experiments.lab.run_virtual` (the real cores, the profile's real link, the real NMPC), run in
a local process pool or on a Dask distributed cluster (``scheduler="tcp://HOST:PORT"``). Per combination it
reports n, and for each metric the mean with a 95 % bootstrap confidence interval (percentile method, 2,000
resamples, a fixed seed, so a sweep's tables are reproducible) and the median; and the share of runs that met
every target of :mod:`experiments.catalog`. A failed run is kept with its seed and its error, never dropped.

Outputs: ``sweep.json`` (``{"runs": [...], "groups": [...], "runs_per_s": F}``), ``sweep.csv`` (one row per
run), ``sweep.md`` (one row per group) and ``plots/`` (the distribution of each metric per group); and, as each
run ends, ``runs.jsonl`` (:mod:`experiments.runlog`): a stopped sweep is resumed, or extended to more seeds,
flying only the runs it lacks.
"""

from __future__ import annotations

import csv
import io
import math
import os
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import as_completed
from pathlib import Path
from typing import Any

import numpy as np

from experiments import regret
from experiments.config import RunConfig, run_config
from experiments.pool import process_pool
from experiments.runlog import RunLog, run_key
from experiments.summary import FLAP_WINDOW_S, flaps
from uavedge import atomic

METRICS = (
    "rmse_m",
    "p95_error_m",
    "max_error_m",
    "onset_to_switch_s",
    "time_onboard_s",
    "switches_to_onboard",
    "switches_to_edge",
    "flaps",
)
# missions with keep-out zones or a route (issue 11): per run, and in a group's metrics where its runs have them
MISSION_METRICS = ("keepout_violation_s", "keepout_max_depth_m", "route_progress")
BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 20261214


def group_of(cfg: RunConfig) -> tuple[str, str, str]:
    """The group a run belongs to: (profile, policy, mission) as named for the log."""
    return (cfg.profile, cfg.policy, cfg.mission)


def run_keys(cfg: RunConfig) -> dict[str, Any]:
    """What a sweep's row says of its run."""
    return {
        "profile": cfg.profile,
        "policy": cfg.policy,
        "mission": cfg.mission,
        "seed": cfg.seed,
        "duration_s": cfg.duration_s,
        "plant": cfg.plant,
        "solve_time": cfg.solve_time,
        "fallback": cfg.fallback,
        "edges": cfg.edges,
        "kill_edges": [list(k) for k in cfg.kill_edges],
    }


def metrics_of(summary: dict[str, Any]) -> dict[str, float | None]:
    """The sweep's metrics of one run's summary (None where a run has no value, e.g. no impairment)."""
    tr = summary.get("tracking", {})
    delays = [d.get("delay_s") for d in summary.get("impairments", [])]
    return {
        "rmse_m": tr.get("rmse_m"),
        "p95_error_m": tr.get("p95_error_m"),
        "max_error_m": tr.get("max_error_m"),
        "onset_to_switch_s": delays[0] if delays else None,
        "time_onboard_s": summary.get("time_onboard_s"),
        "switches_to_onboard": summary.get("switches_to_onboard"),
        "switches_to_edge": summary.get("switches_to_edge"),
        "flaps": flaps(summary.get("switches", [])),
        **{name: tr.get(name) for name in MISSION_METRICS},
    }


def run_one(cfg: RunConfig) -> dict[str, Any]:
    """One virtual run (in a worker process): its metrics, whether it met its targets, or its error."""
    from experiments.lab import run_virtual

    out: dict[str, Any] = {**run_keys(cfg), "ok": False, "error": None, "passed": False, "checks_missed": []}
    t0 = time.perf_counter()
    try:
        s = run_virtual(cfg.replace(plots=False), write=False)
    except Exception as exc:  # a failed run is reported with its seed, never dropped
        out["error"] = f"{type(exc).__name__}: {exc}"
        out.update(dict.fromkeys((*METRICS, *MISSION_METRICS)))
        out["wall_s"] = round(time.perf_counter() - t0, 3)
        return out
    out.update(metrics_of(s))
    missed = [c["name"] for c in s.get("checks", []) if not c["passed"]]
    targets = [c["name"] for c in s.get("checks", []) if c["name"] != "ok"]  # what the catalogue asks of this run
    out.update(ok=bool(s.get("ok")), passed=not missed, checks_missed=missed, wall_s=round(time.perf_counter() - t0, 3))
    out["targets"] = len(targets)
    out["switch_times"] = [[sw["t"], str(sw["to"]), str(sw["reason"])] for sw in s.get("switches", [])]  # as JSON
    return out


# ------------------------------------------------------------------------------------------------------------
# statistics
# ------------------------------------------------------------------------------------------------------------


def bootstrap_ci(
    values: Iterable[float], level: float = 0.95, resamples: int = BOOTSTRAP_RESAMPLES, seed: int = BOOTSTRAP_SEED
) -> tuple[float, float] | None:
    """The percentile bootstrap confidence interval of the mean (None for no values; one value: [v, v])."""
    x = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    if not len(x):
        return None
    if len(x) == 1 or np.all(x == x[0]):
        return (float(x[0]), float(x[0]))
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, len(x), size=(resamples, len(x)))].mean(axis=1)
    a = (1 - level) / 2
    return (float(np.quantile(means, a)), float(np.quantile(means, 1 - a)))


def summarize_group(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """n, the metrics (mean, ci95, median, n of runs with a value) and the pass rate of one combination (None where
    the catalogue has no target for it: a column that cannot fail says so)."""
    targeted = bool(runs) and any(r.get("targets") for r in runs)
    good = [r for r in runs if r["error"] is None]
    metrics: dict[str, Any] = {}
    for name in (*METRICS, *MISSION_METRICS):
        vals = [float(r[name]) for r in good if r.get(name) is not None and math.isfinite(float(r[name]))]
        if name in MISSION_METRICS and not vals:
            continue  # a mission without zones or a route
        ci = bootstrap_ci(vals)
        metrics[name] = {
            "mean": round(float(np.mean(vals)), 6) if vals else None,
            "ci95": [round(ci[0], 6), round(ci[1], 6)] if ci else None,
            "median": round(float(np.median(vals)), 6) if vals else None,
            "n": len(vals),
        }
    first = runs[0]
    return {
        "profile": first["profile"],
        "policy": first["policy"],
        "mission": first["mission"],
        "n": len(runs),
        "failed": [{"seed": r["seed"], "error": r["error"]} for r in runs if r["error"] is not None],
        "metrics": metrics,
        # the share of runs that met every target that applies; None where no target applies (only "ok")
        "pass_rate": round(sum(1 for r in runs if r["passed"]) / len(runs), 4) if targeted else None,
    }


def group_runs(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One summary per (profile, policy, mission), each with its regret in its cell (:mod:`experiments.regret`)
    where more than one policy flew that cell; each run gets its paired regret (against the best run of its seed)."""
    by: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for r in runs:
        by.setdefault((r["profile"], r["policy"], r["mission"]), []).append(r)
    groups = [summarize_group(sorted(v, key=lambda r: r["seed"])) for v in by.values()]
    policies_per_cell: dict[tuple[str, str], set[str]] = {}
    for g in groups:
        policies_per_cell.setdefault((g["profile"], g["mission"]), set()).add(g["policy"])
    regrets = regret.regret(runs)
    for g in groups:
        if len(policies_per_cell[(g["profile"], g["mission"])]) > 1:
            g["regret"] = regrets.get((g["profile"], g["policy"], g["mission"]), {})
    for metric in regret.REGRET_METRICS:
        paired = regret.paired(runs, metric)
        for r in runs:
            r[f"{metric}_regret"] = paired.get((r["profile"], r["policy"], r["mission"], r["seed"]))
    return groups


# ------------------------------------------------------------------------------------------------------------
# running
# ------------------------------------------------------------------------------------------------------------


def specs_for(profiles: list[str], policies: list[str], missions: list[str], seeds: int, **kw: Any) -> list[RunConfig]:
    """Every profile x policy x mission for seeds 1..N, each a virtual run built by :func:`run_config` (``kw``: its
    other flags). A policy that ends in ``.toml`` is a policy file."""
    out = []
    for p in profiles:
        for q in policies:
            which: dict[str, Any] = {"policy_file": q} if q.endswith(".toml") else {"policy": q}
            for m in missions:
                for s in range(1, seeds + 1):
                    out.append(run_config(p, mission=m, seed=s, virtual=True, plots=False, **which, **kw))
    return out


def _local(specs: list[RunConfig], jobs: int) -> Iterator[tuple[int, dict[str, Any]]]:
    """(index in ``specs``, result) of each run as it ends."""
    if jobs <= 1:
        for i, spec in enumerate(specs):
            yield i, run_one(spec)
        return
    pool = process_pool(jobs)
    try:
        futures = {pool.submit(run_one, s): i for i, s in enumerate(specs)}
        for f in as_completed(futures):
            yield futures[f], f.result()
    except BaseException:  # stopped (Ctrl-C, SIGTERM): the queued runs are dropped, not flown before stopping
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()


def _dask(specs: list[RunConfig], scheduler: str) -> Iterator[tuple[int, dict[str, Any]]]:
    try:
        from distributed import Client
        from distributed import as_completed as dask_completed
    except ImportError:
        raise RuntimeError("--scheduler needs Dask: pip install 'uavedge[dask]'") from None
    with Client(scheduler) as client:
        futures = client.map(run_one, specs, pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        for f in dask_completed(futures):
            yield index[f.key], f.result()


def run_sweep(
    specs: list[RunConfig],
    *,
    jobs: int = 1,
    scheduler: str | None = None,
    on_run: Callable[[dict[str, Any], int, int], None] | None = None,
    log: RunLog | None = None,
) -> dict[str, Any]:
    """Run every spec (a process pool of ``jobs``, or the Dask cluster at ``scheduler``); returns
    ``{"runs", "groups", "runs_per_s", "wall_s", "jobs", "resumed"}``. ``on_run(result, done, total)`` after each
    run flown. With ``log`` (:class:`experiments.runlog.RunLog`) each finished run is appended to it as it ends,
    and the runs it already holds are taken from it, not flown again (``resumed`` of them)."""
    t0 = time.perf_counter()
    keys = [run_key(s) for s in specs] if log is not None else []
    held = log.done if log is not None else {}
    runs: list[dict[str, Any]] = [held[k] for k in keys if k in held]
    todo = [i for i in range(len(specs)) if not keys or keys[i] not in held]
    resumed = len(runs)
    source = _dask([specs[i] for i in todo], scheduler) if scheduler else _local([specs[i] for i in todo], jobs)
    for j, r in source:
        if log is not None:
            log.add(keys[todo[j]], r)
        runs.append(r)
        if on_run is not None:
            on_run(r, len(runs) - resumed, len(todo))
    wall = time.perf_counter() - t0
    runs.sort(key=lambda r: (r["profile"], r["policy"], r["mission"], r["seed"]))
    return {
        "runs": runs,
        "groups": group_runs(runs),
        "runs_per_s": round((len(runs) - resumed) / wall, 3) if wall > 0 else None,
        "wall_s": round(wall, 2),
        "jobs": jobs if not scheduler else None,
        "scheduler": scheduler,
        "cpus": os.cpu_count(),
        "resumed": resumed,
    }


# ------------------------------------------------------------------------------------------------------------
# outputs
# ------------------------------------------------------------------------------------------------------------

RUN_COLUMNS = (
    *("profile", "policy", "mission", "seed", "ok", "passed", *METRICS, *MISSION_METRICS),
    *(f"{m}_regret" for m in regret.REGRET_METRICS),
    *("error", "wall_s"),
)
LABELS = {
    "rmse_m": "RMSE (m)",
    "p95_error_m": "p95 err (m)",
    "max_error_m": "max err (m)",
    "onset_to_switch_s": "onset -> switch (s)",
    "time_onboard_s": "onboard (s)",
    "switches_to_onboard": "to onboard",
    "switches_to_edge": "to edge",
    "flaps": "flaps",
    "keepout_violation_s": "in a zone (s)",
    "keepout_max_depth_m": "zone depth (m)",
    "route_progress": "route flown",
}


def _cell(m: dict[str, Any], digits: int = 3) -> str:
    if m["mean"] is None:
        return "never" if m["n"] == 0 else ""
    lo, hi = m["ci95"]
    return f"{m['mean']:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def to_markdown(result: dict[str, Any]) -> str:
    shown = (*METRICS, *(m for m in MISSION_METRICS if any(m in g["metrics"] for g in result["groups"])))
    head = ["profile", "policy", "mission", "n", *[LABELS[m] for m in shown], "targets met"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    for g in result["groups"]:
        cells = [g["profile"], g["policy"], g["mission"], str(g["n"])]
        cells += [
            _cell(
                g["metrics"][m], 2 if m in ("time_onboard_s", "switches_to_onboard", "switches_to_edge", "flaps") else 3
            )
            if m in g["metrics"]
            else ""
            for m in shown
        ]
        cells.append("-" if g["pass_rate"] is None else f"{100 * g['pass_rate']:.0f} %")
        lines.append("| " + " | ".join(cells) + " |")
    failed = [
        f"- {g['profile']} / {g['policy']} / {g['mission']} seed {f['seed']}: {f['error']}"
        for g in result["groups"]
        for f in g["failed"]
    ]
    notes = [
        "",
        f"Mean [95 % bootstrap CI] over the seeds; onset -> switch: the first impairment's onset to the switch "
        f"onboard (runs that never switched are not in its mean); flaps: a return to the edge undone within "
        f"{FLAP_WINDOW_S:g} s. {len(result['runs'])} runs{_resumed(result)}, {result['runs_per_s']} runs/s.",
    ]
    if failed:
        notes += ["", "Failed runs:", "", *failed]
    return "\n".join(lines + notes) + "\n"


def _resumed(result: dict[str, Any]) -> str:
    n = result.get("resumed") or 0
    return f" ({n} of them from an earlier run of this sweep: its runs.jsonl)" if n else ""


def to_csv(result: dict[str, Any]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=RUN_COLUMNS, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in result["runs"]:
        w.writerow({k: "" if r.get(k) is None else r.get(k) for k in RUN_COLUMNS})
    return buf.getvalue()


def plot_distributions(result: dict[str, Any], out_dir: Path) -> list[Path]:
    """One figure per metric: a panel per (profile, mission), in it the distribution over the seeds of each policy
    (box plot with the runs as dots), so that policies compare side by side where they met the same link."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    groups = result["groups"]
    panels: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for g in groups:
        panels.setdefault((g["profile"], g["mission"]), []).append(g)
    by_group: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for r in result["runs"]:
        by_group.setdefault((r["profile"], r["policy"], r["mission"]), []).append(r)
    ncols = min(3, len(panels))
    nrows = -(-len(panels) // ncols)
    for name in (*METRICS, *MISSION_METRICS):
        if not any(r.get(name) is not None for r in result["runs"]):
            continue
        width = max(1.1 * max(len(v) for v in panels.values()), 4.0)
        fig, axes = plt.subplots(nrows, ncols, figsize=(width * ncols, 2.8 * nrows), squeeze=False)
        rng = np.random.default_rng(0)
        for ax, ((profile, mission), gs) in zip(axes.flat, panels.items(), strict=False):
            data = [
                [float(r[name]) for r in by_group[(g["profile"], g["policy"], g["mission"])] if r.get(name) is not None]
                for g in gs
            ]
            ax.boxplot([d if d else [np.nan] for d in data], tick_labels=[g["policy"] for g in gs], showfliers=False)
            for i, d in enumerate(data, start=1):
                ax.plot(i + rng.uniform(-0.12, 0.12, len(d)), d, ".", alpha=0.5, ms=3)
            ax.set_title(profile if mission == "circle" else f"{profile}, {mission}", fontsize=9)
            ax.set_ylabel(LABELS[name], fontsize=8)
            ax.tick_params(axis="x", labelsize=7, rotation=30)
            ax.tick_params(axis="y", labelsize=7)
        for ax in list(axes.flat)[len(panels) :]:
            ax.set_visible(False)
        fig.suptitle(f"{LABELS[name]} over {max(g['n'] for g in groups)} seeds per combination", fontsize=10)
        fig.tight_layout()
        p = out_dir / f"{name}.png"
        with atomic.replace_file(p, binary=True) as fh:
            fig.savefig(fh, format="png", dpi=100)
        plt.close(fig)
        paths.append(p)
    return paths


def write_outputs(result: dict[str, Any], out_dir: Path, plots: bool = True) -> dict[str, Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"json": out_dir / "sweep.json", "csv": out_dir / "sweep.csv", "md": out_dir / "sweep.md"}
    atomic.write_json(paths["json"], result, indent=1)
    atomic.write_text(paths["csv"], to_csv(result))
    regret_md = regret.to_markdown(result["groups"])
    atomic.write_text(
        paths["md"],
        "# Sweep (virtual time)\n\n"
        + to_markdown(result)
        + ("\n## Regret per cell\n\n" + regret_md if regret_md else ""),
    )
    if plots:
        try:
            plot_distributions(result, out_dir / "plots")
            if regret_md:
                regret.plot_heatmap(result["groups"], out_dir / "plots" / "regret.png")
        except Exception as exc:  # a plot failure must not lose the tables
            result.setdefault("errors", []).append(f"plots: {type(exc).__name__}: {exc}")
    return paths
