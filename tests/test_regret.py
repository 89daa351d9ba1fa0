"""Regret per cell (profile x mission): a policy's mean over the best policy's mean, its CI with the seeds
resampled jointly, the paired per-run regret, the table and the heat map."""

import pytest

from experiments import regret
from experiments.sweep import group_runs


def _run(policy, seed, rmse, mx, profile="blackout", mission="figure8"):
    return {"profile": profile, "mission": mission, "policy": policy, "seed": seed, "error": None,
            "passed": True, "rmse_m": rmse, "max_error_m": mx}  # fmt: skip


def _runs():
    out = []
    for s in range(1, 11):
        wind = 0.01 * s  # a seed's wind makes every policy worse together: the joint resampling keeps that
        out.append(_run("a", s, 0.10 + wind, 0.30 + wind))
        out.append(_run("b", s, 0.20 + 2 * wind, 0.30 + wind + 0.004))
    return out


def test_the_best_policy_has_regret_one_and_the_other_its_ratio_of_means():
    r = regret.regret(_runs())
    a, b = r[("blackout", "a", "figure8")], r[("blackout", "b", "figure8")]
    assert a["rmse_m"]["ratio"] == 1.0 and a["rmse_m"]["best"] == "a"
    mean_a, mean_b = 0.10 + 0.055, 0.20 + 0.11
    assert b["rmse_m"]["ratio"] == pytest.approx(mean_b / mean_a, abs=1e-4)
    assert b["rmse_m"]["excess"] == pytest.approx(mean_b - mean_a, abs=1e-6)
    lo, hi = b["rmse_m"]["ci95"]
    assert lo <= b["rmse_m"]["ratio"] <= hi and hi - lo < 0.1  # paired seeds: a narrow interval
    assert b["max_error_m"]["excess"] == pytest.approx(0.004, abs=1e-6)
    assert regret.no_regret(b["max_error_m"])  # 4 mm above the best: within the bound
    assert not regret.no_regret(b["rmse_m"])


def test_paired_regret_and_the_sweeps_groups(tmp_path):
    runs = _runs() + [_run("a", 1, 0.5, 0.5, profile="nominal")]  # a cell with one policy: no regret
    groups = group_runs(runs)
    by = {(g["profile"], g["policy"]): g for g in groups}
    assert "regret" not in by[("nominal", "a")]
    assert by[("blackout", "b")]["regret"]["rmse_m"]["ratio"] > 1.8
    seed1_b = next(r for r in runs if r["policy"] == "b" and r["seed"] == 1 and r["profile"] == "blackout")
    assert seed1_b["rmse_m_regret"] == pytest.approx(0.22 / 0.11, abs=1e-3)
    md = regret.to_markdown(groups)
    assert "| figure8 | blackout | 1.00x / 1.00x | **2.00x** / 1.01x |" in md
    one = regret.to_markdown(groups, policy="b")
    assert "`a`" in one and "[" in one
    assert regret.worst(groups, "b")["metric"] == "rmse_m"
    pytest.importorskip("matplotlib")
    assert regret.plot_heatmap(groups, tmp_path / "r.png").is_file()
