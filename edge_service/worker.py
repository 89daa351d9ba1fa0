"""One worker process of ``edge serve --workers W`` (started by :mod:`edge_service.supervisor`, never by hand).

It reads one JSON line of configuration on stdin (its socket's and its report pipe's file descriptors, the key
file, the edge's settings), serves on the inherited socket (:func:`edge_service.server.serve`), and writes JSON
lines to the report pipe: ``ready``, a ``beat`` eight times per ``--worker-timeout`` (from a timer of its event
loop), a ``snapshot`` of its stats every second, and its final ``stats``, never blocking its event loop on a
supervisor that stops reading (:class:`Reporter`). Its stderr is the supervisor's (logs
go straight through). It stops on SIGTERM/SIGINT, and when its stdin reaches EOF
(the supervisor is gone), so a worker never outlives its supervisor.
"""

from __future__ import annotations

import asyncio
import json
import os
import socket
import sys
import threading
from typing import Any


class Reporter:
    """JSON lines to the supervisor's report pipe that never block the event loop: a supervisor that stops reading
    (stopped, swapped out, stuck) must not freeze the workers that fly its UAVs. The pipe is non-blocking; a line
    that finds it full is dropped (``dropped``, carried on every later line as ``reports_dropped``: the supervisor
    keeps only the newest snapshot, and it reads the backlog of beats when it wakes); a line longer than the pipe
    takes atomically (PIPE_BUF) that it cuts is finished before any other is written. The ``final`` line (the
    worker's last stats) waits for room: by then no UAV is served. (With a blocking pipe a supervisor stopped for
    about half a minute, 64 KiB of snapshots, stopped every worker's event loop and so every UAV's commands.)"""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        os.set_blocking(fd, False)
        self.pending = b""  # the rest of a line the full pipe cut
        self.dropped = 0
        self.closed = False  # the supervisor is gone (its stdin's EOF stops this worker)

    def send(self, event: dict[str, Any], final: bool = False) -> None:
        if self.closed:
            return
        if self.dropped:
            event = {**event, "reports_dropped": self.dropped}
        line = (json.dumps(event) + "\n").encode()
        if final:
            os.set_blocking(self.fd, True)
            self._write(self.pending + line)
            self.pending = b""
            return
        if self.pending:
            self.pending = self._write(self.pending)
            if self.pending:
                self.dropped += 1
                return
        rest = self._write(line)
        if rest == line:
            self.dropped += 1
        else:
            self.pending = rest

    def _write(self, data: bytes) -> bytes:
        """Write what the pipe takes now; returns the rest."""
        while data and not self.closed:
            try:
                n = os.write(self.fd, data)
            except BlockingIOError:
                break
            except OSError:  # BrokenPipeError: the supervisor is gone
                self.closed = True
                return b""
            data = data[n:]
        return data


async def _main(spec: dict[str, Any]) -> int:
    from edge_service.server import serve
    from edge_service.supervisor import config_from_json
    from uavedge.keys import load_keyring

    cfg = config_from_json(spec["config"])
    sock = socket.socket(fileno=spec["fd"])
    ring = load_keyring(spec["key_file"])
    reporter = Reporter(spec["control_fd"])
    send = reporter.send
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()

    def watch_stdin() -> None:  # EOF: the supervisor died (or closed it): stop
        # os.read, not sys.stdin: a daemon thread blocked in a buffered read aborts the interpreter's exit
        while os.read(0, 4096):
            pass
        loop.call_soon_threadsafe(stop.set)

    threading.Thread(target=watch_stdin, name="supervisor-watch", daemon=True).start()

    def ready(bound: tuple[str, int]) -> None:
        send({"event": "ready", "worker": spec["worker"], "pid": os.getpid(), "bind": list(bound)})

    def snapshot(stats: dict[str, Any]) -> None:
        send({**stats, "event": "snapshot", "pid": os.getpid()})

    def beat() -> None:  # from the event loop's timer (edge_service.supervisor kills a worker whose beats stop)
        send({"event": "beat"})

    server = await serve(ring, cfg, ready, stop, sock=sock, snapshot=snapshot, heartbeat=beat)
    send({**server.stats.as_dict(**server.stats_extra()), "pid": os.getpid()}, final=True)
    return 0


def main() -> int:
    from uavedge.runtime import run
    from uavedge.stats import setup_logging

    spec = json.loads(sys.stdin.readline())
    setup_logging(spec.get("log_level", "WARNING"))
    return run(_main(spec))


if __name__ == "__main__":
    sys.exit(main())
