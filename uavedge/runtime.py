"""The one runtime helper of every service: run a coroutine on uvloop (asyncio where uvloop is missing) and
turn SIGTERM / SIGINT into an event, so each service stops cleanly and prints its stats line."""

from __future__ import annotations

import asyncio
import contextlib
import signal
from collections.abc import Callable, Coroutine, Iterator
from typing import Any, TypeVar

T = TypeVar("T")
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


def run(main: Coroutine[Any, Any, T]) -> T:
    """``uvloop.run(main)``, or ``asyncio.run(main)`` where uvloop is not installed."""
    try:
        import uvloop
    except ImportError:  # pragma: no cover - uvloop is a dependency on Linux
        return asyncio.run(main)
    return uvloop.run(main)


@contextlib.contextmanager
def on_stop_signals(handler: Callable[[], None], sigs: tuple[signal.Signals, ...] = STOP_SIGNALS) -> Iterator[None]:
    """Call ``handler`` on SIGTERM/SIGINT while inside the block (in the running loop; a no-op where the loop
    cannot install handlers, e.g. off the main thread)."""
    loop = asyncio.get_running_loop()
    installed = []
    for sig in sigs:
        try:
            loop.add_signal_handler(sig, handler)
            installed.append(sig)
        except (NotImplementedError, RuntimeError, ValueError):
            pass
    try:
        yield
    finally:
        for sig in installed:
            loop.remove_signal_handler(sig)
