"""The regret page of a sweep's run log (``runs.jsonl``, or ``runs.jsonl.gz``), whole or still being flown.

Usage: report.py LOG [OUT_DIR] [SEEDS] [--from LOG2 ...]. Only complete cells are reported: a cell (profile x
mission) counts when each of the nine policies has all SEEDS seeds (default 30) in the log, so a sweep stopped
half way (SIGTERM keeps its runs) is reported on the cells it finished and says which are missing. Writes
regret.md and regret.png into OUT_DIR (default: the log's folder). Uses the sweep's own grouping and regret
(experiments.sweep.group_runs), so the figures are those `uavedge scenario sweep` writes for the same runs.
``--from LOG2``: every policy that LOG2 holds takes its runs from LOG2, none from LOG (a policy changed after
LOG's code, flown again by the new code; the other policies' code is the same), and the page names both
fingerprints.
"""

from __future__ import annotations

import gzip
import json
import sys
from pathlib import Path
from typing import Any

from experiments import regret
from experiments.catalog import NO_REGRET_MISSIONS as MISSIONS
from experiments.sweep import group_runs
from netem_profiles.profile import list_profiles
from uav_agent.switch import POLICIES

DEFAULT = "bridge"
# the sweep's cells: the three missions x every shipped profile; a cell is complete when each of the project's
# policies has every seed in it (a cell with no run yet is named as not flown)
PROFILES = tuple(name for name, _ in list_profiles())


def read_log(path: Path) -> tuple[str, list[dict[str, Any]]]:
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt", encoding="utf-8") as fh:
        lines = fh.read().split("\n")
    head = json.loads(lines[0])
    runs = {}
    for line in lines[1:]:
        if line.strip():
            try:
                entry = json.loads(line)
            except json.JSONDecodeError:
                continue  # a torn last line
            if entry["run"].get("error") is None:
                runs[entry["key"]] = entry["run"]
    return head["code"], list(runs.values())


def complete(runs: list[dict[str, Any]], seeds: int) -> tuple[list[dict[str, Any]], list[tuple[str, str]]]:
    by: dict[tuple[str, str], dict[str, set[int]]] = {}
    for r in runs:
        by.setdefault((r["profile"], r["mission"]), {}).setdefault(r["policy"], set()).add(r["seed"])
    full = {c for c, cell in by.items() if set(cell) == set(POLICIES) and all(len(s) == seeds for s in cell.values())}
    return [r for r in runs if (r["profile"], r["mission"]) in full], sorted(set(by) - full)


def main(argv: list[str]) -> None:
    args, replacements = list(argv[1:]), []
    while "--from" in args:
        i = args.index("--from")
        replacements.append(Path(args[i + 1]))
        del args[i : i + 2]
    log = Path(args[0])
    out = Path(args[1]) if len(args) > 1 else log.parent
    seeds = int(args[2]) if len(args) > 2 else 30
    code, runs = read_log(log)
    for extra in replacements:
        extra_code, extra_runs = read_log(extra)
        theirs = {r["policy"] for r in extra_runs}
        runs = [r for r in runs if r["policy"] not in theirs] + extra_runs
        code += f"; {', '.join(sorted(theirs))} from {extra.name}, code {extra_code}"
    kept, partial = complete(runs, seeds)
    flown = {(r["mission"], r["profile"]) for r in runs}
    unflown = [(m, p) for p in PROFILES for m in MISSIONS if (m, p) not in flown]
    groups = group_runs(kept)
    policies = sorted({g["policy"] for g in groups})
    cells = sorted({(g["mission"], g["profile"]) for g in groups})
    lines = [
        f"# Regret per cell, {seeds} seeds, every policy (virtual time; code fingerprint {code})",
        "",
        f"{len(runs)} runs in the log{'s' if replacements else ''}; {len(kept)} in the {len(cells)} complete cells "
        "reported here"
        + (f"; cells still being flown (left out): {', '.join(f'{m}/{p}' for p, m in partial)}" if partial else "")
        + (f"; cells not flown yet: {', '.join(f'{m}/{p}' for m, p in unflown)}" if unflown else "")
        + ". Produced by `report.py` here from the sweep's run log.",
        "",
        f"## The default, {DEFAULT}, per cell (95 % bootstrap CI over the seeds, resampled jointly)",
        "",
        regret.to_markdown(groups, DEFAULT),
        "## Cells over the bound per policy (more than "
        f"{regret.NO_REGRET_RATIO:.2f}x and more than {1000 * regret.NO_REGRET_EXCESS_M:g} mm above the best)",
        "",
        f"| policy | cells over the bound, of {len(cells)} | worst | runs with a flap | target pass rate "
        "(where one applies) |",
        "|---|---|---|---|---|",
    ]
    for p in policies:
        mine = [g for g in groups if g["policy"] == p]
        over = sum(1 for g in mine if any(not regret.no_regret(r) for r in (g.get("regret") or {}).values()))
        w = regret.worst(groups, p)
        worst = (
            f"{w['mission']} / {w['profile']}, {w['metric']} {w['ratio']:.2f}x (+{1000 * w['excess']:.1f} mm)"
            if w
            else "-"
        )
        flapped = sum(1 for r in kept if r["policy"] == p and (r.get("flaps") or 0) > 0)
        rated = [g for g in mine if g["pass_rate"] is not None]
        rate = f"{sum(g['pass_rate'] * g['n'] for g in rated) / sum(g['n'] for g in rated):.1%}" if rated else "-"
        lines.append(f"| {p} | {over} | {worst} | {flapped} | {rate} |")
    lines += ["", "## Every policy per cell", "", regret.to_markdown(groups)]
    lines += ["## The default's targets per cell (share of seeds that met every target that applies)", ""]
    lines += ["| mission | profile | pass rate | targets missed (runs) |", "|---|---|---|---|"]
    for g in sorted((g for g in groups if g["policy"] == DEFAULT), key=lambda g: (g["mission"], g["profile"])):
        missed: dict[str, int] = {}
        for r in kept:
            if (r["policy"], r["profile"], r["mission"]) == (DEFAULT, g["profile"], g["mission"]):
                for c in r.get("checks_missed") or []:
                    missed[str(c)] = missed.get(str(c), 0) + 1
        rate = "-" if g["pass_rate"] is None else f"{g['pass_rate']:.0%}"
        text = ", ".join(f"{k} ({v})" for k, v in sorted(missed.items())) or "-"
        lines.append(f"| {g['mission']} | {g['profile']} | {rate} | {text} |")
    out.mkdir(parents=True, exist_ok=True)
    (out / "regret.md").write_text("\n".join(lines) + "\n")
    regret.plot_heatmap(groups, out / "regret.png")
    print(f"{len(kept)} runs in {len(cells)} complete cells -> {out / 'regret.md'}")


if __name__ == "__main__":
    main(sys.argv)
