"""The local process pool that flies lab runs (``scenario sweep``, ``scenario tune``), and how its parent stops.

A worker forked from the sweep inherits the parent's SIGTERM handler (it raises KeyboardInterrupt, so that SIGTERM
stops a sweep as Ctrl-C does) and the terminal's Ctrl-C: with it every worker printed a KeyboardInterrupt traceback
of its own, and a second signal to a stopping parent could cut its pool's shutdown short, leaving workers blocked
on their queue for ever, orphaned, holding the parent's stdout (whoever read it hung too). So a worker ignores
SIGINT (the parent stops the pool), takes SIGTERM's default (a signal to the whole group ends it at once; the
parent's log already holds every finished run) and, on Linux, is sent SIGTERM when its parent dies
(``PR_SET_PDEATHSIG``), however the parent died.

The parent (:func:`stop_signals`) takes SIGTERM as Ctrl-C (KeyboardInterrupt: the runs flown are kept), and a
second SIGINT or SIGTERM while it stops ends it at once (exit 130): an impatient second signal cut the pool's
shutdown short inside the interpreter's exit, whose join of the workers then never returned.

The KeyboardInterrupt alone is not a stop one can count on: raised by the handler while the main thread is inside
a CasADi function call (a one-process sweep flies its runs in the parent), it is dropped by the call, and the run
goes on as if nothing had been heard (measured: 63 of 100 interrupts raised during CasADi calls never surfaced; a
sweep told to stop by SIGTERM flew all its runs and exited 0 in about one try in thirty). So the signal is also
recorded, and the loops that fly runs call :meth:`Stop.check` after each run: a stop heard is a stop kept.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import sys
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from typing import ParamSpec

PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
P = ParamSpec("P")


def worker_init(parent: int) -> None:
    """A pool worker's first act (``parent``: the pid that made the pool)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if sys.platform.startswith("linux"):
        # no prctl (another libc): the pool's own shutdown still ends the worker
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    if os.getppid() != parent:  # the parent died before the death signal was asked for
        os._exit(1)


def process_pool(jobs: int) -> ProcessPoolExecutor:
    """A pool of ``jobs`` workers, each set up by :func:`worker_init`."""
    return ProcessPoolExecutor(max_workers=jobs, initializer=worker_init, initargs=(os.getpid(),))


class Stop:
    """The stop signals heard so far (by :func:`stop_signals`)."""

    def __init__(self) -> None:
        self.heard: list[int] = []

    def check(self) -> None:
        """Raise KeyboardInterrupt if a stop signal was heard (its own KeyboardInterrupt may have been dropped)."""
        if self.heard:
            raise KeyboardInterrupt

    def after(self, on_run: Callable[P, None]) -> Callable[P, None]:
        """``on_run`` (a loop's after-each-run callback), then :meth:`check`."""

        def checked(*args: P.args, **kwargs: P.kwargs) -> None:
            on_run(*args, **kwargs)
            self.check()

        return checked


@contextmanager
def stop_signals(what: str) -> Iterator[Stop]:
    """Within: SIGINT and SIGTERM raise KeyboardInterrupt (stop ``what``, keeping what is done) and are recorded in
    the :class:`Stop` yielded (call its ``check`` after each run); once one has been heard, another ends the
    process at once, and the handler stays until the process ends (a stopping process exits)."""
    stop = Stop()
    heard = stop.heard

    def handler(signum: int, frame: object) -> None:
        heard.append(signum)
        if len(heard) > 1:
            os.write(2, f"{what}: stopped at once by a second signal (the runs already logged are kept)\n".encode())
            os._exit(130)
        raise KeyboardInterrupt

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        if not heard:  # a stop keeps the handler through the interpreter's exit (the pool's join is in it)
            for s, h in previous.items():
                signal.signal(s, h)
