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

from netem_profiles.radio import Radio, parse_radio
from netem_profiles.spec import NetemSpec, SpecError, parse_netem

STATE_FIELDS = ("uplink", "downlink", "sinr_db", "uplink_bulk_kbit")
TOP_FIELDS = {"name", "description", "duration_s", "default", "phase", "radio", "trace"}
PHASE_FIELDS = {"name", "start_s", "end_s", *STATE_FIELDS}


class ProfileError(ValueError):
    """A bad profile; the message names the file, the phase and the field."""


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


def _num(value, where: str, key: str, *, minimum: float | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ProfileError(f"{where}: field {key!r}: expected a number, got {value!r}")
    if minimum is not None and value < minimum:
        raise ProfileError(f"{where}: field {key!r}: must be >= {minimum:g}, got {value!r}")
    return float(value)


def _state_fields(table: dict, where: str) -> dict:
    """Validate the state fields present in ``table``; returns parsed values."""
    out: dict = {}
    for key in ("uplink", "downlink"):
        if key in table:
            if not isinstance(table[key], str):
                raise ProfileError(f"{where}: field {key!r}: expected a netem string, got {table[key]!r}")
            try:
                out[key] = parse_netem(table[key])
            except SpecError as exc:
                raise ProfileError(f"{where}: field {key!r}: {exc}") from None
    if "sinr_db" in table:
        out["sinr_db"] = _num(table["sinr_db"], where, "sinr_db")
    if "uplink_bulk_kbit" in table:
        out["uplink_bulk_kbit"] = _num(table["uplink_bulk_kbit"], where, "uplink_bulk_kbit", minimum=0)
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
    ) -> None:
        self.name = name
        self.description = description
        self.duration_s = duration_s
        self.default = default
        self.phases = phases  # sorted, non-overlapping (start, end, state)
        self.radio = radio
        self.source = source
        self.trace = trace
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


def _resolve(base: dict, fields: dict, radio: Radio | None, label: str) -> PhaseState:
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


def _read_trace(csv_path: Path, where: str, duration_s: float) -> list[tuple[float, float, str, dict]]:
    try:
        text = csv_path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ProfileError(f"{where}: field 'trace': cannot read {str(csv_path)!r}: {exc.strerror}") from None
    reader = csv.DictReader(text.splitlines())
    cols = reader.fieldnames or []
    if "t_s" not in cols:
        raise ProfileError(f"{csv_path}: header: field 't_s': missing (columns: t_s, {', '.join(STATE_FIELDS)})")
    unknown = [c for c in cols if c not in ("t_s", *STATE_FIELDS)]
    if unknown:
        raise ProfileError(f"{csv_path}: header: field {unknown[0]!r}: unknown column")
    rows = []
    last_t = -math.inf
    for n, row in enumerate(reader, start=2):
        here = f"{csv_path}: row {n}"
        try:
            t = float(row["t_s"])
        except (TypeError, ValueError):
            raise ProfileError(f"{here}: field 't_s': expected a number, got {row['t_s']!r}") from None
        if not math.isfinite(t) or t < 0 or t <= last_t:
            raise ProfileError(f"{here}: field 't_s': must be >= 0 and increasing, got {row['t_s']!r}")
        last_t = t
        table: dict = {}
        for key in STATE_FIELDS:
            cell = (row.get(key) or "").strip()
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
    out = []
    for k, (t, here, table) in enumerate(rows):
        if t >= duration_s:
            break
        end = rows[k + 1][0] if k + 1 < len(rows) else duration_s
        out.append((t, min(end, duration_s), here, table))
    return out


def parse_profile(data: dict, source: str, base_dir: Path | None = None) -> Profile:
    """Validate a profile given as a TOML-decoded dict (``source`` names it in messages)."""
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
    duration = _num(data["duration_s"], source, "duration_s")
    if duration <= 0:
        raise ProfileError(f"{source}: field 'duration_s': must be > 0, got {data['duration_s']!r}")
    radio = None
    if "radio" in data:
        if not isinstance(data["radio"], dict):
            raise ProfileError(f"{source}: field 'radio': expected a table")
        radio = parse_radio(data["radio"], source)
    default_tbl = data.get("default", {})
    if not isinstance(default_tbl, dict):
        raise ProfileError(f"{source}: field 'default': expected a table [default]")
    where = f"{source}: [default]"
    unknown = set(default_tbl) - set(STATE_FIELDS)
    if unknown:
        raise ProfileError(f"{where}: field {sorted(unknown)[0]!r}: unknown (known: {', '.join(STATE_FIELDS)})")
    base = _state_fields(default_tbl, where)
    default = _resolve(base, {}, radio, "default")

    raw_phases: list[tuple[float, float, str, dict]] = []
    trace = data.get("trace")
    if trace is not None:
        if "phase" in data:
            raise ProfileError(f"{source}: field 'trace': give either [[phase]] tables or a trace, not both")
        if not isinstance(trace, str):
            raise ProfileError(f"{source}: field 'trace': expected a CSV file name")
        csv_path = Path(trace)
        if not csv_path.is_absolute():
            csv_path = (base_dir or Path.cwd()) / csv_path
        for start, end, here, table in _read_trace(csv_path, source, duration):
            raw_phases.append((start, end, here, table))
    else:
        phases = data.get("phase", [])
        if not isinstance(phases, list):
            raise ProfileError(f"{source}: field 'phase': expected [[phase]] tables")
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
            start = _num(ph["start_s"], here, "start_s", minimum=0)
            end = _num(ph["end_s"], here, "end_s")
            if end <= start:
                raise ProfileError(f"{here}: field 'end_s': must be after start_s ({start:g}), got {end:g}")
            if end > duration:
                raise ProfileError(f"{here}: field 'end_s': {end:g} is after duration_s ({duration:g})")
            raw_phases.append((start, end, here, ph))
        raw_phases.sort(key=lambda p: p[0])
        for (_s0, e0, h0, _), (s1, _e1, h1, _) in itertools.pairwise(raw_phases):
            if s1 < e0:
                raise ProfileError(
                    f"{h1}: field 'start_s': {s1:g} overlaps {h0.split(': ', 1)[1]} (which ends at {e0:g})"
                )
    resolved = []
    for start, end, here, table in raw_phases:
        fields = _state_fields(table, here)
        label = here.split(": ", 1)[1] if ": " in here else here
        if trace is not None:
            label = f"trace {label}"
        resolved.append((start, end, _resolve(base, fields, radio, label)))
    return Profile(
        name=data["name"],
        description=" ".join(data["description"].split()),
        duration_s=duration,
        default=default,
        phases=resolved,
        radio=radio,
        source=source,
        trace=trace,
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


def load_profile(name_or_path: str | Path) -> Profile:
    """A shipped profile by name (``"paper-latency"``) or a TOML file by path."""
    if isinstance(name_or_path, Profile):
        return name_or_path
    path = _find(name_or_path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ProfileError(f"{path}: not valid TOML: {exc}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ProfileError(f"{path}: cannot read: {exc}") from None
    return parse_profile(data, str(path), path.parent)


def list_profiles() -> list[tuple[str, str]]:
    """(name, description) of every shipped profile, sorted by name."""
    out = []
    for p in sorted(profiles_dir().glob("*.toml")):
        try:
            data = tomllib.loads(p.read_text(encoding="utf-8"))
            out.append((p.stem, " ".join(str(data.get("description", "")).split())))
        except (tomllib.TOMLDecodeError, OSError):
            out.append((p.stem, "(unreadable profile)"))
    return out
