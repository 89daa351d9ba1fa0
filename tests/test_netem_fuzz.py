"""Fuzzing every netem parser of outside input (hypothesis): any input gives the documented typed error or a valid
object, never another exception and never a hang.

Errors by parser (all ``ValueError`` subclasses, see ``netem_profiles/errors.py``):

* netem strings, :func:`parse_netem`: :class:`SpecError`;
* profiles, :func:`parse_profile` (decoded TOML) and :func:`load_profile` (text): :class:`ProfileError`;
* trace CSV rows, :func:`parse_trace_csv`: :class:`ProfileError`;
* the uccmisl importer, :func:`read_uccmisl` and :func:`import_uccmisl`: :class:`TraceError` (and the written
  profile loads, or gives a :class:`ProfileError`);
* Mahimahi traces, :func:`parse_trace`: :class:`TraceError`; their queues, :func:`parse_queue`: :class:`ProfileError`.

Each property draws both arbitrary text and inputs built from the format's own words (so that deep validation is
reached, not only the first check). ``max_examples`` keeps the whole netem test run fast.
"""

from __future__ import annotations

import datetime as dt
import itertools
import math
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as hs

from netem_profiles import NetemSpec, Profile, ProfileError, ProfileLink, SpecError, bounds, load_profile, parse_netem
from netem_profiles.errors import TraceError
from netem_profiles.mahimahi import MahimahiTrace, QueueSpec, parse_queue, parse_trace
from netem_profiles.profile import STATE_FIELDS, parse_profile, parse_trace_csv
from netem_profiles.spec import render_args
from netem_profiles.trace import import_uccmisl, read_uccmisl

FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
NOWHERE = Path("/nonexistent-netem-fuzz-dir")  # relative file names in fuzzed profiles resolve to nothing


@pytest.fixture(scope="module")
def fuzz_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("netem-fuzz")


# ---------------------------------------------------------------------- netem strings
NETEM_WORDS = [
    "netem", "delay", "latency", "10ms", "1ms", "1.5s", "100", "25%", "100%", "150%", "-1", "1e9", "1e999", "nan",
    "inf", "distribution", "uniform", "normal", "pareto", "paretonormal", "zipf", "loss", "random", "state",
    "gemodel", "5%", "0%", "duplicate", "corrupt", "reorder", "gap", "3", "0", "ecn", "rate", "1mbit", "1mbps",
    "20", "48", "-5", "limit", "slot", "%", "ms", "x", "", "+2", ".5", "1e-3", "99999999999999999999",
    "1000000000000", "4294967296", "2147483648", "3601s", "1tbit", "2tbit", "1000000",
]  # fmt: skip


def _check_spec(spec: NetemSpec) -> None:
    for name in ("delay_s", "jitter_s", "rate_bps", "loss", "duplicate", "reorder", "corrupt"):
        value = getattr(spec, name)
        assert math.isfinite(value) and value >= 0, (name, value)
    assert all(0 <= p <= 1 for p in spec.loss_params) and spec.limit >= 1
    # within the bounds (netem_profiles/bounds.py), which are what keeps the engines' work and memory bounded
    assert bounds.DELAY_S.contains(spec.delay_s) and bounds.DELAY_S.contains(spec.jitter_s)
    assert bounds.RATE_BPS.contains(spec.rate_bps) and bounds.LIMIT_PACKETS.contains(spec.limit)
    assert bounds.GAP.contains(spec.gap) and bounds.CELL_SIZE_BYTES.contains(spec.cell_size)


@FUZZ
@given(hs.one_of(hs.text(max_size=80), hs.lists(hs.sampled_from(NETEM_WORDS), max_size=14).map(" ".join)))
def test_parse_netem_gives_a_spec_or_a_spec_error(text):
    try:
        spec = parse_netem(text)
    except SpecError:
        return
    _check_spec(spec)
    again = parse_netem(" ".join(render_args(spec)))  # what tc is given parses and means the same
    for name, value in vars(spec).items():
        if isinstance(value, (float, tuple)):
            assert getattr(again, name) == pytest.approx(value, rel=1e-9, abs=1e-8), name
        elif name != "text":
            assert getattr(again, name) == value, name


# ---------------------------------------------------------------------- profiles as decoded TOML
SCALARS = hs.one_of(
    hs.none(),
    hs.booleans(),
    hs.integers(-(2**70), 2**70),
    hs.floats(allow_nan=True, allow_infinity=True),
    hs.text(max_size=12),
    hs.sampled_from(["delay 4ms 1ms", "loss 100%", "rate 1mbit limit 5", "delay 5ms wobble", "uplink", "downlink"]),
    hs.dates(),
    hs.datetimes(),
    hs.times(),
)
VALUES = hs.recursive(
    SCALARS,
    lambda inner: hs.lists(inner, max_size=4) | hs.dictionaries(hs.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)
STATE_KEYS = [*STATE_FIELDS, "sinr"]
STATE_VALUES = hs.one_of(
    hs.sampled_from(["delay 4ms 1ms", "loss 100%", "rate 1mbit limit 5", "delay 5ms wobble", "limit 1000000000000"]),
    hs.floats(-10, 5000),
    hs.sampled_from([1e12, 1e16, 10**400, -(10**400)]),
    VALUES,
)
RADIO_KEYS = ["bandwidth_mhz", "share", "overhead", "outage_sinr_db", "links", "cqi_sinr_thresholds_db", "colour"]
MM_KEYS = ["uplink", "downlink", "delay_ms", "uplink_queue", "uplink_queue_args", "downlink_queue", "speed"]
NUMBERS = hs.one_of(hs.integers(-5, 100), hs.floats(-5, 100), hs.floats(allow_nan=True), VALUES)


def _mostly(good, bad=VALUES):
    """Usually (9 in 10) a valid value, so that validation goes deeper; else anything."""
    return hs.integers(0, 9).flatmap(lambda k: bad if k == 0 else good)


def _table(keys, values=None):
    return hs.dictionaries(hs.sampled_from(keys), values or STATE_VALUES, max_size=len(keys))


PHASE = hs.fixed_dictionaries(
    {"start_s": _mostly(hs.floats(0, 50), NUMBERS), "end_s": _mostly(hs.floats(0, 120), NUMBERS)},
    optional=dict.fromkeys(STATE_FIELDS, STATE_VALUES) | {"name": VALUES},
)
PROFILE_DICTS = hs.fixed_dictionaries(
    {
        "name": _mostly(hs.just("fuzz")),
        "description": _mostly(hs.just("a fuzzed profile")),
        "duration_s": _mostly(hs.floats(0.5, 100)),
    },
    optional={
        "default": _mostly(_table(STATE_KEYS)),
        "phase": _mostly(hs.lists(hs.one_of(PHASE, PHASE, VALUES), max_size=4)),
        "radio": _mostly(_table(RADIO_KEYS)),
        "trace": VALUES,
        "mahimahi": _mostly(_table(MM_KEYS)),
    },
)


def _check_profile(prof: Profile) -> None:
    assert prof.duration_s > 0 and math.isfinite(prof.duration_s)
    for seg in prof.timeline():
        assert seg.end_s > seg.start_s
        _check_spec(seg.state.uplink)
        _check_spec(seg.state.downlink)
        assert seg.state.sinr_db is None or bounds.SINR_DB.contains(seg.state.sinr_db)
        assert bounds.BULK_KBIT.contains(seg.state.uplink_bulk_kbit)
    link = ProfileLink(prof, 0)
    for t in (-1.0, 0.0, prof.duration_s / 2, prof.duration_s + 1):
        for v in (link.uplink(t, 100), link.downlink(t, 100)):
            assert all(d >= t - 1e-9 and math.isfinite(d) for d in v.departures)


@FUZZ
@given(hs.one_of(PROFILE_DICTS, hs.dictionaries(hs.text(max_size=10), VALUES, max_size=5)))
def test_parse_profile_gives_a_profile_or_a_profile_error(data):
    try:
        prof = parse_profile(data, "fuzz.toml", NOWHERE)
    except ProfileError as exc:
        assert str(exc).startswith("fuzz.toml"), exc
        return
    _check_profile(prof)


# ---------------------------------------------------------------------- profiles as text
TOML_LINES = [
    'name = "fuzz"', 'description = "a fuzzed profile"', "duration_s = 30", "duration_s = -1", "duration_s = nan",
    "duration_s = 1e400", "[default]", "[[phase]]", "[radio]", "[mahimahi]", "[phase]", 'uplink = "delay 4ms 1ms"',
    'downlink = "delay 60ms 40ms distribution normal loss 5%"', 'uplink = "rate 2mbit limit 5"', "sinr_db = 2",
    "sinr_db = inf", 'sinr_db = "low"', "uplink_bulk_kbit = 4000", "uplink_bulk_kbit = -1", "start_s = 1",
    "uplink_bulk_kbit = 1e12", "uplink_bulk_kbit = 1e16", 'uplink = "rate 2mbit limit 1000000000000"',
    "sinr_db = 1e300", "duration_s = 1e12", "uplink_bulk_kbit = 99999999999999999999999",
    "end_s = 2", "start_s = 5", "end_s = 40", "bandwidth_mhz = 20", "share = 0.1", "share = 0", "links = [1]",
    'links = ["downlink"]', 'uplink = "c.up"', "delay_ms = 4", 'uplink_queue = "droptail"',
    'uplink_queue_args = "packets=5"', 'trace = "t.csv"', "name = [", "x = 1 = 2", "a = [[[[[[[[[[1]]]]]]]]]]",
    '"\\ud800" = 1', "\x00", "key = 1979-05-27T07:32:00Z",
]  # fmt: skip


@FUZZ
@given(
    hs.one_of(
        hs.text(max_size=200),
        hs.lists(hs.sampled_from(TOML_LINES), max_size=16).map("\n".join),
        hs.binary(max_size=60).map(lambda b: b.decode("latin-1")),
    ),
    hs.booleans(),
)
def test_load_profile_gives_a_profile_or_a_profile_error(fuzz_dir, text, as_bytes):
    f = fuzz_dir / "p.toml"
    (fuzz_dir / "c.up").write_text("1\n")
    (fuzz_dir / "t.csv").write_text("t_s,uplink,sinr_db\n0,delay 5ms,20\n2,,3\n")
    if as_bytes:  # not necessarily UTF-8
        f.write_bytes(text.encode("utf-8", "surrogatepass")[:200] + b"\xff\xfe")
    else:
        f.write_text(text, encoding="utf-8", errors="surrogatepass")
    try:
        prof = load_profile(f)
    except ProfileError as exc:
        assert str(f) in str(exc), exc
        return
    _check_profile(prof)


def test_deep_toml_nesting_is_a_profile_error(tmp_path):
    f = tmp_path / "deep.toml"
    f.write_text("a = " + "[" * 100_000 + "]" * 100_000 + "\n")
    with pytest.raises(ProfileError, match="not valid TOML"):
        load_profile(f)


# ---------------------------------------------------------------------- trace CSV rows
CSV_CELLS = ["0", "1", "2.5", "-1", "nan", "inf", "", "delay 5ms", "loss 200%", "20", "x", '"a,b"', "1e400"]
CSV_HEADERS = ["t_s,uplink,sinr_db", "t_s,downlink,uplink_bulk_kbit", "t_s", "time,snr", "t_s,t_s", "t_s,colour"]


@FUZZ
@given(
    hs.one_of(
        hs.text(max_size=200),
        hs.tuples(
            hs.sampled_from(CSV_HEADERS),
            hs.lists(hs.lists(hs.sampled_from(CSV_CELLS), min_size=1, max_size=4).map(",".join), max_size=8),
        ).map(lambda hr: "\n".join([hr[0], *hr[1]])),
        hs.text(alphabet="t_s,0123\x00\r\n\"'", max_size=60),
    ),
    hs.floats(0.1, 100),
)
def test_trace_csv_gives_rows_or_a_profile_error(text, duration):
    try:
        rows = parse_trace_csv(text, "t.csv", duration)
    except ProfileError as exc:
        assert str(exc).startswith("t.csv"), exc
        return
    starts = [r[0] for r in rows]
    assert starts == sorted(starts) and all(0 <= r[0] < r[1] <= duration for r in rows)


def test_trace_csv_with_a_huge_field_is_a_profile_error():
    # the csv module refuses a field over its size limit (131072 characters): named, not a crash
    with pytest.raises(ProfileError, match=r"t\.csv: not a readable CSV"):
        parse_trace_csv('t_s,uplink\n0,"' + "x" * 200_000 + '"\n', "t.csv", 10)


# ---------------------------------------------------------------------- the uccmisl importer
UCC_HEADER = "Timestamp,SNR,PINGAVG,PINGLOSS,DL_bitrate,UL_bitrate"
STAMPS = hs.one_of(
    hs.datetimes(dt.datetime(1900, 1, 1), dt.datetime(2100, 1, 1)).map(lambda d: d.strftime("%Y.%m.%d_%H.%M.%S")),
    hs.sampled_from(["2026.01.15_12.00.00", "2026.01.15_12.00.01", "2026.01.15_11.59.59", "-", "", "today"]),
)
UCC_CELLS = hs.one_of(hs.sampled_from(["-", "", "nan", "inf", "-inf", "1e400", "x"]), hs.floats(-1e6, 1e6).map(str))
UCC_ROWS = hs.lists(hs.tuples(STAMPS, *[UCC_CELLS] * 5).map(",".join), max_size=10)


@FUZZ
@given(
    hs.one_of(
        hs.text(max_size=200),
        UCC_ROWS.map(lambda rows: "\n".join([UCC_HEADER, *rows])),
        hs.text(alphabet=UCC_HEADER + '\x00\n"-0123456789.', max_size=120),
    )
)
def test_uccmisl_import_gives_a_profile_or_a_trace_error(fuzz_dir, text):
    try:
        samples = read_uccmisl(text, "log.csv")
    except TraceError as exc:
        assert str(exc).startswith("log.csv"), exc
        return
    assert [s["t_s"] for s in samples] == sorted({s["t_s"] for s in samples})
    src = fuzz_dir / "log.csv"
    src.write_text(text, encoding="utf-8", errors="surrogatepass")
    try:
        toml_p, _ = import_uccmisl(src, fuzz_dir / "imported.toml", rate_from_bitrate=True)
    except TraceError:
        return
    try:
        prof = load_profile(toml_p)
    except ProfileError:  # e.g. a delay beyond what netem can say: refused, named, not a crash
        return
    _check_profile(prof)


# ---------------------------------------------------------------------- Mahimahi traces and queues
@FUZZ
@given(
    hs.one_of(
        hs.text(max_size=120),
        hs.lists(hs.integers(-3, 40).map(str) | hs.sampled_from(["", " 5", "5 ", "1.0", "+3", "\r"]), max_size=20).map(
            "\n".join
        ),
        hs.lists(hs.integers(0, 10**13), min_size=1, max_size=20).map(lambda v: "\n".join(map(str, sorted(v)))),
    )
)
def test_mahimahi_trace_gives_a_trace_or_a_trace_error(text):
    try:
        tr = parse_trace(text, "cell.up")
    except TraceError as exc:
        assert str(exc).startswith("cell.up: "), exc
        return
    s = tr.schedule
    assert s and all(a <= b for a, b in itertools.pairwise(s)) and s[-1] > 0 and s[0] >= 0
    assert math.isfinite(tr.mean_rate_bps) and tr.mean_rate_bps > 0


@FUZZ
@given(
    hs.one_of(hs.none(), hs.sampled_from(["infinite", "droptail", "drophead", "codel", "pie", ""]), VALUES),
    hs.one_of(
        hs.none(),
        hs.text(max_size=30),
        hs.lists(hs.sampled_from(["packets=5", "bytes=3000", "packets=0", "packets", "x=1", " ", "bytes=-1"])).map(
            ", ".join
        ),
        VALUES,
    ),
)
def test_mahimahi_queue_gives_a_queue_or_a_profile_error(kind, args):
    try:
        q = parse_queue(kind, args, "where")
    except ProfileError:
        return
    assert isinstance(q, QueueSpec) and q.kind in ("infinite", "droptail")
    assert (q.kind == "droptail") == bool(q.packets or q.bytes)


@FUZZ
@given(
    hs.lists(hs.integers(0, 50), min_size=1, max_size=10).map(sorted).filter(lambda s: s[-1] > 0),
    hs.lists(hs.tuples(hs.floats(0, 0.05), hs.integers(0, 70000)), max_size=30),
    hs.integers(0, 20),
)
def test_mahimahi_link_never_crashes_and_never_departs_early(schedule, arrivals, delay_ms):
    from netem_profiles.mahimahi import MahimahiLink

    for delay_first in (False, True):
        eng = MahimahiLink(
            MahimahiTrace("t", tuple(schedule)), QueueSpec("droptail", 8), delay_ms, delay_first=delay_first
        )
        t = -0.01
        for gap, size in arrivals:
            t += gap
            v = eng.submit(t, size)
            assert v.reason in (None, "limit") and all(d > t + delay_ms / 1000 - 1e-9 for d in v.departures)
