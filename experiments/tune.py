"""Tuning a switch policy for no regret in the virtual-time lab (issue 18): ``uavedge scenario tune``.

A policy's options (the switch class's keyword arguments, :func:`uav_agent.switch.option_types`) are searched with
optuna's TPE sampler (seeded, so a tuning is reproducible) to minimise the worst regret over the cells
(profile x mission) it is tuned on. Regret is :mod:`experiments.regret`'s: in a cell, a policy's mean over the best
mean of any policy flown there, on ``rmse_m`` and ``max_error_m``. The competitors (``against``: by default both
pure strategies and every other shipped policy) are flown once per cell and seed; each trial flies its candidate on
the same seeds (the same wind, noise and link draws), so the comparison is paired.

**The objective** is the no-regret bound made a number. The issue's bound holds in a cell when the policy is within
10 % of the best *or* within 5 mm of it (:func:`experiments.regret.no_regret`), i.e. when its excess over the best
mean is at most ``allowed = max(0.10 x best, 5 mm)``. A cell's *bound use* (:func:`bound_use`) is the candidate's
mean minus the best mean of the others, over the allowed excess: 1 on the bound, 2 twice the allowed excess, 0 as
good as the best other, negative better than all of them. The objective is the worst bound use over the tuned cells
and both metrics (``worst <= 1``: no regret in every tuned cell), plus ``TIE_BREAK`` x their mean: a cell where the
candidate and another policy fly the same (the max error of a flight that never left the edge equals edge-only's)
pins the worst at 0 whatever the options do elsewhere, and the mean then says which options are better in the other
cells. Below 1 the sampler keeps pushing the worst cell further inside the bound, past the others too (a plain worst
ratio would stop at 1.00x, flat, once the candidate is the best everywhere; ``max(ratio - 1.10, excess - 0.005)``
would ask for both halves of an "or").
A candidate whose options the switch refuses (``e_return > e_th``,
say) is not flown and not counted against the trials; it, a candidate whose run fails and one that flaps in any
tuning run (the issue: no flap in any seed of any cell; ``allow_flaps`` to score it anyway) are infeasible trials
(an optuna constraint, so TPE learns to avoid the region), recorded, never silently dropped.

**The search space**, by default from the options' defaults: a float option with a positive default on a log scale
from default / 4 to default x 4, an int option likewise (from at least 1), a bool both ways; an option whose default
is 0, negative or infinite has no scale to search around and stays at its default unless a space file gives it a
range. A space file (TOML) overrides that::

    policy = "plan"          # optional: refuse the file for another policy
    search = "all"           # or "listed": only the options below are searched, the others stay at their defaults
    [space]
    dwell = {low = 0.1, high = 3.0, log = true}
    max_dwell = {low = 2, high = 32}
    e_th = 0.15              # held at this value
    some_flag = {choices = [true, false]}

**Against over-fitting**: the policy found is flown again, with the competitors and its own defaults, on seeds never
used in tuning (``holdout_seeds``, 1001..1000+N) on the tuned profiles and on held-out profiles (``holdout``) that
the search never saw; the report puts the three side by side.

Outputs (:func:`write_outputs`): the best policy file ``<policy>-tuned.toml`` (``uav fly --policy-file``,
``scenario run/sweep --policy-file``), ``tune.json`` (every trial, the best, the regret tables) and ``tune.md``.
"""

from __future__ import annotations

import math
import os
import shlex
import time
import tomllib
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from experiments import regret
from experiments.config import RunConfig, run_config
from experiments.pool import process_pool
from experiments.sweep import group_runs, run_one
from uav_agent.config import load_policy_file, policy_file_text
from uav_agent.switch import POLICIES, SWITCHES, OptionValue, PolicyError, PolicySpec, option_defaults, option_types
from uavedge import atomic
from uavedge.configs import ConfigError

if TYPE_CHECKING:
    import optuna

SCALE = 4.0  # a default range: default / SCALE .. default x SCALE, on a log scale
HOLDOUT_SEED0 = 1000  # fresh seeds: HOLDOUT_SEED0 + 1 .. (tuning seeds are 1..K, K <= MAX_SEEDS)
MAX_SEEDS = 1000
TIE_BREAK = 0.05  # the objective: the worst bound use + TIE_BREAK x the mean bound use over the cells
MAX_REFUSED = 200  # candidates in a row the switch refuses before a tuning gives up (its --space is mostly invalid)
SPACE_FIELDS = ("low", "high", "log", "choices")
SPACE_TOP = ("policy", "search", "space")
SETS = (
    ("tuned", "tuned profiles, tuning seeds (in sample)"),
    ("fresh", "tuned profiles, fresh seeds"),
    ("holdout", "held-out profiles, fresh seeds"),
)


class TuneError(ValueError):
    """Bad input to a tuning, naming the flag (``flag``) at fault."""

    def __init__(self, flag: str, message: str) -> None:
        super().__init__(f"{flag}: {message}")
        self.flag, self.message = flag, message


class TuneRunError(RuntimeError):
    """The lab could not give what a tuning needs (a competitor's run failed, a run has no tracking error)."""


# ------------------------------------------------------------------------------------------------------------
# the search space
# ------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Dim:
    """One option's place in the search: between ``low`` and ``high`` (``log``: on a log scale) or one of
    ``choices``; or ``fixed`` at ``value``. ``why`` says where the range came from."""

    name: str
    kind: type
    low: float | None = None
    high: float | None = None
    log: bool = False
    choices: tuple[OptionValue, ...] = ()
    fixed: bool = False
    value: OptionValue | None = None
    why: str = "default"

    def distribution(self) -> optuna.distributions.BaseDistribution:
        from optuna.distributions import CategoricalDistribution, FloatDistribution, IntDistribution

        if self.choices:
            return CategoricalDistribution(self.choices)
        assert self.low is not None and self.high is not None and not self.fixed
        if self.kind is int:
            return IntDistribution(int(self.low), int(self.high), log=self.log)
        return FloatDistribution(float(self.low), float(self.high), log=self.log)

    def contains(self, v: OptionValue) -> bool:
        if self.fixed:
            return v == self.value
        if self.choices:
            return v in self.choices
        assert self.low is not None and self.high is not None
        return self.low <= v <= self.high

    def describe(self) -> str:
        if self.fixed:
            return f"fixed at {_fmt(self.value)}"
        if self.choices:
            return "one of " + ", ".join(_fmt(c) for c in self.choices)
        return f"{_fmt(self.low)} .. {_fmt(self.high)}" + (" (log)" if self.log else "")

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"type": self.kind.__name__, "why": self.why}
        if self.fixed:
            out["fixed"] = self.value
        elif self.choices:
            out["choices"] = list(self.choices)
        else:
            out.update(low=self.low, high=self.high, log=self.log)
        return out


def _fmt(v: object) -> str:
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def default_space(policy: str) -> dict[str, Dim]:
    """The search space of ``policy``'s options derived from their defaults (see the module's docstring)."""
    kind = SWITCHES[policy]
    defaults = option_defaults(kind)
    out: dict[str, Dim] = {}
    for name, typ in option_types(kind).items():
        d = defaults.get(name)
        if typ is bool:
            out[name] = Dim(name, bool, choices=(False, True))
        elif isinstance(d, int | float) and not isinstance(d, bool) and math.isfinite(d) and d > 0:
            if typ is int:
                out[name] = Dim(name, int, low=max(1, int(d // SCALE)), high=max(2, int(d * SCALE)), log=True)
            else:
                out[name] = Dim(name, float, low=d / SCALE, high=d * SCALE, log=True)
        else:
            out[name] = Dim(name, typ, fixed=True, value=d, why=f"default {d!r}: no scale to search around")
    return out


def load_space(path: str | Path, policy: str) -> dict[str, Dim]:
    """``policy``'s search space with a space file's overrides (see the module's docstring); a TuneError naming
    ``--space``, the file and the field for anything it cannot use."""
    p = Path(path)

    def bad(where: str, message: str) -> TuneError:
        return TuneError("--space", f"{p}: {where}: {message}")

    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise TuneError("--space", f"{p}: not a readable TOML space file: {exc}") from None
    for key in data:
        if key not in SPACE_TOP:
            raise bad(key, f"unknown field (a space file has {', '.join(SPACE_TOP)})")
    if data.get("policy", policy) != policy:
        raise bad("policy", f"the file is for {data['policy']!r}, not --policy {policy}")
    search = data.get("search", "all")
    if search not in ("all", "listed"):
        raise bad("search", f"expected 'all' or 'listed', got {search!r}")
    table = data.get("space", {})
    if not isinstance(table, dict):
        raise bad("space", "must be a table of the policy's options")
    base = default_space(policy)
    out = dict(base)
    if search == "listed":
        defaults = option_defaults(SWITCHES[policy])
        out = {n: Dim(n, d.kind, fixed=True, value=defaults.get(n), why="not listed") for n, d in base.items()}
    for name, entry in table.items():
        if name not in base:
            raise bad(f"space.{name}", f"{policy} has no such option; its options: {', '.join(base) or 'none'}")
        out[name] = _space_entry(name, base[name].kind, entry, lambda f, m: bad(f, m))
    if not any(not d.fixed for d in out.values()):
        raise bad("space", "nothing to search: every option is fixed")
    return out


def _space_entry(name: str, kind: type, entry: object, bad: Callable[[str, str], TuneError]) -> Dim:
    """One option's entry of a space file: a value (held fixed) or {low, high, log} or {choices}."""
    where = f"space.{name}"
    if not isinstance(entry, dict):
        return Dim(name, kind, fixed=True, value=_typed(entry, kind, where, bad), why="space file")
    for key in entry:
        if key not in SPACE_FIELDS:
            raise bad(f"{where}.{key}", f"unknown field (an option's range has {', '.join(SPACE_FIELDS)})")
    if "choices" in entry:
        if set(entry) != {"choices"}:
            raise bad(where, "give choices or low/high, not both")
        choices = entry["choices"]
        if not isinstance(choices, list) or not choices:
            raise bad(f"{where}.choices", "must be a non-empty list")
        typed = tuple(dict.fromkeys(_typed(c, kind, f"{where}.choices", bad) for c in choices))
        return Dim(name, kind, choices=typed, why="space file")
    if kind is bool:
        raise bad(where, "a true/false option takes choices = [true, false] or a value")
    if "low" not in entry or "high" not in entry:
        raise bad(where, "needs low and high (or choices)")
    low, high = (_typed(entry[k], kind, f"{where}.{k}", bad) for k in ("low", "high"))
    log = entry.get("log", False)
    if not isinstance(log, bool):
        raise bad(f"{where}.log", f"expected true or false, got {log!r}")
    if not low < high:
        raise bad(f"{where}.high", f"must be above low ({_fmt(low)}), got {_fmt(high)}")
    if log and not low > 0:
        raise bad(f"{where}.low", f"a log scale needs low > 0, got {_fmt(low)}")
    return Dim(name, kind, low=low, high=high, log=log, why="space file")


def _typed(v: object, kind: type, where: str, bad: Callable[[str, str], TuneError]) -> OptionValue:
    if kind is bool:
        if isinstance(v, bool):
            return v
    elif isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v):
        if kind is float:
            return float(v)
        if float(v).is_integer():
            return int(v)
    raise bad(where, f"expected {kind.__name__}, got {v!r}")


# ------------------------------------------------------------------------------------------------------------
# the setup
# ------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TuneSetup:
    """One tuning: what is tuned (``policy`` over ``space``), where (``profiles`` x ``missions``, seeds 1..``seeds``),
    against what (``against``), for how long (``trials``), and where the result is checked (``holdout`` profiles and
    the tuned ones, on ``holdout_seeds`` fresh seeds). ``run_kw``: the runs' other flags (:func:`run_config`)."""

    policy: str
    profiles: tuple[str, ...]
    missions: tuple[str, ...]
    seeds: int
    trials: int
    space: dict[str, Dim]
    against: tuple[str, ...]
    holdout: tuple[str, ...] = ()
    holdout_seeds: int = 0
    sampler_seed: int = 0
    jobs: int = 1
    space_file: str | None = None
    allow_flaps: bool = False
    run_kw: dict[str, Any] = field(default_factory=dict)

    @property
    def label(self) -> str:
        """The tuned candidate's label in the runs (and the policy file's stem)."""
        return f"{self.policy}-tuned"

    @property
    def tuning_seeds(self) -> list[int]:
        return list(range(1, self.seeds + 1))

    @property
    def fresh_seeds(self) -> list[int]:
        return list(range(HOLDOUT_SEED0 + 1, HOLDOUT_SEED0 + 1 + self.holdout_seeds))

    @property
    def searched(self) -> dict[str, Dim]:
        return {n: d for n, d in self.space.items() if not d.fixed}

    def command(self) -> str:
        """The command that makes this tuning (for the policy file and the report)."""
        words = ["uavedge", "scenario", "tune", "--policy", self.policy]
        words += [w for p in self.profiles for w in ("--profile", p)]
        words += [w for m in self.missions for w in ("--mission", m)]
        words += ["--seeds", str(self.seeds), "--trials", str(self.trials)]
        words += [w for p in self.holdout for w in ("--holdout", p)]
        words += ["--holdout-seeds", str(self.holdout_seeds), "--sampler-seed", str(self.sampler_seed)]
        if self.against != default_against(self.policy):
            words += [w for a in self.against for w in ("--against", a)]
        if self.space_file:
            words += ["--space", self.space_file]
        if self.allow_flaps:
            words.append("--allow-flaps")
        flags = {"duration_s": "--duration", "plant": "--plant", "solve_time": "--solve-time", "fallback": "--fallback"}
        for key, flag in flags.items():
            if self.run_kw.get(key) is not None:
                words += [flag, _fmt(self.run_kw[key])]
        return shlex.join(words)


def default_against(policy: str) -> tuple[str, ...]:
    """The competitors by default: every shipped policy but the one tuned (both pure strategies among them)."""
    return tuple(p for p in POLICIES if p != policy)


def make_setup(
    policy: str,
    profiles: list[str],
    missions: list[str],
    *,
    seeds: int,
    trials: int,
    holdout: list[str] | tuple[str, ...] = (),
    holdout_seeds: int | None = None,
    against: list[str] | tuple[str, ...] = (),
    space_file: str | Path | None = None,
    sampler_seed: int = 0,
    jobs: int = 1,
    allow_flaps: bool = False,
    **run_kw: Any,
) -> TuneSetup:
    """A checked :class:`TuneSetup` (a TuneError names the flag at fault). The profiles and missions are the
    caller's to check (they load them)."""
    if policy not in SWITCHES:
        raise TuneError("--policy", f"unknown policy {policy!r}; choose one of {', '.join(POLICIES)}")
    if not option_types(SWITCHES[policy]):
        raise TuneError("--policy", f"{policy} has no options to tune")
    _unique(profiles, "--profile")
    _unique(missions, "--mission")
    _unique(holdout, "--holdout")
    if not profiles:
        raise TuneError("--profile", "give at least one profile to tune on")
    for p in holdout:
        if p in profiles:
            raise TuneError("--holdout", f"{p!r} is tuned on (--profile): a held-out profile must be one it never saw")
    if not 1 <= seeds <= MAX_SEEDS:
        raise TuneError("--seeds", f"must be between 1 and {MAX_SEEDS} (fresh seeds start at {HOLDOUT_SEED0 + 1})")
    if not 1 <= trials <= 100_000:
        raise TuneError("--trials", f"must be between 1 and 100000, got {trials}")
    n_fresh = seeds if holdout_seeds is None else holdout_seeds
    if not 1 <= n_fresh <= MAX_SEEDS:
        raise TuneError("--holdout-seeds", f"must be between 1 and {MAX_SEEDS}, got {n_fresh}")
    if jobs < 1:
        raise TuneError("--jobs", f"must be >= 1, got {jobs}")
    competitors = tuple(against) or default_against(policy)
    _unique(list(competitors), "--against")
    for a in competitors:
        if a == policy:
            raise TuneError("--against", f"{a} is the policy tuned (its defaults are flown as the reference anyway)")
        if a.endswith(".toml"):
            try:
                load_policy_file(a)
            except ValueError as exc:
                raise TuneError("--against", str(exc)) from None
            if Path(a).stem in (policy, f"{policy}-tuned"):
                raise TuneError("--against", f"{a}: its label {Path(a).stem!r} is the tuned policy's; rename the file")
        elif a not in SWITCHES:
            raise TuneError("--against", f"unknown policy {a!r}; choose from {', '.join(POLICIES)} or a .toml file")
    space = load_space(space_file, policy) if space_file is not None else default_space(policy)
    if not any(not d.fixed for d in space.values()):
        raise TuneError("--policy", f"{policy}: no option has a default to search around; give ranges in --space")
    return TuneSetup(
        policy=policy,
        profiles=tuple(profiles),
        missions=tuple(missions),
        seeds=seeds,
        trials=trials,
        space=space,
        against=competitors,
        holdout=tuple(holdout),
        holdout_seeds=n_fresh,
        sampler_seed=sampler_seed,
        jobs=jobs,
        space_file=None if space_file is None else str(space_file),
        allow_flaps=allow_flaps,
        run_kw={k: v for k, v in run_kw.items() if v is not None},
    )


def _unique(items: list[str] | tuple[str, ...], flag: str) -> None:
    seen: set[str] = set()
    for x in items:
        if x in seen:
            raise TuneError(flag, f"{x!r} given twice")
        seen.add(x)


# ------------------------------------------------------------------------------------------------------------
# flying
# ------------------------------------------------------------------------------------------------------------

OnRun = Callable[[str, int, int], None]


class Flyer:
    """Flies batches of virtual runs (:func:`experiments.sweep.run_one`) in one process pool kept for the whole
    tuning, so that each worker's imports and compiled solver are paid once, not once per trial."""

    def __init__(self, jobs: int, on_run: OnRun | None = None) -> None:
        self.jobs, self.on_run = jobs, on_run
        self.pool: ProcessPoolExecutor | None = None
        self.flown = 0

    def __enter__(self) -> Flyer:
        if self.jobs > 1:
            self.pool = process_pool(self.jobs)
        return self

    def __exit__(self, *exc: object) -> None:
        if self.pool is not None:
            self.pool.shutdown(cancel_futures=True)

    def fly(self, specs: list[RunConfig], what: str) -> list[dict[str, Any]]:
        runs = []
        for r in self._results(specs):
            runs.append(r)
            self.flown += 1
            if self.on_run is not None:
                self.on_run(what, len(runs), len(specs))
        return sorted(runs, key=lambda r: (r["profile"], r["policy"], r["mission"], r["seed"]))

    def _results(self, specs: list[RunConfig]) -> Iterator[dict[str, Any]]:
        if self.pool is None:
            yield from (run_one(s) for s in specs)
            return
        futures = [self.pool.submit(run_one, s) for s in specs]
        for f in as_completed(futures):
            yield f.result()


def specs(
    setup: TuneSetup,
    policy: str,
    profiles: tuple[str, ...] | list[str],
    seeds: list[int],
    *,
    options: dict[str, OptionValue] | None = None,
    label: str | None = None,
) -> list[RunConfig]:
    """Every profile x mission x seed flown by ``policy`` (a name or a policy file; ``options``: its options,
    given as ``uav fly --policy-opt NAME=VALUE`` so the candidate is built by the agent's own parser)."""
    which: dict[str, Any] = {"policy_file": policy} if policy.endswith(".toml") else {"policy": policy}
    opts = tuple(w for k, v in sorted((options or {}).items()) for w in ("--policy-opt", f"{k}={_opt_text(v)}"))
    out = []
    for p in profiles:
        for m in setup.missions:
            for s in seeds:
                cfg = run_config(
                    p, mission=m, seed=s, virtual=True, plots=False, agent_args=opts, **which, **setup.run_kw
                )
                out.append(cfg.replace(policy=label) if label is not None else cfg)
    return out


def _opt_text(v: OptionValue) -> str:
    return str(v).lower() if isinstance(v, bool) else repr(v)


def _copies(*batches: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [dict(r) for b in batches for r in b]


def check_competitors(runs: list[dict[str, Any]]) -> None:
    """A TuneRunError if a competitor's run failed or has no tracking error (the cell's best would be wrong)."""
    for r in runs:
        where = f"{r['profile']} / {r['policy']} / {r['mission']} seed {r['seed']}"
        if r["error"] is not None:
            raise TuneRunError(f"a competitor's run failed ({where}): {r['error']}")
        missing = [m for m in regret.REGRET_METRICS if r.get(m) is None]
        if missing:
            raise TuneRunError(
                f"{where} has no {', '.join(missing)}: is --duration ({r['duration_s']:g} s) past the lead-in?"
            )


# ------------------------------------------------------------------------------------------------------------
# scoring
# ------------------------------------------------------------------------------------------------------------


def bound_use(mean: float, rival: float) -> float:
    """A policy's ``mean`` in a cell against ``rival``, the best mean of the other policies there, in units of the
    no-regret bound: ``(mean - rival) / max((ratio bound - 1) x rival, excess bound)``. Above 0 it is the policy's
    excess over the cell's best divided by the excess the bound allows, so ``<= 1`` is exactly
    :func:`experiments.regret.no_regret` (2: twice the allowed excess); 0: as good as the best other; below 0 the
    policy is the best of the cell by that share of the bound (so a search keeps a gradient once it is the best)."""
    allowed = max((regret.NO_REGRET_RATIO - 1.0) * rival, regret.NO_REGRET_EXCESS_M)
    return round((mean - rival) / allowed, 4)


def score(runs: list[dict[str, Any]], label: str, cells: list[tuple[str, str]]) -> dict[str, Any]:
    """``label``'s regret in each of ``cells`` (profile, mission) on both metrics, against every other policy in
    ``runs`` (:func:`experiments.regret.regret`), with its bound use against the best of them (``rival``): the
    cells, the worst (the objective is its bound use) and how many cells are within the bound."""
    table = regret.regret(runs)
    out = []
    for profile, mission in cells:
        others = {p: v for (pr, p, mi), v in table.items() if (pr, mi) == (profile, mission) and p != label}
        for metric in regret.REGRET_METRICS:
            r = table.get((profile, label, mission), {}).get(metric)
            means = {p: v[metric]["mean"] for p, v in others.items() if metric in v}
            if r is None or not means:
                raise TuneRunError(f"{label} has no {metric} regret in {profile} / {mission}")
            rival = min(means, key=lambda p: means[p])
            row = {"profile": profile, "mission": mission, "metric": metric, **r}
            row.pop("ci95", None)
            row.update(rival=rival, rival_mean=means[rival], bound_use=bound_use(r["mean"], means[rival]))
            out.append({**row, "no_regret": regret.no_regret(r)})
    worst = max(out, key=lambda c: c["bound_use"])
    mean = sum(c["bound_use"] for c in out) / len(out)
    return {
        "objective": round(worst["bound_use"] + TIE_BREAK * mean, 5),
        "worst_bound_use": worst["bound_use"],
        "mean_bound_use": round(mean, 4),
        "worst": worst,
        "within": sum(1 for c in out if c["no_regret"]),
        "cells": out,
    }


def _describe(worst: dict[str, Any]) -> str:
    return (
        f"{worst['mission']} / {worst['profile']} {worst['metric']}: {worst['mean'] / worst['rival_mean']:.2f}x "
        f"the best other, `{worst['rival']}` ({1000 * (worst['mean'] - worst['rival_mean']):+.1f} mm)"
    )


# ------------------------------------------------------------------------------------------------------------
# the search
# ------------------------------------------------------------------------------------------------------------

OnTrial = Callable[[dict[str, Any], dict[str, Any] | None], None]


def _candidate(setup: TuneSetup, params: dict[str, Any]) -> tuple[PolicySpec | None, str | None]:
    """The policy of a trial's parameters (with the fixed options), or the complaint about them: the switch's own
    checks, or the run's (a plan margin the edge's horizon cannot cover), as a run of it would be refused."""
    options = {n: d.value for n, d in setup.space.items() if d.fixed and d.value is not None}
    options.update(params)
    try:
        spec = PolicySpec(setup.policy, options)
        specs(setup, setup.policy, setup.profiles[:1], setup.tuning_seeds[:1], options=spec.options)
    except (PolicyError, ConfigError) as exc:
        return None, str(exc)
    return spec, None


def _evaluate(
    setup: TuneSetup, flyer: Flyer, competitors: list[dict[str, Any]], spec: PolicySpec, label: str, what: str
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Fly ``spec`` on the tuning cells and seeds and score it against the competitors' runs."""
    runs = flyer.fly(
        specs(setup, setup.policy, setup.profiles, setup.tuning_seeds, options=spec.options, label=label), what
    )
    failed = [r for r in runs if r["error"] is not None or any(r.get(m) is None for m in regret.REGRET_METRICS)]
    if failed:
        f = failed[0]
        why = f["error"] or "no tracking error"
        return {"state": "failed", "error": f"{f['profile']} / {f['mission']} seed {f['seed']}: {why}"}, runs
    cells = [(p, m) for p in setup.profiles for m in setup.missions]
    s = score(_copies(competitors, runs), label, cells)
    flaps = sum(int(r.get("flaps") or 0) for r in runs)
    state = "flaps" if flaps and not setup.allow_flaps else "complete"  # the issue: no flap in any seed of any cell
    return {"state": state, **s, "flaps": flaps}, runs


def _trial(
    setup: TuneSetup,
    flyer: Flyer,
    competitors: list[dict[str, Any]],
    study: optuna.Study,
    dists: dict[str, optuna.distributions.BaseDistribution],
    n: int,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Ask TPE for a candidate, fly it (as the ``n``-th flown trial) and score it, and tell TPE the objective. A
    candidate the switch refuses (its own checks: ``e_return <= e_th`` ...) is not flown; it and a candidate whose
    run fails are told to TPE as infeasible (a violated constraint), so that it learns to avoid them."""
    trial = study.ask(dists)
    spec, problem = _candidate(setup, trial.params)
    rec: dict[str, Any]
    runs: list[dict[str, Any]] = []
    if spec is None:
        rec = {"state": "invalid", "error": problem, "flown": None}
    else:
        rec, runs = _evaluate(setup, flyer, competitors, spec, setup.label, f"trial {n}/{setup.trials}")
        rec["flown"] = n
    rec = {"params": dict(trial.params), **rec}
    trial.set_constraint("feasible", 0.0 if rec["state"] == "complete" else 1.0)
    study.tell(trial, float(rec.get("objective", math.inf)))
    return rec, runs


def search(
    setup: TuneSetup, flyer: Flyer, competitors: list[dict[str, Any]], on_trial: OnTrial | None = None
) -> dict[str, Any]:
    """The default (the reference, trial 0) and ``setup.trials`` flown TPE trials (candidates the switch refuses
    are recorded and told to TPE but not counted, up to MAX_REFUSED in a row): every trial's record, the best's runs."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(direction="minimize", sampler=optuna.samplers.TPESampler(seed=setup.sampler_seed))
    dists = {n: d.distribution() for n, d in setup.searched.items()}
    default = PolicySpec(setup.policy)
    ref, ref_runs = _evaluate(setup, flyer, competitors, default, setup.label, "the default")
    ref = {"trial": 0, "flown": 0, "params": {n: default.options[n] for n in dists}, **ref}
    ref["in_study"] = all(d.contains(default.options[n]) for n, d in setup.space.items())
    if ref["in_study"]:  # TPE starts from what the default showed
        feasible = {"feasible": 0.0 if ref["state"] == "complete" else 1.0}
        value = float(ref.get("objective", math.inf))
        study.add_trial(
            optuna.trial.create_trial(params=ref["params"], distributions=dists, value=value, constraints=feasible)
        )
    records, best, best_runs = [ref], ref if ref["state"] == "complete" else None, ref_runs
    if on_trial is not None:
        on_trial(ref, best)
    stopped = None
    try:
        for n in range(1, setup.trials + 1):
            for _ in range(MAX_REFUSED):
                rec, runs = _trial(setup, flyer, competitors, study, dists, n)
                rec = {"trial": len(records), **rec}
                records.append(rec)
                if rec["state"] == "complete" and (best is None or rec["objective"] < best["objective"]):
                    best, best_runs = rec, runs
                if on_trial is not None:
                    on_trial(rec, best)
                if rec["state"] != "invalid":
                    break
            else:
                stopped = f"{MAX_REFUSED} candidates in a row refused by {setup.policy}: narrow the --space"
                break
    except KeyboardInterrupt:
        stopped = "interrupted"  # the trials so far are kept
    best_spec = None if best is None else _candidate(setup, best["params"])[0] if best["trial"] else default
    return {
        "trials": records,
        "best": best,
        "best_spec": best_spec,
        "best_runs": best_runs,
        "default_runs": ref_runs,
        "stopped": stopped,
    }


# ------------------------------------------------------------------------------------------------------------
# checking the result where it was not tuned
# ------------------------------------------------------------------------------------------------------------


def _set_tables(
    comp: list[dict[str, Any]], default_runs: list[dict[str, Any]], tuned_runs: list[dict[str, Any]], setup: TuneSetup
) -> dict[str, Any]:
    """One set of cells (the tuned cells in sample, or on fresh seeds, or the held-out ones): each cell's regret of
    the default and of the tuned policy against the competitors, and the sweep's groups (with CIs) of each."""
    default_groups = group_runs(_copies(comp, default_runs))
    tuned_groups = group_runs(_copies(comp, tuned_runs))
    cells = sorted({(r["profile"], r["mission"]) for r in tuned_runs})
    return {
        "cells": [f"{m} / {p}" for p, m in cells],
        "seeds": sorted({r["seed"] for r in tuned_runs}),
        "default": score(_copies(comp, default_runs), setup.policy, cells),
        "tuned": score(_copies(comp, tuned_runs), setup.label, cells),
        "default_groups": [g for g in default_groups if g["policy"] == setup.policy],
        "tuned_groups": [g for g in tuned_groups if g["policy"] == setup.label],
        "groups": tuned_groups,
    }


def validate(setup: TuneSetup, flyer: Flyer, best: PolicySpec) -> dict[str, list[dict[str, Any]]]:
    """The competitors, the default and the tuned policy on the fresh seeds, on the tuned and held-out profiles."""
    where = (*setup.profiles, *setup.holdout)
    seeds = setup.fresh_seeds
    comp = flyer.fly([c for a in setup.against for c in specs(setup, a, where, seeds)], "fresh seeds: competitors")
    check_competitors(comp)
    default = flyer.fly(specs(setup, setup.policy, where, seeds), f"fresh seeds: {setup.policy}")
    if best == PolicySpec(setup.policy):  # the default won: the same runs, its label
        tuned = [{**r, "policy": setup.label} for r in default]
    else:
        tuned = flyer.fly(
            specs(setup, setup.policy, where, seeds, options=best.options, label=setup.label), "fresh seeds: tuned"
        )
    for r in (*default, *tuned):
        if r["error"] is not None:
            raise TuneRunError(f"{r['profile']} / {r['policy']} / {r['mission']} seed {r['seed']}: {r['error']}")
    return {"competitors": comp, "default": default, "tuned": tuned}


def run_tune(
    setup: TuneSetup, on_run: OnRun | None = None, on_trial: OnTrial | None = None, flyer: Flyer | None = None
) -> dict[str, Any]:
    """Tune ``setup.policy``: fly the competitors, search, fly the best where it was not tuned; the result (JSON).
    ``flyer``: what flies the runs (default: a :class:`Flyer` of ``setup.jobs`` processes). A search stopped
    (Ctrl-C, a space the switch keeps refusing) or a check that fails is in ``errors``; what was done is kept."""
    try:
        import optuna  # noqa: F401
    except ImportError:
        raise TuneRunError("scenario tune needs optuna: pip install 'uavedge[tune]'") from None
    t0 = time.perf_counter()
    errors: list[str] = []
    check: dict[str, list[dict[str, Any]]] | None = None
    with flyer or Flyer(setup.jobs, on_run) as flyer:
        comp = flyer.fly(
            [c for a in setup.against for c in specs(setup, a, setup.profiles, setup.tuning_seeds)], "competitors"
        )
        check_competitors(comp)
        found = search(setup, flyer, comp, on_trial)
        best: PolicySpec | None = found["best_spec"]
        if found["stopped"]:
            errors.append(f"search stopped: {found['stopped']} (the fresh seeds and held-out profiles not flown)")
        if best is None:
            errors.append("no feasible trial: every candidate was refused, failed or flapped (see the trials)")
        elif found["stopped"] != "interrupted":
            try:
                check = validate(setup, flyer, best)
            except TuneRunError as exc:
                errors.append(f"the check on fresh seeds failed: {exc}")
            except KeyboardInterrupt:
                found["stopped"] = "interrupted"
                errors.append("interrupted while flying the fresh seeds and held-out profiles (not reported)")
        flown = flyer.flown
    default_runs = [{**r, "policy": setup.policy} for r in found["default_runs"]]  # flown as the candidate
    sets: dict[str, Any] = {"tuned": None, "fresh": None, "holdout": None}
    if best is not None:
        sets["tuned"] = _set_tables(comp, default_runs, found["best_runs"], setup)
    for name, profiles in (("fresh", setup.profiles), ("holdout", setup.holdout)):
        pick = [
            [r for r in (check or {}).get(k, []) if r["profile"] in profiles]
            for k in ("competitors", "default", "tuned")
        ]
        sets[name] = _set_tables(pick[0], pick[1], pick[2], setup) if pick[2] else None
    best_record = None if best is None else {**found["best"], "options": best.options, "changed": best.changed()}
    return {
        "command": setup.command(),
        "policy": setup.policy,
        "label": setup.label,
        "profiles": list(setup.profiles),
        "missions": list(setup.missions),
        "seeds": setup.tuning_seeds,
        "holdout": list(setup.holdout),
        "holdout_seeds": setup.fresh_seeds,
        "against": list(setup.against),
        "sampler": {"name": "optuna TPESampler", "seed": setup.sampler_seed, "trials": setup.trials},
        "objective": "the worst over the tuned cells and both metrics of the bound use, (mean - best other mean) / "
        f"max(0.10 x best other, 5 mm) (<= 1: no regret; < 0: better than every other policy), + {TIE_BREAK:g} x "
        "its mean over them",
        "space": {n: d.to_json() for n, d in setup.space.items()},
        "run": dict(setup.run_kw),
        "trials": found["trials"],
        "best": best_record,
        "sets": sets,
        "runs": {"tuning": {"competitors": comp, "default": default_runs, "best": found["best_runs"]}, "fresh": check},
        "runs_flown": flown,
        "errors": errors,
        "interrupted": found["stopped"] == "interrupted",
        "wall_s": round(time.perf_counter() - t0, 2),
        "jobs": setup.jobs,
        "cpus": os.cpu_count(),
    }


# ------------------------------------------------------------------------------------------------------------
# outputs
# ------------------------------------------------------------------------------------------------------------


def _worst_line(s: dict[str, Any] | None) -> str:
    if s is None:
        return "-"
    n = len(s["cells"])
    return (
        f"{s['worst_bound_use']:.2f}, mean {s['mean_bound_use']:.2f} ({s['within']}/{n} within the bound; "
        f"worst {_describe(s['worst'])})"
    )


def about(result: dict[str, Any]) -> str:
    """The policy file's comment: the command, seeds, trials and the regret found."""
    b, sets = result["best"], result["sets"]
    if b is None:
        return f"`{result['command']}`: no feasible trial"
    lines = [
        f"Tuned by `{result['command']}`",
        f"(TPE, {result['sampler']['trials']} trials, sampler seed {result['sampler']['seed']}; seeds "
        f"{_seed_range(result['seeds'])} on {', '.join(result['profiles'])} x {', '.join(result['missions'])};"
        f" against {', '.join(result['against'])}).",
        "Worst bound use ((mean - best other) / max(10 % of it, 5 mm); <= 1: no regret; < 0: the best):",
        f"  tuned cells, tuning seeds: {_worst_line(sets['tuned']['tuned'])}",
        f"    (the default {result['policy']}: {_worst_line(sets['tuned']['default'])})",
        *(f"Not done: {e}" for e in result["errors"]),
    ]
    for name, title in SETS[1:]:
        if sets.get(name):
            seeds = _seed_range(sets[name]["seeds"])
            lines.append(f"  {title} ({seeds}): {_worst_line(sets[name]['tuned'])}")
    if b["trial"] == 0:
        lines.append("No trial beat the default: these are its options.")
    return "\n".join(lines)


def _seed_range(seeds: list[int]) -> str:
    return f"{seeds[0]}..{seeds[-1]}" if seeds else "-"


def side_by_side(result: dict[str, Any]) -> str:
    """Per cell of each set: the default's and the tuned policy's regret (RMSE / max error), the tuned one's bound
    use and flaps."""
    policy, label = result["policy"], result["label"]
    head = ["set", "mission", "profile", f"`{policy}` (default)", f"`{label}`", "bound use", "flaps/run", "best"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    for name, title in SETS:
        s = result["sets"].get(name)
        if not s:
            continue
        for cell in s["cells"]:
            mission, profile = cell.split(" / ")

            def pick(score: dict[str, Any], profile: str = profile, mission: str = mission) -> list[dict[str, Any]]:
                return [c for c in score["cells"] if c["profile"] == profile and c["mission"] == mission]

            d, t = pick(s["default"]), pick(s["tuned"])
            g = next(x for x in s["tuned_groups"] if x["profile"] == profile and x["mission"] == mission)
            flaps = g["metrics"].get("flaps", {}).get("mean")
            row = [f"{title} {_seed_range(s['seeds'])}", mission, profile]
            row += [" / ".join(_ratio(c) for c in d), " / ".join(_ratio(c) for c in t)]
            row += [f"{max(c['bound_use'] for c in t):.2f}", "-" if flaps is None else f"{flaps:.2f}"]
            row.append(" / ".join(f"`{c['best']}`" for c in t))
            lines.append("| " + " | ".join(row) + " |")
    note = (
        "Regret: mean / best mean of any policy in the cell, RMSE / max error (bold: outside the no-regret bound, "
        f"{regret.NO_REGRET_RATIO:.2f}x or {1000 * regret.NO_REGRET_EXCESS_M:g} mm); bound use: the worse of the two "
        "as (mean - best other mean) / allowed excess (<= 1: no regret; < 0: better than every other); best: the "
        "best policy of the cell for each metric."
    )
    return "\n".join([*lines, "", note]) + "\n"


def _ratio(c: dict[str, Any]) -> str:
    text = f"{c['ratio']:.2f}x"
    return text if c["no_regret"] else f"**{text}**"


def _trials_table(result: dict[str, Any]) -> str:
    names = list(next(iter(result["trials"]))["params"])
    head = ["trial (flown)", "objective", "worst", "mean", "within", "flaps", "worst cell", *names]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    for t in result["trials"]:
        mark = " (default)" if t["trial"] == 0 else f" ({t['flown']})" if t["flown"] else ""
        mark += " **best**" if t["trial"] == (result["best"] or {}).get("trial") else ""
        if "objective" in t:
            value = f"{t['objective']:.3f}" + ("" if t["state"] == "complete" else f" ({t['state']}: infeasible)")
            row = [f"{t['trial']}{mark}", value, f"{t['worst_bound_use']:.3f}", f"{t['mean_bound_use']:.3f}"]
            row += [f"{t['within']}/{len(t['cells'])}", str(t["flaps"]), _describe(t["worst"])]
        else:
            row = [f"{t['trial']}{mark}", t["state"], "-", "-", "-", "-", str(t.get("error", "")).replace("|", "/")]
        row += [_fmt(t["params"].get(n)) for n in names]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def to_markdown(result: dict[str, Any]) -> str:
    b = result["best"]
    refused = sum(1 for t in result["trials"] if t["state"] == "invalid")
    space = "\n".join(
        f"| {n} | {d['why']} | {_space_text(d)} | {_fmt(b['options'].get(n)) if b else '-'} |"
        for n, d in result["space"].items()
    )
    parts = [
        f"# Tuning `{result['policy']}` for no regret (virtual time)\n",
        f"`{result['command']}`\n",
        f"Objective: {result['objective']}. {result['sampler']['trials']} TPE trials flown after the default "
        f"(trial 0), {refused} candidates refused by the switch's own checks (not flown, told to TPE as infeasible); "
        f"{result['runs_flown']} runs in {result['wall_s']:.0f} s with --jobs {result['jobs']}.\n",
        "```\n" + about(result) + "\n```\n",
        *(f"**Not done**: {e}\n" for e in result["errors"]),
        "## Search space and the best options\n",
        "| option | range from | range | best |\n|---|---|---|---|\n" + space + "\n",
        "## Regret, side by side\n",
        side_by_side(result),
    ]
    for name, title in SETS:
        s = result["sets"].get(name)
        if s:
            table = regret.to_markdown(s["groups"], policy=result["label"])
            parts += [f"### `{result['label']}`: {title} {_seed_range(s['seeds'])}, 95 % CIs\n", table]
    if not result["holdout"]:
        parts.append("No held-out profiles (give `--holdout PROFILE`).\n")
    parts += ["## Trials\n", _trials_table(result)]
    return "\n".join(parts)


def _space_text(d: dict[str, Any]) -> str:
    if "fixed" in d:
        return f"fixed at {_fmt(d['fixed'])}"
    if "choices" in d:
        return "one of " + ", ".join(_fmt(c) for c in d["choices"])
    return f"{_fmt(d['low'])} .. {_fmt(d['high'])}" + (" (log)" if d["log"] else "")


def write_outputs(result: dict[str, Any], out_dir: Path) -> dict[str, Path]:
    """``<policy>-tuned.toml`` (the best policy, if a trial was feasible), ``tune.json`` and ``tune.md``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"json": out_dir / "tune.json", "md": out_dir / "tune.md"}
    if result["best"] is not None:
        paths["policy"] = out_dir / f"{result['label']}.toml"
        spec = PolicySpec(result["policy"], result["best"]["options"])
        atomic.write_text(paths["policy"], policy_file_text(spec, about=about(result)))
    atomic.write_json(paths["json"], result, indent=1)
    atomic.write_text(paths["md"], to_markdown(result))
    return paths


__all__ = [
    "Dim",
    "TuneError",
    "TuneRunError",
    "TuneSetup",
    "bound_use",
    "default_space",
    "load_space",
    "make_setup",
    "run_tune",
    "score",
    "write_outputs",
]
