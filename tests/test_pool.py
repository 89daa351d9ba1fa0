"""How a sweep's or a tuning's parent stops (experiments/pool.py): the signal is a stop even where the
KeyboardInterrupt its handler raised was dropped (as a CasADi call drops it)."""

import contextlib
import signal

import pytest

from experiments.pool import stop_signals

STOPS = (signal.SIGINT, signal.SIGTERM)


@pytest.fixture
def handlers_kept():
    """stop_signals keeps its handler once a signal was heard (the process is meant to exit): put pytest's back."""
    saved = {s: signal.getsignal(s) for s in STOPS}
    yield
    for s, h in saved.items():
        signal.signal(s, h)


@pytest.mark.parametrize("sig", STOPS, ids=lambda s: s.name)
def test_a_signal_whose_interrupt_was_dropped_still_stops_the_loop_after_the_run(handlers_kept, sig):
    flown = []
    with stop_signals("test") as stop:
        on_run = stop.after(flown.append)
        on_run(1)  # nothing heard: the loop goes on
        with contextlib.suppress(KeyboardInterrupt):  # dropped inside the run, as a CasADi function call drops it
            signal.raise_signal(sig)
        with pytest.raises(KeyboardInterrupt):
            on_run(2)  # the run that was flying ends (and is kept), then the loop stops
    assert flown == [1, 2] and stop.heard == [sig]


def test_without_a_signal_the_handlers_are_put_back():
    before = {s: signal.getsignal(s) for s in STOPS}
    with stop_signals("test") as stop:
        assert all(signal.getsignal(s) is not before[s] for s in STOPS)
        stop.check()  # nothing heard: no stop
    assert {s: signal.getsignal(s) for s in STOPS} == before
