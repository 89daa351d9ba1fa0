"""The modem KPI feed: what a 5G modem poller (or the netem relay / sidecar) sends to the UAV agent.

One UDP datagram per report, UTF-8 JSON text, for example::

    {"sinr_db": 12.5, "t": 1765590000.25, "source": "relay"}

Real modems are polled about 4 times a second and sometimes report nothing, so ``sinr_db``
may be missing, ``null``, ``"-"``, non-numeric or beyond a float (``1e999``, 400 digits); :func:`decode`
turns all of those into ``None``. Whatever arrives from the network, it raises only ``ValueError`` (a
datagram that is not a feed report: not JSON, nested too deeply, not an object, too large).
"""

from __future__ import annotations

import json
import math

FEED_PERIOD_S = 0.25  # about 4 reports per second, as a modem poller
MAX_FEED_BYTES = 2048


def encode(sinr_db: float | None, t: float, source: str = "relay") -> bytes:
    """One feed datagram. ``sinr_db=None`` reports "no value" as real modems sometimes do."""
    return json.dumps({"sinr_db": sinr_db, "t": t, "source": source}).encode()


def decode(datagram: bytes) -> float | None:
    """SINR in dB from one feed datagram, or ``None`` if it carries no usable value.

    Raises ``ValueError`` only when the datagram is not a feed report at all (not JSON, not an
    object, too large); the caller counts that as malformed and goes on.
    """
    if len(datagram) > MAX_FEED_BYTES:
        raise ValueError("feed datagram too large")
    try:
        obj = json.loads(datagram.decode("utf-8"))
    except ValueError as exc:  # UnicodeDecodeError, JSONDecodeError, an integer beyond int's 4300 digits
        raise ValueError(f"feed datagram is not JSON: {exc}") from None
    except RecursionError:  # "[[[[..." nested deeper than the interpreter's stack
        raise ValueError("feed datagram is not JSON: nested too deeply") from None
    if not isinstance(obj, dict):
        raise ValueError("feed datagram is not a JSON object")
    value = obj.get("sinr_db")
    if isinstance(value, bool) or value is None:
        return None
    try:
        value = float(value)
    except (TypeError, ValueError, OverflowError):  # OverflowError: an integer too large for a float
        return None
    return value if math.isfinite(value) else None
