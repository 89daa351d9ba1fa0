"""`scenario tune` (issue 18): the search space from a policy's options and from a space file, the objective in
units of the no-regret bound, bad input refused by name, and one tuning end to end on a tiny budget whose policy
file round-trips and flies, with the held-out profile and fresh seeds never seen while tuning."""

import json
import math

import pytest
from typer.testing import CliRunner

from experiments import regret
from experiments.cli import app
from experiments.tune import (
    HOLDOUT_SEED0,
    TIE_BREAK,
    TuneError,
    bound_use,
    default_space,
    load_space,
    make_setup,
    score,
)
from uav_agent.config import load_policy_file
from uav_agent.switch import SWITCHES, Policy, PolicySpec, option_defaults


class _Knobs(Policy):
    """A switch with one option of each kind (and one with no scale), to see the default space of each."""

    name = "knobs"

    def __init__(self, x: float = 0.5, n: int = 3, on: bool = True, zero: float = 0.0) -> None:
        super().__init__()


@pytest.fixture
def knobs(monkeypatch):
    monkeypatch.setitem(SWITCHES, "knobs", _Knobs)
    return "knobs"


def test_the_default_space_is_a_log_range_around_each_default(knobs):
    space = default_space(knobs)
    assert (space["x"].low, space["x"].high, space["x"].log) == (0.125, 2.0, True)
    assert (space["n"].kind, space["n"].low, space["n"].high) == (int, 1, 12)
    assert space["on"].choices == (False, True)
    assert space["zero"].fixed and space["zero"].value == 0.0 and "no scale" in space["zero"].why
    plan = default_space("plan")
    for name, d in option_defaults(SWITCHES["plan"]).items():
        assert plan[name].contains(d) and plan[name].low == pytest.approx(d / 4)


def test_a_space_file_overrides_fixes_and_lists(tmp_path, knobs):
    f = tmp_path / "space.toml"
    f.write_text('policy = "knobs"\nsearch = "listed"\n[space]\nx = {low = 0.1, high = 3, log = true}\nn = 5\n')
    space = load_space(f, knobs)
    assert (space["x"].low, space["x"].high, space["x"].why) == (0.1, 3.0, "space file")
    assert space["n"].fixed and space["n"].value == 5
    assert space["on"].fixed and space["on"].value is True and space["on"].why == "not listed"
    f.write_text("[space]\non = {choices = [true]}\nzero = {low = 0, high = 1}\n")
    space = load_space(f, knobs)
    assert space["on"].choices == (True,) and (space["zero"].low, space["zero"].high) == (0.0, 1.0)
    assert not space["x"].fixed  # search = "all": the others keep their default ranges


@pytest.mark.parametrize(
    "text, where",
    [
        ("[space]\nbogus = 1\n", "space.bogus"),
        ("[space]\nx = {low = 1, hi = 2}\n", "space.x.hi"),
        ("[space]\nx = {low = 2, high = 1}\n", "space.x.high"),
        ("[space]\nx = {low = 0, high = 1, log = true}\n", "space.x.low"),
        ("[space]\nn = 2.5\n", "space.n"),
        ("[space]\non = 1\n", "space.on"),
        ("[space]\nx = {choices = []}\n", "space.x.choices"),
        ("ranges = 1\n", "ranges"),
        ('policy = "plan"\n', "policy"),
        ('search = "some"\n', "search"),
        ('search = "listed"\n', "nothing to search"),
        ("[space\n", "not a readable TOML"),
    ],
)
def test_a_bad_space_file_is_refused_naming_the_field(tmp_path, knobs, text, where):
    f = tmp_path / "space.toml"
    f.write_text(text)
    with pytest.raises(TuneError) as err:
        load_space(f, knobs)
    assert err.value.flag == "--space" and where in err.value.message and str(f) in err.value.message


def test_bound_use_is_the_no_regret_bound_as_a_number():
    for best in (0.01, 0.03, 0.05, 0.2, 1.0):
        for ratio in (1.0, 1.05, 1.1, 1.15, 1.3, 2.0, 3.0):
            r = {"ratio": ratio, "excess": round(best * (ratio - 1), 6), "best_mean": best}
            u = bound_use(best * ratio, best)
            assert u >= 0 and (u <= 1.0 + 1e-3) == regret.no_regret(r), (best, ratio, u)
    assert bound_use(0.1, 0.1) == 0.0
    assert bound_use(0.12, 0.1) == pytest.approx(2.0)  # twice the 10 mm allowed
    assert bound_use(0.09, 0.1) == pytest.approx(-1.0)  # the best, by the whole bound


def _run(policy, seed, rmse, mx, profile="blackout", mission="circle"):
    return {"profile": profile, "mission": mission, "policy": policy, "seed": seed, "error": None,
            "rmse_m": rmse, "max_error_m": mx}  # fmt: skip


def test_the_objective_is_the_worst_cell_and_metric():
    runs = []
    for s in (1, 2):
        runs += [_run("edge-only", s, 0.10, 0.30), _run("cand", s, 0.10, 0.36)]  # max error 1.2x: 2x the bound
        runs += [_run("edge-only", s, 0.03, 0.05, "nominal"), _run("cand", s, 0.032, 0.05, "nominal")]  # +2 mm
    s = score(runs, "cand", [("blackout", "circle"), ("nominal", "circle")])
    assert s["worst_bound_use"] == pytest.approx(2.0) and s["worst"]["metric"] == "max_error_m"
    assert s["mean_bound_use"] == pytest.approx((0 + 2.0 + 0.4 + 0) / 4)  # +2 mm of the 5 mm allowed: 0.4
    assert s["objective"] == pytest.approx(2.0 + TIE_BREAK * 0.6)
    assert s["worst"]["profile"] == "blackout" and s["within"] == 3 and len(s["cells"]) == 4
    assert s["worst"]["rival"] == "edge-only"
    better = [dict(r, rmse_m=r["rmse_m"] * 0.9, max_error_m=r["max_error_m"] * 0.8) if r["policy"] == "cand" else r
              for r in runs if r["profile"] == "nominal"]  # fmt: skip
    s = score(better, "cand", [("nominal", "circle")])
    assert s["worst_bound_use"] < 0 and s["worst"]["ratio"] == 1.0 and s["within"] == 2  # the best: below 0


@pytest.mark.parametrize(
    "kw, flag",
    [
        ({"policy": "bogus"}, "--policy"),
        ({"policy": "edge-only"}, "--policy"),
        ({"holdout": ["blackout"]}, "--holdout"),
        ({"against": ["plan"]}, "--against"),
        ({"against": ["nope"]}, "--against"),
        ({"seeds": HOLDOUT_SEED0 + 1}, "--seeds"),
        ({"profiles": ["blackout", "blackout"]}, "--profile"),
        ({"trials": 0}, "--trials"),
        ({"holdout_seeds": 0}, "--holdout-seeds"),
    ],
)
def test_make_setup_refuses_by_flag(kw, flag):
    args = {"policy": "plan", "profiles": ["blackout"], "missions": ["circle"], "seeds": 2, "trials": 2, **kw}
    with pytest.raises(TuneError) as err:
        make_setup(args.pop("policy"), args.pop("profiles"), args.pop("missions"), **args)
    assert err.value.flag == flag


def test_the_default_competitors_and_the_fresh_seeds():
    s = make_setup("plan", ["blackout"], ["circle"], seeds=3, trials=1)
    assert {"edge-only", "onboard-only"} <= set(s.against) and "plan" not in s.against
    assert s.tuning_seeds == [1, 2, 3] and s.fresh_seeds == [1001, 1002, 1003]
    assert not set(s.tuning_seeds) & set(s.fresh_seeds)


@pytest.mark.parametrize(
    "args, flag",
    [
        (["--policy", "bogus"], "--policy"),
        (["--policy", "plan", "--holdout", "blackout"], "--holdout"),
        (["--policy", "plan", "--holdout", "no-such"], "--holdout"),
        (["--policy", "plan", "--against", "plan"], "--against"),
        (["--policy", "plan", "--space", "/nonexistent/space.toml"], "--space"),
        (["--policy", "plan", "--mission", "loop"], "--mission"),
        (["--policy", "plan", "--solve-time", "soon"], "--solve-time"),
    ],
)
def test_scenario_tune_refuses_bad_input_by_name(args, flag):
    r = CliRunner().invoke(app, ["scenario", "tune", "--profile", "blackout", *args, "--quiet"])
    assert r.exit_code == 2 and flag in r.output, r.output


def test_scenario_tune_refuses_a_space_file_naming_the_option(tmp_path):
    f = tmp_path / "space.toml"
    f.write_text("[space]\ndwel = {low = 0.1, high = 3.0, log = true}\n")
    r = CliRunner().invoke(app, ["scenario", "tune", "--policy", "plan", "--profile", "blackout", "--space", str(f)])
    assert r.exit_code == 2 and "--space" in r.output and "space.dwel" in r.output, r.output


def test_scenario_tune_end_to_end_on_a_tiny_budget(tmp_path):
    pytest.importorskip("casadi")
    pytest.importorskip("optuna")
    out = tmp_path / "tune"
    space = tmp_path / "space.toml"  # two options, so a refused candidate is rare and the 2 trials are flown
    space.write_text('search = "listed"\n[space]\ndwell = {low = 0.1, high = 3.0, log = true}\nplan_margin = 0.3\n')
    args = ["scenario", "tune", "--policy", "plan", "--profile", "blackout", "--mission", "circle", "--seeds", "2"]
    args += ["--trials", "2", "--duration", "8", "--against", "edge-only", "--against", "onboard-only"]
    args += ["--holdout", "paper-latency", "--jobs", "2", "--space", str(space), "--out", str(out), "--quiet"]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    result = json.loads((out / "tune.json").read_text())
    flown = [t for t in result["trials"] if t["flown"]]
    assert [t["flown"] for t in flown] == [1, 2] and result["trials"][0]["flown"] == 0
    for t in result["trials"]:
        assert set(t["params"]) == {"dwell"}
        assert t["state"] != "complete" or (math.isfinite(t["objective"]) and len(t["cells"]) == 2)
    best = result["best"]
    done = [t["objective"] for t in result["trials"] if t["state"] == "complete"]
    assert best["objective"] == min(done)
    # a trial flies the space file's fixed value; the default (trial 0) its own
    assert best["options"]["plan_margin"] == (0.5 if best["trial"] == 0 else 0.3)
    # the policy file is the best found, round-trips, and flies
    policy_file = out / "plan-tuned.toml"
    spec = load_policy_file(policy_file)
    assert spec == PolicySpec("plan", best["options"])
    text = policy_file.read_text()
    assert "scenario tune --policy plan" in text and "--trials 2" in text and "seeds 1..2" in text
    # the check where it was not tuned: the held-out profile and fresh seeds, never flown while tuning
    tuning = [r for b in result["runs"]["tuning"].values() for r in b]
    assert {r["profile"] for r in tuning} == {"blackout"} and {r["seed"] for r in tuning} == {1, 2}
    fresh = [r for b in result["runs"]["fresh"].values() for r in b]
    assert {r["profile"] for r in fresh} == {"blackout", "paper-latency"} and {r["seed"] for r in fresh} == {1001, 1002}
    assert result["sets"]["holdout"]["cells"] == ["circle / paper-latency"]
    md = (out / "tune.md").read_text()
    assert "held-out profiles, fresh seeds 1001..1002" in md and "| circle | paper-latency |" in md
    assert "### `plan-tuned`: held-out profiles" in md
    run = CliRunner().invoke(
        app,
        ["scenario", "run", "blackout", "--virtual", "--policy-file", str(policy_file), "--duration", "6"]
        + ["--quiet", "--no-plots", "--out", str(tmp_path / "fly")],
    )
    assert run.exit_code == 0, run.output
    flew = json.loads((tmp_path / "fly" / "config.json").read_text())
    assert flew["policy"] == "plan-tuned" and flew["agent"]["policy"]["options"] == spec.options


class _FakeFlyer:
    """Runs made up from the configs flown (no lab): a competitor flies 0.1 m; the candidate's error grows with
    |log(dwell / 0.5 s)| (best at 0.5 s) and it flaps below 0.2 s. What reaches the runs is what the configs hold."""

    def __init__(self, flap_below=0.2):
        self.configs, self.flap_below = [], flap_below

    @property
    def flown(self):
        return len(self.configs)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        pass

    def fly(self, specs, what):
        self.configs += specs
        out = []
        for c in specs:
            tuned = c.agent.policy.name == "plan"
            dwell = c.agent.policy.options["dwell"] if tuned else 0.5
            e = 0.1 * (1 + abs(math.log(dwell / 0.5))) + 0.001 * c.seed
            out.append({"profile": c.profile, "policy": c.policy, "mission": c.mission, "seed": c.seed,
                        "error": None, "passed": True, "rmse_m": e, "max_error_m": 3 * e,
                        "flaps": int(dwell < self.flap_below)})  # fmt: skip
        return out


def _search(tmp_path, space_text, trials=12, seed=0, **kw):
    pytest.importorskip("optuna")
    from experiments.tune import search, specs

    f = tmp_path / "space.toml"
    f.write_text(space_text)
    setup = make_setup("plan", ["blackout"], ["circle"], seeds=2, trials=trials, against=["edge-only"],
                       space_file=f, sampler_seed=seed, duration_s=8.0, **kw)  # fmt: skip
    flyer = _FakeFlyer()
    competitors = flyer.fly(specs(setup, "edge-only", setup.profiles, setup.tuning_seeds), "edge-only")
    return search(setup, flyer, competitors), flyer


DWELL = 'search = "listed"\n[space]\ndwell = {low = 0.1, high = 3.0, log = true}\n'


def test_the_search_flies_each_candidate_by_its_options_and_finds_the_better_one(tmp_path):
    found, flyer = _search(tmp_path, DWELL)
    trials = found["trials"]
    assert [t["flown"] for t in trials] == list(range(13)) and trials[0]["params"] == {"dwell": 1.0}
    flown = [c for c in flyer.configs if c.agent.policy.name == "plan"]
    assert len(flown) == 13 * 2 and {c.policy for c in flown} == {"plan-tuned"}
    dwells = sorted({c.agent.policy.options["dwell"] for c in flown})
    assert dwells == sorted({t["params"]["dwell"] for t in trials})  # each trial flew its own options
    best = found["best"]
    assert best["objective"] < trials[0]["objective"] and 0.25 <= best["params"]["dwell"] <= 1.0
    assert found["best_spec"] == PolicySpec("plan", {"dwell": best["params"]["dwell"]})
    flapped = [t for t in trials if t["params"]["dwell"] < 0.2]
    assert all(t["state"] == "flaps" for t in flapped) and best["state"] == "complete"
    again, _ = _search(tmp_path, DWELL)
    assert [t["params"] for t in again["trials"]] == [t["params"] for t in trials]  # seeded: reproducible
    other, _ = _search(tmp_path, DWELL, seed=1)
    assert [t["params"] for t in other["trials"]] != [t["params"] for t in trials]


def test_a_refused_candidate_is_recorded_not_flown_and_not_counted(tmp_path):
    space = DWELL + "e_return = {low = 0.05, high = 0.3}\n"  # above e_th (0.15): plan refuses it
    found, flyer = _search(tmp_path, space, trials=6)
    refused = [t for t in found["trials"] if t["state"] == "invalid"]
    assert refused and all("e_return" in t["error"] and t["flown"] is None for t in refused)
    assert [t["flown"] for t in found["trials"] if t["flown"] is not None] == list(range(7))
    assert len([c for c in flyer.configs if c.agent.policy.name == "plan"]) == 7 * 2


def test_the_outputs_of_a_tuning_and_one_with_no_feasible_trial(tmp_path):
    pytest.importorskip("optuna")
    from experiments.tune import run_tune, write_outputs

    f = tmp_path / "space.toml"
    f.write_text(DWELL)
    setup = make_setup("plan", ["blackout"], ["circle", "figure8"], seeds=2, trials=4, against=["edge-only"],
                       holdout=["nominal"], holdout_seeds=3, space_file=f, duration_s=8.0)  # fmt: skip
    result = run_tune(setup, flyer=_FakeFlyer())
    assert not result["errors"] and result["runs_flown"] == 2 * 2 + 5 * 4 + 2 * 2 * 3 * 3
    assert result["sets"]["holdout"]["cells"] == ["circle / nominal", "figure8 / nominal"]
    assert result["sets"]["fresh"]["seeds"] == [1001, 1002, 1003]
    paths = write_outputs(result, tmp_path / "out")
    md = paths["md"].read_text()
    assert md.count("| held-out profiles, fresh seeds 1001..1003 |") == 2 and "## Trials" in md
    assert load_policy_file(paths["policy"]) == PolicySpec("plan", result["best"]["options"])
    assert json.loads(paths["json"].read_text())["best"]["objective"] == result["best"]["objective"]
    # every candidate flaps (the default too): nothing to write as a policy, the trials are kept
    none = run_tune(setup, flyer=_FakeFlyer(flap_below=100.0))
    assert none["best"] is None and "no feasible trial" in none["errors"][0] and len(none["trials"]) == 5
    paths = write_outputs(none, tmp_path / "none")
    assert "policy" not in paths and not (tmp_path / "none" / "plan-tuned.toml").exists()
    assert "no feasible trial" in paths["md"].read_text()


def test_an_interrupted_search_keeps_its_trials_and_flies_no_check(tmp_path):
    pytest.importorskip("optuna")
    from experiments.tune import run_tune

    class Interrupted(_FakeFlyer):
        def fly(self, specs, what):
            if what.startswith("trial 3/"):
                raise KeyboardInterrupt  # Ctrl-C while the third trial flies
            return super().fly(specs, what)

    f = tmp_path / "space.toml"
    f.write_text(DWELL)
    setup = make_setup("plan", ["blackout"], ["circle"], seeds=2, trials=5, against=["edge-only"], holdout=["nominal"],
                       space_file=f, duration_s=8.0)  # fmt: skip
    flyer = Interrupted()
    result = run_tune(setup, flyer=flyer)
    assert result["interrupted"] and "interrupted" in result["errors"][0]
    assert [t["flown"] for t in result["trials"]] == [0, 1, 2] and result["best"] is not None
    assert result["sets"]["fresh"] is None and result["sets"]["holdout"] is None
    assert {c.seed for c in flyer.configs} == {1, 2}  # nothing flown on the fresh seeds


async def test_sigterm_stops_a_tuning_and_keeps_its_trials(tmp_path):
    """SIGTERM (as Ctrl-C) during the search: the trials so far are written, exit 130 (a real process and signal)."""
    pytest.importorskip("casadi")
    pytest.importorskip("optuna")
    import asyncio
    import signal
    import sys
    from pathlib import Path

    out = tmp_path / "tune"
    args = ["scenario", "tune", "--policy", "plan", "--profile", "blackout", "--seeds", "1", "--trials", "50"]
    args += ["--duration", "8", "--against", "edge-only", "--jobs", "1", "--out", str(out)]
    proc = await asyncio.create_subprocess_exec(
        str(Path(sys.executable).with_name("uavedge")), *args, stderr=asyncio.subprocess.PIPE
    )
    try:
        while b" 1/50: " not in (line := await asyncio.wait_for(proc.stderr.readline(), 120.0)):  # trial 1 flown
            assert line, "the tuning ended before its first trial"
    finally:
        proc.send_signal(signal.SIGTERM)
    rest = await asyncio.wait_for(proc.stderr.read(), 120.0)
    assert await asyncio.wait_for(proc.wait(), 30.0) == 130, rest.decode()
    result = json.loads((out / "tune.json").read_text())
    assert result["interrupted"] and 2 <= len(result["trials"]) < 51
    assert (out / "plan-tuned.toml").is_file() and "interrupted" in (out / "tune.md").read_text()
