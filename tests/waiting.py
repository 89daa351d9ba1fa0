"""Test helpers shared by the tests that run services: wait for a condition, or for a JSON event line on a
child process's stream. Nothing sleeps to shape a scenario; each wait has a timeout that names what it waited for."""

import asyncio
import time

from uavedge.events import parse_event


async def until(cond, timeout, what):
    """Wait until ``cond()`` holds (checked every 10 ms), or fail after ``timeout`` s saying ``what``."""
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        await asyncio.sleep(0.01)


async def json_event(stream, want, timeout=20.0):
    """The next JSON line on ``stream`` (an asyncio StreamReader) whose ``event`` is ``want``."""
    while True:
        line = await asyncio.wait_for(stream.readline(), timeout)
        if not line:
            raise AssertionError(f"stream ended before a {want!r} line")
        obj = parse_event(line)
        if obj is not None and obj["event"] == want:
            return obj
