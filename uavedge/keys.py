"""The shared key that authenticates every datagram (HMAC-SHA256, see :mod:`uavedge.wire`).

A key file holds 32 random bytes as 64 hex characters (one line). The key comes from
``--key-file`` or from the ``UAVEDGE_KEY`` environment variable (hex, or ``@path`` to a file).
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path

KEY_BYTES = 32
ENV_VAR = "UAVEDGE_KEY"
HOWTO = "make one with `uavedge keygen PATH` and pass it with --key-file PATH (or set UAVEDGE_KEY)"


class KeyError_(ValueError):
    """The key is missing or unreadable; the message says how to make one."""


def write_key(path: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
    """Write a fresh random key to ``path`` with mode 0600 (created that way, never world-readable)."""
    p = Path(path)
    if p.exists() and not overwrite:
        raise FileExistsError(f"{p} exists; pass --force to replace it")
    p.parent.mkdir(parents=True, exist_ok=True)
    flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC
    fd = os.open(p, flags, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(secrets.token_hex(KEY_BYTES) + "\n")
    os.chmod(p, 0o600)
    return p


def _parse(text: str, where: str) -> bytes:
    text = text.strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise KeyError_(f"{where}: not a hex key; {HOWTO}") from None
    if len(key) < 16:
        raise KeyError_(f"{where}: key has {len(key)} bytes, need at least 16; {HOWTO}")
    return key


def load_key(key_file: str | os.PathLike[str] | None) -> bytes:
    """The key from ``key_file``, else from ``$UAVEDGE_KEY``; raises :class:`KeyError_` if neither."""
    if key_file:
        p = Path(key_file)
        try:
            text = p.read_bytes().decode("ascii")
        except OSError as exc:
            raise KeyError_(f"cannot read key file {p}: {exc.strerror}; {HOWTO}") from None
        except UnicodeDecodeError:
            raise KeyError_(f"{p}: not a hex key (not text); {HOWTO}") from None
        return _parse(text, str(p))
    env = os.environ.get(ENV_VAR)
    if env:
        if env.startswith("@"):
            return load_key(env[1:])
        return _parse(env, f"${ENV_VAR}")
    raise KeyError_(f"no key given; {HOWTO}")
