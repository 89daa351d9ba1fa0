"""edge_service.steering: each UAV's datagrams reach one worker by its uav_id, whatever their source port."""

from __future__ import annotations

import socket
import sys
import time

import pytest

from edge_service import steering
from edge_service.supervisor import bind_group
from uavedge import wire

KEY = b"k" * 32
IDS = ["uav1", "uav2", "uav3", "uav10", "uav-7", "a", "bb", "x" * 40, "drone-ünï", "fleet/42"]
IDS.append("y" * wire.MAX_UAV_ID_LEN)


def test_the_python_twin_spreads_a_fleet_over_the_workers():
    for n in (2, 3, 4):
        picks = [steering.worker_for(f"uav{i}", n) for i in range(1, 41)]
        assert set(picks) == set(range(n))  # every worker gets some of 40 UAVs
        assert max(picks.count(w) for w in range(n)) <= 40 // n + 8
    assert steering.worker_for("uav7", 2) == steering.worker_for("uav7", 2)


def test_program_is_well_formed_and_refuses_a_bad_worker_count():
    prog = steering.program(3)
    assert len(prog) < 256 and all(0 <= jt < 256 and 0 <= jf < 256 for _, jt, jf, _ in prog)
    for bad in (0, -1, 1 << 16):
        with pytest.raises(ValueError, match="workers"):
            steering.program(bad)


def _drain(socks: list[socket.socket]) -> list[list[bytes]]:
    time.sleep(0.2)
    got: list[list[bytes]] = []
    for s in socks:
        s.setblocking(False)
        mine = []
        while True:
            try:
                mine.append(s.recv(wire.MAX_DATAGRAM))
            except BlockingIOError:
                break
        got.append(mine)
    return got


@pytest.mark.skipif(sys.platform != "linux", reason="SO_ATTACH_REUSEPORT_CBPF is Linux's")
@pytest.mark.parametrize("workers", [2, 3])
def test_every_message_of_a_uav_reaches_its_worker_from_any_source_port(workers):
    socks = bind_group("127.0.0.1", 0, workers)
    try:
        assert steering.attach(socks[0], workers)
        port = socks[0].getsockname()[1]
        for uid in IDS:
            sealer = wire.Sealer(KEY, uid)
            for mtype in ("hello", "state", "time_sync", "bye"):
                for _ in range(3):  # a fresh source port each time: a rebind, a NAT, a relay's new flow
                    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as c:
                        c.sendto(sealer.seal(mtype, {}, ts=1.0), ("127.0.0.1", port))
        got = _drain(socks)
        where: dict[str, set[int]] = {}
        for i, datagrams in enumerate(got):
            for d in datagrams:
                where.setdefault(wire.claimed_uav_id(d), set()).add(i)
        assert sum(len(d) for d in got) == len(IDS) * 4 * 3
        assert where == {uid: {steering.worker_for(uid, workers)} for uid in IDS}
    finally:
        for s in socks:
            s.close()


@pytest.mark.skipif(sys.platform != "linux", reason="SO_ATTACH_REUSEPORT_CBPF is Linux's")
def test_foreign_and_short_datagrams_are_still_delivered_once():
    socks = bind_group("127.0.0.1", 0, 2)
    try:
        assert steering.attach(socks[0], 2)
        port = socks[0].getsockname()[1]
        v3 = bytes([wire.VERSION])
        old = b"UE\x02\x96\xa5state\xa4uav1" + bytes(20)  # version 2: the uav_id inside the msgpack array
        junk = [b"", b"U", b"UE", b"UE" + v3, b"UE" + v3 + b"\x00" + bytes(20), b"UE" + v3 + b"\xff" + bytes(300)]
        junk += [b"UE" + v3 + b"\x08uav", old, b"not ours at all", b"\xff" * 100]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as c:
            for d in junk:
                c.sendto(d, ("127.0.0.1", port))
        got = _drain(socks)
        assert sorted(d for ds in got for d in ds) == sorted(junk)  # each once, to some worker, to be counted there
    finally:
        for s in socks:
            s.close()
