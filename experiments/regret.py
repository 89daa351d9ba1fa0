"""Regret: how much worse a policy flies a cell (a profile x mission) than the best policy flown there.

For a metric where less is better (RMSE, max error), a policy's regret in a cell is its mean over the seeds
divided by the best mean of any policy flown in that cell (1.0: it is the best), and its excess the difference
(metres). The policies of a sweep fly the same seeds (the same wind, noise and link draws), so the confidence
interval resamples the seeds jointly: each bootstrap resample draws seed indices once and recomputes every
policy's mean and the best of them from those seeds. Sans-IO: plain data in, plain data out.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import numpy as np

from experiments.catalog import NO_REGRET_EXCESS_M, NO_REGRET_RATIO
from uavedge import atomic

REGRET_METRICS = ("rmse_m", "max_error_m")
RESAMPLES = 2000
SEED = 20261217


def cells(runs: Iterable[dict[str, Any]]) -> dict[tuple[str, str], dict[str, dict[int, dict[str, Any]]]]:
    """(profile, mission) -> policy -> seed -> run, for the runs that did not fail."""
    out: dict[tuple[str, str], dict[str, dict[int, dict[str, Any]]]] = {}
    for r in runs:
        if r.get("error") is None:
            out.setdefault((r["profile"], r["mission"]), {}).setdefault(r["policy"], {})[r["seed"]] = r
    return out


def _matrix(cell: dict[str, dict[int, dict[str, Any]]], metric: str) -> tuple[list[str], np.ndarray]:
    """Policies and their values (policies x seeds, NaN where a run has none), over the seeds every policy flew."""
    policies = sorted(cell)
    seeds = sorted(set.intersection(*(set(v) for v in cell.values()))) if cell else []
    m = np.full((len(policies), len(seeds)), np.nan)
    for i, p in enumerate(policies):
        for j, s in enumerate(seeds):
            v = cell[p][s].get(metric)
            if v is not None and math.isfinite(float(v)):
                m[i, j] = float(v)
    return policies, m


def cell_regret(
    cell: dict[str, dict[int, dict[str, Any]]], metric: str, resamples: int = RESAMPLES, seed: int = SEED
) -> dict[str, dict[str, Any]]:
    """Each policy's regret on ``metric`` in one cell: ratio (mean / best mean), its 95 % CI (seeds resampled
    jointly), excess (mean - best mean), and which policy is the best."""
    policies, m = _matrix(cell, metric)
    if m.size == 0 or np.all(np.isnan(m)):
        return {}
    with np.errstate(all="ignore"):
        means = np.nanmean(m, axis=1)
    best_i = int(np.nanargmin(means))
    best = float(means[best_i])
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, m.shape[1], size=(resamples, m.shape[1]))
    with np.errstate(all="ignore"):
        boot = np.nanmean(m[:, idx], axis=2)  # policies x resamples
        boot_best = np.nanmin(boot, axis=0)
        ratios = boot / boot_best
    out: dict[str, dict[str, Any]] = {}
    for i, p in enumerate(policies):
        mean = float(means[i])
        if not math.isfinite(mean):
            continue
        ratio = mean / best if best > 0 else (1.0 if mean == best else math.inf)
        finite = ratios[i][np.isfinite(ratios[i])]
        ci = [float(np.quantile(finite, 0.025)), float(np.quantile(finite, 0.975))] if len(finite) else None
        out[p] = {
            "ratio": round(ratio, 4),
            "ci95": [round(c, 4) for c in ci] if ci else None,
            "excess": round(mean - best, 6),
            "mean": round(mean, 6),
            "best": policies[best_i],
            "best_mean": round(best, 6),
            "seeds": int(m.shape[1]),
        }
    return out


def regret(
    runs: Iterable[dict[str, Any]], metrics: tuple[str, ...] = REGRET_METRICS
) -> dict[tuple[str, str, str], Any]:
    """(profile, policy, mission) -> metric -> that policy's regret in its cell."""
    out: dict[tuple[str, str, str], dict[str, Any]] = {}
    for (profile, mission), cell in cells(runs).items():
        for metric in metrics:
            for policy, r in cell_regret(cell, metric).items():
                out.setdefault((profile, policy, mission), {})[metric] = r
    return out


def paired(runs: list[dict[str, Any]], metric: str) -> dict[tuple[str, str, str, int], float]:
    """Per run: its value over the best value of any policy on the same seed in its cell (a paired regret)."""
    out: dict[tuple[str, str, str, int], float] = {}
    for (profile, mission), cell in cells(runs).items():
        seeds = set.union(*(set(v) for v in cell.values()))
        for s in seeds:
            vals = {p: float(cell[p][s][metric]) for p in cell if s in cell[p] and cell[p][s].get(metric) is not None}
            if not vals:
                continue
            best = min(vals.values())
            for p, v in vals.items():
                out[(profile, p, mission, s)] = round(v / best, 4) if best > 0 else 1.0
    return out


def no_regret(r: dict[str, Any]) -> bool:
    """Within the issue's bound: at most 1.10x the best, or at most 5 mm above it."""
    return bool(r["ratio"] <= NO_REGRET_RATIO or r["excess"] <= NO_REGRET_EXCESS_M)


def worst(groups: list[dict[str, Any]], policy: str) -> dict[str, Any] | None:
    """The cell where ``policy`` is furthest from the best (by ratio, over both metrics), or None."""
    best: dict[str, Any] | None = None
    for g in groups:
        if g["policy"] != policy:
            continue
        for metric, r in (g.get("regret") or {}).items():
            if best is None or r["ratio"] > best["ratio"]:
                best = {**r, "metric": metric, "profile": g["profile"], "mission": g["mission"]}
    return best


def to_markdown(groups: list[dict[str, Any]], policy: str | None = None) -> str:
    """The regret table: a row per cell, a column per policy, each ``rmse ratio / max ratio`` (or only ``policy``'s
    row per cell with CIs when given). A value outside the no-regret bound is bold."""
    table: dict[tuple[str, str], dict[str, dict[str, Any]]] = {}
    for g in groups:
        if g.get("regret"):
            table.setdefault((g["mission"], g["profile"]), {})[g["policy"]] = g["regret"]
    if not table:
        return ""
    if policy is not None:
        return _one_policy(table, policy)
    policies = sorted({p for row in table.values() for p in row})
    head = ["mission", "profile", *policies]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    for (mission, profile), row in sorted(table.items()):
        cells = [mission, profile]
        for p in policies:
            r = row.get(p, {})
            cells.append(" / ".join(_ratio(r[m]) if m in r else "-" for m in REGRET_METRICS))
        lines.append("| " + " | ".join(cells) + " |")
    note = (
        "Each cell: RMSE regret / max-error regret (mean / best mean of any policy in the cell; bold: more than "
        f"{NO_REGRET_RATIO:.2f}x and more than {1000 * NO_REGRET_EXCESS_M:g} mm above the best)."
    )
    lines += ["", note]
    return "\n".join(lines) + "\n"


def _ratio(r: dict[str, Any]) -> str:
    text = f"{r['ratio']:.2f}x"
    return text if no_regret(r) else f"**{text}**"


def _one_policy(table: dict[tuple[str, str], dict[str, dict[str, Any]]], policy: str) -> str:
    head = ["mission", "profile", "RMSE regret [95 % CI]", "RMSE best", "max-err regret [95 % CI]", "max-err best"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    for (mission, profile), row in sorted(table.items()):
        r = row.get(policy)
        if r is None:
            continue
        cells = [mission, profile]
        for m in REGRET_METRICS:
            x = r.get(m)
            if x is None:
                cells += ["-", "-"]
                continue
            ci = f" [{x['ci95'][0]:.2f}, {x['ci95'][1]:.2f}]" if x["ci95"] else ""
            cells += [f"{_ratio(x)}{ci} ({x['excess'] * 1000:+.1f} mm)", f"`{x['best']}` {x['best_mean']:.3f} m"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_heatmap(groups: list[dict[str, Any]], path: Any) -> Any:
    """A heat map of cells (rows) x policies (columns): the worse of the two regrets, annotated."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    rows = sorted({(g["mission"], g["profile"]) for g in groups if g.get("regret")})
    policies = sorted({g["policy"] for g in groups if g.get("regret")})
    if not rows:
        return None
    z = np.full((len(rows), len(policies)), np.nan)
    for g in groups:
        if g.get("regret"):
            worst_ratio = max(r["ratio"] for r in g["regret"].values())
            z[rows.index((g["mission"], g["profile"])), policies.index(g["policy"])] = worst_ratio
    fig, ax = plt.subplots(figsize=(1.3 * len(policies) + 3, 0.38 * len(rows) + 1.5))
    shown = np.log2(np.clip(z, 1.0, 16.0))
    im = ax.imshow(shown, cmap="Reds", vmin=0.0, vmax=3.0, aspect="auto")
    for i in range(len(rows)):
        for j in range(len(policies)):
            if math.isfinite(z[i, j]):
                ax.text(j, i, f"{z[i, j]:.2f}", ha="center", va="center", fontsize=7,
                        color="white" if shown[i, j] > 1.8 else "black")  # fmt: skip
    ax.set_xticks(range(len(policies)), policies, rotation=30, ha="right", fontsize=8)
    ax.set_yticks(range(len(rows)), [f"{m} / {p}" for m, p in rows], fontsize=8)
    ax.set_title("regret: worse of RMSE and max error, x the best policy in the cell", fontsize=9)
    fig.colorbar(im, ax=ax, label="log2 regret", shrink=0.8)
    fig.tight_layout()
    with atomic.replace_file(path, binary=True) as fh:
        fig.savefig(fh, format="png", dpi=110)
    plt.close(fig)
    return path
