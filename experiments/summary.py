"""Telemetry CSV -> ``summary.json`` (sans-IO: every function takes data, the file helpers are thin).

The telemetry is the UAV agent's log, one row per control tick (columns listed in :data:`TELEMETRY_COLUMNS`,
empty cell = unknown). The summary measures what the paper's experiments show:

- tracking: |p - p_ref(t)| against the mission reference, after the mission's lead-in;
- the switching signal of Fig. 3: every change of ``mode`` (edge <-> onboard) with its reason;
- the delay from each impairment onset (SINR below s_th, a degrading link phase) to the switch to onboard;
- the downlink latency l_d of Eq. 9 and the windowed error estimate e of Eq. 10 against e_th.
"""

from __future__ import annotations

import csv
import io
import itertools
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from experiments.telemetry import Telemetry
from uavedge import atomic, missions
from uavedge.events import last_event
from uavedge.params import E_TH_M, FLAP_WINDOW_S, KEEPOUT_MARGIN_M, S_TH_DB
from uavedge.telemetry import ALL_COLUMNS, COLUMNS, TEXT_COLUMNS, Mode, format_cell, parse_number

# The telemetry contract is the kernel's (columns, text columns, modes); extra columns after these are allowed.
TELEMETRY_COLUMNS = COLUMNS
ONBOARD, EDGE = Mode.ONBOARD, Mode.EDGE


def parse_telemetry(text: str) -> Telemetry:
    """Parse a telemetry CSV (header line first). Unparseable numbers become NaN.

    A file that does not end with a newline was cut mid-row (the agent killed while it wrote): that last row is
    dropped, never padded (a number cut short would read as another number). Any other row with fewer or more cells
    than the header is dropped too. ``dropped_rows`` counts them."""
    cut = bool(text) and not text.endswith(("\n", "\r"))
    if cut:
        text = text[: text.rfind("\n") + 1] if "\n" in text else ""
    reader = csv.reader(io.StringIO(text))
    try:
        header = [h.strip() for h in next(reader)]
    except StopIteration:
        return Telemetry(
            {name: np.array([], dtype=object if name in TEXT_COLUMNS else float) for name in TELEMETRY_COLUMNS},
            int(cut),
        )
    rows = [r for r in reader if r and any(c.strip() for c in r)]
    whole = [r for r in rows if len(r) == len(header)]
    dropped = len(rows) - len(whole) + int(cut)
    rows = whole
    cols: dict[str, np.ndarray] = {}
    for j, name in enumerate(header):
        cells = [r[j] for r in rows]
        if name in TEXT_COLUMNS:
            cols[name] = np.array([c.strip() for c in cells], dtype=object)
        else:
            cols[name] = np.array([parse_number(c) for c in cells], dtype=float)
    tel = Telemetry(cols, dropped)
    if "t" in cols:  # drop rows without a mission time, keep time order
        keep = np.isfinite(cols["t"])
        tel = tel.select(keep)
    return tel


def telemetry_from_rows(rows: Iterable[dict[str, Any]], columns: tuple[str, ...] = ALL_COLUMNS) -> Telemetry:
    """The agent's rows as a :class:`Telemetry`, each cell passed through the CSV's own format, so a summary of
    the rows equals the summary of the CSV they would have written."""
    rows = list(rows)
    cols: dict[str, np.ndarray] = {}
    for name in columns:
        cells = [format_cell(r.get(name)) for r in rows]
        if name in TEXT_COLUMNS:
            cols[name] = np.array(cells, dtype=object)
        else:
            cols[name] = np.array([parse_number(c) for c in cells], dtype=float)
    tel = Telemetry(cols)
    return tel.select(np.isfinite(cols["t"])) if "t" in cols else tel


def read_telemetry(path: str | Path) -> Telemetry:
    """A telemetry log: MCAP for ``*.mcap`` (:func:`experiments.mcap_telemetry.read_mcap`), CSV otherwise."""
    if Path(path).suffix.lower() == ".mcap":
        from experiments.mcap_telemetry import read_mcap

        return read_mcap(path)
    return parse_telemetry(Path(path).read_text(errors="replace"))


# ------------------------------------------------------------------------------------------------
# Metrics
# ------------------------------------------------------------------------------------------------


def flaps(switches: list[dict[str, Any]], window_s: float = FLAP_WINDOW_S) -> int:
    """Returns to the edge followed by a trip back onboard within ``window_s`` (chatter)."""
    n = 0
    for a, b in itertools.pairwise(switches):
        if a["to"] == Mode.EDGE and b["to"] == Mode.ONBOARD and b["t"] - a["t"] < window_s:
            n += 1
    return n


def tracking_error(tel: Telemetry, mission: missions.Mission | None) -> np.ndarray:
    """|p - p_ref(t)| per row: against ``mission.reference(t)`` if given, else the logged ref_x/y/z."""
    p = np.column_stack([tel["px"], tel["py"], tel["pz"]])
    if mission is not None:
        ref = mission.positions(tel["t"]) if len(tel) else np.zeros((0, 3))
    else:
        ref = np.column_stack([tel["ref_x"], tel["ref_y"], tel["ref_z"]])
    return np.linalg.norm(p - ref, axis=1) if len(tel) else np.zeros(0)


def _finite(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    out: np.ndarray = x[np.isfinite(x)]
    return out


def _pct(x: np.ndarray, q: float, scale: float = 1.0) -> float | None:
    x = _finite(x)
    return round(float(np.percentile(x, q)) * scale, 6) if len(x) else None


def tracking_metrics(
    t: np.ndarray, err: np.ndarray, lead_in_s: float, feasible: np.ndarray | None = None
) -> dict[str, Any]:
    """RMSE, 95th percentile and max of the tracking error over rows with t >= lead_in_s (and, for a mission with
    keep-out zones, only where the reference is ``feasible``: outside every zone and the MPC's margin)."""
    keep = np.asarray(t) >= lead_in_s
    if feasible is not None:
        keep &= feasible
    sel = _finite(np.asarray(err)[keep])
    if not len(sel):
        return {"rmse_m": None, "p95_error_m": None, "max_error_m": None, "lead_in_s": lead_in_s, "samples": 0}
    return {
        "rmse_m": round(float(np.sqrt(np.mean(sel**2))), 6),
        "p95_error_m": _pct(sel, 95),
        "max_error_m": round(float(sel.max()), 6),
        "lead_in_s": lead_in_s,
        "samples": len(sel),
    }


LAG_WINDOW_S = 10.0  # the windows of the lag behind the reference: the first and the last this long of the flight
LAG_MOVING_SHARE = 0.1  # a reference moving at less than this share of its top speed carries no timing


def reference_lag(t: np.ndarray, pos: np.ndarray, mission: missions.Mission, iterations: int = 8) -> float | None:
    """The flight's lag behind the reference (s): the time shift tau with which the reference fits the flown
    positions best, p(t) ~ p_ref(t - tau) in least squares (Gauss-Newton from 0; positive: behind). None where
    the reference does not move (no timing to measure)."""
    t = np.asarray(t, dtype=float)
    pos = np.asarray(pos, dtype=float)
    if not len(t):
        return None
    tau = 0.0
    for _ in range(iterations):
        ref, vel, _ = mission.references(t - tau)
        den = float(np.sum(vel * vel))
        if den < 1e-9 * len(t):
            return None
        step = float(np.sum((pos - ref) * vel)) / den
        tau -= step
        if abs(step) < 1e-6:
            break
    return tau


def lag_metrics(
    tel: Telemetry, mission: missions.Mission, feasible: np.ndarray | None = None, window_s: float = LAG_WINDOW_S
) -> dict[str, Any]:
    """The lag behind the reference (:func:`reference_lag`) over the first ``window_s`` after the lead-in and over
    the last ``window_s`` in which the reference moves, and its growth (end minus start), in ms: a flight whose
    commands land later and later behind the times they were meant for shows it, however small its error. Only
    rows where the reference is feasible count (a mission with keep-out zones); None where the flight is too
    short for two windows or the reference does not move."""
    out: dict[str, Any] = {"lag_start_ms": None, "lag_end_ms": None, "lag_growth_ms": None, "lag_window_s": window_s}
    t = np.asarray(tel["t"], dtype=float)
    if len(t) < 2:
        return out
    pos = np.column_stack([tel["px"], tel["py"], tel["pz"]])
    ok = np.isfinite(pos).all(axis=1) & (t >= mission.lead_in_s)
    if feasible is not None:
        ok &= feasible
    _, vel, _ = mission.references(t)
    speed = np.linalg.norm(vel, axis=1)
    moving = ok & (speed >= LAG_MOVING_SHARE * float(speed[ok].max())) if ok.any() else ok
    if not moving.any():
        return out
    a, b = max(mission.lead_in_s, float(t[moving][0])), float(t[moving][-1])
    if b - a < 2 * window_s:
        return out
    start = reference_lag(t[ok & (t >= a) & (t < a + window_s)], pos[ok & (t >= a) & (t < a + window_s)], mission)
    end = reference_lag(t[ok & (t > b - window_s) & (t <= b)], pos[ok & (t > b - window_s) & (t <= b)], mission)
    if start is None or end is None:
        return out
    out.update(
        lag_start_ms=round(1e3 * start, 3), lag_end_ms=round(1e3 * end, 3), lag_growth_ms=round(1e3 * (end - start), 3)
    )
    return out


def extract_switches(t: np.ndarray, mode: Iterable[str], reason: Iterable[str]) -> list[dict[str, Any]]:
    """The switching signal as events: each row whose mode differs from the previous known mode."""
    out: list[dict[str, Any]] = []
    prev = None
    for ti, m, r in zip(t, mode, reason):
        if not m:
            continue
        if prev is not None and m != prev:
            out.append({"t": round(float(ti), 4), "to": m, "reason": r or ""})
        prev = m
    return out


def time_in_mode(t: np.ndarray, mode: np.ndarray, which: str = ONBOARD, t_end: float | None = None) -> float:
    """Seconds spent in ``which``: each row holds its mode until the next row (the last until ``t_end``)."""
    if len(t) == 0:
        return 0.0
    nxt = np.append(np.asarray(t[1:], float), t_end if t_end is not None else t[-1])
    dt = np.clip(nxt - np.asarray(t, float), 0.0, None)
    return round(float(dt[np.asarray(mode) == which].sum()), 4)


def windows_below(t: np.ndarray, values: np.ndarray, threshold: float) -> list[tuple[float, float]]:
    """Intervals [start, end) where ``values < threshold`` (NaN counts as not below)."""
    out: list[tuple[float, float]] = []
    start = None
    for ti, v in zip(t, values):
        below = bool(np.isfinite(v) and v < threshold)
        if below and start is None:
            start = float(ti)
        elif not below and start is not None:
            out.append((start, float(ti)))
            start = None
    if start is not None:
        out.append((start, float(t[-1])))
    return out


def mode_at(t: np.ndarray, mode: np.ndarray, when: float) -> str:
    """The mode in force at time ``when`` (the last row at or before it; the first row's before the log)."""
    idx = int(np.searchsorted(np.asarray(t, float), when, side="right")) - 1
    return str(mode[max(idx, 0)]) if len(mode) else ""


def onset_delays(
    onsets: list[dict[str, Any]], switches: list[dict[str, Any]], t: np.ndarray, mode: np.ndarray, grace_s: float = 3.0
) -> list[dict[str, Any]]:
    """For each impairment ``{"t_start", "t_end", "kind"}``: the first switch to onboard in
    [t_start, t_end + grace_s] and its delay after t_start. ``delay_s`` is 0 if the UAV was already onboard
    at the onset and None if it never switched."""
    out = []
    for on in onsets:
        t0, t1 = float(on["t_start"]), float(on.get("t_end", on["t_start"]))
        row = {
            "kind": on.get("kind", ""),
            "t_start": round(t0, 4),
            "t_end": round(t1, 4),
            "switch_t": None,
            "delay_s": None,
            "reason": None,
        }
        if mode_at(t, mode, t0) == ONBOARD:
            row.update(delay_s=0.0, reason="already onboard")
        else:
            for sw in switches:
                if sw["to"] == ONBOARD and t0 <= sw["t"] <= t1 + grace_s:
                    row.update(switch_t=sw["t"], delay_s=round(sw["t"] - t0, 4), reason=sw["reason"])
                    break
        out.append(row)
    return out


def last_stats(log_text: str) -> dict[str, Any] | None:
    """The last ``{"event": "stats", ...}`` JSON line of a service's stderr log."""
    return last_event(log_text, "stats")


def _row_durations(t: np.ndarray) -> np.ndarray:
    """Each row's share of the flight: until the next row (the last: the median tick)."""
    if len(t) < 2:
        return np.zeros(len(t))
    return np.append(np.diff(t), float(np.median(np.diff(t))))


def route_progress(route: np.ndarray, pos: np.ndarray, gate_m: float = 1.0) -> float:
    """The share of the route's length flown: legs are followed in order (the current leg, or the next one once
    the UAV is nearer to it), each position within ``gate_m`` of its leg counts as far as its projection, and the
    furthest point reached counts (a UAV that flies around a zone and back onto the route keeps its progress)."""
    seg = np.diff(route[:, :2], axis=0)
    lens = np.linalg.norm(seg, axis=1)
    total = float(lens.sum())
    if total <= 0 or not len(pos):
        return 1.0 if total <= 0 else 0.0
    cum = np.concatenate([[0.0], np.cumsum(lens)])

    def project(j: int, p: np.ndarray) -> tuple[float, float]:
        if lens[j] == 0:
            return 1.0, float(np.linalg.norm(p - route[j, :2]))
        tau = float(np.clip(np.dot(p - route[j, :2], seg[j]) / lens[j] ** 2, 0.0, 1.0))
        return tau, float(np.linalg.norm(p - (route[j, :2] + tau * seg[j])))

    j, best = 0, 0.0
    for p in pos[:, :2]:
        tau, d = project(j, p)
        while j + 1 < len(lens):
            tau2, d2 = project(j + 1, p)
            if (tau >= 1.0 or d2 < d) and tau2 > 0.0:
                j, tau, d = j + 1, tau2, d2
            else:
                break
        if d <= gate_m:
            best = max(best, cum[j] + tau * lens[j])
    return round(float(min(best / total, 1.0)), 4)


def keepout_metrics(tel: Telemetry, m: missions.Mission) -> dict[str, Any]:
    """Time inside a keep-out zone and the deepest penetration (the whole flight), and the route progress."""
    out: dict[str, Any] = {}
    pos = np.column_stack([tel["px"], tel["py"], tel["pz"]])
    if m.zones:
        depth = missions.keepout_depth(m.zones, pos) if len(tel) else np.zeros(0)
        inside = depth > 0
        out["keepout_violation_s"] = round(float(_row_durations(tel["t"])[inside].sum()), 4)
        out["keepout_max_depth_m"] = round(max(0.0, float(depth.max())) if len(depth) else 0.0, 6)
    route = m.route()
    if route is not None and len(route) > 1:
        out["route_progress"] = route_progress(route, pos)
    return out


LOOP_STALL_S = 0.1  # a gap between two control ticks this long (5 periods at 50 Hz): the agent's process was stopped


def stalls_text(loop: dict[str, Any]) -> str:
    """How a run's control loop stalled (its :func:`loop_metrics` record), as the tables that name such runs say
    it (``compare.md``, ``crosscheck.md``); a record from before ``stall_over_s`` was kept judged the fixed bound."""
    return (
        f"{loop['stalls']} gaps over {loop.get('stall_over_s', LOOP_STALL_S):g} s between control ticks, "
        f"{loop.get('stalled_s', 0.0):g} s in all, the longest {loop['tick_gap_max_s']:g} s"
    )


def loop_metrics(t: np.ndarray) -> dict[str, Any]:
    """The control loop's own regularity: its longest gap between two ticks and the gaps over ``stall_over_s``:
    :data:`LOOP_STALL_S`, or two of the run's own tick periods (the median gap) where it flies slower than 20 Hz
    (``--control-rate 8``: 125 ms between ticks is its loop, not a stall). A real-time run whose loop stalled
    measured its host (a machine that paused the processes, as a loaded or swapping virtual machine does), not its
    link; the lab's ticks never stall."""
    gaps = np.diff(t) if len(t) > 1 else np.zeros(0)
    over = max(LOOP_STALL_S, 2 * float(np.median(gaps))) if len(gaps) else LOOP_STALL_S
    stalled = gaps[gaps > over]
    return {
        "tick_gap_max_s": round(float(gaps.max()), 4) if len(gaps) else None,
        "stall_over_s": round(over, 4),
        "stalls": len(stalled),
        "stalled_s": round(float(stalled.sum()), 3),
    }


def _ticks_by_edge(tel: Telemetry) -> dict[str, int]:
    """Control ticks each edge drove (its index in uav fly's --edge list); {} for a log without the column."""
    ed = _finite(tel["edge"])
    idx, n = np.unique(ed.astype(int), return_counts=True)
    return {str(int(i)): int(c) for i, c in zip(idx, n)}


def _t_end(t: np.ndarray, duration_s: float | None) -> float | None:
    """Where the last row's mode ends: one tick after it, but not beyond the mission's duration."""
    if len(t) < 2:
        return duration_s
    end = float(t[-1] + np.median(np.diff(t)))
    return min(end, duration_s) if duration_s is not None else end


def summarize(
    tel: Telemetry,
    *,
    profile: str = "",
    policy: str = "",
    mission: missions.Mission | None = None,
    mission_name: str = "",
    duration_s: float | None = None,
    seed: int | None = None,
    impairments: list[dict[str, Any]] | None = None,
    counters: dict[str, Any] | None = None,
    exits: dict[str, Any] | None = None,
    ok: bool | None = None,
    errors: list[str] | None = None,
) -> dict[str, Any]:
    """The run's ``summary.json`` content.

    ``impairments`` are the profile's degrading windows (``{"t_start", "t_end", "kind"}``); if None, the
    SINR dips below s_th seen in the telemetry's ``sinr_db`` column are used.
    """
    if duration_s is not None:
        tel = tel.select((tel["t"] >= 0.0) & (tel["t"] <= duration_s + 1e-9))
    else:
        tel = tel.select(tel["t"] >= 0.0)
    t, mode, reason = tel["t"], tel["mode"], tel["reason"]
    m = mission
    err = tracking_error(tel, m)
    lead_in = m.lead_in_s if m is not None else 0.0
    feasible = None
    if m is not None and m.zones and len(tel):
        refs = m.positions(tel["t"])
        feasible = missions.keepout_depth(m.zones, refs) < -KEEPOUT_MARGIN_M
    switches = extract_switches(t, mode, reason)
    if impairments is None:
        impairments = [{"t_start": a, "t_end": b, "kind": "sinr"} for a, b in windows_below(t, tel["sinr_db"], S_TH_DB)]
    counters = counters or {}
    edge_stats = counters.get("edge") or {}
    ew = tel["e_window"]
    cross = [float(ti) for ti, v in zip(t, ew) if np.isfinite(v) and v >= E_TH_M]
    summary: dict[str, Any] = {
        "profile": profile,
        "policy": policy,
        "mission": mission_name,
        "mission_spec": mission.spec() if mission is not None else None,
        "duration_s": duration_s if duration_s is not None else (round(float(t[-1]), 3) if len(t) else 0.0),
        "seed": seed,
        "rows": len(tel),
        "tracking": {
            **tracking_metrics(t, err, lead_in, feasible),
            **(keepout_metrics(tel, m) if m else {}),
            **(lag_metrics(tel, m, feasible) if m else {}),
        },
        "switches": switches,
        "switches_to_onboard": sum(1 for s in switches if s["to"] == ONBOARD),
        "switches_to_edge": sum(1 for s in switches if s["to"] == EDGE),
        "initial_mode": str(mode[0]) if len(mode) else None,
        "time_onboard_s": time_in_mode(t, mode, ONBOARD, _t_end(t, duration_s)),
        "ticks_by_edge": _ticks_by_edge(tel),
        "loop": loop_metrics(t),
        "impairments": onset_delays(impairments, switches, t, mode),
        "mpc": {
            "solve_ms_p50": edge_stats.get("solve_ms_p50"),
            "solve_ms_p99": edge_stats.get("solve_ms_p99"),
            "solve_ms_max": edge_stats.get("solve_ms_max"),
        },
        "latency": {
            "l_d_p50_ms": _pct(tel["l_d"], 50, 1e3),
            "l_d_p99_ms": _pct(tel["l_d"], 99, 1e3),
            "l_c_p50_ms": _pct(tel["l_c"], 50, 1e3),
            "l_c_p99_ms": _pct(tel["l_c"], 99, 1e3),
        },
        "error_estimate": {
            "e_window_max_m": _pct(ew, 100),
            "e_th_m": E_TH_M,
            "first_cross_t": round(cross[0], 4) if cross else None,
        },
        "sinr": {"min_db": _pct(tel["sinr_db"], 0), "s_th_db": S_TH_DB},
        "counters": counters,
        "exits": exits or {},
        "ok": bool(ok) if ok is not None else True,
        "errors": errors or [],
    }
    return summary


def write_summary(summary: dict[str, Any], path: str | Path) -> Path:
    """Write ``summary.json`` atomically (:mod:`uavedge.atomic`): a reader never sees half of it."""
    return atomic.write_json(path, summary, indent=2)


def format_telemetry(rows: Iterable[dict[str, Any]], extra: tuple[str, ...] = ()) -> str:
    """Rows (dicts) -> telemetry CSV text in the contract's column order (None/NaN -> empty cell)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    names = TELEMETRY_COLUMNS + tuple(extra)
    w.writerow(names)
    for r in rows:
        cells = []
        for n in names:
            v = r.get(n)
            if v is None or (isinstance(v, float) and not math.isfinite(v)):
                cells.append("")
            else:
                cells.append(v)
        w.writerow(cells)
    return buf.getvalue()
