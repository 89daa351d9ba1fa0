"""The edge service's asyncio shell: one UDP socket, per-session tick tasks, solves in a thread pool.

Everything that decides lives in sans-IO classes (:mod:`edge_service.session`, :mod:`edge_service.estimator`,
:mod:`edge_service.mpc`, :mod:`uavedge.wire`); this module only moves datagrams and fires timers.

Concurrency: CasADi 3.8 releases the GIL while a CasADi function runs (measured: a 1 ms ``time.sleep`` loop in
the main thread kept a 1.07 ms median while 25-95 ms ipopt solves ran in a worker thread), so solves run in a
``ThreadPoolExecutor`` and the event loop keeps serving datagrams and time-sync requests meanwhile. Each session
owns its controller (its own warm start, never solved by two threads at once); a session whose previous solve
is still running skips the tick (counted as ``ticks_skipped_busy``), so a slow session never queues work or
delays the others beyond sharing the pool.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal
import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from edge_service.session import IGNORE, REPEAT, REPLACE, Session, SessionTable, TickJob, cold_start_state
from uavedge.params import CRAZYFLIE, MPC_DT_S, MPC_HORIZON
from uavedge.stats import RateLimitedLog, Stats
from uavedge.wire import BYE, COMMAND, HELLO, STATE, TIME_SYNC, UAV_TO_EDGE, WELCOME, Opener, Rejected, Sealer

log = logging.getLogger("uavedge.edge")

EXTRA_COUNTERS = (
    "hello_rx",
    "hello_repeat",
    "hello_ignored",
    "hello_bad_mission",
    "sessions_opened",
    "sessions_replaced",
    "sessions_closed",
    "sessions_expired",
    "states_rx",
    "states_kept",
    "states_stale",
    "states_no_session",
    "time_sync_replies",
    "bye_rx",
    "bye_tx",
    "ticks",
    "ticks_skipped_busy",
    "ticks_no_state",
    "commands_tx",
    "solves_ok",
    "solves_overrun",
    "solves_failed",
    "solver_errors",
    "send_errors",
    "no_l_u",
)


@dataclass
class EdgeConfig:
    host: str = "127.0.0.1"
    port: int = 0
    solver: str = "rti"
    horizon: int = MPC_HORIZON
    rate_hz: float = 1.0 / MPC_DT_S
    idle_timeout_s: float = 10.0
    workers: int = 0  # 0: one per CPU
    estimator: str = "model"
    lookahead_s: float = 0.0
    max_state_age_s: float = 1.0
    send_plan: bool = True


_BUILD_LOCK = threading.Lock()


def _default_controller_factory(cfg: EdgeConfig, period_s: float):
    from edge_service.mpc import Controller  # lazy: CasADi

    return Controller(cfg.solver, horizon=cfg.horizon, dt=MPC_DT_S, period_s=period_s)


def _build(factory, cfg: EdgeConfig, period_s: float):
    """Build one controller. CasADi is not thread-safe while it constructs functions and loads solver plugins
    (two sessions opening at once crashed the process), so builds are serialised; solves of distinct
    controllers do run concurrently."""
    with _BUILD_LOCK:
        return factory(cfg, period_s)


def _solve(controller, mission, job: TickJob, horizon: int):
    """Runs in a worker thread: horizon references (Eq. 2) then the solve."""
    from edge_service.mpc import horizon_refs

    refs = horizon_refs(mission, job.t_mission, horizon, MPC_DT_S, controller.params)
    return controller.solve(job.x0, job.u_prev, refs)


class EdgeServer(asyncio.DatagramProtocol):
    """``await server.start()`` then ``await server.run(stop_event)``; the stats are in ``server.stats``."""

    def __init__(
        self,
        key: bytes,
        cfg: EdgeConfig,
        clock: Callable[[], float] = time.time,
        controller_factory: Callable[[EdgeConfig, float], Any] | None = None,
    ) -> None:
        self.cfg = cfg
        self.clock = clock
        self.opener = Opener(key, UAV_TO_EDGE)
        self.sealer = Sealer(key, "edge")
        self.stats = Stats("edge", EXTRA_COUNTERS)
        self.table = SessionTable(cfg.rate_hz, CRAZYFLIE, cfg.estimator, cfg.lookahead_s)
        self.factory = controller_factory or _default_controller_factory
        self.solve_ms: deque[float] = deque(maxlen=200_000)
        self.rlog = RateLimitedLog(log)
        self.transport: asyncio.DatagramTransport | None = None
        self.bound: tuple[str, int] | None = None
        self._pool = ThreadPoolExecutor(max_workers=cfg.workers or os.cpu_count() or 2, thread_name_prefix="mpc")
        self._tasks: dict[str, asyncio.Task] = {}
        self._cpu0 = time.process_time()
        self._cpu_first: tuple[float, int] | None = None  # (CPU time, commands) at the last session's welcome
        self._tg: asyncio.TaskGroup | None = None
        self._loop: asyncio.AbstractEventLoop | None = None

    # -- lifecycle ------------------------------------------------------------------------------
    async def start(self) -> tuple[str, int]:
        self._loop = asyncio.get_running_loop()
        family = socket.AF_INET6 if ":" in self.cfg.host else socket.AF_INET
        self.transport, _ = await self._loop.create_datagram_endpoint(
            lambda: self, local_addr=(self.cfg.host, self.cfg.port), family=family
        )
        sock = self.transport.get_extra_info("socket")
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.bound = sock.getsockname()[:2]
        return self.bound

    async def run(self, stop: asyncio.Event) -> None:
        """Serve until ``stop`` is set; then cancel the session tasks and close the socket."""
        try:
            async with asyncio.TaskGroup() as tg:
                self._tg = tg
                janitor = tg.create_task(self._janitor())
                await stop.wait()
                janitor.cancel()
                for t in list(self._tasks.values()):
                    t.cancel()
                self._say_bye()
        finally:
            self._tg = None
            if self.transport is not None:
                self.transport.close()
            self._pool.shutdown(wait=True, cancel_futures=True)

    def _say_bye(self) -> None:
        """Tell every UAV its session ends (the agent then says hello again, to this edge's successor)."""
        for s in list(self.table.sessions.values()):
            if s.ready and self._send(BYE, {}, s.uav_id, s.state_addr or s.addr):
                self.stats.inc("bye_tx")

    def stats_extra(self) -> dict[str, Any]:
        arr = np.array(self.solve_ms) if self.solve_ms else None
        cpu = time.process_time() - self._cpu0
        out: dict[str, Any] = {
            "sessions": len(self.table),
            "solver": self.cfg.solver,
            "horizon": self.cfg.horizon,
            "cpu_s": round(cpu, 3),
        }
        if self._cpu_first is not None and self.stats["commands_tx"] > self._cpu_first[1]:
            # process CPU time (all threads: decoding, estimator, references, solves) per command sent, since the
            # newest session was welcomed (so controller builds and cold starts are left out)
            n = self.stats["commands_tx"] - self._cpu_first[1]
            out["cpu_ms_per_command"] = round(1e3 * (time.process_time() - self._cpu_first[0]) / n, 3)
        if arr is not None:
            out.update(
                solve_ms_median=round(float(np.median(arr)), 3),
                solve_ms_p99=round(float(np.percentile(arr, 99)), 3),
                solve_ms_max=round(float(arr.max()), 3),
            )
        return out

    # -- datagrams ------------------------------------------------------------------------------
    def datagram_received(self, data: bytes, addr: Any) -> None:
        t_rx = self.clock()
        self.stats.inc("datagrams_rx")
        try:
            msg = self.opener.open(data)
        except Rejected as rej:
            self.stats.inc(f"rejected_{rej.reason}")
            self.rlog.warning(f"reject-{rej.reason}", "dropped datagram from %s: %s", addr, rej)
            return
        except Exception as exc:
            self.stats.inc("rejected_malformed")
            self.rlog.warning("reject-internal", "dropped datagram from %s: %r", addr, exc)
            return
        self.stats.inc("accepted")
        try:
            if msg.type == TIME_SYNC:
                self._reply_time_sync(msg, addr, t_rx)
            elif msg.type == STATE:
                self._on_state(msg, addr, t_rx)
            elif msg.type == HELLO:
                self._on_hello(msg, addr, t_rx)
            elif msg.type == BYE:
                self._on_bye(msg, t_rx)
        except Exception:
            log.exception("handler error for %s from %s", msg.type, addr)

    def error_received(self, exc: Exception) -> None:
        self.stats.inc("send_errors")
        self.rlog.warning("socket-error", "socket error: %s", exc)

    def _send(self, mtype: str, body: dict, uav_id: str, addr: Any) -> bool:
        if self.transport is None or self.transport.is_closing():
            return False
        try:
            self.transport.sendto(self.sealer.seal(mtype, body, self.clock(), uav_id=uav_id), addr)
            return True
        except (OSError, ValueError) as exc:
            self.stats.inc("send_errors")
            self.rlog.warning("send-error", "send %s to %s failed: %s", mtype, addr, exc)
            return False

    def _reply_time_sync(self, msg, addr, t_rx: float) -> None:
        if "t2" in msg.body:
            return  # a reply travelling the wrong way; requests carry t1 only
        s = self.table.get(msg.uav_id)
        if s is not None and s.epoch == msg.epoch:
            s.last_seen = t_rx
        t3 = self.clock()
        if self._send(TIME_SYNC, {"t1": msg.body["t1"], "t2": t_rx, "t3": t3}, msg.uav_id, addr):
            self.stats.inc("time_sync_replies")

    def _on_state(self, msg, addr, t_rx: float) -> None:
        self.stats.inc("states_rx")
        s = self.table.get(msg.uav_id)
        if s is None:
            self.stats.inc("states_no_session")
            return
        self.stats.inc("states_kept" if s.on_state(msg, addr, t_rx) else "states_stale")

    def _on_hello(self, msg, addr, t_rx: float) -> None:
        self.stats.inc("hello_rx")
        if self._tg is None:  # not serving (yet, or any more): the UAV will repeat its hello
            self.stats.inc("hello_ignored")
            return
        decision = self.table.classify_hello(msg)
        if decision == IGNORE:
            self.stats.inc("hello_ignored")
            return
        if decision == REPEAT:
            s = self.table.get(msg.uav_id)
            self.stats.inc("hello_repeat")
            s.last_seen = t_rx
            s.addr = addr
            if s.ready:
                self._send(WELCOME, s.welcome_body(self.cfg.solver), s.uav_id, addr)
            return
        try:
            s = self.table.open(msg, addr, t_rx)
        except ValueError as exc:
            self.stats.inc("hello_bad_mission")
            self.rlog.warning("bad-mission", "hello from %s (%s): %s", msg.uav_id, addr, exc)
            return
        self.stats.inc("sessions_replaced" if decision == REPLACE else "sessions_opened")
        old = self._tasks.pop(s.uav_id, None)
        if old is not None:
            old.cancel()
        self._tasks[s.uav_id] = self._tg.create_task(self._session_loop(s))

    def _on_bye(self, msg, t_rx: float) -> None:
        self.stats.inc("bye_rx")
        s = self.table.get(msg.uav_id)
        if s is not None and s.epoch == msg.epoch:
            self._close(s.uav_id, "sessions_closed")

    def _close(self, uav_id: str, counter: str) -> None:
        if self.table.close(uav_id) is not None:
            self.stats.inc(counter)
        t = self._tasks.pop(uav_id, None)
        if t is not None:
            t.cancel()

    # -- timers ---------------------------------------------------------------------------------
    async def _janitor(self) -> None:
        period = max(0.05, min(1.0, self.cfg.idle_timeout_s / 4))
        while True:
            await asyncio.sleep(period)
            for uav_id in self.table.expired(self.clock(), self.cfg.idle_timeout_s):
                log.info("session %s expired", uav_id)
                self._close(uav_id, "sessions_expired")

    async def _session_loop(self, s: Session) -> None:
        """Cold start, welcome, then one tick per period until the session closes."""
        loop = asyncio.get_running_loop()
        try:
            s.controller = await loop.run_in_executor(self._pool, _build, self.factory, self.cfg, s.period_s)
            from edge_service.mpc import horizon_refs

            x0 = cold_start_state(s.mission)
            refs = horizon_refs(s.mission, 0.0, self.cfg.horizon, MPC_DT_S)
            sol = await loop.run_in_executor(self._pool, s.controller.solve, x0, CRAZYFLIE.u_hover, refs)
            log.info(
                "session %s opened (%s, cold start %.1f ms, %s)", s.uav_id, s.mission.kind, sol.solve_ms, sol.status
            )
        except asyncio.CancelledError:
            raise
        except Exception:
            log.exception("session %s: controller setup failed", s.uav_id)
            self.stats.inc("solver_errors")
            self.table.close(s.uav_id)
            return
        if s.closed:
            return
        s.ready = True
        self._cpu_first = (time.process_time(), self.stats["commands_tx"])
        self._send(WELCOME, s.welcome_body(self.cfg.solver), s.uav_id, s.addr)
        next_t = loop.time()
        while not s.closed:
            next_t += s.period_s
            delay = next_t - loop.time()
            if delay < -s.period_s:  # the loop fell behind by more than a period: re-anchor, do not burst
                next_t = loop.time()
                delay = 0.0
            await asyncio.sleep(max(0.0, delay))
            self._tick(s)

    def _tick(self, s: Session) -> None:
        self.stats.inc("ticks")
        before = dict(s.counters)
        job = s.plan_tick(self.clock(), self.cfg.max_state_age_s)
        if job is None:
            if s.counters["skipped_busy"] > before["skipped_busy"]:
                self.stats.inc("ticks_skipped_busy")
            else:
                self.stats.inc("ticks_no_state")
            return
        if job.estimate.l_u_raw is None:
            self.stats.inc("no_l_u")
        fut = self._loop.run_in_executor(self._pool, _solve, s.controller, s.mission, job, self.cfg.horizon)
        fut.add_done_callback(lambda f: self._finish(s, job, f))

    def _finish(self, s: Session, job: TickJob, fut) -> None:
        if fut.cancelled():
            s.solve_aborted()
            return
        exc = fut.exception()
        if exc is not None:
            s.solve_aborted()
            self.stats.inc("solver_errors")
            self.rlog.warning("solver-error", "session %s: solve raised %r", s.uav_id, exc)
            return
        sol = fut.result()
        if s.closed:
            s.solve_aborted()
            return
        self.solve_ms.append(sol.solve_ms)
        self.stats.inc(f"solves_{sol.status}")
        body = s.command_body(job, sol, self.clock(), self.cfg.send_plan)
        if self._send(COMMAND, body, s.uav_id, s.state_addr or s.addr):
            self.stats.inc("commands_tx")


async def serve(
    key: bytes,
    cfg: EdgeConfig,
    ready: Callable[[tuple[str, int]], None] | None = None,
    stop: asyncio.Event | None = None,
) -> EdgeServer:
    """Run an edge server until SIGTERM/SIGINT (or ``stop``); returns the server (its stats are final)."""
    stop = stop or asyncio.Event()
    loop = asyncio.get_running_loop()
    # Solver threads run some Python (warm-start shift, references) holding the GIL; a short switch interval
    # hands it back to the event loop within 1 ms instead of 5, so datagrams and time-sync replies wait less.
    sys.setswitchinterval(0.001)
    installed = []
    for sig in (signal.SIGTERM, signal.SIGINT):
        try:
            loop.add_signal_handler(sig, stop.set)
            installed.append(sig)
        except (NotImplementedError, RuntimeError, ValueError):
            pass
    server = EdgeServer(key, cfg)
    try:
        bound = await server.start()
        if ready is not None:
            ready(bound)
        await server.run(stop)
    finally:
        for sig in installed:
            loop.remove_signal_handler(sig)
    return server
