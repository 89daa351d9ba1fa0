"""The services' JSON event lines, read once for every reader: each service writes ``{"event": ...}`` lines on
stderr (``ready``, ``listening``, ``rebind``, ``stats``, a worker's ``snapshot``); the scenario runner, the soak,
the edge supervisor and the tests parse them with :func:`parse_event`."""

from __future__ import annotations

import json
from typing import Any


def parse_event(line: bytes | str) -> dict[str, Any] | None:
    """The JSON object of an event line (one with an ``event`` key), else None (log text, a cut line, a list)."""
    text = line.decode(errors="replace") if isinstance(line, bytes) else line
    text = text.strip()
    if not text.startswith("{"):
        return None
    try:
        obj = json.loads(text)
    except (ValueError, RecursionError):
        return None
    return obj if isinstance(obj, dict) and "event" in obj else None


def last_event(text: str, kind: str) -> dict[str, Any] | None:
    """The last ``kind`` event line of a service's log."""
    found = None
    for line in text.splitlines():
        if kind in line:
            event = parse_event(line)
            if event is not None and event.get("event") == kind:
                found = event
    return found
