"""Issue 19's offset-free figures at 30 seeds, lab, realistic plant. Usage: OUT"""

import csv
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from experiments.config import run_config
from experiments.lab import run_virtual


def one(args):
    mission, policy, seed, wind = args
    out = Path(f"/tmp/off30/{mission}-{policy}-{seed}-{'wind' if wind else 'calm'}")
    cfg = run_config(
        "nominal", mission=mission, policy=policy, seed=seed, virtual=True, plots=False, wind=wind, out_dir=str(out)
    )
    s = run_virtual(cfg)
    with open(out / "telemetry.csv") as fh:
        rows = list(csv.DictReader(fh))
    t = np.array([float(r["t"]) for r in rows])
    e = np.array([float(r["error_m"]) for r in rows])
    last20 = float(e[t >= t[-1] - 20.0].mean())
    return {
        "mission": mission,
        "policy": policy,
        "seed": seed,
        "wind": wind,
        "rmse_m": s["tracking"]["rmse_m"],
        "mean_err_last20_m": last20,
    }


jobs = [
    (m, p, s, None)
    for m, p in (("circle", "edge-only"), ("circle", "onboard-only"), ("figure8", "edge-only"))
    for s in range(1, 31)
] + [("circle", "edge-only", s, "1,0,0") for s in range(1, 31)]
t0 = time.time()
with ProcessPoolExecutor(2) as ex:
    res = list(ex.map(one, jobs))
Path(sys.argv[1]).write_text(json.dumps(res, indent=1))


def ci(v):
    v = np.array(v)
    rng = np.random.default_rng(1)
    b = [rng.choice(v, len(v)).mean() for _ in range(2000)]
    return f"{v.mean():.4f} [{np.percentile(b, 2.5):.4f}, {np.percentile(b, 97.5):.4f}]"


for key in (
    ("circle", "edge-only", None),
    ("circle", "onboard-only", None),
    ("figure8", "edge-only", None),
    ("circle", "edge-only", "1,0,0"),
):
    sel = [r for r in res if (r["mission"], r["policy"], r["wind"]) == key]
    print(
        key,
        "n",
        len(sel),
        "rmse",
        ci([r["rmse_m"] for r in sel]),
        "mean err last 20 s",
        ci([r["mean_err_last20_m"] for r in sel]),
    )
print(f"{len(jobs)} runs in {time.time() - t0:.0f} s")
