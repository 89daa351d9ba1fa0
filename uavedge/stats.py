"""Service counters and the one JSON stats line each service writes to stderr on exit."""

from __future__ import annotations

import atexit
import contextlib
import json
import logging
import logging.handlers
import os
import queue
import sys
import threading
import time
from collections import Counter
from typing import Any, TextIO

BASE_COUNTERS = (
    "datagrams_rx",
    "accepted",
    "rejected_malformed",
    "rejected_oversized",
    "rejected_auth",
    "rejected_replay",
    "rejected_version",
    "rejected_type",
)


class Stats:
    """Named integer counters; every service starts with :data:`BASE_COUNTERS` at zero."""

    def __init__(self, service: str, extra: tuple[str, ...] = ()) -> None:
        self.service = service
        self.counters: Counter[str] = Counter(dict.fromkeys(BASE_COUNTERS + extra, 0))

    def inc(self, name: str, n: int = 1) -> None:
        self.counters[name] += n

    def __getitem__(self, name: str) -> int:
        return self.counters[name]

    def as_dict(self, **extra: Any) -> dict[str, Any]:
        return {"event": "stats", "service": self.service, **dict(self.counters), **extra}

    def emit(self, stream: TextIO | None = None, **extra: Any) -> None:
        if stream is None:
            write_event(self.as_dict(**extra))
            return
        stream.write(json.dumps(self.as_dict(**extra)) + "\n")
        stream.flush()


class RateLimitedLog:
    """Logs at most one line per ``key`` every ``interval`` seconds, counting what it suppressed."""

    def __init__(self, logger: logging.Logger, interval: float = 5.0) -> None:
        self.logger = logger
        self.interval = interval
        self._last: dict[str, float] = {}
        self._suppressed: Counter[str] = Counter()

    def warning(self, key: str, msg: str, *args: Any, exc_info: bool = False) -> None:
        """Log ``msg % args`` (with the traceback of the exception being handled if ``exc_info``), unless ``key``
        was logged less than ``interval`` seconds ago."""
        now = time.monotonic()
        last = self._last.get(key)
        if last is not None and now - last < self.interval:
            self._suppressed[key] += 1
            return
        self._last[key] = now
        n = self._suppressed.pop(key, 0)
        suffix = f" ({n} similar suppressed)" if n else ""
        self.logger.warning(msg + suffix, *args, exc_info=exc_info)


LOG_FORMAT = "%(asctime)s %(name)s %(levelname)s %(message)s"
LOG_QUEUE = 10_000  # log records waiting for stderr at most; beyond, new ones are dropped and counted
LOG_EXIT_WAIT_S = 2.0  # at exit, how long the records still queued may take to reach stderr


class _QueueHandler(logging.handlers.QueueHandler):
    """Hands each record to the writer thread; drops it (counted) if LOG_QUEUE records already wait."""

    dropped = 0  # over the process (one handler is installed)

    def enqueue(self, record: logging.LogRecord) -> None:
        try:
            self.queue.put_nowait(record)
        except queue.Full:
            _QueueHandler.dropped += 1


_WRITER: list[queue.Queue[Any]] = []  # the log writer thread's queue, once setup_logging started it


def flush_logs(timeout: float = LOG_EXIT_WAIT_S) -> None:
    """Wait (at most ``timeout``) until every record logged so far has reached stderr."""
    if not _WRITER:
        return
    reached = threading.Event()
    try:
        _WRITER[0].put(reached, timeout=timeout)
    except queue.Full:
        return
    reached.wait(timeout)


def write_event(event: dict[str, Any]) -> None:
    """One JSON event line on stderr, after the log records logged before it (they go through the log writer
    thread: written straight away, a ``ready`` line could overtake the warning that came before it)."""
    flush_logs()
    sys.stderr.write(json.dumps(event) + "\n")
    sys.stderr.flush()


def log_records_dropped() -> int:
    """Log records dropped because stderr did not take them (see :func:`setup_logging`)."""
    return _QueueHandler.dropped


def setup_logging(level: str = "INFO") -> None:
    """Twelve-factor: logs go to stderr, one line each, written by a thread of their own: a stderr that blocks (a
    terminal paused with Ctrl-S, a pipe nobody reads) must never stop a service's event loop, an agent's control
    loop least of all. With a blocked stderr at most :data:`LOG_QUEUE` records wait; later ones are dropped and
    counted (:func:`log_records_dropped`); at exit the waiting ones get :data:`LOG_EXIT_WAIT_S`, so a blocked
    stderr never holds a process from exiting. The thread writes each line to stderr's file descriptor itself
    (one ``os.write``: no lock of Python's stderr or of a handler is held while it blocks, which would stall the
    interpreter's exit). As ``logging.basicConfig``, it does nothing if the root logger already has handlers (a
    test's log capture, say), and a stderr without a file descriptor gets basicConfig's plain handler."""
    root = logging.getLogger()
    if root.handlers:
        return
    lvl = getattr(logging, level.upper(), logging.INFO)
    try:
        fd = sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):
        logging.basicConfig(stream=sys.stderr, level=lvl, format=LOG_FORMAT)
        return
    fmt = logging.Formatter(LOG_FORMAT)
    records: queue.Queue[Any] = queue.Queue(LOG_QUEUE)  # records; an Event: flush_logs waits; None: stop

    def write() -> None:
        while (record := records.get()) is not None:
            if isinstance(record, threading.Event):
                record.set()
                continue
            data = (fmt.format(record) + "\n").encode("utf-8", "backslashreplace")
            with contextlib.suppress(OSError):  # stderr closed: the line is lost, as it would be
                while data:
                    data = data[os.write(fd, data) :]

    thread = threading.Thread(target=write, name="log-writer", daemon=True)
    thread.start()

    def flush_at_exit() -> None:
        with contextlib.suppress(queue.Full):
            records.put_nowait(None)
        thread.join(LOG_EXIT_WAIT_S)

    atexit.register(flush_at_exit)
    _WRITER[:] = [records]
    root.addHandler(_QueueHandler(records))
    root.setLevel(lvl)
