"""Every kernel parser of outside input, fuzzed: any input gives a valid object or the parser's typed error,
never another exception and never a hang (hypothesis' deadline). The wire decoder has its own in
test_wire.py and a coverage-guided fuzzer in scripts/fuzz; the netem parsers theirs in test_netem_*.py."""

import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from uavedge import mission_file, missions, modem_feed
from uavedge.keys import KeyError_, load_key
from uavedge.netaddr import parse_hostport

FAST = settings(max_examples=400, deadline=500, suppress_health_check=[HealthCheck.too_slow])

# integers beyond a float (10**309 and up: float() raises OverflowError, found by issue 20) and beyond the
# interpreter's 4300-digit int-string limit, where JSON text is concerned
huge_ints = st.integers(min_value=10**308, max_value=10**400) | st.sampled_from([10**309, -(10**309), 10**1000])
scalars = (
    st.none()
    | st.booleans()
    | st.integers(-(2**70), 2**70)
    | huge_ints
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=10)
)
json_like = st.recursive(
    scalars, lambda c: st.lists(c, max_size=6) | st.dictionaries(st.text(max_size=10), c, max_size=6), max_leaves=30
)
kinds = st.sampled_from([*missions.MISSIONS, "warp", "", None])
numbers = st.floats(allow_nan=True, allow_infinity=True) | st.integers(-(2**70), 2**70) | huge_ints | scalars
points = st.lists(numbers, min_size=0, max_size=4) | scalars
spec_like = st.fixed_dictionaries(
    {"kind": kinds},
    optional={
        "point": points,
        "center": points,
        "radius": numbers,
        "speed": numbers,
        "lead_in_s": numbers,
        "points": st.lists(points, max_size=6) | scalars,
    },
)


def _valid_mission(m: missions.Mission) -> None:
    p, v, a = m.references(np.linspace(0.0, 30.0, 7))
    for arr in (p, v, a):
        assert arr.shape == (7, 3) and np.all(np.isfinite(arr))
    assert missions.from_spec(m.spec()) == m  # the spec round-trips


@FAST
@given(json_like | spec_like)
def test_mission_specs(spec):
    try:
        m = missions.from_spec(spec)
    except ValueError as exc:
        assert str(exc).startswith("mission")
    else:
        _valid_mission(m)


def _mission_file_text(spec, fmt: str) -> str | None:
    import json

    if fmt == "json":
        try:
            return json.dumps(spec)
        except (TypeError, ValueError):
            return None
    if not isinstance(spec, dict):
        return None
    lines = []
    for k, v in spec.items():
        if isinstance(v, bool):
            lines.append(f"{json.dumps(str(k))} = {str(v).lower()}")
        elif isinstance(v, (int, float, str)):
            lines.append(f"{json.dumps(str(k))} = {json.dumps(v) if not isinstance(v, int) else v}")
    return "\n".join(lines) + "\n"


@FAST
@given(
    (json_like | spec_like).flatmap(lambda s: st.tuples(st.just(s), st.sampled_from(["json", "toml"])))
    | st.tuples(
        st.sampled_from(["[" * 5000, '{"kind": "circle", "radius": 1' + "0" * 320 + "}", "1" * 5000, "{", ""]),
        st.just("raw"),
    )
)
def test_mission_files(tmp_path_factory, spec_fmt):
    """load_mission on a file: a mission or a ValueError naming the file (a 309-digit number raised OverflowError)."""
    spec, fmt = spec_fmt
    text = spec if fmt == "raw" else _mission_file_text(spec, fmt)
    if text is None:
        return
    p = tmp_path_factory.mktemp("m") / f"mission.{'toml' if fmt == 'toml' else 'json'}"
    p.write_text(text)
    try:
        m = mission_file.load_mission(str(p))
    except ValueError as exc:
        assert str(p) in str(exc)
    else:
        _valid_mission(m)


# what a hostile or broken modem poller can send: nesting deeper than the stack, numbers beyond a float
feed_datagrams = (
    st.binary(max_size=3000)
    | st.integers(1, 2048).map(lambda n: b"[" * n)
    | st.integers(1, 1000).map(lambda n: b'{"sinr_db": ' + b"[" * n)
    | st.integers(300, 2000).map(lambda n: b'{"sinr_db": 1' + b"0" * n + b"}")
    | st.integers(300, 2000).map(lambda n: b'{"sinr_db": -9' + b"9" * n + b".5e2}")
)


@FAST
@given(feed_datagrams)
def test_modem_feed_bytes(data):
    try:
        v = modem_feed.decode(data)
    except ValueError:
        return
    assert v is None or math.isfinite(v)


@FAST
@given(json_like)
def test_modem_feed_json(obj):
    import json

    try:
        data = json.dumps({"sinr_db": obj}).encode()
    except (TypeError, ValueError):
        return
    try:
        v = modem_feed.decode(data)
    except ValueError:
        return
    assert v is None or math.isfinite(v)


@FAST
@given(st.text(max_size=80))
def test_host_port(text):
    try:
        host, port = parse_hostport(text, field="--edge")
    except ValueError as exc:
        assert "--edge" in str(exc)
    else:
        assert host and 0 <= port <= 65535


@settings(max_examples=100, deadline=1000)
@given(st.binary(max_size=200))
def test_key_files(tmp_path_factory, data):
    p = tmp_path_factory.mktemp("k") / "key"
    p.write_bytes(data)
    try:
        key = load_key(p)
    except KeyError_ as exc:
        assert str(p) in str(exc)
    else:
        assert len(key) >= 16
