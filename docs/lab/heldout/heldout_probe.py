"""Held-out profiles: every policy on profiles never used to set bridge's constants. Usage: OUT SEEDS PROFILE.toml..."""

import json
import sys
import time
from collections import defaultdict
from pathlib import Path

from experiments import regret
from experiments.sweep import run_sweep, specs_for

out, seeds, profiles = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
pols = ["bridge", "adaptive", "plan", "resilient", "paper", "timeout", "rtt", "edge-only", "onboard-only"]
specs = specs_for(profiles, pols, ["circle", "figure8", "obstacles"], seeds)
t0 = time.time()
res = run_sweep(specs, jobs=2)
Path(out).write_text(json.dumps(res))
print(f"{len(specs)} runs in {time.time() - t0:.0f} s")
print(regret.to_markdown(res["groups"]))
bad = defaultdict(list)
flaps = defaultdict(float)
for g in res["groups"]:
    for m, v in g.get("regret", {}).items():
        if v["ratio"] > 1.10 and v["excess"] > 0.005:
            bad[g["policy"]].append(f"{g['mission']}/{g['profile']}:{m[:3]}{v['ratio']:.2f}")
    flaps[g["policy"]] = max(flaps[g["policy"]], g["metrics"]["flaps"].get("max", g["metrics"]["flaps"]["mean"]))
for p in sorted({g["policy"] for g in res["groups"]}, key=lambda p: len(bad[p])):
    print(p, "cells over the bound:", len(bad[p]), "flaps(max)", flaps[p], bad[p])
