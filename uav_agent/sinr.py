"""SINR from the modem KPI feed (Sec. II-B.2), sans-IO.

Real modems are polled about 4 times a second and sometimes report nothing: a report without a number
keeps the last value, and a feed that has given no number for ``timeout`` seconds counts as bad signal
(status ``silent``). Without a feed (no --kpi-port) the SINR is ``unknown`` and the SINR switch stays closed.
"""

from __future__ import annotations

import math

from uavedge.params import S_TH_DB

UNKNOWN, OK, LOW, SILENT = "unknown", "ok", "low", "silent"
SILENT_TIMEOUT_S = 1.5  # 6 missed 0.25 s polls


class SinrMonitor:
    def __init__(self, enabled: bool, timeout: float = SILENT_TIMEOUT_S, start: float | None = None) -> None:
        self.enabled = enabled
        self.timeout = timeout
        self.value: float | None = None
        self.t_value: float | None = None
        self._start = start
        self.n_reports = 0
        self.n_empty = 0

    def on_report(self, value: float | None, now: float) -> None:
        self.n_reports += 1
        if self._start is None:
            self._start = now
        if value is None or not math.isfinite(value):
            self.n_empty += 1
            return
        self.value, self.t_value = float(value), now

    def status(self, now: float, threshold: float = S_TH_DB) -> str:
        """``unknown`` (no feed), ``silent`` (no number for ``timeout``), ``low`` (< threshold) or ``ok``."""
        if not self.enabled:
            return UNKNOWN
        if self._start is None:
            self._start = now
        ref = self.t_value if self.t_value is not None else self._start
        if now - ref > self.timeout:
            return SILENT
        if self.value is None:
            return UNKNOWN  # feed just started, no number yet
        return LOW if self.value < threshold else OK

    def current(self, now: float) -> float | None:
        """The SINR in dB if it is not older than the timeout, else ``None``."""
        if self.t_value is None or now - self.t_value > self.timeout:
            return None
        return self.value
