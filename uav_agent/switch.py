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
* :class:`BridgeSwitch` (``bridge``, the default): PX4's offboard-loss timeout with every gap bridged by the edge's
  plan while the flight keeps to it; no SINR or error trip (the least regret over every mission and profile).
* :class:`ResilientSwitch`: the paper's switch made safe: immediate SINR trip; a hard deadline on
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

import inspect
import math
import typing
from dataclasses import dataclass, field
from typing import Any

from uav_agent import sinr as sinr_mod
from uav_agent.kpi import STALE_BOUND_S
from uavedge.missions import Mission
from uavedge.params import E_TH_M, FLAP_WINDOW_S, MPC_DT_S, S_TH_DB
from uavedge.telemetry import Mode, Reason

EDGE, ONBOARD = Mode.EDGE, Mode.ONBOARD
DEFAULT_POLICY = "bridge"  # the least regret over 27 cells (3 missions x 9 profiles) in the lab: README, issue 18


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
    stake: float = 0.0  # what the next seconds onboard would cost: the onboard forecast's error (m, uav_agent.forecast)
    stale_run: int = 0  # stale commands since the newest fresh one (the least over the edges): a congested uplink


@dataclass(frozen=True)
class Decision:
    mode: Mode
    reason: Reason


class PolicyError(ValueError):
    """A policy name, option or policy file that cannot be used; the message names the field, ``option`` the
    option at fault (if one is)."""

    def __init__(self, message: str, option: str | None = None) -> None:
        super().__init__(message)
        self.option = option


def _require(policy: str, **rules: tuple[bool, str]) -> None:
    """A PolicyError naming the first option whose rule (holds, what it must be) does not hold."""
    for option, (holds, what) in rules.items():
        if not holds:
            raise PolicyError(f"{policy}: {option} must be {what}", option)


def _dwell_rules(dwell: float, max_dwell: float, flap_window: float) -> dict[str, tuple[bool, str]]:
    """The rules of a hysteresis policy's return dwell (for :func:`_require`)."""
    return {
        "dwell": (dwell >= 0, ">= 0 s"),
        "max_dwell": (max_dwell >= dwell, ">= dwell"),
        "flap_window": (flap_window >= 0, ">= 0 s"),
    }


def _sinr_bad(k: KpiView, threshold: float) -> Reason | None:
    """``sinr``/``sinr_silent`` if the SINR switch must open against ``threshold``, else None."""
    if k.sinr_status == sinr_mod.SILENT:
        return Reason.SINR_SILENT
    if k.sinr_db is not None and k.sinr_status != sinr_mod.UNKNOWN and k.sinr_db < threshold:
        return Reason.SINR
    return None


def _fresh_deadline(k: KpiView, deadline: float, compute_deadline: float) -> float:
    """The hard deadline on fresh commands: ``deadline`` while nothing shows that the link is up. If a fast
    time-sync round trip completed *after* the newest fresh command (and recently), the link and the edge process
    are alive and only a solve is late (a loaded edge skips ticks): the MPC's plan and the hot-standby PID bridge
    the gap, and the longer ``compute_deadline`` applies. A dead link shows no such sign, nor does a congested one
    (its round trips are slow)."""
    alive = k.since_link_ok < k.since_fresh and k.since_link_ok <= deadline
    return compute_deadline if alive else deadline


def _link_trip(k: KpiView, e_th: float, deadline: float) -> Reason | None:
    """The safe paper switch's link trips: no fresh command within ``deadline``, or the dead-link error, the short
    window or the paper's 50-sample window above ``e_th``."""
    if k.since_fresh > deadline:
        return Reason.DEADLINE
    if k.e_pending > e_th:
        return Reason.ERROR
    for e in (k.e_short, k.e_window):
        if e is not None and e > e_th:
            return Reason.ERROR
    return None


class Policy:
    """A switch: ``update(now, kpis) -> Decision``. Its keyword arguments are its options (typed by their
    annotations, defaults as given): :class:`PolicySpec` reads them from the signature, so an option is declared
    once, here. What the agent must know of a policy is declared by its class: ``flies_plan`` (it flies the
    edge's plan through gaps), ``has_onboard`` (an onboard controller exists to fill gaps or take over) and
    ``fallback`` (its default onboard target; a mission with keep-out zones holds instead); ``bridges_gaps`` (in
    edge mode, a command that was fresh when it arrived has its whole plan flown through a gap, however long the
    gap lasts, rather than the hot-standby PID filling it once the command's state is older than the stale
    bound; a stale command's plan is never flown)."""

    name = "policy"
    flies_plan = False
    bridges_gaps = False
    needs_stake = False  # it reads KpiView.stake (the agent then forecasts the onboard controller's error)
    has_onboard = True
    fallback = "continue"
    stale_bound = STALE_BOUND_S  # the agent's stale bound unless --stale-bound says otherwise (AgentConfig)
    stale_cap = 0.0  # > 0: the stale bound follows the link's loop age up to this (uav_agent.kpi); 0: fixed

    def __init__(self) -> None:
        self.mode = ONBOARD
        self.engaged = False  # has the edge ever been in control

    def update(self, now: float, k: KpiView) -> Decision:
        raise NotImplementedError

    def horizon_problem(self, horizon_s: float) -> str | None:
        """Why this switch cannot work with an edge whose plans cover ``horizon_s`` seconds (None: it can)."""
        return None

    def _go(self, mode: Mode, reason: Reason) -> Decision:
        if mode == EDGE and not self.engaged:
            self.engaged = True
            reason = Reason.ENGAGED
        self.mode = mode
        return Decision(mode, reason)


class PaperSwitch(Policy):
    """The paper's two-level switch (Sec. II-B.3): error switch in series with the SINR switch."""

    name = "paper"
    fallback = "home"  # the paper's Fig. 4: onboard, the PID flies to p_home and hovers

    def __init__(self, e_th: float = E_TH_M, s_th: float = S_TH_DB) -> None:
        super().__init__()
        _require(self.name, e_th=(e_th > 0, "> 0 m"), s_th=(-30 <= s_th <= 60, "between -30 and 60 dB"))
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

    def _dwell_now(self, k: KpiView) -> float:
        """How long the return conditions must hold now (the dwell, backed off after flaps)."""
        return self.dwell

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
        if now - self.good_since >= self._dwell_now(k):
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
        _require(
            self.name,
            e_return=(0 < e_return <= e_th, "in (0, e_th]"),
            s_return=(s_return >= s_th, ">= s_th"),
            deadline=(deadline > 0, "> 0 s"),
            compute_deadline=(compute_deadline > 0, "> 0 s"),
            **_dwell_rules(dwell, max_dwell, flap_window),
        )
        self.e_th, self.e_return, self.s_th, self.s_return = e_th, e_return, s_th, s_return
        self.deadline, self.base_dwell, self.max_dwell, self.flap_window = deadline, dwell, max_dwell, flap_window
        self.compute_deadline = max(compute_deadline, deadline)
        self.dwell = dwell

    def _trip(self, k: KpiView) -> Reason | None:
        bad = _sinr_bad(k, self.s_th)
        if bad:
            return bad
        return _link_trip(k, self.e_th, _fresh_deadline(k, self.deadline, self.compute_deadline))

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
    flies_plan = True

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
        _require(
            self.name,
            e_return=(0 < e_return <= e_th, "in (0, e_th]"),
            s_return=(s_return >= s_th, ">= s_th"),
            plan_deviation=(plan_deviation > 0, "> 0 m"),
            plan_margin=(0 <= plan_margin <= 10, "between 0 and 10 s"),
            return_reserve=(return_reserve >= 0, ">= 0 s"),
            deadline=(deadline > 0, "> 0 s"),
            **_dwell_rules(dwell, max_dwell, flap_window),
        )
        self.e_th, self.e_return, self.s_th, self.s_return = e_th, e_return, s_th, s_return
        self.bound, self.margin, self.reserve = plan_deviation, plan_margin, return_reserve
        self.base_dwell, self.max_dwell, self.flap_window, self.deadline = dwell, max_dwell, flap_window, deadline
        self.dwell = dwell

    def horizon_problem(self, horizon_s: float) -> str | None:
        """A plan arrives with less than the edge's horizon left, so unless ``plan_margin + return_reserve`` is
        below it the way to the edge never opens (and a plan shorter than ``plan_margin`` trips at once)."""
        need = self.margin + self.reserve
        if need < horizon_s - 1e-9:  # (N x 50 ms in floating point)
            return None
        return (
            f"plan_margin {self.margin:g} s + return_reserve {self.reserve:g} s = {need:g} s is not less than the "
            f"edge's horizon {horizon_s:g} s: no plan would ever have that much left, so the {self.name} policy "
            "would never fly on the edge"
        )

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


class AdaptiveSwitch(HysteresisPolicy):
    """It weighs what going onboard would cost on this part of the mission against what the link shows. The stake
    (:attr:`KpiView.stake`) is the onboard controller's forecast error over the next seconds
    (:mod:`uav_agent.forecast`: the PID flying the route on the model).

    * Low stake (the onboard PID would fly these seconds about as well as the edge: the paper's circle): the
      paper's switch made safe, as ``resilient``: a SINR below s_th, a dead link (no fresh command within the
      deadline) or the windowed error estimate above e_th trips at once; the return waits for every KPI to hold
      below its return threshold for a dwell that backs off after flaps. A needless trip costs nothing here, a
      late one does.
    * High stake (the edge is much the better controller: the figure8, the bends round keep-out zones): as
      ``plan``, a gap is flown on the edge's plan for as long as the flight keeps to it (plan deviation, plan
      remaining) and the windowed error estimate stays below e_th; the SINR trips only below ``s_outage`` (a
      link about to be lost), since a SINR dip that leaves the link working costs nothing on the edge; and the
      return is quick (``fast_dwell``, backed off after flaps, on a fresh plan that covers margin + reserve), since
      every second onboard costs accuracy.

    Either way the return needs a fresh plan with ``plan_margin + return_reserve`` left, so no return is undone by
    the plan's horizon within a second."""

    name = "adaptive"
    flies_plan = True
    needs_stake = True

    def __init__(
        self,
        e_th: float = E_TH_M,
        e_return: float = 0.10,
        s_th: float = S_TH_DB,
        s_return: float = 9.0,
        s_outage: float = -3.0,
        stake_m: float = 0.06,
        deadline: float = 3 * MPC_DT_S,
        compute_deadline: float = 8 * MPC_DT_S,
        plan_deviation: float = 0.05,
        plan_margin: float = 0.5,
        return_reserve: float = 1.0,
        dwell: float = 1.0,
        fast_dwell: float = 0.1,
        max_dwell: float = 16.0,
        flap_window: float = 3.0,
    ) -> None:
        super().__init__()
        _require(
            self.name,
            e_return=(0 < e_return <= e_th, "in (0, e_th]"),
            s_return=(s_return >= s_th, ">= s_th"),
            s_outage=(s_outage <= s_th, "<= s_th"),
            stake_m=(stake_m > 0, "> 0 m"),
            deadline=(deadline > 0, "> 0 s"),
            plan_deviation=(plan_deviation > 0, "> 0 m"),
            plan_margin=(0 <= plan_margin <= 10, "between 0 and 10 s"),
            return_reserve=(return_reserve >= 0, ">= 0 s"),
            compute_deadline=(compute_deadline > 0, "> 0 s"),
            **_dwell_rules(dwell, max_dwell, flap_window),
            fast_dwell=(0 <= fast_dwell <= dwell, "in [0, dwell]"),
        )
        self.e_th, self.e_return, self.s_th, self.s_return, self.s_outage = e_th, e_return, s_th, s_return, s_outage
        self.stake_m, self.deadline = stake_m, deadline
        self.compute_deadline = max(compute_deadline, deadline)
        self.bound, self.margin, self.reserve = plan_deviation, plan_margin, return_reserve
        self.base_dwell, self.fast_dwell, self.max_dwell, self.flap_window = dwell, fast_dwell, max_dwell, flap_window
        self.dwell = dwell

    def _high(self, k: KpiView) -> bool:
        """A high stake, or a return less than a flap window ago: then a gap is bridged by the plan (which had
        margin + reserve left at the return) rather than tripped at the deadline, and only an outage's SINR
        trips, so no return is undone within a flap window by a burst the plan can fly through."""
        just_back = self.last_return is not None and k.now - self.last_return < FLAP_WINDOW_S
        return k.stake > self.stake_m or just_back

    def _sinr(self, k: KpiView, low: float) -> Reason | None:
        """The SINR switch against ``low`` at low stake, against ``s_outage`` at high stake."""
        return _sinr_bad(k, min(low, self.s_outage) if self._high(k) else low)

    def _trip(self, k: KpiView) -> Reason | None:
        bad = self._sinr(k, self.s_th)
        if bad:
            return bad
        if self._high(k):
            if k.plan_remaining < self.margin:
                return Reason.PLAN_EXHAUSTED
            if k.plan_deviation is not None and k.plan_deviation > self.bound:
                return Reason.PLAN_DEVIATION
            if k.e_window is not None and k.e_window > self.e_th:
                return Reason.ERROR
            return None
        return _link_trip(k, self.e_th, _fresh_deadline(k, self.deadline, self.compute_deadline))

    def _good(self, k: KpiView) -> Reason | None:
        bad = self._sinr(k, self.s_return)
        if bad:
            return bad
        if k.since_plan > self.deadline or k.since_fresh > self.deadline:
            return Reason.DEADLINE if self.engaged else Reason.NO_SESSION
        if k.plan_remaining < self.margin + self.reserve:
            return Reason.PLAN_EXHAUSTED
        if k.plan_deviation is None or k.plan_deviation >= self.bound / 2:
            return Reason.PLAN_DEVIATION
        if not self._high(k):  # at high stake the window still holds the outage's one late sample: the plan judges
            for e in (k.e_short, k.e_window):
                if e is not None and e >= self.e_return:
                    return Reason.ERROR
        return None

    def _dwell_now(self, k: KpiView) -> float:
        if k.stake <= self.stake_m:
            return self.dwell
        return self.fast_dwell * (self.dwell / self.base_dwell if self.base_dwell > 0 else 1.0)


class TimeoutSwitch(Policy):
    """PX4 offboard-loss style: onboard after ``timeout`` s without a command (COM_OF_LOSS_T, default 1.0 s),
    back on the first fresh command. Commands count when received (PX4 stamps setpoints on receipt)."""

    name = "timeout"

    def __init__(self, timeout: float = 1.0) -> None:
        super().__init__()
        _require(self.name, timeout=(timeout > 0, "> 0 s"))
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


QUEUE_MEMORY_S = 1.0  # BridgeSwitch.queue_rtt: a slow round trip this recent says the path is queueing


class BridgeSwitch(TimeoutSwitch):
    """PX4's offboard loss (onboard after ``timeout`` s without a valid command, COM_OF_LOSS_T = 1.0 s; back on the
    first fresh command), with every gap in edge mode bridged by the edge's plan: the inputs of the newest
    command that was fresh when it arrived are flown on their own clock for as long as its plan lasts (2 s), so a
    burst of losses costs what it costs ``edge-only``, while a blackout still goes onboard after ``timeout``.
    A plan is flown while the flight keeps within ``bridge_deviation`` of its prediction (beyond, the PID fills
    in: an open-loop plan in gusts is worth less than the closed-loop PID). Stale commands (the state they answer
    is older than the stale bound when they arrive) are never flown; a run of ``congested_after`` of them says
    the uplink is congested (one or two are a burst's queue draining): onboard (``congestion``), back on the
    first fresh command. No SINR trip: a SINR dip that leaves the link working costs nothing on the edge, and
    one that breaks it is seen as a gap and then as the timeout. The stale bound follows the link
    (:class:`uav_agent.kpi.KpiMonitor`: 1.5x the least loop age of the last 2 s) between the stale bound and
    ``stale_cap`` (0: a fixed bound), so a steady long round trip flies on the edge, as ``edge-only`` does.
    No gap is bridged while a queue grows on the path: a time-sync round trip more than ``queue_rtt`` slower than
    the link's best (of the last minute) within the last QUEUE_MEMORY_S (0: never judged so). At a congestion's
    onset the last fresh plan answers a state already older than the link's usual and the congestion outlasts it,
    so the PID fills in (on obstacles under paper-latency, 6 seeds: RMSE 0.096 -> 0.088 m; the best, rtt, 0.084);
    a burst of losses loses round trips rather than slowing them, and is still bridged."""

    name = "bridge"
    bridges_gaps = True
    needs_stake = True
    # a real cellular link's loop (RTT ~150 ms on the uccmisl driving trace) must not make every command stale:
    # the edge compensates the delay it measures; congestion (ages growing by a second a second) stays stale.
    # 0.2 s, not 0.25: at a congestion's onset a command 0.2-0.25 s old is worth less than the PID (obstacles /
    # paper-latency, 6 seeds: RMSE 0.088 -> 0.082 m); 0.15 s makes a held-out driving segment's commands stale
    stale_bound = 0.2

    def __init__(
        self,
        timeout: float = 1.0,
        bridge_deviation: float = 0.01,
        congested_after: int = 5,
        stale_cap: float = 0.45,
        queue_rtt: float = 0.1,
    ) -> None:
        super().__init__(timeout)
        _require(
            "bridge",
            bridge_deviation=(bridge_deviation > 0, "> 0"),
            congested_after=(congested_after >= 1, ">= 1"),
            stale_cap=(stale_cap == 0 or self.stale_bound <= stale_cap <= 2.0, f"0 or in [{self.stale_bound}, 2] s"),
            queue_rtt=(0 <= queue_rtt <= 2.0, "in [0, 2] s (0: off)"),
        )
        self.queue_rtt = queue_rtt  # s: a round trip this much slower than the link's best says a queue grows
        self.stale_cap = stale_cap
        self.bridge_deviation = bridge_deviation  # m: a plan is flown through a gap while the flight keeps to it
        self.congested_after = congested_after
        self.congested = False  # onboard for congestion (until the first fresh command)

    def update(self, now: float, k: KpiView) -> Decision:
        if self.mode == EDGE and self.engaged and k.stale_run >= self.congested_after:
            self.congested = True
            return self._go(ONBOARD, Reason.CONGESTION)
        d = super().update(now, k)
        if d.mode == EDGE:
            self.congested = False
        elif self.congested:
            return self._go(ONBOARD, Reason.CONGESTION)
        return d


class RttSwitch(Policy):
    """Threshold on the measured loop latency (the classic RTT-based switch): onboard while the age of the
    newest information exceeds ``threshold``, back once it is below."""

    name = "rtt"

    def __init__(self, threshold: float = 0.25) -> None:
        super().__init__()
        _require(self.name, threshold=(threshold > 0, "> 0 s"))
        self.threshold = threshold

    def update(self, now: float, k: KpiView) -> Decision:
        if not self.engaged and k.since_fresh == math.inf:
            return self._go(ONBOARD, Reason.NO_SESSION)
        if k.info_age > self.threshold:
            return self._go(ONBOARD, Reason.LATENCY)
        return self._go(EDGE, Reason.RECOVERED if self.mode == ONBOARD else Reason.OK)


class FixedSwitch(Policy):
    """A fixed-mode baseline (``edge-only``, ``onboard-only``): the same decision at every tick."""

    fixed_mode: Mode = EDGE

    def __init__(self, mode: Mode | None = None) -> None:
        super().__init__()
        self.mode = self.fixed_mode if mode is None else mode
        self.engaged = self.mode == EDGE

    def update(self, now: float, k: KpiView) -> Decision:
        return Decision(self.mode, Reason.POLICY)


class EdgeOnly(FixedSwitch):
    """The system without an onboard controller: the edge's commands, however late, and its plan; nothing else."""

    name = "edge-only"
    fixed_mode = EDGE
    has_onboard = False


class OnboardOnly(FixedSwitch):
    """The onboard PID alone, the edge never in the loop."""

    name = "onboard-only"
    fixed_mode = ONBOARD


SWITCHES: dict[str, type[Policy]] = {
    cls.name: cls
    for cls in (
        AdaptiveSwitch,
        PlanSwitch,
        ResilientSwitch,
        PaperSwitch,
        TimeoutSwitch,
        BridgeSwitch,
        RttSwitch,
        EdgeOnly,
        OnboardOnly,
    )
}
POLICIES = tuple(SWITCHES)


OptionValue = float | int | bool


@dataclass(frozen=True)
class PolicySpec:
    """A switch policy resolved once, from its name (``--policy``) or a policy file: its kind and every option
    with its value (the defaults of the switch's signature, overridden by what was given, each checked against
    its annotated type; an unknown option is refused by name). The agent builds a fresh switch from it
    (:meth:`build`) and asks it what the policy is (:attr:`flies_plan`, :attr:`has_onboard`,
    :meth:`default_fallback`). ``PolicySpec("plan", {"dwell": 2.0})`` resolves as it constructs."""

    name: str = DEFAULT_POLICY
    options: dict[str, OptionValue] = field(default_factory=dict)

    def __post_init__(self) -> None:
        kind = SWITCHES.get(self.name)
        if kind is None:
            raise PolicyError(f"policy: unknown policy {self.name!r}; choose one of {', '.join(POLICIES)}")
        known = option_types(kind)
        resolved: dict[str, OptionValue] = dict(option_defaults(kind))
        for key, value in self.options.items():
            if key not in known:
                raise PolicyError(
                    f"policy option {key!r}: {self.name} has no such option; its options: "
                    + (", ".join(known) if known else "none"),
                    key,
                )
            resolved[key] = _typed(self.name, key, value, known[key])
        object.__setattr__(self, "options", dict(sorted(resolved.items())))
        self.build()  # the switch's own checks (ranges, orderings) run once, here: a PolicyError names the option

    @property
    def kind(self) -> type[Policy]:
        return SWITCHES[self.name]

    @property
    def flies_plan(self) -> bool:
        return self.kind.flies_plan

    @property
    def has_onboard(self) -> bool:
        return self.kind.has_onboard

    def default_fallback(self, mission: Mission | None = None, safety_filter: bool = True) -> str:
        """The policy's own (``home`` for the paper's switch, reproducing Fig. 4; ``continue`` otherwise). A mission
        with keep-out zones flown without the onboard safety filter (:mod:`uav_agent.safety`) holds instead: the
        bare PID would fly the route through a zone, so it hovers where the switch happened."""
        if mission is not None and mission.zones and not safety_filter:
            return "hold"
        return self.kind.fallback

    def build(self) -> Policy:
        """A fresh switch (its own state) with these options."""
        if issubclass(self.kind, FixedSwitch):
            return self.kind()
        return self.kind(**self.options)

    def changed(self) -> dict[str, OptionValue]:
        """The options that differ from the switch's defaults (for the log)."""
        defaults = option_defaults(self.kind)
        return {k: v for k, v in self.options.items() if defaults.get(k) != v}

    def __str__(self) -> str:
        extra = ", ".join(f"{k}={v:g}" if not isinstance(v, bool) else f"{k}={v}" for k, v in self.changed().items())
        return f"{self.name}({extra})" if extra else self.name


def option_types(kind: type[Policy]) -> dict[str, type]:
    """The options of a switch (its keyword arguments) and their types, from its signature."""
    if issubclass(kind, FixedSwitch):
        return {}
    hints = typing.get_type_hints(kind.__init__)
    out: dict[str, type] = {}
    for name in inspect.signature(kind.__init__).parameters:
        if name == "self":
            continue
        hint = hints.get(name, float)
        out[name] = hint if hint in (float, int, bool) else float
    return out


def option_defaults(kind: type[Policy]) -> dict[str, OptionValue]:
    if issubclass(kind, FixedSwitch):
        return {}
    params = inspect.signature(kind.__init__).parameters
    return {k: p.default for k, p in params.items() if k != "self" and p.default is not inspect.Parameter.empty}


def _typed(policy: str, key: str, value: object, kind: type) -> OptionValue:
    """``value`` as the option's type (an int is a float; a bool is neither), else a PolicyError naming it."""
    if kind is bool:
        if isinstance(value, bool):
            return value
    elif isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value):
        if kind is float:
            return float(value)
        if float(value).is_integer():
            return int(value)
    raise PolicyError(f"policy option {key!r} of {policy}: expected {kind.__name__}, got {value!r}", key)


def make_policy(name: str, **opts: Any) -> Policy:
    """A fresh switch by name with ``opts`` (None values: the default); a PolicyError for what does not apply."""
    return PolicySpec(name, {k: v for k, v in opts.items() if v is not None}).build()


def default_fallback(policy: str, mission: Mission | None = None, safety_filter: bool = True) -> str:
    """The default fallback of the policy ``policy`` (see :meth:`PolicySpec.default_fallback`)."""
    return PolicySpec(policy).default_fallback(mission, safety_filter)
