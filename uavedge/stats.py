"""Service counters and the one JSON stats line each service writes to stderr on exit."""

from __future__ import annotations

import json
import logging
import sys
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
        stream = stream or sys.stderr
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


def setup_logging(level: str = "INFO") -> None:
    """Twelve-factor: logs go to stderr, one line each."""
    logging.basicConfig(
        stream=sys.stderr,
        level=getattr(logging, level.upper(), logging.INFO),
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
