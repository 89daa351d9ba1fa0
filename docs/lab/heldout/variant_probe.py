"""Variants of a policy (its name, agent flags, and optionally the following bound's window) on the cells of earlier
probes, the same seeds: how bridge's following stale bound was chosen (README.md here).

Usage: OUT BASE.json SEEDS HELDOUT.json 'LABEL=POLICY[@WINDOW_S]|--flag value ...' ...

BASE and HELDOUT are earlier probes' JSON (``heldout_probe.py``); their cells are flown again for seeds 1..SEEDS
with each variant, labelled LABEL; OUT holds the earlier runs and the new ones, grouped. ``@WINDOW_S`` sets
``uav_agent.kpi.FOLLOW_WINDOW_S`` (the pool's processes fork after it is set). Judge the variants with
``judge.py OUT``.
"""

import json
import shlex
import sys
import time
from pathlib import Path

import uav_agent.kpi as kpi
from experiments.config import run_config
from experiments.sweep import group_runs, run_sweep

out, base, seeds, heldout = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
old = json.loads(Path(base).read_text())["runs"] + json.loads(Path(heldout).read_text())["runs"]
cells = sorted({(r["mission"], r["profile"]) for r in old})
runs = [r for r in old if r["seed"] <= seeds]
t0 = time.time()
for variant in sys.argv[5:]:
    label, rest = variant.split("=", 1)
    policy, _, args = rest.partition("|")
    if "@" in policy:
        policy, window = policy.split("@")
        kpi.FOLLOW_WINDOW_S = float(window)
    specs = [
        run_config(p, mission=m, seed=s, virtual=True, plots=False, policy=policy, agent_args=tuple(shlex.split(args)))
        for m, p in cells
        for s in range(1, seeds + 1)
    ]
    res = run_sweep(specs, jobs=2)
    runs += [dict(r, policy=label) for r in res["runs"]]
    print(label, f"{len(specs)} runs, {time.time() - t0:.0f} s", flush=True)
Path(out).write_text(json.dumps({"runs": runs, "groups": group_runs(runs)}))
