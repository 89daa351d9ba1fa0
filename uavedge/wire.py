"""The wire protocol, defined once: authenticated msgpack datagrams over UDP.

Datagram layout (bytes)::

    b"UE" | version (1 byte, 3) | n (1 byte) | uav_id (n bytes, UTF-8) | msgpack [type, epoch, seq, ts, body] | tag (16)

* ``tag`` = HMAC-SHA256(key, everything before the tag), truncated to 128 bits (MAVLink 2 signing truncates
  to 48 bits; 128 keeps forgery out of reach for any link lifetime). ``key`` is the shared key, or, with a
  fleet secret (:mod:`uavedge.keys`), the key derived for the datagram's uav_id (in both directions), so a
  UAV's key speaks for its own uav_id only.
* The uav_id sits at a fixed offset, length-prefixed (1 to :data:`MAX_UAV_ID_LEN` bytes), so a receiver finds
  the key and checks the tag before msgpack sees a byte: a forged datagram costs one key derivation and one
  HMAC, whatever it claims and whatever its payload, and leaves nothing behind (the edge's cache of derived
  keys holds only ids that authenticated). The edge's steering program (:mod:`edge_service.steering`) reads
  the uav_id at the same offset. Versions 1 and 2 (the uav_id inside the msgpack array) are refused as
  ``version``.
* ``epoch`` names one incarnation of the sender (a service restart picks a new one); ``seq`` counts the
  sender's datagrams within it. Receivers keep a sliding anti-replay window per (uav_id, epoch), as IPsec
  does (RFC 4303 3.4.3), so a replayed or far-too-old datagram is rejected while a restarted peer, with a
  fresh epoch, is not mistaken for a replay. Commands also echo the UAV epoch they answer, so commands
  recorded in an earlier flight can never be replayed into a later one. That state is bounded however many
  uav_ids a receiver hears (:class:`ReplayState`), and forgetting an id never makes its old datagrams valid.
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
import struct
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

from uavedge.arrays import ArrayLike
from uavedge.keys import Keyring, as_keyring
from uavedge.params import D_ACCEL_MAX, D_ATTITUDE_MAX, ND, NU, NX

MAGIC = b"UE"
VERSION = 3  # 2: the compact state and plan (float32 and int16 bins); 3: the uav_id in the header, before msgpack
TAG_BYTES = 16
ID_LEN_OFFSET = len(MAGIC) + 1  # the uav_id's length byte ...
ID_OFFSET = ID_LEN_OFFSET + 1  # ... and its first byte
MAX_DATAGRAM = 8192
REPLAY_WINDOW = 1024  # sequence numbers remembered per (uav_id, epoch)
EPOCHS_PER_PEER = 4  # older incarnations' windows kept (late datagrams of a restarted peer)
MAX_PEERS = 4096  # uav_ids with windows (the most recently heard); see ReplayState
MAX_TOMBSTONES = 65536  # uav_ids beyond those with their newest epoch and sequence number
FLOOR_BUCKETS = 65536  # epoch floors for the uav_ids forgotten beyond those
MAX_UAV_ID_LEN = 64  # bytes of UTF-8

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
# The state x and the input it was flown with, u: little-endian float32, relative error <= 6e-8 (0.6 mm at 10 km,
# 1e-7 rad).
# The disturbance d (the command's, offset-free tracking): ND little-endian float32, each within its bound.
D_BOUNDS = np.array([D_ACCEL_MAX] * 3 + [D_ATTITUDE_MAX] * 2)


def pack_plan(rows: ArrayLike) -> bytes:
    """The plan (K x 3 inputs) as the command's ``plan`` bin; values beyond the ranges are clipped to them."""
    q = np.rint((np.asarray(rows, dtype=float).reshape(-1, NU) - PLAN_OFFSET) / PLAN_STEP)
    return bytes(np.clip(q, -32767, 32767).astype("<i2").tobytes())


def pack_state(x: ArrayLike) -> bytes:
    """A state x (NX numbers) as the state's ``x`` bin (float32)."""
    return np.asarray(x, dtype="<f4").reshape(NX).tobytes()


def pack_input(u: ArrayLike) -> bytes:
    """An input u (NU numbers) as the state's ``u`` bin (float32)."""
    return np.asarray(u, dtype="<f4").reshape(NU).tobytes()


def pack_disturbance(d: ArrayLike) -> bytes:
    """The disturbance estimate d (ND numbers) as the command's ``d`` bin (float32)."""
    return np.asarray(d, dtype="<f4").reshape(ND).tobytes()


_D_LIMITS = tuple((D_BOUNDS * (1 + 1e-6)).tolist())
_unpack_d = struct.Struct(f"<{ND}f").unpack


def _disturbance(v: Any) -> list[float]:
    if not isinstance(v, bytes) or len(v) != 4 * ND:
        raise ValueError(f"d must be a bin of {ND} float32")
    out = list(_unpack_d(v))
    if not all(abs(x) <= lim for x, lim in zip(out, _D_LIMITS, strict=True)):  # NaN fails too
        raise ValueError("beyond its bounds")
    return out


def _plan(v: Any) -> list[list[float]]:
    if not isinstance(v, bytes) or len(v) % (2 * NU) or len(v) > 2 * NU * MAX_PLAN_ROWS:
        raise ValueError(f"plan must be a bin of at most {MAX_PLAN_ROWS} rows of {NU} int16")
    q = np.frombuffer(v, dtype="<i2").reshape(-1, NU)
    out: list[list[float]] = (q * PLAN_STEP + PLAN_OFFSET).tolist()
    return out


def _floats(n: int, name: str) -> Callable[[Any], list[float]]:
    unpack = struct.Struct(f"<{n}f").unpack  # float32 to Python floats, exactly as numpy's astype(float)

    def check(v: Any) -> list[float]:
        if not isinstance(v, bytes) or len(v) != 4 * n:
            raise ValueError(f"{name} must be a bin of {n} float32")
        out = list(unpack(v))
        if not all(map(math.isfinite, out)):
            raise ValueError("not finite")
        return out

    return check


_state_vec = _floats(NX, "x")
_input_vec = _floats(NU, "u")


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
    # horizon_s: the seconds of plan a command carries (the MPC's horizon N x its step), so the UAV can refuse a
    # plan margin the plans cannot cover before it flies; an edge that does not say it is not checked.
    WELCOME: ({"echo": _int}, {"rate_hz": _num, "solver": _str, "horizon_s": _num}),
    # offset: the UAV's time-sync estimate (edge clock - UAV clock), so the edge can map t_capture into its
    # own clock for the uplink delay l_u (Eq. 3); absent until the first time-sync sample.
    # u: the input the vehicle held up to the capture (whoever gave it), for the edge's disturbance observer.
    STATE: ({"x": _state_vec, "t_capture": _num, "t_mission": _num}, {"offset": _num, "u": _input_vec}),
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
        # d: the disturbance the edge estimated and its plan assumes (offset-free tracking; absent when off)
        {"plan": _plan, "t_mission": _num, "d": _disturbance},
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


def uav_id_problem(uav_id: str) -> str | None:
    """Why ``uav_id`` cannot travel in a datagram's header (None: it can): 1 to :data:`MAX_UAV_ID_LEN` bytes
    of UTF-8. The flags that take an id (``--uav-id``, ``--uav``, ``--allow``) check with this."""
    try:
        n = len(uav_id.encode("utf-8"))
    except UnicodeEncodeError:
        return "must be valid UTF-8"
    return None if 0 < n <= MAX_UAV_ID_LEN else f"must be 1 to {MAX_UAV_ID_LEN} bytes of UTF-8 (has {n})"


def header(uav_id: str) -> bytes:
    """The datagram's header for ``uav_id``: magic, version, the id's length and the id (ValueError if it
    cannot travel)."""
    problem = uav_id_problem(uav_id)
    if problem is not None:
        raise ValueError(f"uav_id {uav_id!r}: {problem}")
    raw = uav_id.encode("utf-8")
    return MAGIC + bytes([VERSION, len(raw)]) + raw


def claimed_uav_id(data: bytes) -> str | None:
    """The uav_id a datagram's header claims (not yet authenticated), or None if it has no valid one (or no
    room for a payload and a tag after it)."""
    found = _claimed(data)
    return found[0] if found is not None else None


def _claimed(data: bytes) -> tuple[str, int] | None:
    """(the claimed uav_id, where the payload starts), or None."""
    if len(data) <= ID_OFFSET or data[:2] != MAGIC or data[2] != VERSION:
        return None
    start = ID_OFFSET + data[ID_LEN_OFFSET]
    if not ID_OFFSET < start <= ID_OFFSET + MAX_UAV_ID_LEN or len(data) < start + 1 + TAG_BYTES:
        return None
    try:
        return data[ID_OFFSET:start].decode("utf-8"), start
    except UnicodeDecodeError:
        return None


def epoch_at(t: float) -> int:
    """A fresh sender incarnation started at time ``t`` (seconds): its milliseconds in the high bits,
    randomness in the low 16. Growing across restarts of one host (so a session layer may prefer the newest),
    unique with overwhelming probability across hosts. The sans-IO cores call it with their ``now``."""
    return (max(0, int(t * 1000)) << 16 | int.from_bytes(os.urandom(2), "big")) & (2**64 - 1)


def new_epoch() -> int:
    """:func:`epoch_at` the wall clock's now (for tools that have no clock of their own, e.g. a probe)."""
    return epoch_at(time.time())


class Sealer:
    """Builds authenticated datagrams for one sender incarnation (sans-IO: the caller passes ``ts``).

    ``key``: the sender's key (bytes), or a keyring (:mod:`uavedge.keys`): the edge seals each datagram with the
    key of the uav_id it goes to (with a fleet secret, that UAV's derived key)."""

    def __init__(self, key: bytes | Keyring, uav_id: str, epoch: int | None = None) -> None:
        self._keys = as_keyring(key)
        self.uav_id = uav_id
        self.epoch = new_epoch() if epoch is None else epoch
        self.seq = 0

    def seal(self, mtype: str, body: dict[str, Any], ts: float, *, uav_id: str | None = None) -> bytes:
        """One datagram. The edge passes ``uav_id`` per session; a UAV's sealer has its own."""
        if mtype not in TYPES:
            raise ValueError(f"unknown message type {mtype!r}")
        who = uav_id or self.uav_id
        prefix = header(who)
        self.seq += 1
        payload = msgpack.packb([mtype, self.epoch, self.seq, float(ts), body], use_bin_type=True)
        head = prefix + bytes(payload)
        data = head + hmac.digest(self._keys.key_for(who), head, "sha256")[:TAG_BYTES]
        if len(data) > MAX_DATAGRAM:
            raise ValueError(f"{mtype} datagram of {len(data)} bytes exceeds {MAX_DATAGRAM}")
        return data


class _ReplayWindow:
    """Sliding anti-replay window over sequence numbers (RFC 4303 style bitmap)."""

    __slots__ = ("bits", "top")

    def __init__(self, top: int = 0, bits: int = 0) -> None:
        self.top = top
        self.bits = bits  # bit i set <=> seq (top - i) seen

    def check(self, seq: int) -> bool:
        if seq > self.top:
            return True
        off = self.top - seq
        return off < REPLAY_WINDOW and not (self.bits >> off) & 1

    def commit(self, seq: int) -> None:
        if seq > self.top:
            shift = seq - self.top
            self.bits = ((self.bits << shift) | 1) & WINDOW_MASK if shift < REPLAY_WINDOW else 1
            self.top = seq
        else:
            self.bits |= 1 << (self.top - seq)


WINDOW_MASK = (1 << REPLAY_WINDOW) - 1


class ReplayState:
    """The anti-replay state of one receiver, per uav_id, in bounded memory.

    Three tiers, each bounded:

    1. **Windows** of the ``max_peers`` most recently heard uav_ids: a window per epoch (the newest
       :data:`EPOCHS_PER_PEER`); a never-seen epoch is accepted only if it is newer than every epoch kept.
    2. **Tombstones** of the next ``max_tombstones`` uav_ids (least recently heard first out of tier 1): the
       newest epoch and its highest sequence number only. A datagram of such an id is accepted only if its epoch
       is newer, or the same epoch with a higher sequence number (a UAV that was merely quiet carries on; what
       was accepted before can never be again: everything at or below the top counts as seen).
    3. **Floors** for the ids that left tier 2 too: ``floor_buckets`` slots indexed by a keyed hash of the uav_id
       (the key is random per receiver, so nobody can aim at a slot), each the newest epoch of any id forgotten
       into it. A forgotten (or never seen) id's datagram is accepted only if its epoch is newer than its slot's
       floor, so no datagram accepted before can be replayed, however long the receiver has run.

    The price of tier 3 is on never-seen ids only: a new uav_id whose epoch (its start time) is older than the
    newest epoch of some id forgotten into the same slot is refused (``replay``) until it restarts. That takes
    ``max_peers + max_tombstones`` (69,632 by default) distinct ids heard since, so it is a concern only for a
    long-running edge with a big churn of ids; the live fleet is never forgotten (each datagram makes an id the
    most recently heard). Memory: ~1 KB per tier-1 id, ~150 B per tombstone, 8 B per floor slot.
    """

    def __init__(
        self, max_peers: int = MAX_PEERS, max_tombstones: int = MAX_TOMBSTONES, floor_buckets: int = FLOOR_BUCKETS
    ) -> None:
        self.max_peers = max(1, max_peers)
        self.max_tombstones = max(0, max_tombstones)
        self._peers: OrderedDict[str, OrderedDict[int, _ReplayWindow]] = OrderedDict()
        self._tombs: OrderedDict[str, tuple[int, int]] = OrderedDict()  # uav_id -> (newest epoch, its top seq)
        self._floors = [-1] * max(1, floor_buckets)
        self._salt = os.urandom(16)
        self.evicted = 0  # ids moved from tier 1 to tier 2
        self.forgotten = 0  # ids moved from tier 2 to tier 3

    def __len__(self) -> int:
        return len(self._peers)

    @property
    def tombstones(self) -> int:
        return len(self._tombs)

    def _slot(self, uav_id: str) -> int:
        h = hashlib.blake2b(uav_id.encode("utf-8", "surrogatepass"), digest_size=8, key=self._salt).digest()
        return int.from_bytes(h, "big") % len(self._floors)

    def window(self, uav_id: str, epoch: int) -> _ReplayWindow | None:
        """The window to check ``(uav_id, epoch)`` against, or None if that epoch may not be opened. Touches
        nothing: :meth:`commit` records the datagram once it is fully validated."""
        per_peer = self._peers.get(uav_id)
        if per_peer is not None:
            w = per_peer.get(epoch)
            if w is not None:
                return w
            return _ReplayWindow() if epoch > max(per_peer) else None
        tomb = self._tombs.get(uav_id)
        if tomb is not None:
            newest, top = tomb
            if epoch > newest:
                return _ReplayWindow()
            return _ReplayWindow(top, WINDOW_MASK) if epoch == newest else None
        return _ReplayWindow() if epoch > self._floors[self._slot(uav_id)] else None

    def commit(self, uav_id: str, epoch: int, window: _ReplayWindow, seq: int) -> None:
        per_peer = self._peers.get(uav_id)
        if per_peer is None:
            self._tombs.pop(uav_id, None)  # back in tier 1 (its window carries the tombstone's top)
            per_peer = self._peers[uav_id] = OrderedDict()
            self._evict()
        else:
            self._peers.move_to_end(uav_id)
        if epoch not in per_peer:
            per_peer[epoch] = window
            if len(per_peer) > EPOCHS_PER_PEER:
                del per_peer[min(per_peer)]
        window.commit(seq)

    def _evict(self) -> None:
        while len(self._peers) > self.max_peers:
            uav_id, per_peer = self._peers.popitem(last=False)
            newest = max(per_peer)
            self.evicted += 1
            if self.max_tombstones:
                self._tombs[uav_id] = (newest, per_peer[newest].top)
            else:
                self._forget(uav_id, newest)
            while len(self._tombs) > self.max_tombstones:
                old_id, (old_epoch, _) = self._tombs.popitem(last=False)
                self._forget(old_id, old_epoch)

    def _forget(self, uav_id: str, epoch: int) -> None:
        i = self._slot(uav_id)
        self._floors[i] = max(self._floors[i], epoch)
        self.forgotten += 1


class Opener:
    """Verifies and decodes datagrams for one receiver (sans-IO).

    ``accept`` is the set of types this receiver takes (:data:`UAV_TO_EDGE` on the edge, :data:`EDGE_TO_UAV`
    on a UAV). :meth:`open` returns a :class:`Message` or raises :class:`Rejected`; the sequence number is
    committed to the replay window only after the whole datagram has been validated.

    ``key``: the key (bytes), or a keyring (:mod:`uavedge.keys`). With a fleet secret the tag is checked with
    the key of the uav_id the header claims, so a datagram that claims another UAV's id fails as ``auth``; the
    keyring keeps the derived key only once the tag is good. Nothing but the fixed header is read before the
    tag is checked. The replay state is bounded (:class:`ReplayState`).
    """

    def __init__(self, key: bytes | Keyring, accept: frozenset[str], replay: ReplayState | None = None) -> None:
        self._keys = as_keyring(key)
        self._accept = accept
        self.replay = replay if replay is not None else ReplayState()

    def open(self, data: bytes) -> Message:
        if len(data) > MAX_DATAGRAM:
            raise Rejected("oversized", f"{len(data)} bytes")
        if len(data) < ID_OFFSET + 1 + 1 + TAG_BYTES or data[:2] != MAGIC:
            raise Rejected("malformed", "not a uavedge datagram")
        if data[2] != VERSION:
            raise Rejected("version", f"version {data[2]}, this build speaks {VERSION}")
        found = _claimed(data)
        if found is None:
            raise Rejected("malformed", "uav_id")
        uav_id, start = found
        view = memoryview(data)
        key = self._keys.key_for(uav_id)  # with a fleet secret: derived, and kept only once the tag is good
        tag = hmac.digest(key, view[:-TAG_BYTES], "sha256")[:TAG_BYTES]
        if not hmac.compare_digest(tag, view[-TAG_BYTES:]):
            raise Rejected("auth", "bad tag")
        self._keys.authenticated(uav_id, key)
        try:  # only now does msgpack see the payload
            obj = msgpack.unpackb(view[start:-TAG_BYTES], raw=False, strict_map_key=True)
        except Exception as exc:  # msgpack raises several types on garbage; all mean malformed
            raise Rejected("malformed", f"msgpack: {type(exc).__name__}") from None
        if not isinstance(obj, list) or len(obj) != 5:
            raise Rejected("malformed", "payload is not a 5-element array")
        mtype, epoch, seq, ts, body = obj
        if not isinstance(mtype, str) or mtype not in self._accept:
            raise Rejected("type", f"type {mtype!r} not accepted here")
        try:
            epoch, seq, ts = _int(epoch), _int(seq), _num(ts)
        except ValueError as exc:
            raise Rejected("malformed", f"header: {exc}") from None
        clean = _check_body(mtype, body)
        window = self.replay.window(uav_id, epoch)
        if window is None:
            raise Rejected("replay", f"{uav_id} epoch {epoch} is older than its newest")
        if not window.check(seq):
            raise Rejected("replay", f"{uav_id} epoch {epoch} seq {seq}")
        self.replay.commit(uav_id, epoch, window, seq)
        return Message(mtype, uav_id, epoch, seq, ts, clean)
