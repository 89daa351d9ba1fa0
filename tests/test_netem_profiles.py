"""Profile format, validation, shipped profile contents, radio model, trace replay/import, CLI list/show."""

from __future__ import annotations

import itertools
import json
import math
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

import netem_profiles
from netem_profiles import ProfileError, list_profiles, load_profile, parse_netem
from netem_profiles.cli import app
from netem_profiles.radio import CQI_EFFICIENCY, Radio
from netem_profiles.spec import SpecError, render_args
from netem_profiles.trace import TraceError, import_uccmisl, read_uccmisl

DATA = Path(__file__).parent / "data"
SHIPPED = [
    "blackout",
    "bursty-loss",
    "jitter-reorder",
    "mahimahi-outage",
    "nominal",
    "paper-latency",
    "paper-sinr",
    "sinr-fade",
    "trace-drive",
]
runner = CliRunner()


# ---------------------------------------------------------------------- netem syntax
def test_parse_full_example():
    s = parse_netem("delay 120ms 30ms 25% distribution normal loss 2% rate 2mbit limit 100")
    assert (s.delay_s, s.jitter_s, s.delay_corr, s.distribution) == (0.120, 0.030, 0.25, "normal")
    assert (s.loss_model, s.loss, s.rate_bps, s.limit) == ("random", 0.02, 2e6, 100)


@pytest.mark.parametrize(
    "text,attr,value",
    [
        ("delay 100", "delay_s", 100e-6),  # tc: a bare time is microseconds
        ("delay 1.5s", "delay_s", 1.5),
        ("rate 100kbit", "rate_bps", 1e5),
        ("rate 1mibit", "rate_bps", 1024.0**2),
        ("rate 1mbps", "rate_bps", 8e6),  # bps = bytes per second in tc
        ("loss random 3% 10%", "loss_corr", 0.10),
        ("loss 3", "loss", 0.03),
        ("delay 10ms reorder 25%", "gap", 1),  # iproute2 sets gap 1 when reorder is given alone
        ("loss state 5%", "loss_params", (0.05, 0.95, 0.0, 1.0, 0.0)),
        ("loss gemodel 1%", "loss_params", (0.01, 0.99, 1.0, 0.0)),
        ("loss gemodel 1% 30%", "loss_params", (0.01, 0.30, 1.0, 0.0)),
        ("rate 1mbit 20 48 5", "cell_overhead", 5),
    ],
)
def test_parse_units_and_defaults(text, attr, value):
    assert getattr(parse_netem(text), attr) == pytest.approx(value)


@pytest.mark.parametrize(
    "text,words",
    [
        ("delay", "delay: missing"),
        ("delay 10parsecs", "unknown time unit"),
        ("loss 120%", "outside 0-100%"),
        ("loss maybe", "loss"),
        ("frobnicate 3", "unknown netem keyword 'frobnicate'"),
        ("reorder 10%", "needs a delay"),
        ("delay 10ms distribution normal", "needs a delay with a jitter"),
        ("delay 10ms 1ms distribution zipf", "unknown 'zipf'"),
        ("rate 2furlongs", "unknown rate unit"),
        ("limit 0", "limit"),
        ("slot 10ms", "slot: not supported"),
        ("delay 1ms delay 2ms", "given twice"),
    ],
)
def test_parse_errors(text, words):
    with pytest.raises(SpecError, match=words.replace("(", r"\(").replace("+", r"\+")):
        parse_netem(text)


@pytest.mark.parametrize(
    "text",
    [
        "delay 4ms 1ms",
        "delay 20ms 15ms 25% distribution pareto reorder 5% 50% gap 3 duplicate 1%",
        "delay 4ms loss gemodel 2% 20% 100% 0% rate 2mbit 20 48 5 limit 150",
        "loss state 1% 2% 3% 4% 5%",
        "delay 100us corrupt 1% 5% loss 1% ecn",
    ],
)
def test_render_round_trips(text):
    s = parse_netem(text)
    assert parse_netem(" ".join(render_args(s))) == s


# ---------------------------------------------------------------------- shipped profiles
def test_list_profiles_names_and_descriptions():
    rows = list_profiles()
    assert [n for n, _ in rows] == SHIPPED
    assert all(d and len(d) > 20 for _, d in rows)


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_profile_loads_with_5g_edge_default(name):
    p = load_profile(name)
    assert p.name == name and p.duration_s > 0
    d = p.at(0.0)
    for direction in ("uplink", "downlink"):
        if p.trace_driven(direction):  # a Mahimahi trace: its mm-delay is the one-way delay
            assert p.mahimahi is not None and 2 <= p.mahimahi.delay_ms <= 6
            continue
        link = getattr(d, direction)
        assert 0.002 <= link.delay_s <= 0.006 and link.loss == 0
    assert 15 <= d.sinr_db <= 25
    assert p.at(-5) == p.default and p.at(p.duration_s + 1) == p.default


def test_nominal():
    p = load_profile("nominal")
    assert p.duration_s == 60 and p.phases == []
    assert p.at(30).uplink == parse_netem("delay 4ms 1ms") and p.at(30).uplink_bulk_kbit == 0


def test_paper_sinr_three_bursts_below_6db_latency_unchanged():
    p = load_profile("paper-sinr")
    assert p.duration_s == 60
    ts = [k * 0.05 for k in range(1200)]
    low = [t for t in ts if p.at(t).sinr_db < 6]
    runs = 1 + sum(1 for a, b in itertools.pairwise(low) if b - a > 0.051)
    assert runs == 3 and all(10 <= t < 14 or 24 <= t < 28 or 38 <= t < 42 for t in low)
    assert {p.at(t).uplink for t in ts} == {p.default.uplink}
    assert {p.at(t).downlink for t in ts} == {p.default.downlink}


def test_paper_latency_bulk_exceeds_uplink_rate_from_18_5_s():
    p = load_profile("paper-latency")
    assert p.duration_s == 60
    assert p.at(18.4).uplink_bulk_kbit == 0
    st = p.at(18.5)
    assert st is p.at(38.4)
    assert st.uplink_bulk_kbit * 1000 > st.uplink.rate_bps > 0 and st.uplink.limit < 1000
    assert st.downlink.delay_s > p.default.downlink.delay_s and st.downlink.loss > 0
    assert p.at(38.5) == p.default and p.at(38.5).uplink_bulk_kbit == 0


def test_blackout():
    p = load_profile("blackout")
    assert p.duration_s == 30
    assert p.at(9.99).uplink.loss == 0
    for t in (10, 11.5, 12.99):
        assert p.at(t).uplink.loss == 1.0 and p.at(t).downlink.loss == 1.0
    assert p.at(13).uplink.loss == 0


def test_bursty_loss_is_gemodel():
    st = load_profile("bursty-loss").at(30)
    assert st.uplink.loss_model == "gemodel" and st.downlink.loss_model == "gemodel"


def test_sinr_fade_radio_rate_and_outage():
    p = load_profile("sinr-fade")
    assert p.radio is not None
    rates = [p.at(t).uplink.rate_bps for t in (5, 12, 17, 22, 27)]
    assert rates == sorted(rates, reverse=True) and rates[-1] > 0  # fading: less and less rate
    assert p.at(35).uplink.loss == 1.0 and p.at(35).sinr_db < p.radio.outage_sinr_db
    assert p.at(85).uplink.loss == 0


def test_timeline_segments_cover_duration():
    for name in SHIPPED:
        p = load_profile(name)
        segs = p.timeline()
        assert segs[0].start_s == 0 and segs[-1].end_s == p.duration_s
        assert all(a.end_s == b.start_s for a, b in itertools.pairwise(segs))


def test_phase_inherits_unset_fields(tmp_path):
    f = tmp_path / "inh.toml"
    f.write_text(
        'name="inh"\ndescription="inheritance test"\nduration_s=10\n[default]\nuplink="delay 5ms"\n'
        'downlink="delay 6ms"\nsinr_db=20\nuplink_bulk_kbit=100\n'
        "[[phase]]\nstart_s=2\nend_s=4\nsinr_db=1\n"
    )
    st = load_profile(f).at(3)
    assert st.sinr_db == 1 and st.uplink.delay_s == 0.005 and st.downlink.delay_s == 0.006
    assert st.uplink_bulk_kbit == 100


# ---------------------------------------------------------------------- validation errors
GOOD_HEAD = 'name = "bad"\ndescription = "a bad profile"\nduration_s = 30\n[default]\nuplink = "delay 4ms"\n'


@pytest.mark.parametrize(
    "body,where,fieldname",
    [
        (
            '[[phase]]\nstart_s = 1\nend_s = 2\n[[phase]]\nname = "b"\nstart_s = 3\nend_s = 4\n'
            'uplink = "delay 4ms loss 200%"\n',
            "phase 2 ('b')",
            "'uplink'",
        ),
        (
            '[[phase]]\nstart_s = 1\nend_s = 2\n[[phase]]\nstart_s = 3\nend_s = 4\ndownlink = "delay 4ms wobble"\n',
            "phase 2",
            "'downlink'",
        ),
        ("[[phase]]\nstart_s = 1\nend_s = 2\nsinr = 3\n", "phase 1", "'sinr'"),
        ('[[phase]]\nstart_s = 1\nend_s = 2\nsinr_db = "low"\n', "phase 1", "'sinr_db'"),
        ("[[phase]]\nstart_s = 5\nend_s = 2\n", "phase 1", "'end_s'"),
        ("[[phase]]\nstart_s = 5\nend_s = 40\n", "phase 1", "'end_s'"),
        ("[[phase]]\nend_s = 4\n", "phase 1", "'start_s'"),
        ("[[phase]]\nstart_s = 1\nend_s = 5\n[[phase]]\nstart_s = 4\nend_s = 6\n", "phase 2", "'start_s'"),
        ("[[phase]]\nstart_s = 1\nend_s = 2\nuplink_bulk_kbit = -5\n", "phase 1", "'uplink_bulk_kbit'"),
        ('[radio]\nbandwidth_mhz = "wide"\n', "[radio]", "'bandwidth_mhz'"),
        ("[radio]\ncolour = 3\n", "[radio]", "'colour'"),
    ],
)
def test_bad_profiles_name_file_phase_and_field(tmp_path, body, where, fieldname):
    f = tmp_path / "broken.toml"
    f.write_text(GOOD_HEAD + body)
    with pytest.raises(ProfileError) as ei:
        load_profile(f)
    msg = str(ei.value)
    assert str(f) in msg and where in msg and fieldname in msg, msg


@pytest.mark.parametrize(
    "text,fieldname",
    [
        ('description = "x"\nduration_s = 3\n', "'name'"),
        ('name = "x"\ndescription = "x"\n', "'duration_s'"),
        ('name = "x"\ndescription = "x"\nduration_s = -1\n', "'duration_s'"),
        ('name = "x"\ndescription = "x"\nduration_s = 3\nphases = []\n', "'phases'"),
        ('name = "x"\ndescription = "x"\nduration_s = 3\n[default]\nuplink = 5\n', "'uplink'"),
        ('name = "x"\ndescription = "x"\nduration_s = 3\n[default]\nup = "delay 1ms"\n', "'up'"),
        ('name = "x" = 3\n', "not valid TOML"),
    ],
)
def test_bad_top_level(tmp_path, text, fieldname):
    f = tmp_path / "top.toml"
    f.write_text(text)
    with pytest.raises(ProfileError, match=fieldname) as ei:
        load_profile(f)
    assert str(f) in str(ei.value)
    if "[default]" in text:
        assert "[default]" in str(ei.value)


def test_unknown_profile_name_lists_shipped():
    with pytest.raises(ProfileError, match="shipped: blackout"):
        load_profile("no-such-profile")
    assert issubclass(ProfileError, ValueError)


# ---------------------------------------------------------------------- radio model
def test_radio_cqi_table():
    r = Radio()
    assert r.cqi(-10) == 0 and r.cqi(-6.7) == 1 and r.cqi(30) == 15
    assert r.rate_bps(30) == pytest.approx(5.5547 * 20e6 * 0.86)
    assert len(CQI_EFFICIENCY) == 15 and list(CQI_EFFICIENCY) == sorted(CQI_EFFICIENCY)
    s = parse_netem("delay 4ms rate 100kbit")
    assert r.apply(s, 20) == s  # an explicit lower rate wins
    assert r.apply(s, -20).loss == 1.0
    assert r.apply(s, None) == s


# ---------------------------------------------------------------------- trace replay and import
def test_trace_replay_profile(tmp_path):
    (tmp_path / "t.csv").write_text("t_s,uplink,sinr_db\n0,delay 5ms,20\n2,delay 50ms loss 10%,3\n5,,10\n")
    (tmp_path / "t.toml").write_text(
        'name="t"\ndescription="trace test"\nduration_s=8\ntrace="t.csv"\n'
        '[default]\nuplink="delay 4ms"\ndownlink="delay 4ms"\nsinr_db=20\n'
    )
    p = load_profile(tmp_path / "t.toml")
    assert p.at(1).uplink.delay_s == 0.005
    assert p.at(3).uplink.loss == pytest.approx(0.10) and p.at(3).sinr_db == 3
    assert p.at(6).uplink.delay_s == 0.004 and p.at(6).sinr_db == 10  # empty cell: [default]
    assert p.at(7.9).sinr_db == 10 and p.at(8) == p.default


def test_trace_bad_row_names_row_and_field(tmp_path):
    (tmp_path / "t.csv").write_text("t_s,sinr_db\n0,20\n1,loud\n")
    (tmp_path / "t.toml").write_text('name="t"\ndescription="trace test"\nduration_s=8\ntrace="t.csv"\n')
    with pytest.raises(ProfileError, match=r"t\.csv: row 3: field 'sinr_db'"):
        load_profile(tmp_path / "t.toml")


def test_read_uccmisl_handles_missing_and_duplicates():
    samples = read_uccmisl((DATA / "netem_uccmisl_small.csv").read_text())
    assert [s["t_s"] for s in samples] == [float(k) for k in range(60)]  # duplicate timestamps merged
    assert samples[7]["sinr_db"] == samples[6]["sinr_db"]  # "-" holds the last value
    assert samples[0]["rtt_ms"] == 8.0  # before the first ping: back-filled with it
    assert samples[17]["loss_pct"] == 20.0 and samples[18]["loss_pct"] == 20.0


def test_import_trace_and_shipped_example_match(tmp_path):
    toml_p, csv_p = import_uccmisl(DATA / "netem_uccmisl_small.csv", tmp_path / "trace-drive.toml", name="trace-drive")
    shipped = netem_profiles.profile.profiles_dir()
    assert csv_p.read_text() == (shipped / "trace-drive.csv").read_text()
    assert toml_p.read_text() == (shipped / "trace-drive.toml").read_text()
    p = load_profile(toml_p)
    st = p.at(17.5)
    assert st.sinr_db == -8 and st.uplink.delay_s == pytest.approx(0.031)
    assert 1 - (1 - st.uplink.loss) ** 2 == pytest.approx(0.20, abs=1e-3)  # round-trip loss preserved


def test_import_trace_rejects_other_formats(tmp_path):
    bad = tmp_path / "x.csv"
    bad.write_text("time,snr\n1,2\n")
    with pytest.raises(TraceError, match="'Timestamp'"):
        import_uccmisl(bad, tmp_path / "x.toml")


# the public uccmisl traces live beside the checkout (../shared/traces/ on CI), never in it (GPL-3.0, 1 MB each)
TRACES = Path(__file__).resolve().parents[2] / "shared" / "traces"
REAL = TRACES / "uccmisl_5G_Download_Static_B_2020.02.14_13.21.26.csv"


@pytest.mark.skipif(not REAL.exists(), reason=f"the public uccmisl trace is not beside the checkout ({REAL})")
def test_import_real_public_trace(tmp_path):
    toml_p, _ = import_uccmisl(REAL, tmp_path / "static.toml", rate_from_bitrate=True)
    p = load_profile(toml_p)
    assert 900 < p.duration_s < 1300
    sinrs = [p.at(t).sinr_db for t in range(0, int(p.duration_s), 5)]
    assert min(sinrs) >= -9 and max(sinrs) <= 11
    assert all(0.030 < p.at(t).uplink.delay_s < 0.040 for t in range(0, int(p.duration_s), 30))


# ---------------------------------------------------------------------- CLI
def test_cli_list():
    r = runner.invoke(app, ["list"])
    assert r.exit_code == 0
    for name in SHIPPED:
        assert name in r.output
    assert "Paper latency experiment" in r.output


def test_cli_show_text_and_json():
    r = runner.invoke(app, ["show", "paper-latency"])
    assert r.exit_code == 0 and "rate 2mbit limit 250" in r.output and "18.50" in r.output
    r = runner.invoke(app, ["show", "blackout", "--json"])
    doc = json.loads(r.output)
    assert [s["start_s"] for s in doc["segments"]] == [0, 10, 13]
    assert "loss random 100%" in doc["segments"][1]["uplink"]


def test_cli_show_path_and_bad(tmp_path):
    f = tmp_path / "mine.toml"
    shutil.copy(netem_profiles.profile.profiles_dir() / "nominal.toml", f)
    assert runner.invoke(app, ["show", str(f)]).exit_code == 0
    f.write_text(GOOD_HEAD + '[[phase]]\nstart_s = 1\nend_s = 2\nuplink = "delay 4ms loss lots"\n')
    r = runner.invoke(app, ["show", str(f)])
    assert r.exit_code != 0 and "phase 1" in r.output and "'uplink'" in r.output


def test_cli_import_trace(tmp_path):
    out = tmp_path / "imp.toml"
    r = runner.invoke(
        app, ["import-trace", str(DATA / "netem_uccmisl_small.csv"), "--out", str(out), "--duration", "30"]
    )
    assert r.exit_code == 0, r.output
    assert load_profile(out).duration_s == 30 and math.isclose(load_profile(out).at(0).sinr_db, 18)


# ---------------------------------------------------------------------- fuzz: bad input is a SpecError, never a crash
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as hs  # noqa: E402

_WORDS = [
    "delay",
    "10ms",
    "1ms",
    "25%",
    "distribution",
    "normal",
    "pareto",
    "loss",
    "random",
    "state",
    "gemodel",
    "5%",
    "100%",
    "duplicate",
    "reorder",
    "gap",
    "3",
    "corrupt",
    "rate",
    "1mbit",
    "20",
    "limit",
    "0",
    "ecn",
    "-1",
    "1e9",
    "%",
    "ms",
    "x",
    "slot",
    "150%",
    "nan",
]


@settings(max_examples=300, deadline=None)
@given(hs.lists(hs.sampled_from(_WORDS), max_size=12), hs.integers(0, 2000))
def test_parser_and_engine_never_crash(tokens, size):
    from netem_profiles.engine import ImpairmentEngine

    try:
        spec = parse_netem(" ".join(tokens))
    except SpecError:
        return
    eng = ImpairmentEngine(spec, seed=0)
    for k in range(50):
        v = eng.submit(k * 0.001, size)
        assert all(d >= k * 0.001 for d in v.departures)
    assert parse_netem(" ".join(render_args(spec))) == spec
