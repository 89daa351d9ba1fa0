"""Trace import: turn a public 5G measurement log (uccmisl CSV) or a Mahimahi trace pair into a profile.

Supported format: the uccmisl 5G dataset (Raca et al., "Beyond Throughput, the Next Generation: A 5G
Dataset with Channel and Context Metrics", ACM MMSys 2020; G-NetTrack Pro logs), columns used:
``Timestamp`` (``YYYY.MM.DD_HH.MM.SS``), ``SNR`` (dB), ``PINGAVG`` (ms, round trip), ``PINGLOSS`` (%),
``DL_bitrate``/``UL_bitrate`` (kbit/s). ``-`` (or an empty cell) is missing.

Mapping, and why:

* rows are grouped by whole second (the logs are nominally 1 Hz with duplicates and gaps); within a
  second the last present value wins; a missing value holds the last known one (pings are only filled
  every ~14 s), and values before the first present one take that first one;
* ``sinr_db`` = ``SNR`` (a coarse channel indicator in this data set, see its README);
* one-way delay = ``PINGAVG / 2`` on each link (the logs give only round trips);
* per-direction loss ``p`` so that a round trip survives with the measured probability:
  ``1 - (1 - p)^2 = PINGLOSS`` i.e. ``p = 1 - sqrt(1 - PINGLOSS)``;
* with ``rate_from_bitrate`` the measured bitrates become netem ``rate`` limits (floored at
  ``min_rate_kbit``). Off by default: those columns are the throughput the phone *used* (0 when idle),
  not the capacity of the link, so as limits they would invent outages.

:func:`import_mahimahi` (``import-trace --format mahimahi UP DOWN``): a Mahimahi uplink and downlink trace
(format and semantics: :mod:`netem_profiles.mahimahi`) become a profile with a ``[mahimahi]`` table; the traces are
copied next to the profile (``<name>.up``, ``<name>.down``) so that it is self-contained.
"""

from __future__ import annotations

import csv
import io
import math
from datetime import datetime
from pathlib import Path
from typing import Any

from netem_profiles import bounds
from netem_profiles.bounds import Bound
from netem_profiles.errors import TraceError
from netem_profiles.mahimahi import MahimahiTrace, QueueSpec, parse_trace
from uavedge import atomic

REQUIRED = ("Timestamp", "SNR", "PINGAVG", "PINGLOSS", "DL_bitrate", "UL_bitrate")
# each column's bound (netem_profiles.bounds), in the column's unit: a round trip is twice a one-way delay
COLUMN_BOUNDS = {
    "SNR": bounds.SINR_DB,
    "PINGAVG": Bound(0.0, 2 * 1000.0 * bounds.DELAY_S.hi, "ms"),
    "PINGLOSS": bounds.PERCENT,
    "DL_bitrate": Bound(0.0, bounds.RATE_BPS.hi / 1000.0, "kbit/s"),
    "UL_bitrate": Bound(0.0, bounds.RATE_BPS.hi / 1000.0, "kbit/s"),
}
DEFAULT_MAHIMAHI_SINR_DB = 20.0  # a Mahimahi trace has no radio KPI: report a healthy cell unless told
MIN_MAHIMAHI_DURATION_S = 60.0

__all__ = ["TraceError", "import_mahimahi", "import_uccmisl", "read_mahimahi", "read_uccmisl", "toml_string"]


def toml_string(text: str) -> str:
    """``text`` as a TOML basic string (quotes, backslashes and control characters escaped)."""
    out = ['"']
    for ch in text:
        code = ord(ch)
        if ch == '"':
            out.append('\\"')
        elif ch == "\\":
            out.append("\\\\")
        elif code < 0x20 or code == 0x7F or 0xD800 <= code <= 0xDFFF:
            out.append(f"\\u{code if code < 0xD800 else 0xFFFD:04X}")
        else:
            out.append(ch)
    out.append('"')
    return "".join(out)


def _val(cell: str | None) -> float | None:
    cell = (cell or "").strip()
    if cell in ("", "-"):
        return None
    try:
        v = float(cell)
    except ValueError:
        return None
    return v if math.isfinite(v) else None


def read_uccmisl(text: str, source: str = "trace") -> list[dict[str, Any]]:
    """Per-second samples ``{t_s, sinr_db, rtt_ms, loss_pct, dl_kbit, ul_kbit}`` (``None`` = never seen)."""
    try:
        return _read_uccmisl(text, source)
    except csv.Error as exc:
        raise TraceError(f"{source}: not a readable CSV: {exc}") from None


def _read_uccmisl(text: str, source: str) -> list[dict[str, Any]]:
    reader = csv.DictReader(io.StringIO(text))
    cols = reader.fieldnames or []
    missing = [c for c in REQUIRED if c not in cols]
    if missing:
        raise TraceError(f"{source}: header: field {missing[0]!r}: missing (need {', '.join(REQUIRED)})")
    per_sec: dict[int, dict[str, float]] = {}
    t0 = None
    for n, row in enumerate(reader, start=2):
        stamp = row["Timestamp"]
        try:
            ts = datetime.strptime(stamp.strip() if isinstance(stamp, str) else "", "%Y.%m.%d_%H.%M.%S")
        except ValueError:
            raise TraceError(
                f"{source}: row {n}: field 'Timestamp': expected YYYY.MM.DD_HH.MM.SS, got {row['Timestamp']!r}"
            ) from None
        if t0 is None:
            t0 = ts
        t = int((ts - t0).total_seconds())
        if t < 0:
            raise TraceError(f"{source}: row {n}: field 'Timestamp': goes back in time")
        slot = per_sec.setdefault(t, {})
        for key, col in (
            ("sinr_db", "SNR"),
            ("rtt_ms", "PINGAVG"),
            ("loss_pct", "PINGLOSS"),
            ("dl_kbit", "DL_bitrate"),
            ("ul_kbit", "UL_bitrate"),
        ):
            cell = row.get(col)
            v = _val(cell if isinstance(cell, str) else None)
            if v is not None:
                problem = COLUMN_BOUNDS[col].problem(v)
                if problem is not None:
                    raise TraceError(f"{source}: row {n}: field {col!r}: {problem}")
                slot[key] = v
    if not per_sec:
        raise TraceError(f"{source}: no rows")
    keys = ("sinr_db", "rtt_ms", "loss_pct", "dl_kbit", "ul_kbit")
    first = {k: next((per_sec[t][k] for t in sorted(per_sec) if k in per_sec[t]), None) for k in keys}
    out: list[dict[str, Any]] = []
    last = dict(first)
    for t in sorted(per_sec):
        last.update(per_sec[t])
        out.append({"t_s": float(t), **last})
    return out


def _link(rtt_ms: float | None, loss_pct: float | None, rate_kbit: float | None) -> str:
    parts = []
    if rtt_ms is not None:
        parts.append(f"delay {max(rtt_ms, 0) / 2:.1f}ms")
    if loss_pct:
        lp = min(max(loss_pct, 0.0), 100.0) / 100.0
        p = 1.0 - math.sqrt(1.0 - lp)
        parts.append(f"loss {p * 100:.2f}%")
    if rate_kbit is not None:
        parts.append(f"rate {rate_kbit:.0f}kbit")
    return " ".join(parts) or "delay 0ms"


def import_uccmisl(
    csv_path: str | Path,
    out_toml: str | Path,
    *,
    name: str | None = None,
    start_s: float = 0.0,
    duration_s: float | None = None,
    rate_from_bitrate: bool = False,
    min_rate_kbit: float = 64.0,
) -> tuple[Path, Path]:
    """Write ``out_toml`` and its trace CSV next to it; returns both paths."""
    csv_path, out_toml = Path(csv_path), Path(out_toml)
    samples = read_uccmisl(csv_path.read_text(encoding="utf-8", errors="replace"), str(csv_path))
    samples = [dict(s, t_s=s["t_s"] - start_s) for s in samples if s["t_s"] >= start_s]
    if not samples:
        raise TraceError(f"{csv_path}: no samples after --start {start_s:g}")
    end = samples[-1]["t_s"] + 1.0
    if duration_s is not None:
        end = min(end, duration_s)
        samples = [s for s in samples if s["t_s"] < end]
    if not bounds.DURATION_S.contains(end):
        raise TraceError(
            f"{csv_path}: the trace lasts {end:g} s: a profile's duration_s must be {bounds.DURATION_S.describe()} "
            "(give --duration)"
        )
    rows: list[dict[str, str]] = []
    prev = None
    for s in samples:
        ul = max(s["ul_kbit"] or 0.0, min_rate_kbit) if rate_from_bitrate else None
        dl = max(s["dl_kbit"] or 0.0, min_rate_kbit) if rate_from_bitrate else None
        row = {
            "uplink": _link(s["rtt_ms"], s["loss_pct"], ul),
            "downlink": _link(s["rtt_ms"], s["loss_pct"], dl),
            "sinr_db": "" if s["sinr_db"] is None else f"{s['sinr_db']:g}",
        }
        if row != prev:
            rows.append({"t_s": f"{s['t_s']:g}", **row})
            prev = row
    name = name or out_toml.stem
    out_csv = out_toml.with_suffix(".csv")
    out_toml.parent.mkdir(parents=True, exist_ok=True)
    with atomic.replace_file(out_csv, newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["t_s", "uplink", "downlink", "sinr_db"])
        w.writeheader()
        w.writerows(rows)
    first = rows[0]
    sinr_line = f"sinr_db = {first['sinr_db']}\n" if first["sinr_db"] else ""
    description = (
        f"Trace replay of {csv_path.name} (uccmisl 5G format): SNR as sinr_db, ping RTT/2 "
        "as one-way delay, ping loss split over both directions"
    )
    atomic.write_text(
        out_toml,
        f"name = {toml_string(name)}\n"
        f"description = {toml_string(description)}\n"
        f"duration_s = {end:g}\n"
        f"trace = {toml_string(out_csv.name)}\n\n"
        "[default]\n"
        f"uplink = {toml_string(first['uplink'])}\n"
        f"downlink = {toml_string(first['downlink'])}\n"
        f"{sinr_line}",
    )
    return out_toml, out_csv


def read_mahimahi(path: str | Path) -> MahimahiTrace:
    """Read and parse one Mahimahi trace file (:class:`TraceError` names the file and the line)."""
    path = Path(path)
    if not path.is_file():
        raise TraceError(f"{path}: no such file (or not a regular file)")
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise TraceError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise TraceError(f"{path}: cannot read: {exc}") from None
    return parse_trace(text, str(path))


def import_mahimahi(
    uplink: str | Path,
    downlink: str | Path,
    out_toml: str | Path,
    *,
    name: str | None = None,
    delay_ms: int = 0,
    duration_s: float | None = None,
    uplink_queue: QueueSpec | None = None,
    downlink_queue: QueueSpec | None = None,
    sinr_db: float | None = DEFAULT_MAHIMAHI_SINR_DB,
) -> tuple[Path, Path, Path]:
    """Write ``out_toml`` and copies of both traces next to it (``.up``, ``.down``); returns the three paths.

    ``duration_s`` defaults to the longer trace's period (one pass of the recording), at least 60 s.
    """
    out_toml = Path(out_toml)
    up, down = read_mahimahi(uplink), read_mahimahi(downlink)
    if isinstance(delay_ms, bool) or not isinstance(delay_ms, int) or not bounds.MM_DELAY_MS.contains(delay_ms):
        raise TraceError(
            f"--delay-ms: expected a whole number of milliseconds {bounds.MM_DELAY_MS.describe()}, got {delay_ms!r}"
        )
    if duration_s is None:
        duration_s = max(MIN_MAHIMAHI_DURATION_S, math.ceil(max(up.period_ms, down.period_ms) / 1000.0))
    if not bounds.DURATION_S.contains(duration_s):
        raise TraceError(f"--duration: must be {bounds.DURATION_S.describe()}, got {duration_s!r}")
    name = name or out_toml.stem
    out_toml.parent.mkdir(parents=True, exist_ok=True)
    copies = []
    for src, suffix in ((Path(uplink), ".up"), (Path(downlink), ".down")):
        dst = out_toml.with_suffix(suffix)
        try:
            if not (dst.exists() and dst.samefile(src)):
                atomic.write_bytes(dst, Path(src).read_bytes())
        except OSError as exc:
            raise TraceError(f"{dst}: cannot write: {exc.strerror or exc}") from None
        copies.append(dst)
    uq, dq = uplink_queue or QueueSpec(), downlink_queue or QueueSpec()
    lines = [
        f"name = {toml_string(name)}",
        "description = "
        + toml_string(
            f"Mahimahi trace replay: uplink {Path(uplink).name} ({up.mean_rate_bps / 1e6:.3g} Mbit/s mean), "
            f"downlink {Path(downlink).name} ({down.mean_rate_bps / 1e6:.3g} Mbit/s mean), mm-delay {delay_ms} ms"
        ),
        f"duration_s = {duration_s:g}",
        "",
        "[default]",
    ]
    if sinr_db is not None:
        lines.append(f"sinr_db = {sinr_db:g}  # a Mahimahi trace has no radio KPI: the modem feed reports this")
    lines += [
        "",
        "[mahimahi]",
        f"uplink = {toml_string(copies[0].name)}",
        f"downlink = {toml_string(copies[1].name)}",
        f"delay_ms = {delay_ms}",
    ]
    for direction, q in (("uplink", uq), ("downlink", dq)):
        lines.append(f"{direction}_queue = {toml_string(q.kind)}")
        if q.args():
            lines.append(f"{direction}_queue_args = {toml_string(q.args())}")
    atomic.write_text(out_toml, "\n".join(lines) + "\n")
    return out_toml, copies[0], copies[1]
