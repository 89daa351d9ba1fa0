"""The edge service's asyncio shell around :class:`~edge_service.core.EdgeCore`: one UDP socket, one timer,
solves on the event loop or in a thread pool. Every decision is the core's; this module only moves datagrams,
fires the timer at the core's :meth:`~edge_service.core.EdgeCore.next_wakeup`, runs its jobs and times them.

Where a solve runs (``--solves``): ``auto`` (the default) runs the compiled RTI step on the event loop, one solve
per loop iteration (datagrams and time-sync requests are read between two solves), because it is short and bounded
(one SQP iteration, a capped QP: a few tenths of a millisecond) and handing it to a thread cost more CPU than the
solve (measured at 50 UAVs on 2 workers, `bench edge --compare-solvers rti,rti:pool,rti-sx`, medians of 3
interleaved runs: 1.06 ms of edge CPU per command on the loop against 1.12 ms in the pool with the CPU's BLASFEO,
1.33 against 1.50 ms with casadi's; the thread hand-off, the GIL's back-and-forth between the solver thread's Python
and the loop, and the wake-ups of each). Solves that take milliseconds (the SX path: ``rti-sx``, or the fallback
where no compiler was found; ``ipopt``) and any other controller run in a ``ThreadPoolExecutor`` (``--threads``), so
the event loop keeps serving datagrams and time-sync requests while one runs (CasADi releases the GIL inside its
functions: measured, a busy loop in the main thread kept 65 % of its speed while RTI solves ran in a worker thread;
the rest of a solve is numpy and Python, holding it); on the loop, ``rti-sx`` at 50 UAVs left time-sync requests
unanswered for seconds. ``loop`` and ``pool`` force one or the other. A session's setup (a build, seconds for a long
ipopt horizon, and its cold start) always runs in the pool.

Every session of this process shares one compiled NMPC per keep-out setting (0 or 1 zone constraints per stage: at
most two builds, made once, the first before the ready line), so a session's setup is its cold start and nothing
else; each session keeps only its own warm start. Calls into one build are serialised by its lock, since
concurrent calls of one HPIPM conic or ipopt nlpsol crash the process (measured, see
:class:`edge_service.mpc.CompiledNmpc`); builds are serialised too (two concurrent builds crashed). Threads do not
add solver throughput (measured: two threads, each with its own build, took as long for twice the solves as one
thread for the solves alone): more cores are used by more processes (``edge serve --workers``,
:mod:`edge_service.supervisor`). A session whose previous solve still runs (or waits on the loop) skips its tick
(``ticks_skipped_busy``), so a slow session never queues work.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import socket
import sys
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

from edge_service.builds import controller_factory as controller_factory_for
from edge_service.builds import mpc_backend, mpc_hpipm, shared_build
from edge_service.control import Controller, ControllerFactory, Solution
from edge_service.core import CoreConfig, EdgeCore, Job, Send, SetupJob, SolveJob
from uavedge.arrays import Addr
from uavedge.configs import check_choice, check_range
from uavedge.keys import Keyring
from uavedge.runtime import on_stop_signals
from uavedge.stats import RateLimitedLog

log = logging.getLogger("uavedge.edge")


AUTO, LOOP, POOL = SOLVES_ON = ("auto", "loop", "pool")  # --solves: where a session's steady solves run
AUTO_THREADS = 2  # --threads 0: one solver thread per shared build (missions without and with keep-out zones)
WORKER_TIMEOUT_S = 2.0  # edge_service.supervisor: the liveness bound of a worker's event loop


@dataclass
class EdgeConfig(CoreConfig):
    """The core's settings plus the shell's: where to listen and how many solver threads."""

    host: str = "127.0.0.1"
    port: int = 0
    threads: int = 0  # solver threads, 0: AUTO_THREADS
    solves: str = AUTO  # where steady solves run: SOLVES_ON (see the module docstring)
    worker_timeout_s: float = WORKER_TIMEOUT_S  # `--workers W`: a worker silent this long is killed and restarted

    @property
    def heartbeat_s(self) -> float:
        """A worker's heartbeat period: eight beats per timeout, so only eight missed in a row kill it."""
        return self.worker_timeout_s / 8

    def __post_init__(self) -> None:
        super().__post_init__()
        check_range(self.port, "port", 0, 65535)
        check_range(self.threads, "threads", 0, 64)
        check_choice(self.solves, "solves", SOLVES_ON)
        check_range(self.worker_timeout_s, "worker_timeout_s", 0.5, 600.0, "s")


def _run_setup(job: SetupJob, factory: ControllerFactory) -> tuple[Controller, Solution, float]:
    """Worker thread: the session's controller (on the shared build) and its cold start, timed."""
    t0 = time.perf_counter()
    controller, cold = job.run(factory)
    return controller, cold, (time.perf_counter() - t0) * 1e3


def _run_solve(job: SolveJob) -> tuple[Solution, float]:
    """Worker thread: the solve, timed here (the caller's clock, never the solver's)."""
    t0 = time.perf_counter()
    sol = job.run()
    return sol, (time.perf_counter() - t0) * 1e3


class EdgeServer(asyncio.DatagramProtocol):
    """``await server.start()`` then ``await server.run(stop_event)``; the stats are in ``server.stats``."""

    def __init__(
        self,
        key: bytes | Keyring,
        cfg: EdgeConfig,
        clock: Callable[[], float] = time.time,
        controller_factory: ControllerFactory | None = None,
    ) -> None:
        self.cfg = cfg
        self.clock = clock
        self.core = EdgeCore(key, cfg, now=clock())
        self.stats = self.core.stats
        self.factory = controller_factory or controller_factory_for(cfg.solver, cfg.horizon)
        self._shared = controller_factory is None  # the shared builds (warm_up builds one ahead)
        self.rlog = RateLimitedLog(log)
        self.transport: asyncio.DatagramTransport | None = None
        self.bound: tuple[str, int] | None = None
        self._pool = ThreadPoolExecutor(max_workers=cfg.threads or AUTO_THREADS, thread_name_prefix="mpc")
        self._cpu0 = time.process_time()
        self._cpu_first: tuple[float, int] | None = None  # (CPU time, commands) at the newest session's welcome
        self._wake = asyncio.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._on_loop: deque[SolveJob] = deque()  # solves waiting for their turn on the event loop
        self._on_loop_scheduled = False

    # -- lifecycle ------------------------------------------------------------------------------
    async def start(self, sock: socket.socket | None = None) -> tuple[str, int]:
        """Listen on ``cfg.host:cfg.port``, or on ``sock`` (already bound: a worker's share of the port, see
        :mod:`edge_service.supervisor`); replies leave from the same socket, so from the address the UAV sent
        to."""
        self._loop = asyncio.get_running_loop()
        if sock is not None:
            transport, _ = await self._loop.create_datagram_endpoint(lambda: self, sock=sock)
        else:
            family = socket.AF_INET6 if ":" in self.cfg.host else socket.AF_INET
            transport, _ = await self._loop.create_datagram_endpoint(
                lambda: self, local_addr=(self.cfg.host, self.cfg.port), family=family
            )
        self.transport = transport
        s = transport.get_extra_info("socket")
        with contextlib.suppress(OSError):
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        host, port = s.getsockname()[:2]
        self.bound = (str(host), int(port))
        return self.bound

    async def warm_up(self) -> None:
        """Build the shared NMPC for missions without keep-out zones now (in the pool), so the first session
        costs no build. Only with the default controller factory (a test's stub needs none)."""
        if self._shared:
            loop = asyncio.get_running_loop()
            await loop.run_in_executor(self._pool, shared_build, self.cfg.solver, self.cfg.horizon, 0)

    async def run(self, stop: asyncio.Event) -> None:
        """Serve until ``stop`` is set; then say bye to every session and close the socket."""
        stopper = asyncio.ensure_future(stop.wait())
        try:
            while not stop.is_set():
                self._dispatch(self.core.due(self.clock()))
                wake = self.core.next_wakeup()
                timeout = None if wake is None else max(0.0, wake - self.clock())
                if timeout == 0.0:
                    await asyncio.sleep(0)
                    continue
                self._wake.clear()
                waiter = asyncio.ensure_future(self._wake.wait())
                await asyncio.wait({waiter, stopper}, timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
                waiter.cancel()
        finally:
            stopper.cancel()
            self._send_all(self.core.shutdown(self.clock()))
            if self.transport is not None:
                self.transport.close()
            self._pool.shutdown(wait=True, cancel_futures=True)

    def stats_extra(self) -> dict[str, Any]:
        out = self.core.stats_extra()
        out["cpu_s"] = round(time.process_time() - self._cpu0, 3)
        out["threads"] = self._pool._max_workers
        out["solves"] = self.cfg.solves
        backend = mpc_backend(self.cfg.solver, self.cfg.horizon) if self._shared else None
        if backend is not None:
            out["mpc_backend"] = backend
        lib = mpc_hpipm(self.cfg.solver, self.cfg.horizon) if self._shared else None
        if lib is not None:
            out["mpc_hpipm"] = lib  # "casadi" or the imported BLASFEO's target (edge_service/hpipm.py)
        if self._cpu_first is not None and self.stats["commands_tx"] > self._cpu_first[1]:
            # process CPU time (all threads: decoding, estimator, references, solves) per command sent, since the
            # newest session was welcomed (so cold starts are left out); the window's CPU and commands too, so a
            # supervisor can sum them over its workers
            n = self.stats["commands_tx"] - self._cpu_first[1]
            cpu = time.process_time() - self._cpu_first[0]
            out.update(cpu_ms_per_command=round(1e3 * cpu / n, 3), cpu_window_s=round(cpu, 4), cpu_window_commands=n)
        return out

    # -- datagrams ------------------------------------------------------------------------------
    def datagram_received(self, data: bytes, addr: Addr) -> None:
        try:
            self._send_all(self.core.on_datagram(data, addr, self.clock()))
        except Exception:  # a bug in one handler must not stop the service
            log.exception("handler error for a datagram from %s", addr)
        if self.core.next_wakeup() == float("-inf"):
            self._wake.set()  # a new session waits for its setup
        for err in self.core.errors:
            self.rlog.warning("core", "%s", err)
        self.core.errors.clear()

    def error_received(self, exc: Exception) -> None:
        self.stats.inc("send_errors")
        self.rlog.warning("socket-error", "socket error: %s", exc)

    def _send_all(self, sends: list[Send]) -> None:
        for s in sends:
            if self.transport is None or self.transport.is_closing():
                return
            try:
                self.transport.sendto(s.data, s.addr)
                self.stats.inc("datagrams_tx")
            except OSError as exc:
                self.stats.inc("send_errors")
                self.rlog.warning("send-error", "send to %s failed: %s", s.addr, exc)

    # -- jobs -----------------------------------------------------------------------------------
    def _dispatch(self, jobs: list[Job]) -> None:
        assert self._loop is not None
        loop = self._loop
        for job in jobs:
            fut: Future[Any]
            if isinstance(job, SetupJob):
                fut = self._pool.submit(_run_setup, job, self._build)
            elif self.solves_on_loop(job.session.controller):
                self._on_loop.append(job)
                continue
            else:
                fut = self._pool.submit(_run_solve, job)
            fut.add_done_callback(functools.partial(self._done, loop, job))
        if self._on_loop and not self._on_loop_scheduled:
            self._on_loop_scheduled = True
            loop.call_soon(self._solve_on_loop)

    def solves_on_loop(self, controller: Controller | None) -> bool:
        """Whether this controller's steady solves run on the event loop (``--solves``; ``auto``: a controller
        that says its solves are short and bounded, the compiled RTI step's)."""
        if self.cfg.solves != AUTO:
            return self.cfg.solves == LOOP
        return bool(getattr(controller, "short_solves", False))

    def _solve_on_loop(self) -> None:
        """One waiting solve, on the event loop; the next in the next loop iteration, so that the datagrams that
        came meanwhile are read between two solves."""
        self._on_loop_scheduled = False
        if not self._on_loop:
            return
        job = self._on_loop.popleft()
        fut: Future[Any] = Future()
        try:
            fut.set_result(_run_solve(job))
        except Exception as exc:  # as a solver thread's future would carry it
            fut.set_exception(exc)
        self.stats.inc("solves_on_loop")
        self._finish(job, fut)
        if self._on_loop and self._loop is not None:
            self._on_loop_scheduled = True
            self._loop.call_soon(self._solve_on_loop)

    def _done(self, loop: asyncio.AbstractEventLoop, job: Job, fut: Future[Any]) -> None:
        """Worker thread: hand the finished job back to the event loop."""
        loop.call_soon_threadsafe(self._finish, job, fut)

    def _build(self, period_s: float, zones: int) -> Controller:
        return self.factory(period_s, zones)

    def _finish(self, job: Job, fut: Future[Any]) -> None:
        now = self.clock()
        if fut.cancelled() or fut.exception() is not None:
            exc = None if fut.cancelled() else fut.exception()
            self.core.on_job_failed(job, now, repr(exc))
            self.rlog.warning("solver-error", "session %s: %s raised %r", job.session.uav_id, type(job).__name__, exc)
            return
        if isinstance(job, SetupJob):
            controller, cold, ms = fut.result()
            sends = self.core.on_setup(job, controller, now)
            if sends:
                self._cpu_first = (time.process_time(), self.stats["commands_tx"])
                log.info(
                    "session %s opened (%s, setup %.1f ms, cold start ok=%s)",
                    job.session.uav_id,
                    job.session.mission.kind,
                    ms,
                    cold.ok,
                )
        else:
            sol, ms = fut.result()
            sends = self.core.on_solution(job, sol, ms, now)
        self._send_all(sends)
        self._wake.set()


async def serve(
    key: bytes | Keyring,
    cfg: EdgeConfig,
    ready: Callable[[tuple[str, int]], None] | None = None,
    stop: asyncio.Event | None = None,
    controller_factory: ControllerFactory | None = None,
    *,
    sock: socket.socket | None = None,
    snapshot: Callable[[dict[str, Any]], None] | None = None,
    snapshot_period_s: float = 1.0,
    heartbeat: Callable[[], None] | None = None,
) -> EdgeServer:
    """Run an edge server until SIGTERM/SIGINT (or ``stop``); returns the server (its stats are final).
    ``sock``: listen on this bound socket. ``snapshot``: called every ``snapshot_period_s`` with the stats so far
    (a supervisor keeps the newest, in case the process dies). ``heartbeat``: called every ``cfg.heartbeat_s``
    from a timer of the event loop (never from a solver thread: a long solve does not stop it, a blocked loop
    does), once the server is ready; a supervisor kills a worker whose beats stop."""
    stop = stop or asyncio.Event()
    # Solver threads run some Python (warm-start shift, references) holding the GIL; a short switch interval
    # hands it back to the event loop within 1 ms instead of 5, so datagrams and time-sync replies wait less.
    sys.setswitchinterval(0.001)
    server = EdgeServer(key, cfg, controller_factory=controller_factory)
    with on_stop_signals(stop.set):
        bound = await server.start(sock)
        await server.warm_up()
        if ready is not None:
            ready(bound)
        tickers = [asyncio.ensure_future(_snapshots(server, snapshot, snapshot_period_s, stop))] if snapshot else []
        if heartbeat is not None:
            tickers.append(asyncio.ensure_future(_every(heartbeat, cfg.heartbeat_s, stop)))
        try:
            await server.run(stop)
        finally:
            for ticker in tickers:
                ticker.cancel()
    return server


async def _every(call: Callable[[], None], period_s: float, stop: asyncio.Event) -> None:
    while not stop.is_set():
        call()
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), period_s)


async def _snapshots(
    server: EdgeServer, snapshot: Callable[[dict[str, Any]], None], period_s: float, stop: asyncio.Event
) -> None:
    while not stop.is_set():
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), period_s)
        if not stop.is_set():
            snapshot(server.stats.as_dict(**server.stats_extra()))
