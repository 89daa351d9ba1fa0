"""HOST:PORT parsing shared by every CLI flag that takes an address."""

from __future__ import annotations


def parse_hostport(text: str, *, field: str = "address") -> tuple[str, int]:
    """``"127.0.0.1:9000"`` -> ``("127.0.0.1", 9000)``; ``"[::1]:9000"`` for IPv6.

    Raises ``ValueError`` naming ``field`` on anything else.
    """
    host, sep, port_s = text.rpartition(":")
    if not sep or not host:
        raise ValueError(f"{field}: expected HOST:PORT, got {text!r}")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    try:
        port = int(port_s)
    except ValueError:
        raise ValueError(f"{field}: port must be an integer, got {port_s!r}") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"{field}: port {port} out of range 0-65535")
    return host, port


def hostport_flag(value: str | None, flag: str) -> tuple[str, int] | None:
    """A HOST:PORT command-line flag (None stays None); a bad value is a usage error naming ``flag``."""
    import typer

    if value is None:
        return None
    try:
        return parse_hostport(value, field=flag)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint=flag) from None
