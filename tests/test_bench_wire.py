"""`uavedge bench wire`: both orders refuse every forgery; only the old one cached the forged ids' keys and made
the fleet derive its keys again (no timing is asserted: the figures are the benchmark's to print)."""

import json
import subprocess
import sys
from pathlib import Path

from experiments.bench_wire import bench_collateral, bench_forged

UAVEDGE = str(Path(sys.executable).with_name("uavedge"))


def test_the_baseline_and_version_3_refuse_every_forgery_and_only_the_baseline_caches():
    for kind in ("state", "8k-ints"):
        r = bench_forged(kind, n=200, rounds=2)
        assert r["refused_as_before"] == ["auth"] and r["refused_as_after"] == ["auth"]
        assert r["keys_cached_before"] == 400 and r["keys_cached_after"] == 0
        assert r["before_us"] > 0 and r["after_us"] > 0
    c = bench_collateral(fleet=10, per_genuine=500, flood=10_000)
    assert c["genuine_derivations_before"] == c["genuine_before"] == 20  # each flushed out before it came back
    assert c["genuine_derivations_after"] == 10  # each UAV's key derived once


def test_bench_wire_prints_json():
    r = subprocess.run([UAVEDGE, "bench", "wire", "--datagrams", "100", "--rounds", "1", "--json"],
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert [f["forgery"] for f in out["forged"]] == ["state", "8k-ints"] and "collateral" in out
    bad = subprocess.run([UAVEDGE, "bench", "wire", "--rounds", "0"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--rounds" in bad.stderr
