"""Clocks and the NTP-style time-sync filter (sans-IO).

The paper's l_d = t'_i - t_i (Eq. 9) compares the edge's clock (t_i) with the UAV's (t'_i). The UAV asks the
edge for the time over the same UDP channel: it sends t1 (its clock), the edge stamps t2 on receipt and t3 on
reply, the UAV stamps t4 on receipt. Then (RFC 5905, section 8)::

    offset = ((t2 - t1) + (t3 - t4)) / 2      (edge clock minus UAV clock)
    rtt    = (t4 - t1) - (t3 - t2)

The error of one sample is at most rtt / 2, and it is smallest when both legs are fast, so the filter keeps
the sample of minimum RTT within a sliding time window (the NTP clock filter's idea). There is no RTT cap, unlike
PX4's timesync, which drops every sample above 10 ms: over a congested 5G uplink, RTTs of hundreds of ms
are the normal case and the minimum of a window is still the best estimate available.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True)
class SyncSample:
    t_local: float  # t4, when the sample was taken (local clock)
    offset: float  # edge - local, seconds
    rtt: float  # seconds


class TimeSyncFilter:
    """The minimum-RTT sample among those of the last ``max_age`` seconds (sliding-window minimum).

    Clocks drift by parts per million, so one good sample stays good for a minute or more; a long window is
    what keeps the estimate right through a long congestion, when every new exchange is slow and asymmetric
    (a saturated uplink, a fast downlink: a sample's bias is half the asymmetry, hundreds of ms here).
    A monotonic deque keeps only the candidates (each the fastest sample of some suffix of the window), so
    :meth:`add` and :meth:`best` are O(1) amortised; ``window`` caps how many candidates are kept.
    """

    def __init__(self, window: int = 4096, max_age: float = 60.0) -> None:
        if window < 1:
            raise ValueError("window must be >= 1")
        if max_age <= 0:
            raise ValueError("max_age must be > 0")
        self.window = window
        self.max_age = max_age
        self._cands: deque[SyncSample] = deque()  # increasing t_local and increasing rtt
        self.n_samples = 0
        self.n_rejected = 0

    def add(self, t1: float, t2: float, t3: float, t4: float) -> SyncSample | None:
        """Feed one exchange; returns the sample, or ``None`` if it is impossible (negative RTT)."""
        rtt = (t4 - t1) - (t3 - t2)
        if rtt < 0 or t4 < t1:
            self.n_rejected += 1
            return None
        sample = SyncSample(t4, ((t2 - t1) + (t3 - t4)) / 2.0, rtt)
        c = self._cands
        while c and c[-1].rtt >= rtt:
            c.pop()
        c.append(sample)
        while c[0].t_local < t4 - self.max_age or len(c) > self.window:
            c.popleft()
        self.n_samples += 1
        return sample

    def best(self, now: float | None = None) -> SyncSample | None:
        """The minimum-RTT sample of the window; with ``now``, of the samples no older than ``max_age`` at
        ``now`` if any (else the newest one: stale, but the best there is)."""
        if not self._cands:
            return None
        if now is None:
            return self._cands[0]
        for s in self._cands:
            if now - s.t_local <= self.max_age:
                return s
        return self._cands[-1]

    @property
    def has_estimate(self) -> bool:
        return bool(self._cands)

    def offset(self, now: float | None = None) -> float | None:
        b = self.best(now)
        return None if b is None else b.offset

    def to_local(self, t_edge: float, now: float | None = None) -> float | None:
        """An edge-clock time on the local clock (``None`` before the first sample)."""
        off = self.offset(now)
        return None if off is None else t_edge - off

    def to_edge(self, t_local: float, now: float | None = None) -> float | None:
        off = self.offset(now)
        return None if off is None else t_local + off
