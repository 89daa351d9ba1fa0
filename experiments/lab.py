"""The virtual-time lab: the real :class:`~uav_agent.agent.AgentCore` and the real
:class:`~edge_service.core.EdgeCore` (with a real or stub controller) on one virtual clock, over an impaired
link model, with no sockets and no sleeping. A 60 s mission runs in seconds, so policies can be compared over
whole scenarios and many seeds.

Time: one virtual clock ``s`` (seconds from the start). The agent's clock is ``s + agent_offset``, the edge's
``s + edge_offset`` (they never agree unless told to); mission (and profile) time is ``s - warmup``.

A solve takes ``solve_s`` virtual seconds (fixed, so runs are reproducible), or its measured CPU time with
``solve_s="measured"`` (a slower machine's solves), or its measured wall time with ``solve_s="wall"`` (a loaded
machine's too: the lab process is preempted as the real edge is, so the lab feels the machine's load as real
time does; neither is reproducible to the bit). The command leaves the edge ``dispatch_s`` later (the real
edge's hop of each solve to its thread pool and back), and every datagram arrives ``hop_s`` after the link
delivers it (the real-time stack's own cost: event loops, sockets, the relay's forwarding); :func:`run_virtual`
charges both as measured in real time (:data:`HOP_S`, :data:`DISPATCH_S`).

Links are objects with ``uplink(t, size)`` and ``downlink(t, size)`` returning the departure times of a datagram
sent at profile time ``t`` (empty: lost), and ``sinr_db(t)``.
"""

from __future__ import annotations

import dataclasses
import heapq
import itertools
import math
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from edge_service.builds import controller_factory
from edge_service.control import ControllerFactory
from edge_service.core import CoreConfig, EdgeCore, Job, SetupJob
from experiments.config import RunConfig, SolveTime, default_out_dir
from netem_profiles.engine import Verdict
from uav_agent.agent import AgentCore
from uav_agent.config import AgentConfig
from uavedge import atomic, modem_feed
from uavedge.arrays import Vec
from uavedge.telemetry import Mode, Reason


class Link(Protocol):
    """Both directions of one UAV's link, at profile time ``t`` (seconds; negative before the origin): the
    verdict's departures (empty: lost), and the SINR the modem feed reports. The one implementation is
    :class:`netem_profiles.link.ProfileLink` (the relay's semantics, from a profile)."""

    def uplink(self, t: float, size: int) -> Verdict: ...

    def downlink(self, t: float, size: int) -> Verdict: ...

    def sinr_db(self, t: float) -> float | None: ...


def nominal_link(seed: int | str = 0) -> Link:
    """The shipped ``nominal`` profile's link."""
    from netem_profiles.link import ProfileLink
    from netem_profiles.profile import load_profile

    return ProfileLink(load_profile("nominal"), seed)


@dataclass
class SimResult:
    rows: list[dict[str, Any]]
    stats: dict[str, Any]
    agent: AgentCore
    edge_stats: dict[str, Any]
    link: Link | None = None

    def switch_times(self, to: str = Mode.ONBOARD) -> list[float]:
        """Mission times of switches to ``to`` (the first edge engagement is not a switch)."""
        out = []
        for a, b in itertools.pairwise(self.rows):
            if a["mode"] != b["mode"] and b["mode"] == to and b["reason"] != Reason.ENGAGED:
                out.append(b["t"])
        return out

    def column(self, name: str) -> Vec:
        return np.array([np.nan if r.get(name) is None else r[name] for r in self.rows], dtype=float)


@dataclass
class _Edge:
    """One edge process of a virtual run: its core (None while dead), its link to the agent, its generation
    (bumped on a restart: the old process's pending results are dropped), its scheduled wakeup."""

    index: int
    link: Link
    core: EdgeCore | None
    down: tuple[float, float] | None = None
    generation: int = 0
    wake: float | None = None
    last_stats: dict[str, Any] = field(default_factory=dict)  # its counters when it last died


@dataclass
class _Lab:
    """The event loop of one virtual run: a heap of (virtual time, order, kind, data) events, one handler per
    kind (:meth:`run`). Virtual time ``s`` is seconds from the start; the agent's clock is ``s + agent_offset``,
    the edges' ``s + edge_offset``, mission (and profile) time ``s - warmup``."""

    agent: AgentCore
    edges: list[_Edge]
    key: bytes
    edge_cfg: CoreConfig
    factory: ControllerFactory
    warmup: float
    agent_offset: float
    edge_offset: float
    solve_s: SolveTime
    setup_s: float
    edge_stalls: tuple[tuple[float, float], ...]
    on_row: Callable[[dict[str, Any]], None] | None
    sinr_link: Link
    events: list[tuple[float, int, str, Any]] = field(default_factory=list)
    order: Any = field(default_factory=itertools.count)
    rows: list[dict[str, Any]] = field(default_factory=list)
    hop_s: float = 0.0  # each datagram's cost in the real-time stack beyond the link (see HOP_S)
    dispatch_s: float = 0.0  # the edge's hop of a solve to its pool and back (see DISPATCH_S)

    def push(self, s: float, kind: str, data: Any = None) -> None:
        heapq.heappush(self.events, (s, next(self.order), kind, data))

    def up(self, edge: _Edge, s: float, data: bytes) -> None:
        t = s - self.warmup
        for dep in edge.link.uplink(t, len(data)).departures:
            self.push(max(dep + self.warmup, s) + self.hop_s, "to_edge", (edge.index, data))

    def down(self, edge: _Edge, s: float, data: bytes) -> None:
        t = s - self.warmup
        for dep in edge.link.downlink(t, len(data)).departures:
            self.push(max(dep + self.warmup, s) + self.hop_s, "to_agent", (edge.index, data))

    def run(self, end: float) -> None:
        """Every event up to virtual time ``end``, in time order (ties in the order they were pushed)."""
        handlers: dict[str, Callable[[float, Any], None]] = {
            "agent": self._agent,
            "to_edge": self._to_edge,
            "edge_wake": self._edge_wake,
            "setup_done": self._edge_result,
            "solved": self._edge_result,
            "to_agent": self._to_agent,
            "sinr": self._sinr,
        }
        while self.events:
            s, _, kind, data = heapq.heappop(self.events)
            if s > end + 1e-9:
                break
            self._life(s)
            handlers[kind](s, (kind, data) if kind in ("setup_done", "solved") else data)

    # -- the edges: their life, their wakeups, their jobs ---------------------------------------------------
    def _life(self, s: float) -> None:
        """Kill an edge entering its dead window, restart one leaving it (a new process: new epoch, no session)."""
        t_m = s - self.warmup
        for e in self.edges:
            if e.down is None:
                continue
            dead = e.down[0] <= t_m < e.down[1]
            if e.core is not None and dead:
                e.last_stats = e.core.stats.as_dict(**e.core.stats_extra())
                e.core, e.generation, e.wake = None, e.generation + 1, None
            elif e.core is None and not dead:
                e.core = EdgeCore(self.key, self.edge_cfg, now=s + self.edge_offset)

    def _schedule(self, e: _Edge, s: float) -> None:
        if e.core is None:
            return
        w = e.core.next_wakeup()
        if w is None:
            return
        ws = max(s, w - self.edge_offset)
        if e.wake is None or ws < e.wake - 1e-12:
            e.wake = ws
            self.push(ws, "edge_wake", (e.index, e.generation))

    def _jobs(self, e: _Edge, s: float, jobs: list[Job]) -> None:
        for job in jobs:
            if isinstance(job, SetupJob):
                controller_obj, _ = job.run(self.factory)
                self.push(s + self.setup_s, "setup_done", (e.index, e.generation, job, controller_obj))
                continue
            t0, w0 = time.process_time(), time.perf_counter()
            sol = job.run()
            cpu, wall = time.process_time() - t0, time.perf_counter() - w0
            dt = cpu if self.solve_s == "measured" else wall if self.solve_s == "wall" else float(self.solve_s)
            t_m = s - self.warmup
            for a, b in self.edge_stalls:
                if a <= t_m < b:
                    dt = max(dt, b - t_m)
            self.push(s + dt + self.dispatch_s, "solved", (e.index, e.generation, job, sol, dt * 1e3))

    # -- the handlers ---------------------------------------------------------------------------------------
    def _agent(self, s: float, _: Any) -> None:
        agent, now = self.agent, s + self.agent_offset
        if agent.done(now):  # the flight is over: the agent says bye and stops, as its shell does
            for e in self.edges:
                self.up(e, s, agent.bye(now))
            return
        out, row = agent.step(now)
        for i, d in out:
            self.up(self.edges[i], s, d)
        if row is not None and row["t"] >= 0:
            self.rows.append(row)
            if self.on_row is not None:
                self.on_row(row)
        cfg = agent.cfg
        self.push(s + 1.0 / max(cfg.sensor_rate, cfg.control_rate), "agent")

    def _to_edge(self, s: float, data: tuple[int, bytes]) -> None:
        e = self.edges[data[0]]
        if e.core is not None:
            for send in e.core.on_datagram(data[1], "uav", s + self.edge_offset):
                self.down(e, s, send.data)
            self._schedule(e, s)

    def _edge_wake(self, s: float, data: tuple[int, int]) -> None:
        e = self.edges[data[0]]
        if e.core is not None and data[1] == e.generation:
            e.wake = None
            self._jobs(e, s, e.core.due(s + self.edge_offset))
            self._schedule(e, s)

    def _edge_result(self, s: float, event: tuple[str, Any]) -> None:
        kind, (i, gen, job, *rest) = event
        e = self.edges[i]
        if e.core is None or gen != e.generation:
            return  # a dead or restarted process's result: lost with it
        if kind == "setup_done":
            sends = e.core.on_setup(job, rest[0], s + self.edge_offset)
        else:
            sends = e.core.on_solution(job, rest[0], rest[1], s + self.edge_offset)
        for send in sends:
            self.down(e, s, send.data)
        self._schedule(e, s)

    def _to_agent(self, s: float, data: tuple[int, bytes]) -> None:
        self.agent.on_datagram(data[1], s + self.agent_offset, edge=data[0])

    def _sinr(self, s: float, _: Any) -> None:
        if self.agent.cfg.sinr_enabled:
            sinr = self.sinr_link.sinr_db(s - self.warmup)
            self.agent.on_sinr(modem_feed.encode(sinr, s), s + self.agent_offset)
        self.push(s + modem_feed.FEED_PERIOD_S, "sinr")


def simulate(
    cfg: AgentConfig,
    link: Link | None = None,
    *,
    key: bytes = b"k" * 32,
    controller: ControllerFactory | None = None,
    edge_cfg: CoreConfig | None = None,
    agent_offset: float = 0.0,
    edge_offset: float = 1000.0,
    solve_s: SolveTime = 0.005,
    setup_s: float = 0.1,
    warmup: float = 1.0,
    edge_down: tuple[float, float] | None = None,
    edge_stalls: tuple[tuple[float, float], ...] = (),
    on_row: Callable[[dict[str, Any]], None] | None = None,
    agent_phase: float = 0.0,
    feed_phase: float = 0.0,
    links: list[Link] | None = None,
    edges_down: dict[int, tuple[float, float]] | None = None,
    hop_s: float = 0.0,
    dispatch_s: float = 0.0,
) -> SimResult:
    """Run one mission in virtual time. Mission t = 0 is at virtual ``warmup`` (the agent hovers before).

    ``controller``: the edge sessions' controller factory (default: the real NMPC on the shared builds,
    :func:`edge_service.builds.controller_factory`).
    ``on_row`` sees each telemetry row as it is made (the CSV writer, a progress display). ``agent_phase`` and
    ``feed_phase`` delay the agent's first step and the first SINR report (real processes start at arbitrary
    times relative to the mission's origin).
    ``edge_down = (a, b)``: the edge process is dead from mission time a to b and comes back as a fresh
    process (new epoch; ``b = inf``: it never comes back). ``edge_stalls``: windows of mission time in which
    the edge is alive (it answers time sync) but its solves do not finish before the window ends (a loaded edge
    skipping ticks).
    Redundant edges: ``links`` gives one link per edge (``cfg.edges`` of them; the SINR feed is the first
    link's), ``edges_down`` the dead window of each edge by index (``edge_down`` is edge 0's).
    ``hop_s``, ``dispatch_s``: the real-time stack's costs (see the module's docstring); 0: none.
    """
    n = max(1, cfg.edges)
    if links is None:
        links = [link or nominal_link()]
    if len(links) != n:
        raise ValueError(f"{n} edges need {n} links, got {len(links)}")
    down = dict(edges_down or {})
    if edge_down is not None:
        down[0] = edge_down
    ecfg = edge_cfg or CoreConfig()
    cfg = dataclasses.replace(cfg, clock_offset=agent_offset, start_at=warmup + agent_offset)
    agent = AgentCore(cfg, key, now=agent_offset)
    edges = [_Edge(i, lk, EdgeCore(key, ecfg, now=edge_offset), down.get(i)) for i, lk in enumerate(links)]
    lab = _Lab(
        agent,
        edges,
        key,
        ecfg,
        controller or controller_factory(),
        warmup,
        agent_offset,
        edge_offset,
        solve_s,
        setup_s,
        edge_stalls,
        on_row,
        links[0],
        hop_s=hop_s,
        dispatch_s=dispatch_s,
    )
    lab.push(agent_phase, "agent")
    lab.push(feed_phase, "sinr")
    lab.run(warmup + cfg.duration)
    first = edges[0].core
    edge_stats = first.stats.as_dict(**first.stats_extra()) if first is not None else edges[0].last_stats
    return SimResult(lab.rows, agent.stats.as_dict(), agent, edge_stats, links[0])


# ------------------------------------------------------------------------------------------------------------
# A scenario run in virtual time: the same run as `scenario run`, with the profile's real link and no sockets
# ------------------------------------------------------------------------------------------------------------

VIRTUAL_EPOCH = 1_767_225_600.0  # mission clocks start here (2026-01-01T00:00:00Z): unix_t stays reproducible
WARMUP_S = 2.0  # before mission t = 0 the agent hovers, says hello, is welcomed (the runner gives it ~4 s)
# What real time costs beyond the link and the solve, which virtual time would otherwise leave out (issue 23;
# medians of a traced real run of `nominal` on the project's 2-core machine, edge and agent processes, the relay
# between): each datagram's trip through its sender's and receiver's event loops, the sockets and the relay's
# forwarding (uplink 2.0 ms, downlink 1.4 ms beyond netem's delay), and the edge's hop of each solve to its thread
# pool and back to its event loop (0.36 + 0.31 ms).
HOP_S = 0.0017
DISPATCH_S = 0.0007


def run_virtual(
    cfg: RunConfig, *, write: bool = True, progress: Callable[[dict[str, Any]], None] | None = None
) -> dict[str, Any]:
    """Fly ``cfg`` in virtual time: the real agent core and the real edge core built from ``cfg.agent`` and
    ``cfg.edge`` (the very configs a real-time run hands its processes), the real NMPC, the profile's real link
    (:class:`netem_profiles.link.ProfileLink`, the relay's semantics and seeds), one virtual clock. Writes the run
    folder as `scenario run` does (config.json, telemetry.csv, summary.json with ``"clock": "virtual"``, plots)
    unless ``write`` is False; returns the summary."""
    from netem_profiles.link import ProfileLink
    from uav_agent.telemetry import CsvLog

    agent_cfg = cfg.agent
    profile_links = [ProfileLink(cfg.loaded_profile, cfg.seed, i) for i in range(cfg.edges)]  # own streams each
    run_dir = Path(cfg.out_dir) if cfg.out_dir else default_out_dir(cfg.profile, cfg.policy)
    stream = None
    if write:
        run_dir.mkdir(parents=True, exist_ok=True)
        atomic.write_json(run_dir / "config.json", cfg.to_json(), indent=1)
        stream = open(run_dir / "telemetry.csv", "w", newline="")  # noqa: SIM115 - closed below
    csv_log = CsvLog(stream) if stream is not None else None

    def on_row(row: dict[str, Any]) -> None:
        if csv_log is not None:
            csv_log.write(row)
        if progress is not None:
            progress(row)

    phases = random.Random(f"lab-phases/{cfg.seed}")  # where the agent's ticks and the SINR feed fall, per seed
    agent_phase = phases.uniform(0.0, 1.0 / max(agent_cfg.sensor_rate, agent_cfg.control_rate))
    feed_phase = phases.uniform(0.0, modem_feed.FEED_PERIOD_S)
    try:
        res = simulate(
            agent_cfg,
            key=b"virtual-lab-key-".ljust(32, b"."),
            controller=controller_factory(cfg.edge.solver, cfg.edge.horizon),
            edge_cfg=cfg.edge,
            agent_offset=VIRTUAL_EPOCH - WARMUP_S + agent_cfg.clock_offset,
            edge_offset=VIRTUAL_EPOCH - WARMUP_S,
            solve_s=cfg.solve_time,
            warmup=WARMUP_S,
            on_row=on_row,
            agent_phase=agent_phase,
            feed_phase=feed_phase,
            links=list(profile_links),
            edges_down={i: (t, math.inf) for i, t in cfg.kill_edges},
            hop_s=HOP_S,
            dispatch_s=DISPATCH_S,
        )
    finally:
        if stream is not None:
            stream.close()
    return _virtual_summary(cfg, res, profile_links[0], run_dir, write)


def _virtual_summary(cfg: RunConfig, res: SimResult, link: Any, run_dir: Path, write: bool) -> dict[str, Any]:
    """The run's summary, as `scenario run` writes it, from a virtual run's rows and counters."""
    from experiments.results import write_run_summary
    from experiments.summary import telemetry_from_rows

    ok_exit = {"code": 0, "killed": False}
    core = res.agent
    counters = {
        "edge": {"event": "stats", **res.edge_stats},
        "relay": {"event": "stats", "service": "relay", **link.stats.as_dict()},
        "uav": core.stats.as_dict(policy=cfg.policy, uav_id=cfg.agent.uav_id, rows=len(res.rows), mode=core.mode),
    }
    extra: dict[str, Any] = {
        "clock": "virtual",
        "solve_time": cfg.solve_time,
        "host": {"hop_s": HOP_S, "dispatch_s": DISPATCH_S},
        "fallback": cfg.fallback,
        "plant": cfg.plant,
        "agent_args": list(cfg.agent_args),
        "edge_args": list(cfg.edge_args),
        "interrupted": False,
    }
    if cfg.edges > 1 or cfg.kill_edges:
        extra.update(edges=cfg.edges, kill_edges=[list(k) for k in cfg.kill_edges])
    killed = dict(cfg.kill_edges)
    staged = []
    if len(killed) == cfg.edges:  # every edge dies: from the last death on, no edge is left
        t_dead = max(killed.values())
        if t_dead < cfg.duration_s:
            staged.append({"t_start": t_dead, "t_end": cfg.duration_s, "kind": "edge", "label": "every edge down"})
    return write_run_summary(
        run_dir,
        impairments=staged,
        profile=cfg.loaded_profile,
        profile_name=cfg.profile,
        policy=cfg.policy,
        mission=cfg.mission,
        mission_obj=cfg.agent.mission,
        duration=cfg.duration_s,
        seed=cfg.seed,
        counters=counters,
        exits={"edge": ok_exit, "relay": ok_exit, "uav": ok_exit},
        errors=[],
        extra=extra,
        plots=cfg.plots,
        telemetry=telemetry_from_rows(res.rows),
        write=write,
    )
