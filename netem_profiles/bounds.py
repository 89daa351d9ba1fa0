"""The bounds of every number a profile, a trace or a netem string may hold, defined once.

Each parser checks its numbers against this table when it reads them (:func:`Bound.problem`), so a bad value is
refused at parse time with the field named, before any engine sees it: ``parse_netem`` (raising ``SpecError``),
``parse_profile`` and the trace CSV rows (``ProfileError``), the Mahimahi trace and queue parsers and the uccmisl
importer (``TraceError`` / ``ProfileError``), the ``[radio]`` table. The engines check the two values whose size is
work (the bulk rate) or memory (queue limits) again, as a last line (a ``ValueError``).

Why bounds at all: the bulk source and the queues do work proportional to the packets they carry, so a rate or a
limit is a promise of CPU and memory. Each bound is far beyond any radio link this project models (a 5G uplink
carries tens to hundreds of Mbit/s) and far below what would hang the relay or the lab:

* the bulk source at :data:`BULK_KBIT`'s 1 Gbit/s is 89,286 packets of 1400 bytes per second of profile time;
* a netem queue holds at most :data:`LIMIT_PACKETS` (10^6) packets, a Mahimahi queue at most
  :data:`QUEUE_BYTES` (64 MiB, also the cap of mm-link's ``infinite`` queue, whose drops are counted as
  ``dropped_cap``);
* delays (netem delay and jitter, ``mm-delay``) at most an hour, durations and trace times at most 10^6 s (11.6 days,
  longer than the longest soak, 24 h).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Bound:
    """A closed range ``[lo, hi]`` (``lo`` excluded when ``lo_open``) of one kind of number, with its unit."""

    lo: float
    hi: float
    unit: str = ""
    lo_open: bool = False

    def contains(self, value: float) -> bool:
        if isinstance(value, float) and not math.isfinite(value):
            return False
        above = value > self.lo if self.lo_open else value >= self.lo
        return above and value <= self.hi

    def describe(self) -> str:
        """``"in [0, 1e+06] kbit/s"``: what the error message says."""
        left = "(" if self.lo_open else "["
        unit = f" {self.unit}" if self.unit else ""
        return f"in {left}{_fmt(self.lo)}, {_fmt(self.hi)}]{unit}"

    def problem(self, value: float) -> str | None:
        """None if ``value`` is within the bound, else the message's reason (``"must be in [...], got X"``)."""
        if self.contains(value):
            return None
        shown = _fmt(value) if not isinstance(value, int) or abs(value) < 10**30 else "a huge number"
        return f"must be {self.describe()}, got {shown}"


def _fmt(x: float) -> str:
    """Integers exactly (a limit, a gap), other numbers as ``%g``."""
    return str(x) if isinstance(x, int) else f"{x:g}"


# --- the profile's own numbers
DURATION_S = Bound(0.0, 1e6, "s", lo_open=True)  # duration_s; phase and trace-row times lie within it
SINR_DB = Bound(-100.0, 100.0, "dB")  # sinr_db, [radio] thresholds (a modem reports about -23 to 40 dB)
BULK_KBIT = Bound(0.0, 1e6, "kbit/s")  # uplink_bulk_kbit: at most 1 Gbit/s of modelled bulk traffic
BANDWIDTH_MHZ = Bound(0.0, 2000.0, "MHz", lo_open=True)  # [radio] bandwidth_mhz (NR carriers are <= 400 MHz)

# --- netem strings (iproute2's types where they are smaller)
PERCENT = Bound(0.0, 100.0, "%")  # loss, duplicate, corrupt, reorder and their correlations
DELAY_S = Bound(0.0, 3600.0, "s")  # delay and jitter
RATE_BPS = Bound(0.0, 1e12, "bit/s")  # rate (0: no limit)
LIMIT_PACKETS = Bound(1, 1_000_000, "packets")  # limit (the queue the relay holds in memory)
GAP = Bound(0, 2**32 - 1)  # reorder gap: a u32 in the kernel
OVERHEAD_BYTES = Bound(-(2**31), 2**31 - 1, "bytes")  # rate's packet and cell overheads: s32
CELL_SIZE_BYTES = Bound(0, 2**32 - 1, "bytes")  # rate's cell size: u32

# --- Mahimahi
TRACE_MS = Bound(0, 1_000_000_000, "ms")  # a trace's delivery opportunities (DURATION_S in ms)
MM_DELAY_MS = Bound(0, 3_600_000, "ms")  # [mahimahi] delay_ms (DELAY_S in ms)
QUEUE_PACKETS = LIMIT_PACKETS  # droptail packets=N
QUEUE_BYTES = Bound(1, 64 * 1024 * 1024, "bytes")  # droptail bytes=N; and the cap of an `infinite` queue
INFINITE_QUEUE_BYTES = int(QUEUE_BYTES.hi)

# --- files
MAX_TEXT_BYTES = 64 * 1024 * 1024  # a profile, CSV trace or Mahimahi trace larger than this is refused

__all__ = [
    "BANDWIDTH_MHZ",
    "BULK_KBIT",
    "CELL_SIZE_BYTES",
    "DELAY_S",
    "DURATION_S",
    "GAP",
    "INFINITE_QUEUE_BYTES",
    "LIMIT_PACKETS",
    "MAX_TEXT_BYTES",
    "MM_DELAY_MS",
    "OVERHEAD_BYTES",
    "PERCENT",
    "QUEUE_BYTES",
    "QUEUE_PACKETS",
    "RATE_BPS",
    "SINR_DB",
    "TRACE_MS",
    "Bound",
]
