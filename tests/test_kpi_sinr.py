"""SINR from the modem KPI feed: missing, null, non-numeric values and a silent feed."""

from uav_agent.agent import AgentCore
from uav_agent.config import AgentConfig
from uav_agent.sinr import LOW, OK, SILENT, UNKNOWN, SinrMonitor
from uavedge import modem_feed


def test_without_feed_sinr_is_unknown_forever():
    s = SinrMonitor(enabled=False)
    assert s.status(0.0) == UNKNOWN and s.status(1e6) == UNKNOWN and s.current(1e6) is None


def test_values_thresholds_and_gaps():
    s = SinrMonitor(enabled=True, timeout=1.5, start=0.0)
    assert s.status(0.1) == UNKNOWN  # started, no number yet
    s.on_report(12.0, 0.25)
    assert s.status(0.3) == OK and s.current(0.3) == 12.0
    s.on_report(None, 0.5)  # the modem reported nothing: keep the last value
    s.on_report(float("nan"), 0.75)
    assert s.status(1.0) == OK and s.n_empty == 2
    s.on_report(2.0, 1.0)
    assert s.status(1.1) == LOW
    assert s.status(2.6) == SILENT and s.current(2.6) is None


def test_feed_never_starting_goes_silent():
    s = SinrMonitor(enabled=True, timeout=1.5, start=10.0)
    assert s.status(11.0) == UNKNOWN
    assert s.status(11.6) == SILENT


def test_agent_survives_garbage_feed_datagrams():
    core = AgentCore(AgentConfig(sinr_enabled=True), b"k" * 32, now=0.0)
    for d in (
        b"",
        b"\xff\xfe",
        b"[1,2]",
        b"{not json",
        b"x" * 5000,
        b'{"sinr_db": "-"}',
        b'{"sinr_db": null}',
        b'{"sinr_db": true}',
        b'{"sinr_db": "7.5"}',
        modem_feed.encode(None, 0),
    ):
        core.on_sinr(d, 0.1)
    st = core.stats
    assert st["sinr_malformed"] == 5 and st["sinr_rx"] == 5 and st["sinr_empty"] == 4
    assert core.sinr.current(0.2) == 7.5
