"""The keys that authenticate every datagram (HMAC-SHA256, see :mod:`uavedge.wire`).

Two kinds of key file, both text, both written with mode 0600 by ``uavedge keygen``:

* **A shared key** (``uavedge keygen PATH``): 32 random bytes as 64 hex characters on one line. Every UAV and
  the edge hold the same key, so any holder can speak for any uav_id. A UAV's *derived* key (below) is a file
  of this same form.
* **A fleet secret** (``uavedge keygen --fleet PATH``): the line ``uavedge fleet secret v1``, then 32 random
  bytes as 64 hex characters. Only the edge (and its healthcheck) holds it. Each UAV holds its own key,
  derived from the fleet secret and its uav_id (``uavedge keygen --from FLEET --uav ID PATH``):

      key(uav_id) = HKDF-SHA256(ikm = fleet secret, salt = "", info = b"uavedge uav key" + uav_id, L = 32)

  (RFC 5869). The edge derives the key of the uav_id each datagram's header claims and checks the tag with it
  before it decodes anything else, so a UAV's key authenticates only its own uav_id: a datagram sealed with
  UAV A's key that claims to be UAV B fails the tag check (``rejected_auth``), and only the keys of ids that
  authenticated are cached. The edge seals what it sends a UAV with that UAV's key.

The key comes from ``--key-file`` or from the ``UAVEDGE_KEY`` environment variable (hex of a shared key, or
``@path`` to either kind of file). :func:`load_keyring` reads either kind; :func:`load_key` a shared key only
(what a UAV uses).
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
from collections import OrderedDict
from pathlib import Path

KEY_BYTES = 32
MIN_KEY_BYTES = 16
ENV_VAR = "UAVEDGE_KEY"
FLEET_HEADER = "uavedge fleet secret v1"
UAV_KEY_INFO = b"uavedge uav key"
DERIVED_CACHE = 4096  # derived keys the edge keeps (least recently used beyond that are derived again)
HOWTO = "make one with `uavedge keygen PATH` and pass it with --key-file PATH (or set UAVEDGE_KEY)"


class KeyError_(ValueError):
    """The key is missing or unreadable; the message says how to make one."""


# --------------------------------------------------------------------------------------------------
# HKDF (RFC 5869) over HMAC-SHA256
# --------------------------------------------------------------------------------------------------
def hkdf_extract(salt: bytes, ikm: bytes) -> bytes:
    """RFC 5869 2.2: PRK = HMAC-Hash(salt, IKM); an empty salt is HashLen zeros."""
    return hmac.new(salt or bytes(hashlib.sha256().digest_size), ikm, hashlib.sha256).digest()


def hkdf_expand(prk: bytes, info: bytes, length: int = KEY_BYTES) -> bytes:
    """RFC 5869 2.3: T(i) = HMAC-Hash(PRK, T(i-1) | info | i), the first ``length`` bytes of T(1) | T(2) ..."""
    size = hashlib.sha256().digest_size
    if not 0 < length <= 255 * size:
        raise ValueError(f"HKDF length must be 1 to {255 * size} bytes")
    out, t = b"", b""
    for i in range(1, -(-length // size) + 1):
        t = hmac.new(prk, t + info + bytes([i]), hashlib.sha256).digest()
        out += t
    return out[:length]


def hkdf_sha256(ikm: bytes, *, salt: bytes = b"", info: bytes = b"", length: int = KEY_BYTES) -> bytes:
    """HKDF-SHA256 (RFC 5869): extract, then expand."""
    return hkdf_expand(hkdf_extract(salt, ikm), info, length)


def uav_key_info(uav_id: str) -> bytes:
    return UAV_KEY_INFO + uav_id.encode("utf-8")


def derive_uav_key(fleet_secret: bytes, uav_id: str) -> bytes:
    """The key of ``uav_id`` under ``fleet_secret`` (32 bytes)."""
    if not uav_id:
        raise ValueError("a uav_id is required")
    return hkdf_sha256(fleet_secret, info=uav_key_info(uav_id))


# --------------------------------------------------------------------------------------------------
# Keyrings: which key authenticates a datagram of a given uav_id
# --------------------------------------------------------------------------------------------------
class SharedKey:
    """One key for every uav_id (the shared-key mode)."""

    fleet = False

    def __init__(self, key: bytes) -> None:
        if not key:
            raise ValueError("a key is required")
        self.key = key

    def key_for(self, uav_id: str) -> bytes:
        return self.key

    def authenticated(self, uav_id: str, key: bytes) -> None:
        """A datagram of ``uav_id`` passed its tag check (nothing to remember with one key)."""


class FleetKeys:
    """Per-UAV keys derived from a fleet secret. HKDF's extract step is done once; a derivation is one HMAC.

    The derived keys of ids that *authenticated* are cached (at most ``cache`` of them, least recently used
    dropped first): :meth:`key_for` derives a key it does not hold without keeping it, and the receiver calls
    :meth:`authenticated` once a datagram's tag proved it right. So datagrams that claim random ids, however
    many, cost a derivation each and never push the fleet's keys out of the cache."""

    fleet = True

    def __init__(self, secret: bytes, cache: int = DERIVED_CACHE) -> None:
        if len(secret) < MIN_KEY_BYTES:
            raise ValueError(f"a fleet secret needs at least {MIN_KEY_BYTES} bytes")
        self._prk = hkdf_extract(b"", secret)
        self._cache: OrderedDict[str, bytes] = OrderedDict()
        self._cap = max(1, cache)
        self.derived = 0  # derivations done (cache misses)

    def key_for(self, uav_id: str) -> bytes:
        """``uav_id``'s key: from the cache, or derived (and not kept: see :meth:`authenticated`)."""
        key = self._cache.get(uav_id)
        if key is not None:
            return key
        self.derived += 1
        return hkdf_expand(self._prk, uav_key_info(uav_id), KEY_BYTES)

    def authenticated(self, uav_id: str, key: bytes) -> None:
        """A datagram of ``uav_id`` passed its tag check under ``key``: keep the key (the most recently used)."""
        if uav_id in self._cache:
            self._cache.move_to_end(uav_id)
            return
        self._cache[uav_id] = key
        if len(self._cache) > self._cap:
            self._cache.popitem(last=False)

    def __len__(self) -> int:
        return len(self._cache)


Keyring = SharedKey | FleetKeys


def as_keyring(key: bytes | Keyring) -> Keyring:
    """A keyring for ``key``: raw bytes are a shared key."""
    return SharedKey(key) if isinstance(key, bytes | bytearray) else key


# --------------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------------
def _write_private(path: str | os.PathLike[str], text: str, overwrite: bool) -> Path:
    p = Path(path)
    if p.exists() and not overwrite:
        raise FileExistsError(f"{p} exists; pass --force to replace it")
    p.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.chmod(p, 0o600)
    return p


def write_key(path: str | os.PathLike[str], *, overwrite: bool = False, key: bytes | None = None) -> Path:
    """Write a shared key (fresh and random unless ``key`` is given) to ``path`` with mode 0600 (created that
    way, never world-readable)."""
    return _write_private(path, (key if key is not None else secrets.token_bytes(KEY_BYTES)).hex() + "\n", overwrite)


def write_fleet_secret(path: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
    """Write a fresh fleet secret to ``path`` (mode 0600)."""
    return _write_private(path, f"{FLEET_HEADER}\n{secrets.token_hex(KEY_BYTES)}\n", overwrite)


def write_uav_key(
    fleet_file: str | os.PathLike[str], uav_id: str, path: str | os.PathLike[str], *, overwrite: bool = False
) -> Path:
    """Derive ``uav_id``'s key from the fleet secret in ``fleet_file`` and write it to ``path`` as a plain key
    file (mode 0600): the file that UAV flies with."""
    ring = load_keyring(fleet_file)
    if not isinstance(ring, FleetKeys):
        raise KeyError_(f"{fleet_file}: a shared key, not a fleet secret (make one with `uavedge keygen --fleet PATH`)")
    return write_key(path, overwrite=overwrite, key=ring.key_for(uav_id))


def _hex_key(text: str, where: str) -> bytes:
    text = text.strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise KeyError_(f"{where}: not a hex key; {HOWTO}") from None
    if len(key) < MIN_KEY_BYTES:
        raise KeyError_(f"{where}: key has {len(key)} bytes, need at least {MIN_KEY_BYTES}; {HOWTO}")
    return key


def _parse(text: str, where: str) -> Keyring:
    lines = text.strip().splitlines()
    if lines and lines[0].strip() == FLEET_HEADER:
        if len(lines) != 2:
            raise KeyError_(f"{where}: a fleet secret is the line {FLEET_HEADER!r} and one line of hex")
        return FleetKeys(_hex_key(lines[1], where))
    return SharedKey(_hex_key(text, where))


def _read(key_file: str | os.PathLike[str]) -> tuple[str, str]:
    p = Path(key_file)
    try:
        return p.read_bytes().decode("ascii"), str(p)
    except OSError as exc:
        raise KeyError_(f"cannot read key file {p}: {exc.strerror}; {HOWTO}") from None
    except UnicodeDecodeError:
        raise KeyError_(f"{p}: not a hex key (not text); {HOWTO}") from None


def load_keyring(key_file: str | os.PathLike[str] | None) -> Keyring:
    """A shared key or a fleet secret, from ``key_file`` or else ``$UAVEDGE_KEY``; raises :class:`KeyError_`."""
    if key_file:
        return _parse(*_read(key_file))
    env = os.environ.get(ENV_VAR)
    if env:
        if env.startswith("@"):
            return load_keyring(env[1:])
        return _parse(env, f"${ENV_VAR}")
    raise KeyError_(f"no key given; {HOWTO}")


def load_key(key_file: str | os.PathLike[str] | None) -> bytes:
    """A shared (or a UAV's derived) key from ``key_file``, else from ``$UAVEDGE_KEY``; raises :class:`KeyError_`
    if neither, or if it is a fleet secret (which only the edge holds)."""
    ring = load_keyring(key_file)
    if isinstance(ring, FleetKeys):
        raise KeyError_(
            f"{key_file or '$' + ENV_VAR}: a fleet secret, which only the edge holds; give this UAV its own key: "
            "`uavedge keygen --from FLEET_FILE --uav ID PATH`"
        )
    return ring.key


__all__ = [
    "DERIVED_CACHE",
    "ENV_VAR",
    "FLEET_HEADER",
    "KEY_BYTES",
    "FleetKeys",
    "KeyError_",
    "Keyring",
    "SharedKey",
    "as_keyring",
    "derive_uav_key",
    "hkdf_sha256",
    "load_key",
    "load_keyring",
    "write_fleet_secret",
    "write_key",
    "write_uav_key",
]
