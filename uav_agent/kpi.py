"""KPI monitor (Eq. 8-10), sans-IO: every received command is judged and, if in order, yields a sample.

For a command u_i arriving at t'_i (UAV clock) with per-session counter ``cmd_seq``:

* k = cmd_seq - cmd_seq_{i-(k+1)} - 1: commands missing since the previous valid one (lost, out of order,
  duplicate or a failed solve all count here, Eq. 8-9).
* l_c = t'_i - t'_{i-(k+1)}                              (Eq. 8)
* l_d = t'_i - t_i + t_exec k, t_i = t_gen mapped to the UAV clock with the time-sync offset (Eq. 9)
* l_loop = t'_i - t_capture (the capture time of the state the command answers, echoed by the edge; both on
  the UAV clock, so no clock sync is needed): the whole loop age, uplink + edge + downlink.
* e_c = v l_c, e_d = v l_d' and e = (e_c + e_d) / 2 (Eq. 8-10) with v = |v(t_{i-(k+1)})|, the UAV speed at
  the previous valid command, and l_d' the latency the error switch uses:

  - ``latency="loop"`` (default): l_d' = l_loop + t_exec k. The paper's latency experiment congests the
    *uplink* (Sec. III); a downlink-only l_d barely moves then, while the loop age grows by the whole uplink
    queueing delay. The paper's Fig. 5-7 show the error rising with the congestion, as only the loop age
    does here (ROS controllers stamp their output with the input's stamp, so the paper's t_i behaved so).
  - ``latency="downlink"``: l_d' = l_d (Eq. 9 literally; falls back to the loop form before the first
    time-sync sample).

A command is **valid** if it is in order (cmd_seq above every one seen from this edge epoch) and its solve did
not fail; a valid command whose loop age exceeds ``stale_bound`` is **stale**: never applied, but it still
yields a KPI sample and becomes the reference i-(k+1) of the next one (dropping late commands from the KPIs
would freeze the window exactly when latency is high). Only fresh and stale commands yield samples; the
window holds the last ``window`` (50, Sec. III) values of e.

With ``stale_cap`` the bound **follows the link**: it is ``FOLLOW_FACTOR`` times the least loop age of the last
``FOLLOW_WINDOW_S`` of commands, never below ``stale_bound`` and never above ``stale_cap``. A steady long round trip
(a cellular link stepping to 285 ms) then keeps its commands fresh after 2 s, while congestion still makes them
stale: its ages grow faster than the bound follows (1.5x in 2 s) until they pass the cap, which holds.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

from uavedge.params import MPC_DT_S, WINDOW_SAMPLES

FRESH, STALE, OUT_OF_ORDER, DUPLICATE, FAILED = "fresh", "stale", "out_of_order", "duplicate", "failed"
VERDICTS = (FRESH, STALE, OUT_OF_ORDER, DUPLICATE, FAILED)
LATENCIES = ("loop", "downlink")
STALE_BOUND_S = 0.15  # hard bound on a command's loop age (3 command periods; nominal loop p99 ~60 ms)
SHORT_WINDOW = 10  # the resilient switch's fast trip window (0.5 s of commands)
FOLLOW_WINDOW_S = 2.0  # a following stale bound looks at the least loop age of this long a window
FOLLOW_FACTOR = 1.5  # ... and allows this much above it (the jitter of a steady cellular link)


@dataclass(frozen=True)
class KpiSample:
    """One command's KPIs (Eq. 8-10). ``l_c``/``e*`` are ``None`` for the first command of a session."""

    t_arrival: float
    cmd_seq: int
    verdict: str
    k: int
    l_c: float | None
    l_d: float | None  # Eq. 9 with the time-sync offset; None before the first sync sample
    l_loop: float
    v: float | None
    e_c: float | None
    e_d: float | None
    e: float | None
    e_window: float | None


class KpiMonitor:
    def __init__(
        self,
        t_exec: float = MPC_DT_S,
        window: int = WINDOW_SAMPLES,
        latency: str = "loop",
        stale_bound: float = STALE_BOUND_S,
        short_window: int = SHORT_WINDOW,
        stale_cap: float = 0.0,
    ) -> None:
        if latency not in LATENCIES:
            raise ValueError(f"--latency: choose one of {', '.join(LATENCIES)}")
        if t_exec <= 0 or window < 1 or stale_bound <= 0:
            raise ValueError("t_exec, window and stale_bound must be positive")
        if stale_cap and stale_cap < stale_bound:
            raise ValueError(f"stale_cap {stale_cap:g} s is below the stale bound {stale_bound:g} s")
        self.t_exec = t_exec
        self.latency = latency
        self.stale_bound = stale_bound  # the bound, or with stale_cap its floor
        self.stale_cap = stale_cap  # > 0: the bound follows the link up to this; 0: fixed
        self._ages: deque[tuple[float, float]] = deque()  # (arrival, loop age), ages rising: the least first
        self._e: deque[float] = deque(maxlen=window)
        self._e_short: deque[float] = deque(maxlen=short_window)
        self.last: KpiSample | None = None
        self.last_fresh_t: float | None = None  # arrival of the newest fresh command
        self.last_valid_t: float | None = None  # t'_{i-(k+1)}: arrival of the newest valid command
        self.last_t_capture: float | None = None  # echoed capture time of the newest valid command
        self.counts = dict.fromkeys(VERDICTS, 0)
        self.reset_session()

    def reset_session(self) -> None:
        """A new edge epoch: sequence tracking starts over (k is never computed across edges). The error
        window is kept: it describes the link, not the edge process."""
        self._top_seq = 0  # highest cmd_seq seen (any verdict) in this edge session
        self._valid_seq: int | None = None
        self._valid_speed: float | None = None
        self.last_valid_t = None

    def bound(self, now: float) -> float:
        """The stale bound at ``now``: ``stale_bound``, or, following the link, FOLLOW_FACTOR x the least loop
        age of the commands of the last FOLLOW_WINDOW_S, clipped to [stale_bound, stale_cap]."""
        if not self.stale_cap:
            return self.stale_bound
        while self._ages and self._ages[0][0] < now - FOLLOW_WINDOW_S:
            self._ages.popleft()
        if not self._ages:
            return self.stale_bound
        return min(self.stale_cap, max(self.stale_bound, FOLLOW_FACTOR * self._ages[0][1]))

    def _note_age(self, now: float, age: float) -> None:
        if not self.stale_cap:
            return
        while self._ages and self._ages[-1][1] >= age:  # a younger command outlives every older, larger age
            self._ages.pop()
        self._ages.append((now, age))

    # -- per command -------------------------------------------------------------------------------
    def judge(self, now: float, body: dict[str, Any]) -> str:
        seq = body["cmd_seq"]
        if seq <= self._top_seq:
            return DUPLICATE if seq == self._top_seq else OUT_OF_ORDER
        if body["status"] == "failed":
            return FAILED
        age = now - body["t_capture"]
        self._note_age(now, age)
        return STALE if age > self.bound(now) else FRESH

    def on_command(
        self, now: float, body: dict[str, Any], speed: float, offset: float | None = None
    ) -> tuple[str, KpiSample | None]:
        """Judge one (authenticated, schema-checked) command body received at ``now`` (UAV clock).

        ``speed`` is |v| now (it becomes v(t_{i-(k+1)}) for the next command); ``offset`` is the time-sync
        estimate edge - UAV. Returns the verdict and the sample (``None`` unless fresh or stale)."""
        verdict = self.judge(now, body)
        self.counts[verdict] += 1
        seq = body["cmd_seq"]
        if verdict in (DUPLICATE, OUT_OF_ORDER):
            return verdict, None
        self._top_seq = seq
        if verdict == FAILED:
            return verdict, None
        l_loop = now - body["t_capture"]
        l_d: float | None = None
        l_c: float | None = None
        v: float | None = None
        k = 0
        if self._valid_seq is not None and self.last_valid_t is not None:
            k = seq - self._valid_seq - 1
            l_c = now - self.last_valid_t
            v = self._valid_speed
        if offset is not None:
            l_d = now - (body["t_gen"] - offset) + self.t_exec * k
        e_c: float | None = None
        e_d: float | None = None
        e: float | None = None
        if l_c is not None and v is not None:
            l_err = l_d if (self.latency == "downlink" and l_d is not None) else l_loop + self.t_exec * k
            e_c, e_d = v * l_c, v * l_err
            e = (e_c + e_d) / 2.0  # Eq. 10
            self._e.append(e)
            self._e_short.append(e)
        self._valid_seq, self._valid_speed, self.last_valid_t = seq, float(speed), now
        self.last_t_capture = body["t_capture"]
        if verdict == FRESH:
            self.last_fresh_t = now
        sample = KpiSample(now, seq, verdict, k, l_c, l_d, l_loop, v, e_c, e_d, e, self.e_window)
        self.last = sample
        return verdict, sample

    # -- views used by the switch -----------------------------------------------------------------
    @property
    def e_window(self) -> float | None:
        """Sliding-window mean of e (window 50, Sec. III)."""
        return sum(self._e) / len(self._e) if self._e else None

    @property
    def e_short(self) -> float | None:
        return sum(self._e_short) / len(self._e_short) if self._e_short else None

    @property
    def n_samples(self) -> int:
        return len(self._e)

    def e_pending(self, now: float) -> float:
        """The dead-link error: e_c the next command would have if it arrived now, v (now - t'_{i-(k+1)}).
        Fed to the resilient switch at every tick, so silence raises the error estimate."""
        if self.last_valid_t is None or self._valid_speed is None:
            return 0.0
        return self._valid_speed * max(0.0, now - self.last_valid_t)

    def since_fresh(self, now: float) -> float:
        return math.inf if self.last_fresh_t is None else now - self.last_fresh_t

    def since_valid(self, now: float) -> float:
        return math.inf if self.last_valid_t is None else now - self.last_valid_t

    def info_age(self, now: float) -> float:
        """Age of the newest information in the loop: max(l_loop of the newest sample, now - its capture)."""
        if self.last_t_capture is None:
            return math.inf
        return now - self.last_t_capture
