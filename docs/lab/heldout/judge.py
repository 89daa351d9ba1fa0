"""Each variant of ``variant_probe.py`` in bridge's place, among the shipped policies only: its (cell, metric)
pairs over the no-regret bound (more than 1.10x and more than 5 mm above the best).

Usage: judge.py RUNS.json ...  (runs seen twice, by policy, cell and seed, count once)
"""

import json
import sys
from pathlib import Path

from experiments import regret
from experiments.sweep import group_runs

SHIPPED = {"adaptive", "plan", "resilient", "paper", "timeout", "rtt", "edge-only", "onboard-only"}

runs, seen = [], set()
for f in sys.argv[1:]:
    for r in json.loads(Path(f).read_text())["runs"]:
        key = (r["policy"], r["mission"], r["profile"], r["seed"])
        if key not in seen:
            seen.add(key)
            runs.append(r)
for label in sorted({r["policy"] for r in runs} - SHIPPED):
    flown = [r for r in runs if r["policy"] in SHIPPED]
    flown += [dict(r, policy="bridge") for r in runs if r["policy"] == label]
    over = [
        f"{g['mission']}/{Path(g['profile']).stem}:{metric} {v['ratio']:.2f}x"
        for g in group_runs(flown)
        if g["policy"] == "bridge"
        for metric, v in g.get("regret", {}).items()
        if not regret.no_regret(v)
    ]
    print(f"{label:12s} over: {len(over)} {over}")
