"""Progress of a running scenario: a sans-IO tracker of the growing telemetry CSV, and the one-line display on
stderr (a terminal line redrawn in place, or a periodic line when stderr is not a terminal)."""

from __future__ import annotations

import sys
from typing import TextIO


class ProgressTracker:
    """Follows a growing telemetry CSV: the last row, the mode and the number of switches so far."""

    def __init__(self, duration_s: float) -> None:
        self.duration_s = duration_s
        self._buf = ""
        self._header: list[str] | None = None
        self.last: dict[str, str] = {}
        self.switches = 0
        self._mode: str | None = None

    def feed(self, text: str) -> None:
        self._buf += text
        *lines, self._buf = self._buf.split("\n")
        for line in lines:
            cells = line.rstrip("\r").split(",")
            if self._header is None:
                self._header = [c.strip() for c in cells]
                continue
            row = dict(zip(self._header, cells))
            try:
                if float(row.get("t", "")) < 0:
                    continue
            except ValueError:
                continue
            self.last = row
            m = row.get("mode", "")
            if m:
                if self._mode is not None and m != self._mode:
                    self.switches += 1
                self._mode = m

    def line(self) -> str:
        r = self.last
        if not r:
            return f"waiting for the mission start ({self.duration_s:g} s mission)"

        def num(name: str, fmt: str) -> str:
            try:
                return format(float(r.get(name, "")), fmt)
            except ValueError:
                return "-"

        try:
            frac = min(1.0, max(0.0, float(r["t"]) / self.duration_s))
        except (KeyError, ValueError, ZeroDivisionError):
            frac = 0.0
        bar = "#" * int(frac * 20) + "." * (20 - int(frac * 20))
        return (
            f"[{bar}] {num('t', '5.1f')}/{self.duration_s:g} s  mode {r.get('mode', '-') or '-':<7} "
            f"err {num('error_m', '.3f')} m  e {num('e_window', '.3f')} m  sinr {num('sinr_db', '.0f')} dB"
            f"  switches {self.switches}"
        )


class Display:
    """The one-line progress display on stderr (a periodic line when stderr is not a terminal)."""

    def __init__(self, enabled: bool, stream: TextIO | None = None) -> None:
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.tty = enabled and self.stream.isatty()
        self._last_print = 0.0

    def show(self, text: str, now: float) -> None:
        if not self.enabled:
            return
        if self.tty:
            self.stream.write("\r" + text[:150].ljust(150))
            self.stream.flush()
        elif now - self._last_print >= 5.0:
            self._last_print = now
            self.stream.write(text + "\n")
            self.stream.flush()

    def note(self, text: str) -> None:
        if not self.enabled:
            return
        if self.tty:
            self.stream.write("\r" + " " * 150 + "\r")
        self.stream.write(text + "\n")
        self.stream.flush()

    def done(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()
