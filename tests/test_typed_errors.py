"""Parsers raise only their typed errors (issue 20, finding 7): a mission number of 309+ digits raised
OverflowError through ``load_mission``; the modem feed's ``decode`` let OverflowError and RecursionError (a 2 KB
datagram of ``[``) escape, and the agent logged each with a full traceback, unmetered and not counted as malformed.
The hypothesis properties in test_fuzz_parsers.py draw these inputs too; these are the cases the audit tried."""

from __future__ import annotations

import asyncio
import logging
import socket

import pytest
from waiting import until

from uav_agent.client import run_agent
from uav_agent.config import AgentConfig
from uavedge import mission_file, modem_feed
from uavedge.missions import Hover


@pytest.mark.parametrize("suffix", [".json", ".toml"])
def test_a_309_digit_mission_number_is_a_value_error_naming_the_file_and_the_field(tmp_path, suffix):
    p = tmp_path / f"m{suffix}"
    big = "1" + "0" * 320
    text = f'{{"kind": "circle", "radius": {big}}}' if suffix == ".json" else f'kind = "circle"\nradius = {big}\n'
    p.write_text(text)
    with pytest.raises(ValueError) as info:
        mission_file.load_mission(str(p))
    assert type(info.value) is ValueError and str(p) in str(info.value) and "radius" in str(info.value)


def test_mission_files_of_deep_nesting_or_4300_digit_numbers_are_value_errors(tmp_path):
    for name, text in (("deep.json", "[" * 100_000), ("digits.json", '{"kind": "hover", "point": [' + "1" * 5000)):
        p = tmp_path / name
        p.write_text(text)
        with pytest.raises(ValueError, match=str(p)):
            mission_file.load_mission(str(p))


@pytest.mark.parametrize(
    "datagram",
    [b"[" * 2048, b'{"sinr_db": ' + b"[" * 2000, b"1" * 2000, b'{"sinr_db": ' + b"9" * 5000 + b"}"],
    ids=["brackets", "nested-value", "digits", "too-large"],
)
def test_the_feed_decoder_raises_only_value_error(datagram):
    with pytest.raises(ValueError):
        modem_feed.decode(datagram)


def test_a_feed_value_beyond_a_float_is_no_value():
    assert modem_feed.decode(b'{"sinr_db": 1' + b"0" * 400 + b"}") is None
    assert modem_feed.decode(b'{"sinr_db": -1' + b"0" * 400 + b".5}") is None
    assert modem_feed.decode(modem_feed.encode(12.5, 1.0)) == 12.5


async def test_the_agent_counts_bad_feed_datagrams_as_malformed_and_logs_them_rate_limited(caplog):
    """A real agent shell (its feed socket on loopback) gets 300 hostile feed datagrams: each is counted (as
    ``sinr_malformed``, or as a report without a value) and the log has at most a couple of lines, without
    tracebacks."""
    cores = []
    ready: dict = {}
    stop = asyncio.Event()
    edge = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # a silent edge: the agent flies onboard
    edge.bind(("127.0.0.1", 0))
    cfg = AgentConfig(mission=Hover(), duration=60.0, sinr_enabled=True, seed=1)
    bad = [b"[" * 2048, b'{"sinr_db": 1' + b"0" * 400 + b"}", b'{"sinr_db": ' + b"[" * 1500, b"\xff" * 100]
    caplog.set_level(logging.DEBUG, logger="uav_agent")
    task = asyncio.create_task(
        run_agent(
            cfg,
            b"k" * 32,
            edge.getsockname(),
            kpi_port=0,
            ready=ready.update,
            stop=stop,
            install_signals=False,
            on_core=cores.append,
            rebind_after=0,
        )
    )
    try:
        await until(lambda: "kpi" in ready, 10, "the agent's ready line")
        port = int(ready["kpi"].rsplit(":", 1)[1])
        core = cores[0]
        seen = lambda: core.stats["sinr_malformed"] + core.stats["sinr_rx"]
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            for i in range(300):
                tx.sendto(bad[i % 2] if i < 200 else bad[2 + i % 2], ("127.0.0.1", port))
                if i % 20 == 19:  # in batches that the socket buffer holds
                    await until(lambda n=i + 1: seen() >= n, 10, f"{i + 1} feed datagrams")
            tx.sendto(modem_feed.encode(15.0, 0.0), ("127.0.0.1", port))
        finally:
            tx.close()
        await until(lambda: seen() >= 301, 10, "every feed datagram")
    finally:
        stop.set()
        await asyncio.wait_for(task, 10)
        edge.close()
    # the brackets, the unclosed nesting and the bytes that are no UTF-8 are malformed; a value beyond a float is a
    # report with no value (as a modem's "-")
    assert core.stats["sinr_malformed"] == 200 and core.stats["sinr_rx"] == 101 and core.stats["sinr_empty"] == 100
    lines = [r for r in caplog.records if r.name == "uav_agent" and r.levelno >= logging.WARNING]
    assert 1 <= len(lines) <= 2, [r.getMessage() for r in lines]
    assert not any(r.exc_info for r in lines) and "malformed modem feed datagram" in lines[0].getMessage()
