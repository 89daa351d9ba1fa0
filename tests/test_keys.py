"""Per-UAV keys: HKDF-SHA256 (RFC 5869's own test vectors), fleet secret files, the derived keys' cache, and
`uavedge keygen --fleet` / `--uav ID --from FLEET`."""

import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from experiments.cli import app
from uavedge import keys
from uavedge.keys import FleetKeys, KeyError_, SharedKey, derive_uav_key, hkdf_sha256, load_key, load_keyring

UAVEDGE = str(Path(sys.executable).with_name("uavedge"))


@pytest.mark.parametrize(
    "ikm, salt, info, length, okm",
    [
        (  # RFC 5869 A.1
            "0b" * 22,
            "000102030405060708090a0b0c",
            "f0f1f2f3f4f5f6f7f8f9",
            42,
            "3cb25f25faacd57a90434f64d0362f2a2d2d0a90cf1a5a4c5db02d56ecc4c5bf34007208d5b887185865",
        ),
        (  # RFC 5869 A.3: no salt, no info
            "0b" * 22,
            "",
            "",
            42,
            "8da4e775a563c18f715f802a063c5a31b8a11f5c5ee1879ec3454e5f3c738d2d9d201395faa4b61a96c8",
        ),
    ],
)
def test_hkdf_matches_rfc_5869(ikm, salt, info, length, okm):
    out = hkdf_sha256(bytes.fromhex(ikm), salt=bytes.fromhex(salt), info=bytes.fromhex(info), length=length)
    assert out.hex() == okm


def test_each_uav_has_its_own_key_and_the_cache_is_bounded():
    secret = bytes(range(32))
    a, b = derive_uav_key(secret, "uav-a"), derive_uav_key(secret, "uav-b")
    assert len(a) == 32 and a != b and a == hkdf_sha256(secret, info=b"uavedge uav key" + b"uav-a")
    assert derive_uav_key(bytes(32), "uav-a") != a  # another fleet, another key
    ring = FleetKeys(secret, cache=8)
    assert ring.key_for("uav-a") == a and ring.key_for("uav-a") == a and ring.derived == 2  # derived, not kept
    ring.authenticated("uav-a", a)  # kept once a datagram proved it
    assert ring.key_for("uav-a") == a and ring.derived == 2 and len(ring) == 1
    for i in range(100):
        ring.authenticated(f"u{i}", ring.key_for(f"u{i}"))
    assert len(ring) == 8 and ring.key_for("uav-b") == b
    assert SharedKey(b"k" * 32).key_for("anyone") == b"k" * 32


def test_fleet_secret_files_and_derived_key_files(tmp_path, monkeypatch):
    fleet = keys.write_fleet_secret(tmp_path / "fleet")
    assert stat.S_IMODE(os.stat(fleet).st_mode) == 0o600
    assert fleet.read_text().splitlines()[0] == keys.FLEET_HEADER
    ring = load_keyring(fleet)
    assert isinstance(ring, FleetKeys)
    with pytest.raises(KeyError_, match="only the edge holds"):
        load_key(fleet)  # a UAV never flies with the fleet secret
    uav = keys.write_uav_key(fleet, "uav7", tmp_path / "uav7.key")
    assert stat.S_IMODE(os.stat(uav).st_mode) == 0o600
    assert load_key(uav) == ring.key_for("uav7")  # a plain key file: `uav fly --key-file` reads it as ever
    assert isinstance(load_keyring(uav), SharedKey)
    monkeypatch.setenv(keys.ENV_VAR, f"@{fleet}")
    assert isinstance(load_keyring(None), FleetKeys)
    with pytest.raises(KeyError_, match="not a fleet secret"):
        keys.write_uav_key(uav, "uav8", tmp_path / "uav8.key")
    (tmp_path / "broken").write_text(keys.FLEET_HEADER + "\nzz\n")
    with pytest.raises(KeyError_, match="not a hex key"):
        load_keyring(tmp_path / "broken")


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=200) | st.text(max_size=200).map(lambda t: (keys.FLEET_HEADER + "\n" + t).encode()))
def test_any_key_file_loads_or_says_why(tmp_path_factory, data):
    p = tmp_path_factory.mktemp("k") / "key"
    p.write_bytes(data)
    try:
        ring = load_keyring(p)
    except KeyError_:
        return
    assert ring.key_for("x") and len(ring.key_for("x")) >= 16


def _keygen(*args, cwd):
    return subprocess.run([UAVEDGE, "keygen", *args], capture_output=True, text=True, timeout=60, cwd=cwd)


def test_keygen_cli_fleet_and_uav(tmp_path):
    r = _keygen("--fleet", "fleet.key", cwd=tmp_path)
    assert r.returncode == 0 and "fleet secret" in r.stdout, r.stderr
    r = _keygen("--uav", "uav1", "--from", "fleet.key", "uav1.key", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert load_key(tmp_path / "uav1.key") == load_keyring(tmp_path / "fleet.key").key_for("uav1")
    assert _keygen("plain.key", cwd=tmp_path).returncode == 0
    assert isinstance(load_keyring(tmp_path / "plain.key"), SharedKey)
    for args, flag in (
        (["--uav", "uav1", "x.key"], "--from"),
        (["--from", "fleet.key", "x.key"], "--uav"),
        (["--fleet", "--uav", "u", "--from", "fleet.key", "x.key"], "--fleet"),
        (["--uav", "u" * 65, "--from", "fleet.key", "x.key"], "--uav"),
        (["--uav", "é" * 33, "--from", "fleet.key", "x.key"], "--uav"),  # 66 bytes of UTF-8
        (["--uav", "u", "--from", "plain.key", "x.key"], "--from"),
        (["--uav", "u", "--from", "missing.key", "x.key"], "--from"),
    ):
        with pytest.MonkeyPatch.context() as mp:  # in this process: the refusals need no installed entry point
            mp.chdir(tmp_path)
            r = CliRunner().invoke(app, ["keygen", *args])
        assert r.exit_code == 2 and flag in r.stderr, (args, r.stderr)
    assert _keygen("--fleet", "fleet.key", cwd=tmp_path).returncode == 1  # exists: --force to replace
