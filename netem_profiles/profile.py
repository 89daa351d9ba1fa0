"""Profiles: one TOML file each, a ``[default]`` state and ``[[phase]]`` tables (or a CSV trace).

Example::

    name = "blackout"
    description = "Total loss for 3 s"
    duration_s = 30

    [default]
    uplink = "delay 4ms 1ms"          # netem's own syntax, as typed after `tc qdisc ... netem`
    downlink = "delay 4ms 1ms"
    sinr_db = 20                      # published on the modem KPI feed
    uplink_bulk_kbit = 0              # the UAV's own bulk uplink traffic

    [[phase]]
    name = "outage"
    start_s = 10
    end_s = 13
    uplink = "loss 100%"
    downlink = "loss 100%"            # a phase inherits (field by field) what it does not set

    [radio]                           # optional: derive rate/outage from sinr_db (see radio.py)
    bandwidth_mhz = 20

Instead of phases, ``trace = "file.csv"`` (relative to the profile) replays a time series: a column ``t_s``
and any of ``uplink``, ``downlink``, ``sinr_db``, ``uplink_bulk_kbit``; each row holds until the next one
(the last until ``duration_s``); an empty cell inherits from ``[default]``.

Phases may not overlap; times are seconds from the profile origin; before 0 and from ``duration_s`` on the
``[default]`` state applies. Every validation error is a :class:`ProfileError` naming file, phase and field.

A ``[mahimahi]`` table drives a direction by a Mahimahi cellular trace instead of netem (see
:mod:`netem_profiles.mahimahi` for the semantics)::

    [mahimahi]
    uplink = "cell.up"                 # trace files, relative to the profile (either or both directions)
    downlink = "cell.down"
    delay_ms = 10                      # mm-delay: one-way, whole milliseconds, each direction (default 0)
    uplink_queue = "droptail"          # mm-link --uplink-queue: infinite (default) | droptail
    uplink_queue_args = "packets=100"  # mm-link --uplink-queue-args: packets=N and/or bytes=N
    downlink_queue = "infinite"

A trace-driven direction is the trace at all times (before 0 and after ``duration_s`` too: it repeats), so
neither ``[default]``, a phase nor a trace CSV row may give a netem string for it, and ``[radio]`` may not act on
it (set ``links`` to the netem directions). ``sinr_db`` (the modem KPI feed) and ``uplink_bulk_kbit`` (the
modelled bulk source, which then joins the Mahimahi uplink queue) keep working in phases.
"""

from __future__ import annotations

import bisect
import csv
import itertools
import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from netem_profiles import bounds
from netem_profiles.bounds import MAX_TEXT_BYTES, Bound
from netem_profiles.constants import DIRECTIONS
from netem_profiles.errors import ProfileError, TraceError
from netem_profiles.mahimahi import MahimahiConfig, MahimahiTrace, parse_queue, parse_trace
from netem_profiles.radio import Radio, parse_radio
from netem_profiles.spec import NetemSpec, SpecError, parse_netem

STATE_FIELDS = ("uplink", "downlink", "sinr_db", "uplink_bulk_kbit")
TOP_FIELDS = {"name", "description", "duration_s", "default", "phase", "radio", "trace", "mahimahi"}
PHASE_FIELDS = {"name", "start_s", "end_s", *STATE_FIELDS}
MAHIMAHI_FIELDS = {
    "uplink",
    "downlink",
    "delay_ms",
    "uplink_queue",
    "uplink_queue_args",
    "downlink_queue",
    "downlink_queue_args",
}

__all__ = [
    "PhaseState",
    "Profile",
    "ProfileError",
    "Segment",
    "list_profiles",
    "load_profile",
    "parse_profile",
    "profiles_dir",
]


@dataclass(frozen=True)
class PhaseState:
    """The resolved state of both links at one mission time."""

    uplink: NetemSpec
    downlink: NetemSpec
    sinr_db: float | None
    uplink_bulk_kbit: float
    label: str = "default"


@dataclass(frozen=True)
class Segment:
    start_s: float
    end_s: float
    state: PhaseState


def profiles_dir() -> Path:
    return Path(str(resources.files("netem_profiles") / "profiles"))


def _is_finite_number(value: object) -> bool:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:  # an int too large for a float
        return False


def _num(value: object, where: str, key: str, bound: Bound) -> float:
    """A number within ``bound`` (:mod:`netem_profiles.bounds`), else a :class:`ProfileError` naming the field."""
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) > 10**30:
        raise ProfileError(f"{where}: field {key!r}: must be {bound.describe()}, got a huge number")
    if not _is_finite_number(value):
        raise ProfileError(f"{where}: field {key!r}: expected a number, got {value!r}")
    assert isinstance(value, (int, float))
    problem = bound.problem(value)
    if problem is not None:
        raise ProfileError(f"{where}: field {key!r}: {problem}")
    return float(value)


def _state_fields(table: dict[str, Any], where: str) -> dict[str, Any]:
    """Validate the state fields present in ``table``; returns parsed values."""
    out: dict[str, Any] = {}
    for key in DIRECTIONS:
        if key in table:
            if not isinstance(table[key], str):
                raise ProfileError(f"{where}: field {key!r}: expected a netem string, got {table[key]!r}")
            try:
                out[key] = parse_netem(table[key])
            except SpecError as exc:
                raise ProfileError(f"{where}: field {key!r}: {exc}") from None
    if "sinr_db" in table:
        out["sinr_db"] = _num(table["sinr_db"], where, "sinr_db", bounds.SINR_DB)
    if "uplink_bulk_kbit" in table:
        out["uplink_bulk_kbit"] = _num(table["uplink_bulk_kbit"], where, "uplink_bulk_kbit", bounds.BULK_KBIT)
    return out


class Profile:
    """A loaded, validated profile. ``at(t)`` gives the :class:`PhaseState` at mission time ``t``."""

    def __init__(
        self,
        *,
        name: str,
        description: str,
        duration_s: float,
        default: PhaseState,
        phases: list[tuple[float, float, PhaseState]],
        radio: Radio | None,
        source: str,
        trace: str | None = None,
        mahimahi: MahimahiConfig | None = None,
    ) -> None:
        self.name = name
        self.description = description
        self.duration_s = duration_s
        self.default = default
        self.phases = phases  # sorted, non-overlapping (start, end, state)
        self.radio = radio
        self.source = source
        self.trace = trace
        self.mahimahi = mahimahi  # directions driven by a Mahimahi trace (None: both are netem)
        self._starts = [p[0] for p in phases]

    def __repr__(self) -> str:
        return f"Profile({self.name!r}, duration_s={self.duration_s}, phases={len(self.phases)})"

    def at(self, t: float) -> PhaseState:
        """The resolved state at mission time ``t`` (seconds from the profile origin)."""
        if t < 0 or t >= self.duration_s:
            return self.default
        k = bisect.bisect_right(self._starts, t) - 1
        if k >= 0:
            start, end, state = self.phases[k]
            if start <= t < end:
                return state
        return self.default

    def change_times(self) -> list[float]:
        """Times in [0, duration_s] at which the state may change."""
        ts = {0.0, self.duration_s}
        for start, end, _ in self.phases:
            ts.add(start)
            ts.add(end)
        return sorted(t for t in ts if 0 <= t <= self.duration_s)

    def timeline(self) -> list[Segment]:
        """Consecutive segments covering [0, duration_s], each with its state."""
        ts = self.change_times()
        segs: list[Segment] = []
        for a, b in itertools.pairwise(ts):
            if b > a:
                st = self.at(a)
                if segs and segs[-1].state is st:
                    segs[-1] = Segment(segs[-1].start_s, b, st)
                else:
                    segs.append(Segment(a, b, st))
        return segs

    def trace_driven(self, direction: str) -> bool:
        """Whether ``direction`` (``uplink``/``downlink``) is driven by a Mahimahi trace rather than netem."""
        return self.mahimahi is not None and self.mahimahi.trace(direction) is not None


def _resolve(base: dict[str, Any], fields: dict[str, Any], radio: Radio | None, label: str) -> PhaseState:
    merged = {**base, **fields}
    up = merged.get("uplink", NetemSpec())
    down = merged.get("downlink", NetemSpec())
    sinr = merged.get("sinr_db")
    if radio is not None:
        if "uplink" in radio.links:
            up = radio.apply(up, sinr)
        if "downlink" in radio.links:
            down = radio.apply(down, sinr)
    return PhaseState(up, down, sinr, merged.get("uplink_bulk_kbit", 0.0), label)


def _read_text(path: Path, where: str, key: str) -> str:
    """A UTF-8 text file named by a profile field; :class:`ProfileError` names the field if it cannot be read."""
    problem = None
    try:
        if not path.is_file():  # also refuses devices and FIFOs, which could block a service forever
            problem = "not a readable file"
        elif path.stat().st_size > MAX_TEXT_BYTES:
            problem = f"larger than {MAX_TEXT_BYTES} bytes"
        else:
            return path.read_text(encoding="utf-8")
    except OSError as exc:
        problem = f"cannot read it: {exc.strerror or exc}"
    except ValueError as exc:  # UnicodeDecodeError, a NUL in the path
        problem = f"cannot read it: {exc}"
    raise ProfileError(f"{where}: field {key!r}: {str(path)!r}: {problem}")


def _read_trace(csv_path: Path, where: str, duration_s: float) -> list[tuple[float, float, str, dict[str, Any]]]:
    return parse_trace_csv(_read_text(csv_path, where, "trace"), str(csv_path), duration_s)


def parse_trace_csv(text: str, source: str, duration_s: float) -> list[tuple[float, float, str, dict[str, Any]]]:
    """The rows of a trace CSV (see the module docstring) as ``(start, end, where, fields)`` up to ``duration_s``.

    The fields are not yet validated as state fields (:func:`parse_profile` does it, naming the row).
    """
    csv_path = source
    try:
        return _trace_rows(text, csv_path, duration_s)
    except csv.Error as exc:
        raise ProfileError(f"{csv_path}: not a readable CSV: {exc}") from None


def _trace_rows(text: str, csv_path: str, duration_s: float) -> list[tuple[float, float, str, dict[str, Any]]]:
    reader = csv.DictReader(text.splitlines())
    cols = reader.fieldnames or []
    if "t_s" not in cols:
        raise ProfileError(f"{csv_path}: header: field 't_s': missing (columns: t_s, {', '.join(STATE_FIELDS)})")
    unknown = [c for c in cols if c not in ("t_s", *STATE_FIELDS)]
    if unknown:
        raise ProfileError(f"{csv_path}: header: field {unknown[0]!r}: unknown column")
    rows: list[tuple[float, str, dict[str, Any]]] = []
    last_t = -math.inf
    for n, row in enumerate(reader, start=2):
        here = f"{csv_path}: row {n}"
        try:
            t = float(row["t_s"])
        except (TypeError, ValueError, OverflowError):
            raise ProfileError(f"{here}: field 't_s': expected a number, got {row['t_s']!r}") from None
        if not math.isfinite(t) or t < 0 or t <= last_t:
            raise ProfileError(f"{here}: field 't_s': must be >= 0 and increasing, got {row['t_s']!r}")
        last_t = t
        table: dict[str, Any] = {}
        for key in STATE_FIELDS:
            value = row.get(key)
            cell = value.strip() if isinstance(value, str) else ""
            if cell:
                if key in ("sinr_db", "uplink_bulk_kbit"):
                    try:
                        table[key] = float(cell)
                    except ValueError:
                        raise ProfileError(f"{here}: field {key!r}: expected a number, got {cell!r}") from None
                else:
                    table[key] = cell
        rows.append((t, here, table))
    if not rows:
        raise ProfileError(f"{csv_path}: no rows")
    out: list[tuple[float, float, str, dict[str, Any]]] = []
    for k, (t, here, table) in enumerate(rows):
        if t >= duration_s:
            break
        end = rows[k + 1][0] if k + 1 < len(rows) else duration_s
        out.append((t, min(end, duration_s), here, table))
    return out


def _parse_mahimahi(table: dict[str, Any], source: str, base_dir: Path | None) -> MahimahiConfig:
    where = f"{source}: [mahimahi]"
    unknown = set(table) - MAHIMAHI_FIELDS
    if unknown:
        raise ProfileError(
            f"{where}: field {sorted(unknown)[0]!r}: unknown (known: {', '.join(sorted(MAHIMAHI_FIELDS))})"
        )
    traces: dict[str, MahimahiTrace | None] = {"uplink": None, "downlink": None}
    for direction in traces:
        name = table.get(direction)
        if name is None:
            for key in (f"{direction}_queue", f"{direction}_queue_args"):
                if key in table:
                    raise ProfileError(f"{where}: field {key!r}: the {direction} has no trace (field {direction!r})")
            continue
        if not isinstance(name, str) or not name.strip():
            raise ProfileError(f"{where}: field {direction!r}: expected a Mahimahi trace file name, got {name!r}")
        path = Path(name)
        if not path.is_absolute():
            path = (base_dir or Path.cwd()) / path
        text = _read_text(path, where, direction)
        try:
            traces[direction] = parse_trace(text, str(path))
        except TraceError as exc:
            raise ProfileError(f"{where}: field {direction!r}: {exc}") from None
    if traces["uplink"] is None and traces["downlink"] is None:
        raise ProfileError(f"{where}: field 'uplink': give an uplink and/or a downlink Mahimahi trace")
    delay = table.get("delay_ms", 0)
    if isinstance(delay, bool) or not isinstance(delay, int) or not bounds.MM_DELAY_MS.contains(delay):
        raise ProfileError(
            f"{where}: field 'delay_ms': expected a whole number of milliseconds {bounds.MM_DELAY_MS.describe()} "
            f"(as mm-delay), got {delay!r}"
        )
    queues = {
        d: parse_queue(table.get(f"{d}_queue"), table.get(f"{d}_queue_args"), f"{where}: field '{d}_queue'")
        for d in DIRECTIONS
    }
    return MahimahiConfig(traces["uplink"], traces["downlink"], delay, queues["uplink"], queues["downlink"])


def _no_netem_on_traces(table: dict[str, Any], where: str, mahimahi: MahimahiConfig | None) -> None:
    if mahimahi is None:
        return
    for direction in mahimahi.directions():
        if direction in table:
            raise ProfileError(
                f"{where}: field {direction!r}: this direction is driven by the Mahimahi trace "
                f"[mahimahi].{direction}; remove the netem string (or the trace)"
            )


def _header(data: Any, source: str) -> float:
    """The top-level fields checked; the profile's duration."""
    if not isinstance(data, dict):
        raise ProfileError(f"{source}: expected a table of fields, got {type(data).__name__}")
    unknown = set(data) - TOP_FIELDS
    if unknown:
        raise ProfileError(
            f"{source}: field {sorted(unknown)[0]!r}: unknown top-level field (known: {', '.join(sorted(TOP_FIELDS))})"
        )
    for key in ("name", "description"):
        if not isinstance(data.get(key), str) or not data[key].strip():
            raise ProfileError(f"{source}: field {key!r}: required, a non-empty string")
    if "duration_s" not in data:
        raise ProfileError(f"{source}: field 'duration_s': required")
    return _num(data["duration_s"], source, "duration_s", bounds.DURATION_S)


def _links(data: dict[str, Any], source: str, base_dir: Path | None) -> tuple[Radio | None, MahimahiConfig | None]:
    """The ``[radio]`` model and the ``[mahimahi]`` traces, each optional, and never both on one direction."""
    radio = None
    if "radio" in data:
        if not isinstance(data["radio"], dict):
            raise ProfileError(f"{source}: field 'radio': expected a table")
        radio = parse_radio(data["radio"], source)
    mahimahi = None
    if "mahimahi" in data:
        if not isinstance(data["mahimahi"], dict):
            raise ProfileError(f"{source}: field 'mahimahi': expected a table [mahimahi]")
        mahimahi = _parse_mahimahi(data["mahimahi"], source, base_dir)
        if radio is not None:
            driven = [d for d in radio.links if d in mahimahi.directions()]
            if driven:
                netem = [d for d in DIRECTIONS if d not in mahimahi.directions()]
                raise ProfileError(
                    f"{source}: [radio]: field 'links': the {driven[0]} is driven by the Mahimahi trace "
                    f"[mahimahi].{driven[0]} (the trace is its capacity); "
                    + (f"set links = {netem!r}" if netem else "remove [radio]")
                )
    return radio, mahimahi


def _default(data: dict[str, Any], source: str, mahimahi: MahimahiConfig | None) -> dict[str, Any]:
    """The ``[default]`` table's fields, checked."""
    default_tbl = data.get("default", {})
    if not isinstance(default_tbl, dict):
        raise ProfileError(f"{source}: field 'default': expected a table [default]")
    where = f"{source}: [default]"
    unknown = set(default_tbl) - set(STATE_FIELDS)
    if unknown:
        raise ProfileError(f"{where}: field {sorted(unknown)[0]!r}: unknown (known: {', '.join(STATE_FIELDS)})")
    _no_netem_on_traces(default_tbl, where, mahimahi)
    return _state_fields(default_tbl, where)


def _phase_tables(data: dict[str, Any], source: str, duration: float) -> list[tuple[float, float, str, dict[str, Any]]]:
    """The ``[[phase]]`` tables as (start, end, where, table), checked and in time order, none overlapping."""
    phases = data.get("phase", [])
    if not isinstance(phases, list):
        raise ProfileError(f"{source}: field 'phase': expected [[phase]] tables")
    raw: list[tuple[float, float, str, dict[str, Any]]] = []
    for n, ph in enumerate(phases, start=1):
        label = f"phase {n}"
        if isinstance(ph, dict) and isinstance(ph.get("name"), str):
            label += f" ({ph['name']!r})"
        here = f"{source}: {label}"
        if not isinstance(ph, dict):
            raise ProfileError(f"{here}: expected a table")
        unknown = set(ph) - PHASE_FIELDS
        if unknown:
            raise ProfileError(
                f"{here}: field {sorted(unknown)[0]!r}: unknown (known: {', '.join(sorted(PHASE_FIELDS))})"
            )
        for key in ("start_s", "end_s"):
            if key not in ph:
                raise ProfileError(f"{here}: field {key!r}: required")
        start = _num(ph["start_s"], here, "start_s", Bound(0.0, duration, "s"))
        end = _num(ph["end_s"], here, "end_s", Bound(-math.inf, math.inf))
        if end <= start:
            raise ProfileError(f"{here}: field 'end_s': must be after start_s ({start:g}), got {end:g}")
        if end > duration:
            raise ProfileError(f"{here}: field 'end_s': {end:g} is after duration_s ({duration:g})")
        raw.append((start, end, here, ph))
    raw.sort(key=lambda p: p[0])
    for (_s0, e0, h0, _), (s1, _e1, h1, _) in itertools.pairwise(raw):
        if s1 < e0:
            raise ProfileError(f"{h1}: field 'start_s': {s1:g} overlaps {h0.split(': ', 1)[1]} (which ends at {e0:g})")
    return raw


def _trace_tables(
    data: dict[str, Any], source: str, base_dir: Path | None, duration: float
) -> list[tuple[float, float, str, dict[str, Any]]]:
    """The rows of the profile's trace CSV as phases (start, end, where, table)."""
    trace = data["trace"]
    if "phase" in data:
        raise ProfileError(f"{source}: field 'trace': give either [[phase]] tables or a trace, not both")
    if not isinstance(trace, str):
        raise ProfileError(f"{source}: field 'trace': expected a CSV file name")
    csv_path = Path(trace)
    if not csv_path.is_absolute():
        csv_path = (base_dir or Path.cwd()) / csv_path
    return list(_read_trace(csv_path, source, duration))


def parse_profile(data: dict[str, Any], source: str, base_dir: Path | None = None) -> Profile:
    """Validate a profile given as a TOML-decoded dict (``source`` names it in messages)."""
    duration = _header(data, source)
    radio, mahimahi = _links(data, source, base_dir)
    base = _default(data, source, mahimahi)
    trace = data.get("trace")
    if trace is not None:
        raw_phases = _trace_tables(data, source, base_dir, duration)
    else:
        raw_phases = _phase_tables(data, source, duration)
    resolved: list[tuple[float, float, PhaseState]] = []
    for start, end, here, table in raw_phases:
        _no_netem_on_traces(table, here, mahimahi)
        fields = _state_fields(table, here)
        label = here.split(": ", 1)[1] if ": " in here else here
        if trace is not None:
            label = f"trace {label}"
        resolved.append((start, end, _resolve(base, fields, radio, label)))
    return Profile(
        name=data["name"],
        description=" ".join(data["description"].split()),
        duration_s=duration,
        default=_resolve(base, {}, radio, "default"),
        phases=resolved,
        radio=radio,
        source=source,
        trace=trace,
        mahimahi=mahimahi,
    )


def _find(name_or_path: str | Path) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists() or "/" in str(name_or_path):
        if not p.is_file():
            raise ProfileError(f"{p}: no such profile file")
        return p
    shipped = profiles_dir() / f"{name_or_path}.toml"
    if shipped.is_file():
        return shipped
    names = ", ".join(n for n, _ in list_profiles())
    raise ProfileError(f"{name_or_path}: no shipped profile or file of that name (shipped: {names})")


def load_profile(name_or_path: str | Path | Profile) -> Profile:
    """A shipped profile by name (``"paper-latency"``) or a TOML file by path."""
    if isinstance(name_or_path, Profile):
        return name_or_path
    path = _find(name_or_path)
    try:
        too_big = path.stat().st_size > MAX_TEXT_BYTES
    except OSError as exc:
        raise ProfileError(f"{path}: cannot read: {exc}") from None
    if too_big:
        raise ProfileError(f"{path}: larger than {MAX_TEXT_BYTES} bytes")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ProfileError(f"{path}: not valid TOML: {exc}") from None
    except RecursionError:
        raise ProfileError(f"{path}: not valid TOML: nested too deeply") from None
    except (OSError, ValueError) as exc:  # ValueError: undecodable bytes (UnicodeDecodeError), NUL in the path
        raise ProfileError(f"{path}: cannot read: {exc}") from None
    return parse_profile(data, str(path), path.parent)


def list_profiles() -> list[tuple[str, str]]:
    """(name, description) of every shipped profile, sorted by name."""
    out: list[tuple[str, str]] = []
    for p in sorted(profiles_dir().glob("*.toml")):
        try:
            data = tomllib.loads(p.read_text(encoding="utf-8"))
            out.append((p.stem, " ".join(str(data.get("description", "")).split())))
        except (tomllib.TOMLDecodeError, OSError, ValueError):
            out.append((p.stem, "(unreadable profile)"))
    return out
