"""Switch policies (Sec. II-B.3), pure and stepped through time: ``update(now, kpis) -> Decision``.

Each policy sees a :class:`KpiView` at every control tick and returns the mode (``edge`` or ``onboard``)
with a reason. Reasons: ``no_session`` (no command yet), ``engaged`` (first edge control), ``ok``,
``sinr`` (SINR below threshold), ``sinr_silent`` (modem feed silent), ``error`` (estimated error above e_th),
``deadline`` (no fresh command within the deadline), ``timeout``, ``latency``, ``dwell`` (KPIs good, waiting
out the return dwell), ``recovered`` (back to the edge), ``policy`` (fixed-mode baselines).

* :class:`PaperSwitch`: exactly the paper's two-level switch: the error switch (sliding-window mean of e over
  50 samples > e_th = 0.15 m goes onboard, below goes back) in series with the SINR switch (s < s_th = 6 dB
  forces onboard). The window only moves when commands arrive, so a dead link freezes it: during a blackout
  `paper` stays on the edge (the agent then fills the silence with the hot-standby PID, as it never re-applies
  a command), and the single late sample when the link returns (l_c ~ blackout length) adds only 1/50 of
  its e to the mean, so a 3 s blackout at 0.5 m/s does not trip it at all (~0.06 m < 0.15 m).
* :class:`ResilientSwitch` (default): the paper's switch made safe: immediate SINR trip; a hard deadline on
  fresh commands (3 command periods; 8 while a fast time-sync round trip after the newest command proves
  the link alive, so a busy edge skipping ticks is bridged by its plan / the PID instead of tripping); the
  dead-link error v (now - t'_last) fed at every tick; a fast trip on the mean of the last 10 samples
  besides the 50-sample window; return only after the KPIs stay below lower thresholds (e < 0.10 m,
  SINR >= 9 dB) for a dwell time (1 s) that doubles (up to 16 s) whenever a trip follows a return within
  3 s (the flap window), and relaxes again after 6 s of good edge control.
* Baselines: :class:`TimeoutSwitch` (PX4's offboard loss, COM_OF_LOSS_T = 1.0 s, back on the first fresh
  command), :class:`RttSwitch` (threshold on the measured loop age), :class:`FixedSwitch` (``edge-only``,
  ``onboard-only``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from uav_agent import sinr as sinr_mod
from uavedge.missions import Mission
from uavedge.params import E_TH_M, MPC_DT_S, S_TH_DB
from uavedge.telemetry import Mode, Reason

EDGE, ONBOARD = Mode.EDGE, Mode.ONBOARD
POLICIES = ("plan", "resilient", "paper", "timeout", "rtt", "edge-only", "onboard-only")
DEFAULT_POLICY = "plan"  # it bridges what its plan bridges and trips on what the gap does to the flight


@dataclass(frozen=True)
class KpiView:
    """What a policy sees at one tick (all times on the UAV clock, seconds)."""

    now: float
    e_window: float | None = None  # Eq. 10 sliding-window mean (50 samples)
    e_short: float | None = None  # mean of the last 10 samples
    e_pending: float = 0.0  # dead-link error v (now - t'_last valid)
    since_fresh: float = math.inf  # time since the newest fresh (applicable) command arrived
    since_valid: float = math.inf  # time since the newest valid (fresh or stale) command arrived
    info_age: float = math.inf  # now - t_capture of the newest valid command (loop age, growing)
    sinr_db: float | None = None
    sinr_status: str = sinr_mod.UNKNOWN  # unknown | ok | low | silent (low is judged against s_th)
    fresh_rx: bool = False  # a fresh command arrived since the previous tick
    since_link_ok: float = math.inf  # time since a fast time-sync round trip (the edge and link are alive)
    since_plan: float = math.inf  # time since the newest plan arrived (fresh or late)
    plan_deviation: float | None = None  # |p - the newest plan's prediction at now| (m); None: no plan
    plan_remaining: float = 0.0  # seconds of the newest plan's horizon left at now


@dataclass(frozen=True)
class Decision:
    mode: Mode
    reason: Reason


def _sinr_bad(k: KpiView, threshold: float) -> Reason | None:
    """``sinr``/``sinr_silent`` if the SINR switch must open against ``threshold``, else None."""
    if k.sinr_status == sinr_mod.SILENT:
        return Reason.SINR_SILENT
    if k.sinr_db is not None and k.sinr_status != sinr_mod.UNKNOWN and k.sinr_db < threshold:
        return Reason.SINR
    return None


class Policy:
    name = "policy"

    def __init__(self) -> None:
        self.mode = ONBOARD
        self.engaged = False  # has the edge ever been in control

    def update(self, now: float, k: KpiView) -> Decision:
        raise NotImplementedError

    def _go(self, mode: Mode, reason: Reason) -> Decision:
        if mode == EDGE and not self.engaged:
            self.engaged = True
            reason = Reason.ENGAGED
        self.mode = mode
        return Decision(mode, reason)


class PaperSwitch(Policy):
    """The paper's two-level switch (Sec. II-B.3): error switch in series with the SINR switch."""

    name = "paper"

    def __init__(self, e_th: float = E_TH_M, s_th: float = S_TH_DB) -> None:
        super().__init__()
        self.e_th, self.s_th = e_th, s_th

    def update(self, now: float, k: KpiView) -> Decision:
        bad = _sinr_bad(k, self.s_th)
        if bad:
            return self._go(ONBOARD, bad)
        if not self.engaged and k.since_fresh == math.inf:
            return self._go(ONBOARD, Reason.NO_SESSION)
        if k.e_window is not None and k.e_window > self.e_th:
            return self._go(ONBOARD, Reason.ERROR)
        return self._go(EDGE, Reason.RECOVERED if self.mode == ONBOARD and self.engaged else Reason.OK)


class HysteresisPolicy(Policy):
    """A switch with trips (:meth:`_trip`, on the edge) and return conditions (:meth:`_good`, onboard): back to
    the edge only after every return condition held for a dwell, which doubles (up to ``max_dwell``) when a trip
    follows a return within ``flap_window`` and is reset after a good spell of twice that. Subclasses set
    ``base_dwell``, ``dwell``, ``max_dwell`` and ``flap_window`` and define the two judgements."""

    base_dwell: float
    dwell: float
    max_dwell: float
    flap_window: float

    def __init__(self) -> None:
        super().__init__()
        self.good_since: float | None = None
        self.last_return: float | None = None

    def _trip(self, k: KpiView) -> Reason | None:
        raise NotImplementedError

    def _good(self, k: KpiView) -> Reason | None:
        raise NotImplementedError

    def update(self, now: float, k: KpiView) -> Decision:
        if self.mode == EDGE:
            if self.last_return is not None and now - self.last_return > 2 * self.flap_window:
                self.dwell = self.base_dwell  # a long good spell: trust the link again
            reason = self._trip(k)
            if reason is None:
                return self._go(EDGE, Reason.OK)
            if self.last_return is not None and now - self.last_return < self.flap_window:
                self.dwell = min(max(self.dwell, 0.5) * 2.0, self.max_dwell)  # back off: it keeps failing
            self.good_since = None
            return self._go(ONBOARD, reason)
        not_good = self._good(k)
        if not_good is not None:
            self.good_since = None
            return self._go(ONBOARD, not_good)
        if not self.engaged:
            return self._go(EDGE, Reason.ENGAGED)
        if self.good_since is None:
            self.good_since = now
        if now - self.good_since >= self.dwell:
            self.last_return, self.good_since = now, None
            return self._go(EDGE, Reason.RECOVERED)
        return self._go(ONBOARD, Reason.DWELL)


class ResilientSwitch(HysteresisPolicy):
    name = "resilient"

    def __init__(
        self,
        e_th: float = E_TH_M,
        e_return: float = 0.10,
        s_th: float = S_TH_DB,
        s_return: float = 9.0,
        deadline: float = 3 * MPC_DT_S,
        dwell: float = 1.0,
        max_dwell: float = 16.0,
        flap_window: float = 3.0,
        compute_deadline: float = 8 * MPC_DT_S,
    ) -> None:
        super().__init__()
        if not (0 < e_return <= e_th) or s_return < s_th or deadline <= 0 or dwell < 0:
            raise ValueError("resilient: need 0 < e_return <= e_th, s_return >= s_th, deadline > 0, dwell >= 0")
        self.e_th, self.e_return, self.s_th, self.s_return = e_th, e_return, s_th, s_return
        self.deadline, self.base_dwell, self.max_dwell, self.flap_window = deadline, dwell, max_dwell, flap_window
        self.compute_deadline = max(compute_deadline, deadline)
        self.dwell = dwell

    def _deadline(self, k: KpiView) -> float:
        """The hard deadline on fresh commands: 3 command periods while nothing shows that the link is up.
        If a fast time-sync round trip completed *after* the newest fresh command (and recently), the link
        and the edge process are alive and only a solve is late (a loaded edge skips ticks): the MPC's plan
        and the hot-standby PID bridge the gap, and the longer ``compute_deadline`` applies. A dead link
        shows no such sign, nor does a congested one (its round trips are slow)."""
        alive = k.since_link_ok < k.since_fresh and k.since_link_ok <= self.deadline
        return self.compute_deadline if alive else self.deadline

    def _trip(self, k: KpiView) -> Reason | None:
        bad = _sinr_bad(k, self.s_th)
        if bad:
            return bad
        if k.since_fresh > self._deadline(k):
            return Reason.DEADLINE
        if k.e_pending > self.e_th:
            return Reason.ERROR
        for e in (k.e_short, k.e_window):
            if e is not None and e > self.e_th:
                return Reason.ERROR
        return None

    def _good(self, k: KpiView) -> Reason | None:
        """None if every KPI is below its return threshold, else the reason it is not."""
        bad = _sinr_bad(k, self.s_return)
        if bad:
            return bad
        if k.since_fresh > self.deadline:
            return Reason.DEADLINE if self.engaged else Reason.NO_SESSION
        for e in (k.e_short, k.e_window):
            if e is not None and e >= self.e_return:
                return Reason.ERROR
        return None


class PlanSwitch(HysteresisPolicy):
    """Judge a gap by what it does to the plan (the newest command's horizon, :mod:`uav_agent.plan`).

    On the edge the UAV flies the plan, time-indexed, through any gap; it goes onboard when the paper's triggers
    fire (SINR below s_th; the windowed error estimate e above e_th), or when the plan cannot be trusted any
    more: the flight has left it by more than ``plan_deviation`` (``plan_deviation``), or less than
    ``plan_margin`` seconds of it are left (``plan_exhausted``). A burst of loss that the plan bridges costs
    nothing; a dead link or a plan played too long does.

    The way back: every KPI below its return threshold (SINR >= s_return, e_window < e_return, a plan just
    received with at least ``plan_margin + return_reserve`` seconds left and a deviation under half the bound)
    for a dwell that doubles (up to ``max_dwell``) when a trip follows a return within ``flap_window``. A plan
    that arrives with margin + reserve left runs out no sooner than ``return_reserve`` after a return, so no
    outage undoes a return within a second through the plan's horizon."""

    name = "plan"

    def __init__(
        self,
        e_th: float = E_TH_M,
        e_return: float = 0.10,
        s_th: float = S_TH_DB,
        s_return: float = 9.0,
        plan_deviation: float = 0.05,
        plan_margin: float = 0.5,
        dwell: float = 1.0,
        max_dwell: float = 16.0,
        flap_window: float = 3.0,
        return_reserve: float = 1.0,
        deadline: float = 3 * MPC_DT_S,
    ) -> None:
        super().__init__()
        if not (0 < e_return <= e_th) or s_return < s_th or plan_deviation <= 0 or plan_margin < 0 or dwell < 0:
            raise ValueError(
                "plan: need 0 < e_return <= e_th, s_return >= s_th, plan_deviation > 0, plan_margin >= 0, dwell >= 0"
            )
        self.e_th, self.e_return, self.s_th, self.s_return = e_th, e_return, s_th, s_return
        self.bound, self.margin, self.reserve = plan_deviation, plan_margin, return_reserve
        self.base_dwell, self.max_dwell, self.flap_window, self.deadline = dwell, max_dwell, flap_window, deadline
        self.dwell = dwell

    def _trip(self, k: KpiView) -> Reason | None:
        bad = _sinr_bad(k, self.s_th)
        if bad:
            return bad
        if k.plan_remaining < self.margin:
            return Reason.PLAN_EXHAUSTED
        if k.plan_deviation is not None and k.plan_deviation > self.bound:
            return Reason.PLAN_DEVIATION
        if k.e_window is not None and k.e_window > self.e_th:
            return Reason.ERROR
        return None

    def _good(self, k: KpiView) -> Reason | None:
        """None if every KPI is below its return threshold, else the reason it is not."""
        bad = _sinr_bad(k, self.s_return)
        if bad:
            return bad
        if k.since_plan > self.deadline:
            return Reason.PLAN_EXHAUSTED if self.engaged else Reason.NO_SESSION
        if k.plan_remaining < self.margin + self.reserve:
            return Reason.PLAN_EXHAUSTED
        if k.plan_deviation is None or k.plan_deviation >= self.bound / 2:
            return Reason.PLAN_DEVIATION
        if k.e_window is not None and k.e_window >= self.e_return:
            return Reason.ERROR
        return None


class TimeoutSwitch(Policy):
    """PX4 offboard-loss style: onboard after ``timeout`` s without a command (COM_OF_LOSS_T, default 1.0 s),
    back on the first fresh command. Commands count when received (PX4 stamps setpoints on receipt)."""

    name = "timeout"

    def __init__(self, timeout: float = 1.0) -> None:
        super().__init__()
        self.timeout = timeout

    def update(self, now: float, k: KpiView) -> Decision:
        if not self.engaged and k.since_fresh == math.inf:
            return self._go(ONBOARD, Reason.NO_SESSION)
        if self.mode == EDGE:
            if k.since_valid > self.timeout:
                return self._go(ONBOARD, Reason.TIMEOUT)
            return self._go(EDGE, Reason.OK)
        if k.fresh_rx or not self.engaged:
            return self._go(EDGE, Reason.RECOVERED)
        return self._go(ONBOARD, Reason.TIMEOUT)


class RttSwitch(Policy):
    """Threshold on the measured loop latency (the classic RTT-based switch): onboard while the age of the
    newest information exceeds ``threshold``, back once it is below."""

    name = "rtt"

    def __init__(self, threshold: float = 0.25) -> None:
        super().__init__()
        self.threshold = threshold

    def update(self, now: float, k: KpiView) -> Decision:
        if not self.engaged and k.since_fresh == math.inf:
            return self._go(ONBOARD, Reason.NO_SESSION)
        if k.info_age > self.threshold:
            return self._go(ONBOARD, Reason.LATENCY)
        return self._go(EDGE, Reason.RECOVERED if self.mode == ONBOARD else Reason.OK)


class FixedSwitch(Policy):
    def __init__(self, mode: Mode) -> None:
        super().__init__()
        self.name = "edge-only" if mode == EDGE else "onboard-only"
        self.mode = mode
        self.engaged = mode == EDGE

    def update(self, now: float, k: KpiView) -> Decision:
        return Decision(self.mode, Reason.POLICY)


def make_policy(name: str, **opts: Any) -> Policy:
    """A policy by name (``--policy``); ``opts`` override its defaults (unknown ones are ignored)."""
    import inspect

    classes: dict[str, type[Policy]] = {
        "resilient": ResilientSwitch,
        "plan": PlanSwitch,
        "paper": PaperSwitch,
        "timeout": TimeoutSwitch,
        "rtt": RttSwitch,
    }
    if name in classes:
        cls = classes[name]
        allowed = inspect.signature(cls).parameters
        return cls(**{k: v for k, v in opts.items() if k in allowed and v is not None})
    if name == "edge-only":
        return FixedSwitch(EDGE)
    if name == "onboard-only":
        return FixedSwitch(ONBOARD)
    raise ValueError(f"--policy: unknown policy {name!r}; choose one of {', '.join(POLICIES)}")


def default_fallback(policy: str, mission: Mission | None = None) -> str:
    """``hold`` for a mission with keep-out zones (the onboard PID knows nothing of them: it hovers where the switch
    happened, the paper's safe hover, rather than fly the reference through a zone); ``home`` for the paper policy
    (reproduces Fig. 4); ``continue`` otherwise."""
    if mission is not None and mission.zones:
        return "hold"
    return "home" if policy == "paper" else "continue"
