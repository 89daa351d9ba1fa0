"""The child processes of the orchestration (a scenario's edge, relay and agent; the soak's edge, relay and
fleet), one helper for all: the child's merged stdout and stderr copied line by line to its log file, its JSON
event lines (:func:`uavedge.events.parse_event`) kept by kind and awaitable, SIGTERM then SIGKILL to stop it."""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
from collections.abc import Callable
from pathlib import Path
from typing import Any

from uavedge.events import parse_event

READY_EVENTS = ("ready", "listening")  # the relay says "listening"


class Child:
    """One child process; ``on_event(name, event)`` sees each of its JSON event lines."""

    def __init__(
        self, name: str, argv: list[str], log_path: Path, on_event: Callable[[str, dict[str, Any]], None] | None = None
    ) -> None:
        self.name, self.argv, self.log_path = name, argv, log_path
        self.on_event = on_event
        self.proc: asyncio.subprocess.Process | None = None
        self.events: dict[str, dict[str, Any]] = {}  # the newest event of each kind
        self._seen: dict[str, asyncio.Event] = {}
        self.ready = asyncio.Event()
        self.ready_info: dict[str, Any] = {}
        self.killed = False
        self.stopped_by_us = False
        self._pump: asyncio.Task[None] | None = None

    @property
    def stats(self) -> dict[str, Any] | None:
        return self.events.get("stats")

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    @property
    def returncode(self) -> int | None:
        return None if self.proc is None else self.proc.returncode

    async def start(self) -> Child:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = await asyncio.create_subprocess_exec(
            *self.argv,
            stdin=asyncio.subprocess.DEVNULL,
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.STDOUT,
            env=env,
            start_new_session=True,
        )
        self._pump = asyncio.create_task(self._copy(), name=f"pump-{self.name}")
        return self

    async def _copy(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        with open(self.log_path, "ab") as log:
            log.write(("# " + " ".join(self.argv) + "\n").encode())
            while True:
                try:
                    line = await self.proc.stdout.readline()
                except (ValueError, asyncio.LimitOverrunError):  # an over-long line: skip it
                    continue
                if not line:
                    break
                log.write(line)
                log.flush()
                event = parse_event(line)
                if event is not None:
                    self._event(event)

    def _event(self, event: dict[str, Any]) -> None:
        kind = str(event["event"])
        self.events[kind] = event
        self._seen.setdefault(kind, asyncio.Event()).set()
        if self.on_event is not None:
            self.on_event(self.name, event)
        if kind in READY_EVENTS:
            self.ready_info = event
            self.ready.set()

    async def wait_event(self, kind: str, timeout: float) -> dict[str, Any]:
        """The child's ``kind`` event line (the newest), once it has printed one; a RuntimeError if it exits first
        or ``timeout`` passes."""
        assert self.proc is not None
        seen = self._seen.setdefault(kind, asyncio.Event())
        waits = {asyncio.ensure_future(seen.wait()), asyncio.ensure_future(self.proc.wait())}
        try:
            await asyncio.wait(waits, timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for w in waits:
                w.cancel()
        if kind not in self.events:
            raise RuntimeError(
                f"{self.name}: no {kind!r} line within {timeout:g} s (exit {self.proc.returncode}); see {self.log_path}"
            )
        return self.events[kind]

    async def wait(self) -> int:
        assert self.proc is not None
        rc = await self.proc.wait()
        if self._pump is not None:
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(asyncio.shield(self._pump), 5.0)
        return rc

    async def stop(self, timeout: float) -> int | None:
        """SIGTERM, wait ``timeout``, then SIGKILL. Returns the exit code."""
        if self.proc is None:
            return None
        if self.proc.returncode is None:
            self.stopped_by_us = True
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(signal.SIGTERM)
            try:
                await asyncio.wait_for(self.proc.wait(), timeout)
            except TimeoutError:
                self.killed = True
                with contextlib.suppress(ProcessLookupError):
                    self.proc.kill()
        return await self.wait()

    def log_tail(self, n: int = 5) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return " | ".join(line.strip() for line in lines[-n:] if line.strip())


__all__ = ["Child"]
