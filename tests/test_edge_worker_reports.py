"""edge_service.worker.Reporter: a worker's reports never block its event loop when its supervisor stops reading;
what is written is whole JSON lines, what is dropped is counted."""

import json
import os
import threading

from edge_service.worker import Reporter


def _drain(fd):
    out = b""
    while True:
        try:
            chunk = os.read(fd, 1 << 16)
        except BlockingIOError:
            return out
        if not chunk:
            return out
        out += chunk


def _in_thread(fn):
    t = threading.Thread(target=fn, daemon=True)
    t.start()
    t.join(30)
    return not t.is_alive()


def test_a_supervisor_that_stops_reading_never_blocks_the_worker():
    r, w = os.pipe()
    os.set_blocking(r, False)
    rep = Reporter(w)
    snapshot = {"event": "snapshot", "pad": "x" * 2000}  # about a second's worth of a worker's reports
    assert _in_thread(lambda: [rep.send(snapshot) for _ in range(5000)])  # a blocking pipe stops after ~32
    assert rep.dropped > 4000
    lines = _drain(r).decode().splitlines()
    assert len(lines) + rep.dropped == 5000 and all(json.loads(x)["event"] == "snapshot" for x in lines)
    rep.send({"event": "stats", "commands_tx": 7}, final=True)  # room again: the final line, with the count
    [last] = _drain(r).decode().splitlines()
    assert json.loads(last) == {"event": "stats", "commands_tx": 7, "reports_dropped": rep.dropped}
    os.close(r)
    os.close(w)


def test_a_line_longer_than_the_pipe_takes_at_once_is_finished_before_the_next():
    """A line beyond PIPE_BUF may be cut by a nearly full pipe: its rest goes first, so the reader never sees a
    line cut or two lines interleaved."""
    r, w = os.pipe()
    os.set_blocking(r, False)
    rep = Reporter(w)
    big = {"event": "snapshot", "pad": "y" * 20_000}
    got = b""
    assert _in_thread(lambda: [rep.send(big) for _ in range(50)])
    for i in range(200):  # read a little at a time while the worker goes on writing
        got += _drain(r)[: 1 << 30]
        rep.send({"event": "beat", "i": i})
    rep.send({"event": "stats"}, final=True)
    got += _drain(r)
    events = [json.loads(x) for x in got.decode().splitlines()]  # every line whole
    assert events[-1]["event"] == "stats" and events[-1].get("reports_dropped", 0) == rep.dropped
    assert {e["event"] for e in events} <= {"snapshot", "beat", "stats"}
    os.close(r)
    os.close(w)


def test_a_gone_supervisor_is_not_an_error():
    r, w = os.pipe()
    os.close(r)
    rep = Reporter(w)
    rep.send({"event": "beat"})  # EPIPE: noted, never raised (the worker stops on its stdin's EOF)
    rep.send({"event": "stats"}, final=True)
    assert rep.closed
    os.close(w)
