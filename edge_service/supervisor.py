"""``edge serve --workers W``: W edge processes on one UDP port, under one supervisor (this module).

The supervisor binds W UDP sockets to the port with ``SO_REUSEPORT`` (the first on the given port, possibly 0:
it learns the ephemeral port; the others on that port) and starts one worker process per socket
(:mod:`edge_service.worker`), which serves on the socket it inherits (:meth:`EdgeServer.start(sock)
<edge_service.server.EdgeServer.start>`) and replies from it, so replies come from the address the UAV sent to.
A classic BPF program on the group (:mod:`edge_service.steering`) picks the socket from the uav_id in each
datagram's header, so one UAV always lands on the same worker, with its session, warm start and estimator,
even when its source port changes (its rebind, a NAT); where the program cannot be attached, Linux's hash of
the 4-tuple decides (``steering`` in the stats says which). Workers share nothing but the port.

The supervisor keeps its own copy of every socket open and never reads from it. So the group never changes: a
worker's death does not move the other workers' UAVs (Linux re-deals a reuseport group's flows when a socket
leaves it), and datagrams for a dead worker's UAVs wait in its socket's buffer for the restarted worker, which
serves the same socket. Those UAVs have no session there: after a second without commands the agent says hello
again (``reopen_after``), and the new worker's epoch is newer, which the UAV accepts.

A worker that exits while the edge runs is restarted after a back-off (0.25 s, doubling up to 8 s; back to
0.25 s after 30 s of life), counted ``worker_restarts``. A worker that exits before it was ever ready stops the
edge with an error (a bad flag, a port, CasADi missing: restarting would not help).

Liveness (as gunicorn's arbiter): each worker beats on its report pipe from a timer of its event loop, eight
times per ``--worker-timeout`` (2 s by default). A worker whose beats stop for longer than that, once it was
ready (a hung event loop: a deadlock, a C call that never returns, a stopped process) is killed with SIGKILL and
restarted like a dead one, counted ``workers_killed_silent``; its UAVs return as after a crash. The beats come
from the event loop, never from a solver thread, so a long solve (in the thread pool) does not stop them. A
CPU-starved machine delays the supervisor as much as its workers, so silence is counted on the supervisor's own
clock in steps of at most two check periods (:class:`Liveness`): a supervisor that was itself descheduled for
seconds does not find its workers silent when it wakes; only beats missing while the supervisor ran count.

Workers report over a pipe: ready, heartbeats, a stats snapshot every second, their final stats. The supervisor
prints ONE ready line once every worker is ready (``workers``, ``pids``) and, on exit, ONE stats line: every
counter summed over the workers' incarnations (a dead incarnation's newest snapshot counts; ``workers_lost``
says how many died without final stats), ``sessions`` summed, ``cpu_s`` and ``cpu_ms_per_command`` over all
workers' CPU time, the solve-time percentiles of the worst worker, and ``per_worker``. SIGTERM or SIGINT is
forwarded to every worker; the supervisor waits for them (SIGKILL after ``stop_grace_s``) and then prints its
stats.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import logging
import math
import os
import signal
import socket
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from edge_service import steering
from edge_service.server import EdgeConfig
from uavedge.events import parse_event
from uavedge.runtime import on_stop_signals

log = logging.getLogger("uavedge.edge.supervisor")

BACKOFF_MIN_S, BACKOFF_MAX_S, BACKOFF_RESET_S = 0.25, 8.0, 30.0
CHECK_S = 0.1  # how often the supervisor looks at its workers' heartbeats
READY_TIMEOUT_S = 180.0
NOT_SUMMED = {"event", "service", "solver", "horizon", "pid", "solve_ms_p50", "solve_ms_p99", "solve_ms_max"}


def available_cpus() -> int:
    """The CPUs this process may use: its affinity mask, and a cgroup v2 CPU quota (a container's limit) if lower."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    with contextlib.suppress(OSError, ValueError, IndexError):
        quota, period = Path("/sys/fs/cgroup/cpu.max").read_text().split()[:2]
        if quota != "max":
            n = min(n, max(1, math.ceil(int(quota) / int(period))))
    return max(1, n)


def bind_group(host: str, port: int, n: int) -> list[socket.socket]:
    """``n`` UDP sockets on ``host:port`` in one SO_REUSEPORT group (port 0: an ephemeral port, the same for all).
    A port some other socket already holds is refused (OSError), as a single process's bind would be, rather
    than joining someone else's group."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    if port:
        with socket.socket(family, socket.SOCK_DGRAM) as probe:
            probe.bind((host, port))  # EADDRINUSE if taken (by anyone, with or without SO_REUSEPORT)
    socks: list[socket.socket] = []
    try:
        for _ in range(n):
            s = socket.socket(family, socket.SOCK_DGRAM)
            socks.append(s)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            with contextlib.suppress(OSError):
                s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            s.bind((host, port))
            port = s.getsockname()[1]
    except OSError:
        for s in socks:
            s.close()
        raise
    return socks


def aggregate(parts: list[dict[str, Any]]) -> dict[str, Any]:
    """One stats dict from the workers' stats dicts: integers summed (counters, sessions, caps), CPU seconds
    summed, CPU per command over the summed window, solve-time percentiles of the worst worker."""
    out: dict[str, Any] = {"event": "stats", "service": "edge"}
    for p in parts:
        for k, v in p.items():
            if k in ("event", "service", "pid"):
                continue
            if k in NOT_SUMMED or isinstance(v, bool) or not isinstance(v, int | float):
                out.setdefault(k, v)
            else:
                out[k] = out.get(k, 0) + v
    for k in ("solve_ms_p99", "solve_ms_max"):
        vals = [p[k] for p in parts if p.get(k) is not None]
        if vals:
            out[k] = max(vals)
    med = [(p["solve_ms_p50"], p.get("commands_tx", 0)) for p in parts if p.get("solve_ms_p50") is not None]
    if med:
        w = sum(n for _, n in med)
        out["solve_ms_p50"] = round(sum(m * n for m, n in med) / w, 3) if w else med[0][0]
    for k in ("cpu_s", "cpu_window_s"):
        if k in out:
            out[k] = round(out[k], 4)
    if out.get("cpu_window_commands"):
        out["cpu_ms_per_command"] = round(1e3 * out["cpu_window_s"] / out["cpu_window_commands"], 3)
    else:
        out.pop("cpu_ms_per_command", None)
    return out


class Liveness:
    """Which workers have been silent for longer than ``timeout_s`` (sans-IO: the caller passes ``now``).

    :meth:`watch` a slot once its worker is ready, :meth:`beat` on each of its reports, :meth:`forget` it when it
    exits; :meth:`check` every ``check_s`` returns the slots to kill. Silence grows by the time since the previous
    check, but by at most ``2 * check_s`` per check: a supervisor that was not scheduled for a while (a loaded
    machine, a stop) wakes with its workers' beats still unread in their pipes, and must read them before it
    judges; silence counts only the time the supervisor was running to see beats."""

    def __init__(self, timeout_s: float, check_s: float = CHECK_S) -> None:
        self.timeout_s, self.check_s = timeout_s, check_s
        self.silent: dict[int, float] = {}
        self._last: float | None = None

    def watch(self, slot: int) -> None:
        self.silent[slot] = 0.0

    def beat(self, slot: int) -> None:
        if slot in self.silent:
            self.silent[slot] = 0.0

    def forget(self, slot: int) -> None:
        self.silent.pop(slot, None)

    def check(self, now: float) -> list[int]:
        step = 0.0 if self._last is None else min(max(0.0, now - self._last), 2 * self.check_s)
        self._last = now
        late = []
        for slot in self.silent:
            self.silent[slot] += step
            if self.silent[slot] > self.timeout_s:
                late.append(slot)
        for slot in late:
            del self.silent[slot]
        return late


@dataclasses.dataclass
class _Incarnation:
    pid: int
    started: float
    last: dict[str, Any] | None = None  # newest snapshot
    final: dict[str, Any] | None = None  # the stats it wrote on its way out
    ready: bool = False
    killed_silent: bool = False  # killed by the liveness check


class Supervisor:
    """Runs W workers on one port until ``stop``; :meth:`run` returns the aggregated stats."""

    def __init__(
        self,
        cfg: EdgeConfig,
        workers: int,
        key_file: str | None,
        *,
        log_level: str = "WARNING",
        stop_grace_s: float = 10.0,
        python: str = sys.executable,
    ) -> None:
        self.cfg, self.n, self.key_file, self.log_level = cfg, workers, key_file, log_level
        self.stop_grace_s, self.python = stop_grace_s, python
        self.socks: list[socket.socket] = []
        self.bound: tuple[str, int] | None = None
        self.procs: list[asyncio.subprocess.Process | None] = [None] * workers
        self.incarnations: list[list[_Incarnation]] = [[] for _ in range(workers)]
        self.restarts = 0
        self.killed_silent = 0
        self.liveness = Liveness(cfg.worker_timeout_s)
        self.steering = "4-tuple"
        self.failed: str | None = None
        self.stopping = False
        self._stop = asyncio.Event()
        self._ready = [asyncio.Event() for _ in range(workers)]
        self._cpu0 = time.process_time()

    # -- lifecycle ------------------------------------------------------------------------------
    def bind(self) -> tuple[str, int]:
        self.socks = bind_group(self.cfg.host, self.cfg.port, self.n)
        host, port = self.socks[0].getsockname()[:2]
        self.bound = (str(host), int(port))
        # each UAV to one worker by its uav_id, whatever its source port (edge_service.steering)
        self.steering = "uav_id" if self.n > 1 and steering.attach(self.socks[0], self.n) else "4-tuple"
        if self.n > 1 and self.steering != "uav_id":
            log.warning("cannot attach the uav_id steering program: a UAV whose source port changes may move worker")
        return self.bound

    @property
    def pids(self) -> list[int]:
        return [p.pid if p is not None else 0 for p in self.procs]

    def stop(self) -> None:
        self._stop.set()

    async def run(self, ready: Callable[[tuple[str, int], list[int]], None] | None = None) -> dict[str, Any]:
        if not self.socks:
            self.bind()
        assert self.bound is not None
        loops = [asyncio.ensure_future(self._keep(i)) for i in range(self.n)]
        watchdog = asyncio.ensure_future(self._watch())
        try:
            all_ready: asyncio.Future[Any] = asyncio.ensure_future(asyncio.gather(*(e.wait() for e in self._ready)))
            stopped: asyncio.Future[Any] = asyncio.ensure_future(self._stop.wait())
            await asyncio.wait({all_ready, stopped}, timeout=READY_TIMEOUT_S, return_when=asyncio.FIRST_COMPLETED)
            if not all_ready.done() and not self._stop.is_set():
                self.failed = f"the workers were not ready within {READY_TIMEOUT_S:g} s"
            all_ready.cancel()
            # a cancelled gather ends with CancelledError as its exception: read it, or asyncio logs
            # "_GatheringFuture exception was never retrieved" when the future is collected
            all_ready.add_done_callback(lambda f: f.cancelled() or f.exception())
            if self.failed is None and not self._stop.is_set() and ready is not None:
                ready(self.bound, self.pids)
            if self.failed is None:
                await stopped
            stopped.cancel()
        finally:
            self.stopping = True
            watchdog.cancel()
            await self._terminate()
            await asyncio.wait(loops, timeout=10.0)  # each slot reads its worker's last report to the end
            for t in loops:
                t.cancel()
            await asyncio.gather(*loops, return_exceptions=True)
            for s in self.socks:
                s.close()
        return self.stats()

    async def _terminate(self) -> None:
        live = [p for p in self.procs if p is not None and p.returncode is None]
        for p in live:
            with contextlib.suppress(ProcessLookupError):
                p.send_signal(signal.SIGTERM)
        if not live:
            return
        _, pending = await asyncio.wait([asyncio.ensure_future(p.wait()) for p in live], timeout=self.stop_grace_s)
        for p in live:
            if p.returncode is None:
                log.warning("worker %d did not stop within %.0f s: killed", p.pid, self.stop_grace_s)
                with contextlib.suppress(ProcessLookupError):
                    p.kill()
        if pending:
            await asyncio.wait(pending, timeout=5.0)

    async def _watch(self) -> None:
        """Every CHECK_S: kill (SIGKILL) each ready worker silent for longer than the timeout; its slot's
        :meth:`_keep` then restarts it as it would a dead one."""
        loop = asyncio.get_running_loop()
        while not self.stopping:
            await asyncio.sleep(self.liveness.check_s)
            for i in self.liveness.check(loop.time()):
                proc = self.procs[i]
                if proc is None or proc.returncode is not None or self.stopping:
                    continue
                self.killed_silent += 1
                self.incarnations[i][-1].killed_silent = True
                log.warning(
                    "edge worker %d (pid %d) silent for more than %.1f s: killed", i, proc.pid, self.liveness.timeout_s
                )
                with contextlib.suppress(ProcessLookupError):
                    proc.kill()

    # -- one worker slot --------------------------------------------------------------------------
    async def _keep(self, i: int) -> None:
        """Worker slot ``i``: start it, read its reports, restart it when it dies (with back-off)."""
        loop = asyncio.get_running_loop()
        backoff = BACKOFF_MIN_S
        while not (self.stopping or self._stop.is_set()):
            inc, proc, reports = await self._spawn(i)
            if self.stopping or self._stop.is_set():  # stopped while it started: it stops too
                with contextlib.suppress(ProcessLookupError):
                    proc.send_signal(signal.SIGTERM)
            await self._read(i, inc, reports)
            self.liveness.forget(i)
            rc = await proc.wait()
            if self.stopping:
                return
            lived = loop.time() - inc.started
            if not any(x.ready for x in self.incarnations[i]):
                self.failed = f"edge worker {i} exited with code {rc} before it was ready"
                log.error("%s", self.failed)
                self._stop.set()
                return
            self.restarts += 1
            backoff = BACKOFF_MIN_S if lived >= BACKOFF_RESET_S else backoff
            # a worker killed for its silence has been out of service for the timeout already: that counts
            wait = max(0.0, backoff - self.liveness.timeout_s) if inc.killed_silent else backoff
            log.warning("edge worker %d (pid %d) exited with code %s; restarting in %.2f s", i, inc.pid, rc, wait)
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._stop.wait(), wait)
            backoff = min(2 * backoff, BACKOFF_MAX_S)

    async def _spawn(self, i: int) -> tuple[_Incarnation, asyncio.subprocess.Process, asyncio.StreamReader]:
        loop = asyncio.get_running_loop()
        r, w = os.pipe()
        sock = self.socks[i]
        spec = {
            "fd": sock.fileno(),
            "control_fd": w,
            "key_file": self.key_file,
            "log_level": self.log_level,
            "worker": i,
            "config": config_to_json(self.cfg),
        }
        try:
            proc = await asyncio.create_subprocess_exec(
                self.python,
                "-m",
                "edge_service.worker",
                stdin=asyncio.subprocess.PIPE,
                pass_fds=(sock.fileno(), w),
            )
        finally:
            os.close(w)
        assert proc.stdin is not None
        # one line of configuration; the pipe then stays open: its EOF tells the worker the supervisor is gone
        proc.stdin.write((json.dumps(spec) + "\n").encode())
        await proc.stdin.drain()
        reader = asyncio.StreamReader(limit=1 << 22)
        await loop.connect_read_pipe(lambda: asyncio.StreamReaderProtocol(reader), os.fdopen(r, "rb", 0))
        self.procs[i] = proc
        inc = _Incarnation(proc.pid, loop.time())
        self.incarnations[i].append(inc)
        return inc, proc, reader

    async def _read(self, i: int, inc: _Incarnation, reader: asyncio.StreamReader) -> None:
        while line := await reader.readline():
            self.liveness.beat(i)  # any report is a sign of life; "beat" lines say nothing else
            event = parse_event(line)
            if event is None:
                continue
            kind = event["event"]
            if kind == "ready":
                inc.ready = True
                self.liveness.watch(i)
                self._ready[i].set()
            elif kind == "snapshot":
                inc.last = event
            elif kind == "stats":
                inc.final = event

    # -- reporting --------------------------------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        parts, per_worker, lost = [], [], 0
        for i, incs in enumerate(self.incarnations):
            mine = []
            for inc in incs:
                got = inc.final or inc.last
                if inc.final is None:
                    lost += 1
                if got is not None:
                    mine.append(got)
            parts += mine
            sub = aggregate(mine) if mine else {}
            per_worker.append(
                {
                    "worker": i,
                    "pid": incs[-1].pid if incs else None,
                    "incarnations": len(incs),
                    **{k: sub.get(k) for k in ("commands_tx", "datagrams_rx", "sessions", "cpu_s")},
                }
            )
        out = aggregate(parts)
        out.update(
            workers=self.n,
            steering=self.steering,
            worker_restarts=self.restarts,
            workers_killed_silent=self.killed_silent,
            workers_lost=lost,
            supervisor_cpu_s=round(time.process_time() - self._cpu0, 3),
            per_worker=per_worker,
        )
        if self.failed:
            out["error"] = self.failed
        return out


def config_to_json(cfg: EdgeConfig) -> dict[str, Any]:
    d = dataclasses.asdict(cfg)
    d["allow"] = sorted(cfg.allow) if cfg.allow is not None else None
    return d


def config_from_json(d: dict[str, Any]) -> EdgeConfig:
    d = dict(d)
    if d.get("allow") is not None:
        d["allow"] = frozenset(d["allow"])
    return EdgeConfig(**d)


async def supervise(
    cfg: EdgeConfig,
    workers: int,
    key_file: str | None,
    ready: Callable[[tuple[str, int], list[int]], None] | None = None,
    *,
    log_level: str = "WARNING",
) -> dict[str, Any]:
    """Bind, run W workers until SIGTERM/SIGINT, return the aggregated stats (OSError: the port)."""
    sup = Supervisor(cfg, workers, key_file, log_level=log_level)
    sup.bind()
    with on_stop_signals(sup.stop):
        return await sup.run(ready)


__all__ = ["Liveness", "Supervisor", "aggregate", "available_cpus", "bind_group", "supervise"]
