"""Keys, addresses and the modem feed format."""

import os
import stat

import pytest

from uavedge import keys, modem_feed
from uavedge.netaddr import parse_hostport


def test_keygen_writes_private_random_key(tmp_path):
    p = keys.write_key(tmp_path / "k")
    assert stat.S_IMODE(os.stat(p).st_mode) == 0o600
    k1 = keys.load_key(p)
    assert len(k1) == keys.KEY_BYTES
    with pytest.raises(FileExistsError):
        keys.write_key(p)
    keys.write_key(p, overwrite=True)
    assert keys.load_key(p) != k1


def test_missing_key_says_how_to_make_one(tmp_path, monkeypatch):
    monkeypatch.delenv(keys.ENV_VAR, raising=False)
    with pytest.raises(keys.KeyError_, match="uavedge keygen"):
        keys.load_key(None)
    with pytest.raises(keys.KeyError_, match="uavedge keygen"):
        keys.load_key(tmp_path / "nope")
    (tmp_path / "bad").write_text("not hex at all")
    with pytest.raises(keys.KeyError_, match="not a hex key"):
        keys.load_key(tmp_path / "bad")
    (tmp_path / "short").write_text("abcd")
    with pytest.raises(keys.KeyError_, match="at least 16"):
        keys.load_key(tmp_path / "short")


def test_key_from_environment(tmp_path, monkeypatch):
    p = keys.write_key(tmp_path / "k")
    monkeypatch.setenv(keys.ENV_VAR, p.read_text().strip())
    assert keys.load_key(None) == keys.load_key(p)
    monkeypatch.setenv(keys.ENV_VAR, f"@{p}")
    assert keys.load_key(None) == keys.load_key(p)


@pytest.mark.parametrize(
    "text, expected",
    [
        ("127.0.0.1:9000", ("127.0.0.1", 9000)),
        ("localhost:0", ("localhost", 0)),
        ("[::1]:53", ("::1", 53)),
    ],
)
def test_parse_hostport(text, expected):
    assert parse_hostport(text) == expected


@pytest.mark.parametrize("text", ["127.0.0.1", ":80", "host:port", "h:70000"])
def test_parse_hostport_rejects_naming_the_flag(text):
    with pytest.raises(ValueError, match="--edge"):
        parse_hostport(text, field="--edge")


def test_modem_feed_round_trip_and_missing_values():
    assert modem_feed.decode(modem_feed.encode(12.5, 1.0)) == 12.5
    assert modem_feed.decode(modem_feed.encode(None, 1.0)) is None
    for raw in [
        b'{"sinr_db": "-"}',
        b'{"sinr_db": "n/a"}',
        b'{"t": 1}',
        b'{"sinr_db": true}',
        b'{"sinr_db": NaN}',
        b'{"sinr_db": [1]}',
    ]:
        assert modem_feed.decode(raw) is None, raw
    assert modem_feed.decode(b'{"sinr_db": "7.5"}') == 7.5


@pytest.mark.parametrize("raw", [b"", b"\xff\xfe", b"[1, 2]", b"{", b"x" * 5000])
def test_modem_feed_garbage_raises_value_error(raw):
    with pytest.raises(ValueError):
        modem_feed.decode(raw)
