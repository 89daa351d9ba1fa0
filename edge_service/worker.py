"""One worker process of ``edge serve --workers W`` (started by :mod:`edge_service.supervisor`, never by hand).

It reads one JSON line of configuration on stdin (its socket's and its report pipe's file descriptors, the key
file, the edge's settings), serves on the inherited socket (:func:`edge_service.server.serve`), and writes JSON
lines to the report pipe: ``ready``, a ``beat`` eight times per ``--worker-timeout`` (from a timer of its event
loop), a ``snapshot`` of its stats every second, and its final ``stats``. Its stderr is the supervisor's (logs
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
from typing import Any, TextIO


def _reporter(fd: int) -> tuple[TextIO, Any]:
    out = os.fdopen(fd, "w", buffering=1)

    def send(event: dict[str, Any]) -> None:
        try:
            out.write(json.dumps(event) + "\n")
            out.flush()
        except (BrokenPipeError, OSError, ValueError):
            pass  # the supervisor is gone; stdin's EOF stops this worker

    return out, send


async def _main(spec: dict[str, Any]) -> int:
    from edge_service.server import serve
    from edge_service.supervisor import config_from_json
    from uavedge.keys import load_keyring

    cfg = config_from_json(spec["config"])
    sock = socket.socket(fileno=spec["fd"])
    ring = load_keyring(spec["key_file"])
    _, send = _reporter(spec["control_fd"])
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
    send({**server.stats.as_dict(**server.stats_extra()), "pid": os.getpid()})
    return 0


def main() -> int:
    from uavedge.runtime import run
    from uavedge.stats import setup_logging

    spec = json.loads(sys.stdin.readline())
    setup_logging(spec.get("log_level", "WARNING"))
    return run(_main(spec))


if __name__ == "__main__":
    sys.exit(main())
