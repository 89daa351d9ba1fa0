"""Trace import: turn a public 5G measurement log into a trace-driven profile (TOML + CSV).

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
"""

from __future__ import annotations

import csv
import io
import math
from datetime import datetime
from pathlib import Path

REQUIRED = ("Timestamp", "SNR", "PINGAVG", "PINGLOSS", "DL_bitrate", "UL_bitrate")


class TraceError(ValueError):
    pass


def _val(cell: str | None) -> float | None:
    cell = (cell or "").strip()
    if cell in ("", "-"):
        return None
    try:
        v = float(cell)
    except ValueError:
        return None
    return v if math.isfinite(v) else None


def read_uccmisl(text: str, source: str = "trace") -> list[dict]:
    """Per-second samples ``{t_s, sinr_db, rtt_ms, loss_pct, dl_kbit, ul_kbit}`` (``None`` = never seen)."""
    reader = csv.DictReader(io.StringIO(text))
    cols = reader.fieldnames or []
    missing = [c for c in REQUIRED if c not in cols]
    if missing:
        raise TraceError(f"{source}: header: field {missing[0]!r}: missing (need {', '.join(REQUIRED)})")
    per_sec: dict[int, dict] = {}
    t0 = None
    for n, row in enumerate(reader, start=2):
        try:
            ts = datetime.strptime((row["Timestamp"] or "").strip(), "%Y.%m.%d_%H.%M.%S")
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
            v = _val(row.get(col))
            if v is not None:
                slot[key] = v
    if not per_sec:
        raise TraceError(f"{source}: no rows")
    keys = ("sinr_db", "rtt_ms", "loss_pct", "dl_kbit", "ul_kbit")
    first = {k: next((per_sec[t][k] for t in sorted(per_sec) if k in per_sec[t]), None) for k in keys}
    out, last = [], dict(first)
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
    rows, prev = [], None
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
    with out_csv.open("w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=["t_s", "uplink", "downlink", "sinr_db"])
        w.writeheader()
        w.writerows(rows)
    first = rows[0]
    sinr_line = f"sinr_db = {first['sinr_db']}\n" if first["sinr_db"] else ""
    out_toml.write_text(
        f'name = "{name}"\n'
        f'description = "Trace replay of {csv_path.name} (uccmisl 5G format): SNR as sinr_db, ping RTT/2 '
        f'as one-way delay, ping loss split over both directions"\n'
        f"duration_s = {end:g}\n"
        f'trace = "{out_csv.name}"\n\n'
        "[default]\n"
        f'uplink = "{first["uplink"]}"\n'
        f'downlink = "{first["downlink"]}"\n'
        f"{sinr_line}",
        encoding="utf-8",
    )
    return out_toml, out_csv
