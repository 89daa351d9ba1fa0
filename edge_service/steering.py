"""Keep each UAV on one edge worker by its uav_id, whatever its source address (``edge serve --workers W``).

Linux spreads the datagrams of a ``SO_REUSEPORT`` group over its sockets by a hash of the 4-tuple, so a UAV
whose source port changes (its conntrack-proof rebind, ``uav fly --rebind-after``; a carrier NAT that rebinds;
a relay that opens a new flow) would land on another worker, where it has no session, and the two workers'
edge epochs would make it refuse one of them. So the supervisor attaches a classic BPF program to the group
(``SO_ATTACH_REUSEPORT_CBPF``) that picks the socket from the datagram itself: it reads the uav_id from the
fixed header of our wire format (:mod:`uavedge.wire`: ``b"UE" | version | n | uav_id (n bytes) | ...``) and
returns a hash of its last (up to) four bytes modulo W. Every message of a UAV (hello, state, time sync, bye)
carries its uav_id at that offset, so they all reach the same worker.

The program never reads past the datagram (a short one makes classic BPF return 0, i.e. the first worker, which
drops and counts it); a datagram that does not start with ``UE``, of another wire version, or whose length
byte is 0 or beyond :data:`~uavedge.wire.MAX_UAV_ID_LEN` gets an out-of-range index, so the kernel falls back
to its 4-tuple hash (the worker it picks refuses and counts it). :func:`worker_for` is the same function in
Python, for tests and for the docs. Linux only (3.9+ for the group, 4.5+ for the program); elsewhere
:func:`attach` says it could not, and the 4-tuple hash stays.
"""

from __future__ import annotations

import ctypes
import socket
import struct

from uavedge import wire

SO_ATTACH_REUSEPORT_CBPF = 51  # asm-generic/socket.h; the same on x86-64 and arm64
HASH_BYTES = 4
HASH_MUL = 31
FALLBACK = 0xFFFFFFFF  # an index beyond the group: the kernel's own 4-tuple hash decides

# classic BPF opcodes (linux/filter.h)
_LDB_ABS, _LDB_IND, _LD_MEM, _LDX_MEM, _ST = 0x30, 0x50, 0x60, 0x61, 0x02
_ADD_K, _SUB_K, _MUL_K, _MOD_K, _ADD_X = 0x04, 0x14, 0x24, 0x94, 0x0C
_JEQ_K, _JGT_K, _JA = 0x15, 0x25, 0x05
_TAX, _RET_K, _RET_A = 0x07, 0x06, 0x16
# scratch memory: M[0] = the uav_id's length, M[1] = the hash, M[2] = a byte, M[3] = the offset of its last byte
_LEN, _HASH, _BYTE, _LAST = range(4)


def worker_for(uav_id: str, workers: int) -> int:
    """The worker the kernel steers ``uav_id``'s datagrams to (what the BPF program computes)."""
    b = uav_id.encode("utf-8")
    h = b[-1]
    for i in range(1, min(len(b), HASH_BYTES)):
        h = (h * HASH_MUL + b[-1 - i]) & 0xFFFFFFFF
    return h % workers


def program(workers: int) -> list[tuple[int, int, int, int]]:
    """The classic BPF program, as (code, jt, jf, k) instructions."""
    if not 1 <= workers <= 0xFFFF:
        raise ValueError("workers must be 1 to 65535")
    code: list[tuple[object, object, object, object]] = [
        (_LDB_ABS, 0, 0, 0),
        (_JEQ_K, 0, "fallback", wire.MAGIC[0]),
        (_LDB_ABS, 0, 0, 1),
        (_JEQ_K, 0, "fallback", wire.MAGIC[1]),
        (_LDB_ABS, 0, 0, len(wire.MAGIC)),
        (_JEQ_K, 0, "fallback", wire.VERSION),
        (_LDB_ABS, 0, 0, wire.ID_LEN_OFFSET),  # n, the uav_id's length
        (_JEQ_K, "fallback", 0, 0),
        (_JGT_K, "fallback", 0, wire.MAX_UAV_ID_LEN),
        (_ST, 0, 0, _LEN),
        (_ADD_K, 0, 0, wire.ID_OFFSET - 1),  # the offset of its last byte
        (_ST, 0, 0, _LAST),
        (_TAX, 0, 0, 0),
        (_LDB_IND, 0, 0, 0),
        (_ST, 0, 0, _HASH),
    ]
    for i in range(1, HASH_BYTES):
        code += [
            (_LD_MEM, 0, 0, _LEN),
            (_JGT_K, 0, "done", i),
            (_LD_MEM, 0, 0, _LAST),
            (_SUB_K, 0, 0, i),
            (_TAX, 0, 0, 0),
            (_LDB_IND, 0, 0, 0),
            (_ST, 0, 0, _BYTE),
            (_LD_MEM, 0, 0, _HASH),
            (_MUL_K, 0, 0, HASH_MUL),
            (_LDX_MEM, 0, 0, _BYTE),
            (_ADD_X, 0, 0, 0),
            (_ST, 0, 0, _HASH),
        ]
    code += [
        ("done", 0, 0, 0),
        (_LD_MEM, 0, 0, _HASH),
        (_MOD_K, 0, 0, workers),
        (_RET_A, 0, 0, 0),
        ("fallback", 0, 0, 0),
        (_RET_K, 0, 0, FALLBACK),
    ]
    return _assemble(code)


def _assemble(code: list[tuple[object, object, object, object]]) -> list[tuple[int, int, int, int]]:
    labels: dict[str, int] = {}
    out: list[tuple[object, object, object, object]] = []
    for ins in code:
        if isinstance(ins[0], str):
            labels[ins[0]] = len(out)
        else:
            out.append(ins)
    done: list[tuple[int, int, int, int]] = []
    for pc, (op, jt, jf, k) in enumerate(out):

        def rel(target: object, pc: int = pc) -> int:
            if isinstance(target, str):
                return labels[target] - pc - 1
            assert isinstance(target, int)
            return target

        assert isinstance(op, int)
        if op == _JA:
            done.append((op, 0, 0, rel(k)))
        else:
            done.append((op, rel(jt), rel(jf), rel(k)))
    return done


def attach(sock: socket.socket, workers: int) -> bool:
    """Attach the steering program to ``sock``'s reuseport group (any socket of it, once every socket is bound).
    False if this system cannot (then the kernel's 4-tuple hash stays)."""
    prog = program(workers)
    buf = ctypes.create_string_buffer(b"".join(struct.pack("HBBI", *ins) for ins in prog))
    fprog = struct.pack("HL", len(prog), ctypes.addressof(buf))
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_REUSEPORT_CBPF, fprog)
    except OSError:
        return False
    return True


__all__ = ["attach", "program", "worker_for"]
