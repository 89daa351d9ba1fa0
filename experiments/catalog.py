"""The named scenarios and their targets, each defined once: a target's prose (``scenario list``, the
scenario's "must show") and its check (``summary.json``'s ``checks``) come from the same object and the same
constants.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from uavedge.params import E_TH_M, S_TH_DB
from uavedge.telemetry import Mode

# The targets' numbers (the paper's experiments, as the project's issues set them).
NOMINAL_RMSE_M = 0.05  # nominal: tracking RMSE after the lead-in
SINR_SWITCH_S = 0.5  # paper-sinr: each switch to onboard within this of SINR < s_th
LATENCY_SWITCH_S = {
    "paper": 3.0,
    "resilient": 1.0,
    "plan": 3.0,
    "adaptive": 1.0,
    "bridge": 1.0,  # a run of 5 stale commands: its 0.2 s stale bound of queue, then 5 command periods
}  # paper-latency: onboard within this of the congestion
BLACKOUT_SWITCH_S = 0.2  # blackout: resilient onboard within this of the loss
BLACKOUT_MAX_ERROR_M = 0.5
EDGE_ONLY_RATIO = 2.0  # paper-latency: edge-only's max error at least this times resilient's (compare tables)
PX4_TIMEOUT_S = 1.0  # the timeout baseline's COM_OF_LOSS_T
PLAN_HORIZON_S = 2.0  # the edge's plan: N = 40 steps of 50 ms
PLAN_BLACKOUT_MAX_ERROR_M = 0.10  # blackout: plan onboard before its plan runs out, max error within this
BURST_ONBOARD_S = 5.0  # bursty-loss: plan spends at most this long onboard (the plan bridges the bursts)
OBSTACLE_MISSIONS = ("obstacles",)
HOLE_SWITCH_S = 0.2  # mahimahi-outage: resilient onboard within this of each coverage hole
EDGES_DOWN_SWITCH_S = {
    "resilient": BLACKOUT_SWITCH_S,
    "adaptive": BLACKOUT_SWITCH_S,
    "plan": PLAN_HORIZON_S,
    "timeout": PX4_TIMEOUT_S + 0.1,
    "bridge": PX4_TIMEOUT_S + 0.1,
}
FIGURE8_RMSE_M = 0.08  # figure8, nominal: the edge's tracking RMSE after the lead-in (the PID's is ~0.5 m)
NO_REGRET_RATIO = 1.10  # issue 18: the default within 10 % of the best policy of each cell ...
NO_REGRET_EXCESS_M = 0.005  # ... or within 5 mm of it (RMSE and max error; experiments.regret)
NO_REGRET_MISSIONS = ("circle", "figure8", "obstacles")  # ... in every cell of these x the shipped profiles
ANY = "*"  # a target of every profile


@dataclass(frozen=True)
class Check:
    name: str
    passed: bool
    detail: str

    def as_dict(self) -> dict[str, Any]:
        return {"name": self.name, "passed": self.passed, "detail": self.detail}


Summary = dict[str, Any]


@dataclass(frozen=True)
class Target:
    """One target of one profile, for the listed policies: ``says`` is its prose, ``check`` its test."""

    profile: str
    policies: tuple[str, ...] | None  # None: every policy but ``exclude``
    says: str
    check: Callable[[Summary], list[Check]]
    exclude: tuple[str, ...] = ()
    missions: tuple[str, ...] = ("circle",)  # the paper's experiments fly the circle

    def applies(self, profile: str | None, policy: str | None, mission: str | None = "circle") -> bool:
        if self.profile not in (ANY, profile) or policy in self.exclude or (mission or "circle") not in self.missions:
            return False
        return self.policies is None or policy in self.policies


def _delays(s: Summary, kind: str | None = None) -> list[float | None]:
    return [d["delay_s"] for d in s.get("impairments", []) if kind is None or d["kind"] == kind]


def _nominal(s: Summary) -> list[Check]:
    sw, rmse = s.get("switches", []), s.get("tracking", {}).get("rmse_m")
    return [
        Check("no switch", len(sw) == 0, f"{len(sw)} switches"),
        Check(f"rmse <= {NOMINAL_RMSE_M:g} m", rmse is not None and rmse <= NOMINAL_RMSE_M, f"rmse {rmse} m"),
    ]


def _sinr(s: Summary) -> list[Check]:
    dips = [d for d in s.get("impairments", []) if d["kind"] == "sinr"]
    n_on, n_edge = s.get("switches_to_onboard", 0), s.get("switches_to_edge", 0)
    ds = _delays(s, "sinr")
    return [
        Check(
            f"{len(dips)} switches to onboard and back",
            n_on == len(dips) and n_edge == len(dips),
            f"{n_on} to onboard, {n_edge} to edge",
        ),
        Check(
            f"each switch within {SINR_SWITCH_S:g} s of SINR < {S_TH_DB:g} dB",
            bool(ds) and all(d is not None and d <= SINR_SWITCH_S for d in ds),
            f"delays {ds} s",
        ),
    ]


def _latency(s: Summary) -> list[Check]:
    limit = LATENCY_SWITCH_S[str(s.get("policy"))]
    ds = _delays(s)
    first = ds[0] if ds else None
    imp = s.get("impairments", [])
    t_end = imp[0]["t_end"] if imp else None
    sw = s.get("switches", [])
    n_on, n_edge = s.get("switches_to_onboard", 0), s.get("switches_to_edge", 0)
    out = [
        Check(f"onboard within {limit:g} s of the congestion", first is not None and first <= limit, f"delay {first} s")
    ]
    back = [x for x in sw if x["to"] != Mode.ONBOARD and t_end is not None and x["t"] >= t_end]
    if t_end is not None and t_end < s.get("duration_s", 0):
        out.append(Check("back to edge after it clears", bool(back), f"first at {back[0]['t']} s" if back else "never"))
    out.append(Check("no other switches", n_on <= 1 and n_edge <= 1, f"{n_on} to onboard, {n_edge} to edge"))
    cross = s.get("error_estimate", {}).get("first_cross_t")
    out.append(Check(f"windowed e crosses {E_TH_M} m", cross is not None, f"first at {cross} s"))
    return out


def _blackout_plan(s: Summary) -> list[Check]:
    ds = _delays(s)
    mx = s.get("tracking", {}).get("max_error_m")
    first = ds[0] if ds else None
    return [
        Check(
            f"onboard before the plan runs out ({PLAN_HORIZON_S:g} s)",
            first is not None and first < PLAN_HORIZON_S,
            f"delay {first} s",
        ),
        Check(
            f"max error <= {PLAN_BLACKOUT_MAX_ERROR_M:g} m",
            mx is not None and mx <= PLAN_BLACKOUT_MAX_ERROR_M,
            f"max error {mx} m",
        ),
    ]


def _bursts_plan(s: Summary) -> list[Check]:
    from experiments.summary import flaps

    n, onboard = flaps(s.get("switches", [])), s.get("time_onboard_s")
    return [
        Check("no flaps (a return undone within 1 s)", n == 0, f"{n} flaps"),
        Check(
            f"at most {BURST_ONBOARD_S:g} s onboard",
            onboard is not None and onboard <= BURST_ONBOARD_S,
            f"{onboard} s onboard",
        ),
    ]


def _no_flaps(s: Summary) -> list[Check]:
    from experiments.summary import flaps

    n = flaps(s.get("switches", []))
    return [Check("no flaps (a return undone within 1 s)", n == 0, f"{n} flaps")]


def _figure8(s: Summary) -> list[Check]:
    rmse = s.get("tracking", {}).get("rmse_m")
    return [Check(f"figure8 rmse <= {FIGURE8_RMSE_M:g} m", rmse is not None and rmse <= FIGURE8_RMSE_M, f"rmse {rmse}")]


def _keepout(s: Summary) -> list[Check]:
    tr = s.get("tracking", {})
    depth, progress = tr.get("keepout_max_depth_m"), tr.get("route_progress")
    out = [Check("never inside a keep-out zone", depth is not None and depth <= 0.0, f"deepest {depth} m")]
    if s.get("profile") == "nominal":
        out.append(Check("completes the route", progress is not None and progress >= 0.99, f"progress {progress}"))
    return out


def _blackout(s: Summary) -> list[Check]:
    ds = _delays(s)
    mx = s.get("tracking", {}).get("max_error_m")
    first = ds[0] if ds else None
    return [
        Check(
            f"onboard within {BLACKOUT_SWITCH_S:g} s of the loss",
            first is not None and first <= BLACKOUT_SWITCH_S,
            f"delay {first} s",
        ),
        Check(
            f"max error <= {BLACKOUT_MAX_ERROR_M:g} m",
            mx is not None and mx <= BLACKOUT_MAX_ERROR_M,
            f"max error {mx} m",
        ),
    ]


def _blackout_bridge(s: Summary) -> list[Check]:
    """bridge: onboard at its timeout (PX4's COM_OF_LOSS_T, one tick of margin), the plan bridging until then."""
    ds = _delays(s)
    mx = s.get("tracking", {}).get("max_error_m")
    first = ds[0] if ds else None
    bound = PX4_TIMEOUT_S + 0.1
    return [
        Check(f"onboard within {bound:g} s of the loss", first is not None and first <= bound, f"delay {first} s"),
        Check(
            f"max error <= {PLAN_BLACKOUT_MAX_ERROR_M:g} m",
            mx is not None and mx <= PLAN_BLACKOUT_MAX_ERROR_M,
            f"max error {mx} m",
        ),
    ]


def _holes(s: Summary) -> list[Check]:
    holes = [w for w in s.get("impairments", []) if w["t_end"] - w["t_start"] >= 1.0]
    ds = [w["delay_s"] for w in holes]
    sw = s.get("switches", [])
    ends = [w["t_end"] for w in holes]
    nexts = [w["t_start"] for w in holes[1:]] + [s.get("duration_s", 0)]
    back = [any(x["to"] != Mode.ONBOARD and a <= x["t"] < b for x in sw) for a, b in zip(ends, nexts) if a < b]
    return [
        Check(
            f"onboard within {HOLE_SWITCH_S:g} s of each hole",
            bool(ds) and all(d is not None and d <= HOLE_SWITCH_S for d in ds),
            f"delays {ds} s",
        ),
        Check("back to edge before the next hole", all(back), f"{sum(back)} of {len(back)} returns"),
    ]


TARGETS: tuple[Target, ...] = (
    Target(
        "nominal",
        None,
        f"no switch; tracking RMSE <= {NOMINAL_RMSE_M:g} m after the lead-in",
        _nominal,
        exclude=("onboard-only",),
    ),
    Target(
        "paper-sinr",
        ("paper", "resilient", "plan", "adaptive"),
        f"Fig. 3/4: one switch to onboard and one back per SINR dip (3 + 3), each within {SINR_SWITCH_S:g} s of "
        f"SINR < {S_TH_DB:g} dB",
        _sinr,
    ),
    Target(
        "paper-latency",
        ("paper", "resilient", "plan", "adaptive", "bridge"),
        "Fig. 5-7: onboard after the 18.5 s congestion (within "
        + ", ".join(f"{v:g} s for {k}" for k, v in LATENCY_SWITCH_S.items())
        + f"), back after it clears, no other switch, windowed e crosses {E_TH_M:g} m",
        _latency,
    ),
    Target(
        "blackout",
        ("resilient", "adaptive"),
        f"onboard within {BLACKOUT_SWITCH_S:g} s of the loss, max error <= {BLACKOUT_MAX_ERROR_M:g} m",
        _blackout,
    ),
    Target(
        "blackout",
        ("plan",),
        f"plan onboard before its plan runs out ({PLAN_HORIZON_S:g} s), max error <= {PLAN_BLACKOUT_MAX_ERROR_M:g} m",
        _blackout_plan,
    ),
    Target(
        "blackout",
        ("bridge",),
        f"bridge: onboard at its timeout ({PX4_TIMEOUT_S:g} s + a tick), the plan bridging until then, max error <= "
        f"{PLAN_BLACKOUT_MAX_ERROR_M:g} m",
        _blackout_bridge,
        missions=("circle",),
    ),
    Target(
        "bursty-loss",
        ("plan", "bridge"),
        f"plan, bridge: no flaps, at most {BURST_ONBOARD_S:g} s onboard (the plan bridges the bursts)",
        _bursts_plan,
    ),
    Target(
        "mahimahi-outage",
        ("resilient", "adaptive"),
        f"onboard within {HOLE_SWITCH_S:g} s of each 2 s coverage hole of the Mahimahi trace, back before the next",
        _holes,
    ),
    Target(
        ANY,
        None,
        "obstacles: never inside a zone (the MPC's constraints on the edge, the safety filter onboard); under "
        "nominal the route completed",
        _keepout,
        missions=OBSTACLE_MISSIONS,
    ),
    Target(
        "nominal", None, f"figure8: tracking RMSE <= {FIGURE8_RMSE_M:g} m", _figure8, ("onboard-only",), ("figure8",)
    ),
    Target(ANY, ("adaptive", "bridge"), "no flap in any run", _no_flaps, missions=NO_REGRET_MISSIONS),
)


def _edges_down(s: Summary) -> list[Check]:
    """A run with redundant edges, some killed (``--kill-edge``): no switch while one is alive; onboard within
    the policy's usual delay once none is."""
    down = [w for w in s.get("impairments", []) if w["kind"] == "edge"]
    sw = [x for x in s.get("switches", []) if x["to"] == Mode.ONBOARD]
    t_dead = down[0]["t_start"] if down else math.inf
    early = [x["t"] for x in sw if x["t"] < t_dead]
    out = [Check("no switch while an edge is alive", not early, f"switches onboard at {early} s")]
    limit = EDGES_DOWN_SWITCH_S.get(str(s.get("policy")))
    if down and limit is not None:
        d = down[0]["delay_s"]
        out.append(
            Check(f"onboard within {limit:g} s once every edge is down", d is not None and d <= limit, f"delay {d} s")
        )
    return out


def check_targets(summary: Summary) -> list[Check]:
    """The targets that apply to this run (by profile and policy), after the ``ok`` check.

    Only the impairments inside the run's duration count, so shortened runs are checked on what they flew.
    A run that kills edges (redundancy) is checked on what that must show instead of the profile's targets.
    """
    ok = bool(summary.get("ok"))
    detail = "every process exited cleanly" if ok else "; ".join(summary.get("errors", [])) or "a process failed"
    out = [Check("ok", ok, detail)]
    if summary.get("kill_edges"):
        if summary.get("policy") in ("edge-only", "onboard-only"):
            return out
        return out + _edges_down(summary)
    for t in TARGETS:
        if t.applies(summary.get("profile"), summary.get("policy"), summary.get("mission")):
            out.extend(t.check(summary))
    return out


@dataclass(frozen=True)
class Scenario:
    """A named experiment: a profile (its duration is the run's), the policies to fly, what it is about.
    What it must show is its targets' prose (:attr:`shows`)."""

    name: str
    profile: str
    policies: tuple[str, ...]
    about: str = ""

    @property
    def shows(self) -> str:
        said = [
            t.says for t in TARGETS if any(t.applies(self.profile, p, m) for p in self.policies for m in t.missions)
        ]
        return "; ".join([*said, self.about] if self.about else said)


SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario("nominal", "nominal", ("plan",)),
        Scenario("paper-sinr", "paper-sinr", ("paper", "resilient", "plan")),
        Scenario(
            "paper-latency",
            "paper-latency",
            ("paper", "resilient", "plan", "edge-only"),
            f"edge-only's max error >= {EDGE_ONLY_RATIO:g}x resilient's",
        ),
        Scenario("blackout", "blackout", ("resilient", "plan", "timeout"), f"timeout ({PX4_TIMEOUT_S:g} s) slower"),
        Scenario(
            "bursty-loss",
            "bursty-loss",
            ("plan", "resilient", "edge-only"),
            "Gilbert-Elliott loss bursts 10-50 s: bounded error, few switches",
        ),
        Scenario(
            "jitter-reorder",
            "jitter-reorder",
            ("resilient", "edge-only"),
            "Pareto jitter and reordering 10-50 s: old commands never applied, bounded error",
        ),
        Scenario(
            "sinr-fade",
            "sinr-fade",
            ("resilient", "paper"),
            "a slow fade through s_th into outage and back: onboard before the outage, back after",
        ),
        Scenario("mahimahi-outage", "mahimahi-outage", ("resilient", "plan", "edge-only")),
    )
}

PAPER_EXPERIMENTS = ("nominal", "paper-sinr", "paper-latency", "blackout")
