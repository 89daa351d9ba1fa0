"""Fly bridge (current code) on BASE's cells for seeds 1..K, replace BASE's bridge runs, regroup. Usage: OUT BASE K"""

import json
import sys
import time
from pathlib import Path

from experiments.config import run_config
from experiments.sweep import group_runs, run_sweep

out, base, k = sys.argv[1], sys.argv[2], int(sys.argv[3])
d = json.loads(Path(base).read_text())
cellset = sorted({(r["mission"], r["profile"]) for r in d["runs"]})
specs = [
    run_config(p, mission=m, seed=s, virtual=True, plots=False, policy="bridge")
    for m, p in cellset
    for s in range(1, k + 1)
]
t0 = time.time()
res = run_sweep(specs, jobs=2)
runs = [r for r in d["runs"] if r["policy"] != "bridge"] + res["runs"]
groups = group_runs(runs)
Path(out).write_text(json.dumps({**d, "runs": runs, "groups": groups}))
print(f"{len(specs)} runs in {time.time() - t0:.0f} s")
