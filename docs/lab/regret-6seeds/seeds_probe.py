"""More seeds on the contenders of each cell. Usage: OUT BASE FIRST LAST [RATIO]
Per cell (mission, profile) of BASE, the policies whose mean RMSE or mean max error is within RATIO (default 1.25)
of the cell's best at BASE's seeds, plus bridge, plus edge-only and onboard-only (the two pure strategies), fly seeds
FIRST..LAST; merged with BASE's runs of the same policies (other policies dropped from the cell) and regrouped."""

import json
import sys
import time
from collections import defaultdict
from pathlib import Path

from experiments import regret
from experiments.config import run_config
from experiments.sweep import group_runs, run_sweep

out, base, first, last = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
ratio = float(sys.argv[5]) if len(sys.argv) > 5 else 1.25
old = json.loads(Path(base).read_text())
cell = defaultdict(lambda: defaultdict(list))
for r in old["runs"]:
    cell[(r["mission"], r["profile"])][r["policy"]].append(r)
keep = {}
for c, pols in cell.items():
    mean = {p: {m: sum(x[m] for x in rs) / len(rs) for m in ("rmse_m", "max_error_m")} for p, rs in pols.items()}
    best = {m: min(v[m] for v in mean.values()) for m in ("rmse_m", "max_error_m")}
    keep[c] = sorted(
        {p for p, v in mean.items() if any(v[m] <= ratio * best[m] for m in best)}
        | {"bridge", "edge-only", "onboard-only"}
    )
specs = []
for (m, p), pols in sorted(keep.items()):
    for q in pols:
        for s in range(first, last + 1):
            specs.append(run_config(p, mission=m, seed=s, virtual=True, plots=False, policy=q))
print(
    f"{len(specs)} runs; per cell: " + "; ".join(f"{m}/{p}: {','.join(v)}" for (m, p), v in sorted(keep.items())),
    flush=True,
)
t0 = time.time()
done = [0]


def tick(r, d, n):
    if d % 50 == 0:
        print(f"{d}/{n} {time.time() - t0:.0f} s", flush=True)


res = run_sweep(specs, jobs=2, on_run=tick)
runs = [r for r in old["runs"] if r["policy"] in keep[(r["mission"], r["profile"])]] + res["runs"]
groups = group_runs(runs)
Path(out).write_text(
    json.dumps({"runs": runs, "groups": groups, "keep": {f"{m}/{p}": v for (m, p), v in keep.items()}})
)
print(f"{len(specs)} runs in {time.time() - t0:.0f} s")
print(regret.to_markdown(groups))
bad = defaultdict(list)
flaps = defaultdict(float)
for g in groups:
    for m, v in g.get("regret", {}).items():
        if v["ratio"] > 1.10 and v["excess"] > 0.005:
            bad[g["policy"]].append(f"{g['mission']}/{g['profile']}:{m[:3]}{v['ratio']:.2f}")
    flaps[g["policy"]] = max(flaps[g["policy"]], g["metrics"]["flaps"].get("max", g["metrics"]["flaps"]["mean"]))
for p in sorted({g["policy"] for g in groups}, key=lambda p: len(bad[p])):
    print(p, "cells over the bound:", len(bad[p]), "flaps(max)", flaps[p], bad[p])
