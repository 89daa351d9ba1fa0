"""bridge's variants (agent flags, e.g. ``--stale-bound 0.2``) flown on the cells of earlier sweeps' CSVs, each
judged in bridge's place among the CSVs' other policies (their bridge rows are left out): how bridge's stale
bound went from 0.25 to 0.2 s (README.md here).

Usage: floor_probe.py OUT.json SEEDS CSV[:PROFILE_DIR] ... -- 'LABEL|--flag value ...' ...

Seeds 1..SEEDS of every (mission, profile) cell in the CSVs; PROFILE_DIR holds the profiles whose CSV rows name
them by stem (the held-out rounds). OUT keeps each variant's runs (a variant already in it is not flown again);
prints, per variant, its (cell, metric) pairs over the no-regret bound, its worst ratio and its flapping runs.
"""

import csv
import json
import shlex
import sys
import time
from pathlib import Path

from experiments import regret
from experiments.config import run_config
from experiments.sweep import run_sweep

args = sys.argv[1:]
out, seeds = Path(args[0]), int(args[1])
sep = args.index("--")
old, cells = [], []
for src in args[2:sep]:
    path, _, pdir = src.partition(":")
    with open(path) as fh:
        for row in csv.DictReader(fh):
            if int(row["seed"]) > seeds or row["policy"] == "bridge" or row["ok"] != "True":
                continue
            name = Path(row["profile"]).stem
            old.append(
                {
                    "profile": name,
                    "policy": row["policy"],
                    "mission": row["mission"],
                    "seed": int(row["seed"]),
                    "rmse_m": float(row["rmse_m"]),
                    "max_error_m": float(row["max_error_m"]),
                }
            )
            cell = (row["mission"], f"{pdir}/{name}.toml" if pdir else row["profile"])
            if cell not in cells:
                cells.append(cell)
res = json.loads(out.read_text()) if out.exists() else {}
t0 = time.time()
for variant in args[sep + 1 :]:
    label, _, flags = variant.partition("|")
    agent_args = tuple(shlex.split(flags))
    if label in res:
        continue
    specs = [
        run_config(p, mission=m, seed=s, virtual=True, plots=False, policy="bridge", agent_args=agent_args)
        for m, p in cells
        for s in range(1, seeds + 1)
    ]
    flown = run_sweep(specs, jobs=2)["runs"]
    keep = ("policy", "mission", "seed", "rmse_m", "max_error_m", "flaps")
    res[label] = [dict({k: r.get(k) for k in keep}, profile=Path(r["profile"]).stem) for r in flown]
    out.write_text(json.dumps(res))
    print(label, len(specs), f"runs, {time.time() - t0:.0f} s", flush=True)
for label, runs in res.items():
    over, ratios = [], []
    for (p, pol, m), metrics in sorted(regret.regret(old + runs).items()):
        for metric, v in metrics.items() if pol == "bridge" else ():
            ratios.append(v["ratio"])
            if not regret.no_regret(v):
                over.append(f"{m}/{p}:{metric} {v['ratio']:.2f}x (+{1000 * v['excess']:.1f} mm)")
    flapped = sum(1 for r in runs if r.get("flaps"))
    print(f"{label:10s} over the bound: {len(over)}, worst {max(ratios):.3f}x, flapping runs {flapped} {over}")
