"""The wire protocol, defined once: authenticated msgpack datagrams over UDP.

Datagram layout (bytes)::

    b"UE" | version (1 byte) | msgpack [type, uav_id, epoch, seq, ts, body] | tag (16 bytes)

* ``tag`` = HMAC-SHA256(key, everything before the tag), truncated to 128 bits (MAVLink 2 signing truncates
  to 48 bits; 128 keeps forgery out of reach for any link lifetime).
* ``epoch`` names one incarnation of the sender (a service restart picks a new one); ``seq`` counts the
  sender's datagrams within it. Receivers keep a sliding anti-replay window per (uav_id, epoch), as IPsec
  does (RFC 4303 3.4.3), so a replayed or far-too-old datagram is rejected while a restarted peer, with a
  fresh epoch, is not mistaken for a replay. Commands also echo the UAV epoch they answer, so commands
  recorded in an earlier flight can never be replayed into a later one.
* Commands carry their own per-session counter ``cmd_seq`` (1, 2, 3 ...), so the UAV's count k of dropped
  commands (Eq. 8-9) is not disturbed by the other message types sharing ``seq``.
* ``ts`` is the sender's clock (seconds). No timestamp freshness is enforced at this layer, since clocks
  are not assumed synchronised; freshness of commands is judged from their echoed state capture time.

Nothing received is executed or unpickled: msgpack decodes to plain data, then each type's schema is
checked field by field before anything uses it.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import os
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

from uavedge.arrays import ArrayLike
from uavedge.params import NU, NX

MAGIC = b"UE"
VERSION = 2  # 2: the compact state and plan (float32 and int16 bins)
TAG_BYTES = 16
HEADER_BYTES = len(MAGIC) + 1
MAX_DATAGRAM = 8192
REPLAY_WINDOW = 1024  # sequence numbers remembered per (uav_id, epoch)
EPOCHS_PER_PEER = 4  # older incarnations' windows kept (late datagrams of a restarted peer)
MAX_UAV_ID_LEN = 64

# Message types and the direction each travels.
HELLO, WELCOME, STATE, COMMAND, TIME_SYNC, BYE = "hello", "welcome", "state", "command", "time_sync", "bye"
UAV_TO_EDGE = frozenset({HELLO, STATE, TIME_SYNC, BYE})
EDGE_TO_UAV = frozenset({WELCOME, COMMAND, TIME_SYNC, BYE})
TYPES = UAV_TO_EDGE | EDGE_TO_UAV

# Solver status carried by commands.
STATUS_OK, STATUS_OVERRUN, STATUS_FAILED = "ok", "overrun", "failed"
STATUSES = (STATUS_OK, STATUS_OVERRUN, STATUS_FAILED)

# Counter names: every reject reason maps to the stats counter it increments.
REJECT_REASONS = ("malformed", "oversized", "auth", "replay", "version", "type")


class Rejected(Exception):
    """A datagram was dropped; ``reason`` is one of :data:`REJECT_REASONS`."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True)
class Message:
    type: str
    uav_id: str
    epoch: int
    seq: int
    ts: float
    body: dict[str, Any] = field(default_factory=dict)


# --------------------------------------------------------------------------------------------------
# Schemas: field -> checker. A checker returns the cleaned value or raises ValueError.
# --------------------------------------------------------------------------------------------------


def _num(v: Any) -> float:
    if type(v) is float and v - v == 0.0:  # the common case, fast: a finite float (inf - inf and nan are nan)
        return v
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError("not a number")
    f = float(v)
    if not math.isfinite(f):
        raise ValueError("not finite")
    return f


def _int(v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < 0 or v >= 2**64:
        raise ValueError("not a u64")
    return v


def _vec(n: int) -> Callable[[Any], list[float]]:
    def check(v: Any) -> list[float]:
        if not isinstance(v, (list, tuple)) or len(v) != n:
            raise ValueError(f"not a list of {n} numbers")
        return [_num(x) for x in v]

    return check


# Compact encodings (msgpack ``bin``), each defined once here, with its error bound.
# The plan: per input row [T, phi_ref, theta_ref] as little-endian int16, q = round((v - offset) / step):
#   T in [0, 40] m/s^2 (2 g beyond the thrust limit), step 40/65534: error <= 3.1e-4 m/s^2
#   angles in [-pi/2, pi/2] rad, step pi/65534: error <= 2.4e-5 rad (0.0014 deg)
PLAN_OFFSET = np.array([20.0, 0.0, 0.0])
PLAN_STEP = np.array([40.0 / 65534, math.pi / 65534, math.pi / 65534])
MAX_PLAN_ROWS = 200
# The state x: little-endian float32, relative error <= 6e-8 (0.6 mm at 10 km, 1e-7 rad).


def pack_plan(rows: ArrayLike) -> bytes:
    """The plan (K x 3 inputs) as the command's ``plan`` bin; values beyond the ranges are clipped to them."""
    q = np.rint((np.asarray(rows, dtype=float).reshape(-1, NU) - PLAN_OFFSET) / PLAN_STEP)
    return bytes(np.clip(q, -32767, 32767).astype("<i2").tobytes())


def pack_state(x: ArrayLike) -> bytes:
    """A state x (NX numbers) as the state's ``x`` bin (float32)."""
    return np.asarray(x, dtype="<f4").reshape(NX).tobytes()


def _plan(v: Any) -> list[list[float]]:
    if not isinstance(v, bytes) or len(v) % (2 * NU) or len(v) > 2 * NU * MAX_PLAN_ROWS:
        raise ValueError(f"plan must be a bin of at most {MAX_PLAN_ROWS} rows of {NU} int16")
    q = np.frombuffer(v, dtype="<i2").reshape(-1, NU)
    out: list[list[float]] = (q * PLAN_STEP + PLAN_OFFSET).tolist()
    return out


def _state_vec(v: Any) -> list[float]:
    if not isinstance(v, bytes) or len(v) != 4 * NX:
        raise ValueError(f"x must be a bin of {NX} float32")
    x = np.frombuffer(v, dtype="<f4").astype(float)
    if not np.all(np.isfinite(x)):
        raise ValueError("not finite")
    out: list[float] = x.tolist()
    return out


def _status(v: Any) -> str:
    if not isinstance(v, str) or v not in STATUSES:
        raise ValueError(f"status must be one of {STATUSES}")
    return v


def _mission(v: Any) -> dict[str, Any]:
    if not isinstance(v, dict):
        raise ValueError("mission must be a map")
    return v  # validated by uavedge.missions.from_spec where it is used


def _str(v: Any) -> str:
    if not isinstance(v, str) or len(v) > 64:
        raise ValueError("not a short string")
    return v


# (required, optional) field checkers per type
SCHEMAS: dict[str, tuple[dict[str, Any], dict[str, Any]]] = {
    HELLO: ({"mission": _mission}, {"rate_hz": _num}),
    WELCOME: ({"echo": _int}, {"rate_hz": _num, "solver": _str}),
    # offset: the UAV's time-sync estimate (edge clock - UAV clock), so the edge can map t_capture into its
    # own clock for the uplink delay l_u (Eq. 3); absent until the first time-sync sample.
    STATE: ({"x": _state_vec, "t_capture": _num, "t_mission": _num}, {"offset": _num}),
    COMMAND: (
        {
            "u": _vec(NU),
            "cmd_seq": _int,
            "t_gen": _num,
            "state_seq": _int,
            "t_capture": _num,
            "echo": _int,
            "solve_ms": _num,
            "status": _status,
        },
        {"plan": _plan, "t_mission": _num},
    ),
    TIME_SYNC: ({"t1": _num}, {"t2": _num, "t3": _num}),
    BYE: ({}, {}),
}


def _check_body(mtype: str, body: Any) -> dict[str, Any]:
    if not isinstance(body, dict):
        raise Rejected("malformed", f"{mtype}: body is not a map")
    required, optional = SCHEMAS[mtype]
    out: dict[str, Any] = {}
    for name, check in required.items():
        if name not in body:
            raise Rejected("malformed", f"{mtype}: missing field {name!r}")
        try:
            out[name] = check(body[name])
        except ValueError as exc:
            raise Rejected("malformed", f"{mtype}.{name}: {exc}") from None
    for name, check in optional.items():
        if name in body and body[name] is not None:
            try:
                out[name] = check(body[name])
            except ValueError as exc:
                raise Rejected("malformed", f"{mtype}.{name}: {exc}") from None
    return out


def epoch_at(t: float) -> int:
    """A fresh sender incarnation started at time ``t`` (seconds): its milliseconds in the high bits,
    randomness in the low 16. Growing across restarts of one host (so a session layer may prefer the newest),
    unique with overwhelming probability across hosts. The sans-IO cores call it with their ``now``."""
    return (max(0, int(t * 1000)) << 16 | int.from_bytes(os.urandom(2), "big")) & (2**64 - 1)


def new_epoch() -> int:
    """:func:`epoch_at` the wall clock's now (for tools that have no clock of their own, e.g. a probe)."""
    return epoch_at(time.time())


class Sealer:
    """Builds authenticated datagrams for one sender incarnation (sans-IO: the caller passes ``ts``)."""

    def __init__(self, key: bytes, uav_id: str, epoch: int | None = None) -> None:
        if not key:
            raise ValueError("a key is required")
        self._key = key
        self.uav_id = uav_id
        self.epoch = new_epoch() if epoch is None else epoch
        self.seq = 0

    def seal(self, mtype: str, body: dict[str, Any], ts: float, *, uav_id: str | None = None) -> bytes:
        """One datagram. The edge passes ``uav_id`` per session; a UAV's sealer has its own."""
        if mtype not in TYPES:
            raise ValueError(f"unknown message type {mtype!r}")
        self.seq += 1
        payload = msgpack.packb(
            [mtype, uav_id or self.uav_id, self.epoch, self.seq, float(ts), body], use_bin_type=True
        )
        head = MAGIC + bytes([VERSION]) + bytes(payload)
        data = head + hmac.new(self._key, head, hashlib.sha256).digest()[:TAG_BYTES]
        if len(data) > MAX_DATAGRAM:
            raise ValueError(f"{mtype} datagram of {len(data)} bytes exceeds {MAX_DATAGRAM}")
        return data


class _ReplayWindow:
    """Sliding anti-replay window over sequence numbers (RFC 4303 style bitmap)."""

    __slots__ = ("bits", "top")

    def __init__(self) -> None:
        self.top = 0
        self.bits = 0  # bit i set <=> seq (top - i) seen

    def check(self, seq: int) -> bool:
        if seq > self.top:
            return True
        off = self.top - seq
        return off < REPLAY_WINDOW and not (self.bits >> off) & 1

    def commit(self, seq: int) -> None:
        if seq > self.top:
            shift = seq - self.top
            self.bits = ((self.bits << shift) | 1) & ((1 << REPLAY_WINDOW) - 1) if shift < REPLAY_WINDOW else 1
            self.top = seq
        else:
            self.bits |= 1 << (self.top - seq)


class Opener:
    """Verifies and decodes datagrams for one receiver (sans-IO).

    ``accept`` is the set of types this receiver takes (:data:`UAV_TO_EDGE` on the edge, :data:`EDGE_TO_UAV`
    on a UAV). :meth:`open` returns a :class:`Message` or raises :class:`Rejected`; the sequence number is
    committed to the replay window only after the whole datagram has been validated.
    """

    def __init__(self, key: bytes, accept: frozenset[str]) -> None:
        if not key:
            raise ValueError("a key is required")
        self._key = key
        self._accept = accept
        self._windows: dict[str, OrderedDict[int, _ReplayWindow]] = {}

    def open(self, data: bytes) -> Message:
        if len(data) > MAX_DATAGRAM:
            raise Rejected("oversized", f"{len(data)} bytes")
        if len(data) < HEADER_BYTES + TAG_BYTES + 1 or data[:2] != MAGIC:
            raise Rejected("malformed", "not a uavedge datagram")
        if data[2] != VERSION:
            raise Rejected("version", f"version {data[2]}, this build speaks {VERSION}")
        head, tag = data[:-TAG_BYTES], data[-TAG_BYTES:]
        if not hmac.compare_digest(hmac.new(self._key, head, hashlib.sha256).digest()[:TAG_BYTES], tag):
            raise Rejected("auth", "bad tag")
        try:
            obj = msgpack.unpackb(head[HEADER_BYTES:], raw=False, strict_map_key=True)
        except Exception as exc:  # msgpack raises several types on garbage; all mean malformed
            raise Rejected("malformed", f"msgpack: {type(exc).__name__}") from None
        if not isinstance(obj, list) or len(obj) != 6:
            raise Rejected("malformed", "header is not a 6-element array")
        mtype, uav_id, epoch, seq, ts, body = obj
        if not isinstance(mtype, str) or mtype not in self._accept:
            raise Rejected("type", f"type {mtype!r} not accepted here")
        if not isinstance(uav_id, str) or not 0 < len(uav_id) <= MAX_UAV_ID_LEN:
            raise Rejected("malformed", "uav_id")
        try:
            epoch, seq, ts = _int(epoch), _int(seq), _num(ts)
        except ValueError as exc:
            raise Rejected("malformed", f"header: {exc}") from None
        clean = _check_body(mtype, body)
        window = self._window(uav_id, epoch)
        if window is None:
            raise Rejected("replay", f"{uav_id} epoch {epoch} is older than its newest")
        if not window.check(seq):
            raise Rejected("replay", f"{uav_id} epoch {epoch} seq {seq}")
        self._commit(uav_id, epoch, window, seq)
        return Message(mtype, uav_id, epoch, seq, ts, clean)

    def _window(self, uav_id: str, epoch: int) -> _ReplayWindow | None:
        """The window of (uav_id, epoch), or ``None`` if that epoch may not be opened.

        A never-seen epoch is accepted only if it is newer than every epoch seen from that peer (epochs grow
        across restarts, see :func:`new_epoch`); so an evicted or recorded old incarnation cannot be replayed.
        """
        per_peer = self._windows.setdefault(uav_id, OrderedDict())
        w = per_peer.get(epoch)
        if w is not None:
            return w
        if per_peer and epoch < max(per_peer):
            return None
        return _ReplayWindow()

    def _commit(self, uav_id: str, epoch: int, window: _ReplayWindow, seq: int) -> None:
        per_peer = self._windows[uav_id]
        if epoch not in per_peer:
            per_peer[epoch] = window
            while len(per_peer) > EPOCHS_PER_PEER:
                per_peer.popitem(last=False)
        window.commit(seq)
