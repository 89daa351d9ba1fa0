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

from edge_service.control import Controller, ControllerFactory
from edge_service.core import CoreConfig, EdgeCore, Job, SetupJob
from netem_profiles.engine import Verdict
from uav_agent.agent import AgentConfig, AgentCore
from uavedge import modem_feed
from uavedge.arrays import Vec
from uavedge.telemetry import Mode, Reason


class Link(Protocol):
    """Both directions of one UAV's link, at profile time ``t`` (seconds; negative before the origin): the
    verdict's departures (empty: lost), and the SINR the modem feed reports. The real one is
    :class:`netem_profiles.link.ProfileLink` (the relay's semantics); :class:`PhaseLink` is a unit-test model."""

    def uplink(self, t: float, size: int) -> Verdict: ...

    def downlink(self, t: float, size: int) -> Verdict: ...

    def sinr_db(self, t: float) -> float | None: ...


@dataclass(frozen=True)
class Phase:
    """Link conditions from ``start`` to ``end`` (profile seconds). Delays in seconds, loss in [0, 1].
    ``up_ramp`` grows the uplink delay by that many seconds per second after ``start`` (a filling queue),
    capped at ``up_cap``."""

    start: float = 0.0
    end: float = math.inf
    up_delay: float = 0.004
    down_delay: float = 0.004
    up_jitter: float = 0.001
    down_jitter: float = 0.001
    up_loss: float = 0.0
    down_loss: float = 0.0
    sinr_db: float | None = 20.0
    up_ramp: float = 0.0
    up_cap: float = 0.84


@dataclass
class PhaseLink:
    """A simple seeded link of phases (a unit-test model; profiles have netem's exact semantics)."""

    default: Phase = field(default_factory=Phase)
    phases: list[Phase] = field(default_factory=list)
    seed: int = 0

    def __post_init__(self) -> None:
        self.rng = random.Random(self.seed)

    def at(self, t: float) -> Phase:
        for ph in self.phases:
            if ph.start <= t < ph.end:
                return ph
        return self.default

    def uplink(self, t: float, size: int) -> Verdict:
        ph = self.at(t)
        if self.rng.random() < ph.up_loss:
            return Verdict([], "loss")
        ramp = min(ph.up_ramp * (t - ph.start), ph.up_cap) if ph.up_ramp else 0.0
        return Verdict([t + max(0.0, ph.up_delay + ramp + self.rng.gauss(0.0, ph.up_jitter))])

    def downlink(self, t: float, size: int) -> Verdict:
        ph = self.at(t)
        if self.rng.random() < ph.down_loss:
            return Verdict([], "loss")
        return Verdict([t + max(0.0, ph.down_delay + self.rng.gauss(0.0, ph.down_jitter))])

    def sinr_db(self, t: float) -> float | None:
        return self.at(t).sinr_db


def nominal() -> PhaseLink:
    return PhaseLink()


def blackout(start: float = 10.0, end: float = 13.0) -> PhaseLink:
    return PhaseLink(phases=[Phase(start, end, up_loss=1.0, down_loss=1.0)])


def sinr_dips(
    dips: tuple[tuple[float, float], ...] = ((10.0, 14.0), (24.0, 28.0), (38.0, 42.0)), low: float = 2.0
) -> PhaseLink:
    return PhaseLink(phases=[Phase(a, b, sinr_db=low) for a, b in dips])


def congestion(start: float = 18.5, end: float = 38.5) -> PhaseLink:
    """Like the paper-latency profile: uplink queue builds 0.2 s/s to 0.84 s, some loss; downlink degrades."""
    return PhaseLink(
        phases=[Phase(start, end, up_ramp=0.2, up_loss=0.03, down_delay=0.06, down_jitter=0.04, down_loss=0.05)]
    )


def flapping(start: float = 10.0, end: float = 40.0, on: float = 0.6, off: float = 0.6) -> PhaseLink:
    """Blackouts of ``on`` seconds every ``on + off`` seconds (bursty loss)."""
    phases, s = [], start
    while s < end:
        phases.append(Phase(s, s + on, up_loss=1.0, down_loss=1.0))
        s += on + off
    return PhaseLink(phases=phases)


def mpc_factory(solver: str = "rti", horizon: int | None = None) -> ControllerFactory:
    """The real NMPC (CasADi, imported here, lazily) for the edge's sessions."""
    from edge_service.mpc import Controller as Nmpc
    from uavedge.params import MPC_HORIZON

    def build(period_s: float, zones: int = 0) -> Controller:
        return Nmpc(solver, horizon=horizon or MPC_HORIZON, zones=zones)

    return build


SolveTime = float | str  # seconds, "measured" (the solve's CPU time) or "wall" (its wall time)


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
    """The event loop of one virtual run."""

    agent: AgentCore
    warmup: float
    agent_offset: float
    edge_offset: float
    events: list[tuple[float, int, str, Any]] = field(default_factory=list)
    order: Any = field(default_factory=itertools.count)
    hop_s: float = 0.0  # each datagram's cost in the real-time stack beyond the link (see HOP_S)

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

    ``controller``: the edge sessions' controller factory (default: the real NMPC, :func:`mpc_factory`).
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
        links = [link or nominal()]
    if len(links) != n:
        raise ValueError(f"{n} edges need {n} links, got {len(links)}")
    down = dict(edges_down or {})
    if edge_down is not None:
        down[0] = edge_down
    factory = controller or mpc_factory()
    ecfg = edge_cfg or CoreConfig()
    cfg.clock_offset = agent_offset
    cfg.start_at = warmup + agent_offset
    agent = AgentCore(cfg, key, now=agent_offset)
    lab = _Lab(agent, warmup, agent_offset, edge_offset, hop_s=hop_s)
    edges = [_Edge(i, lk, EdgeCore(key, ecfg, now=edge_offset), down.get(i)) for i, lk in enumerate(links)]
    period = 1.0 / max(cfg.sensor_rate, cfg.control_rate)
    lab.push(agent_phase, "agent")
    lab.push(feed_phase, "sinr")
    end = warmup + cfg.duration
    rows: list[dict[str, Any]] = []

    def edge_time(s: float) -> float:
        return s + edge_offset

    def schedule_edge(e: _Edge, s: float) -> None:
        if e.core is None:
            return
        w = e.core.next_wakeup()
        if w is None:
            return
        ws = max(s, w - edge_offset)
        if e.wake is None or ws < e.wake - 1e-12:
            e.wake = ws
            lab.push(ws, "edge_wake", (e.index, e.generation))

    def run_jobs(e: _Edge, s: float, jobs: list[Job]) -> None:
        for job in jobs:
            if isinstance(job, SetupJob):
                controller_obj, _ = job.run(factory)
                lab.push(s + setup_s, "setup_done", (e.index, e.generation, job, controller_obj))
                continue
            t0, w0 = time.process_time(), time.perf_counter()
            sol = job.run()
            cpu, wall = time.process_time() - t0, time.perf_counter() - w0
            dt = cpu if solve_s == "measured" else wall if solve_s == "wall" else float(solve_s)
            t_m = s - warmup
            for a, b in edge_stalls:
                if a <= t_m < b:
                    dt = max(dt, b - t_m)
            lab.push(s + dt + dispatch_s, "solved", (e.index, e.generation, job, sol, dt * 1e3))

    while lab.events:
        s, _, kind, data = heapq.heappop(lab.events)
        if s > end + 1e-9:
            break
        t_m = s - warmup
        for e in edges:
            if e.down is None:
                continue
            dead = e.down[0] <= t_m < e.down[1]
            if e.core is not None and dead:
                e.last_stats = e.core.stats.as_dict(**e.core.stats_extra())
                e.core, e.generation, e.wake = None, e.generation + 1, None
            elif e.core is None and not dead:
                e.core = EdgeCore(key, ecfg, now=edge_time(s))  # a restarted edge: new epoch, no session
        if kind == "agent":
            if agent.done(s + agent_offset):  # the flight is over: the agent says bye and stops, as its shell does
                for e in edges:
                    lab.up(e, s, agent.bye(s + agent_offset))
                continue
            out, row = agent.step(s + agent_offset)
            for i, d in out:
                lab.up(edges[i], s, d)
            if row is not None and row["t"] >= 0:
                rows.append(row)
                if on_row is not None:
                    on_row(row)
            lab.push(s + period, "agent")
        elif kind == "to_edge":
            e = edges[data[0]]
            if e.core is not None:
                for send in e.core.on_datagram(data[1], "uav", edge_time(s)):
                    lab.down(e, s, send.data)
                schedule_edge(e, s)
        elif kind == "edge_wake":
            e = edges[data[0]]
            if e.core is not None and data[1] == e.generation:
                e.wake = None
                run_jobs(e, s, e.core.due(edge_time(s)))
                schedule_edge(e, s)
        elif kind in ("setup_done", "solved"):
            i, gen, job, *rest = data
            e = edges[i]
            if e.core is None or gen != e.generation:
                continue
            if kind == "setup_done":
                sends = e.core.on_setup(job, rest[0], edge_time(s))
            else:
                sends = e.core.on_solution(job, rest[0], rest[1], edge_time(s))
            for send in sends:
                lab.down(e, s, send.data)
            schedule_edge(e, s)
        elif kind == "to_agent":
            agent.on_datagram(data[1], s + agent_offset, edge=data[0])
        elif kind == "sinr":
            if cfg.sinr_enabled:
                agent.on_sinr(modem_feed.encode(links[0].sinr_db(t_m), s), s + agent_offset)
            lab.push(s + modem_feed.FEED_PERIOD_S, "sinr")
    first = edges[0].core
    edge_stats = first.stats.as_dict(**first.stats_extra()) if first is not None else edges[0].last_stats
    return SimResult(rows, agent.stats.as_dict(), agent, edge_stats, links[0])


# ------------------------------------------------------------------------------------------------------------
# A scenario run in virtual time: the same run as `scenario run`, with the profile's real link and no sockets
# ------------------------------------------------------------------------------------------------------------

VIRTUAL_EPOCH = 1_767_225_600.0  # mission clocks start here (2026-01-01T00:00:00Z): unix_t stays reproducible
WARMUP_S = 2.0  # before mission t = 0 the agent hovers, says hello, is welcomed (the runner gives it ~4 s)
DEFAULT_SOLVE_S = 0.00125  # `uavedge bench mpc`: the rti solver's median on the 2-core CI machine, 1.23 ms
# What real time costs beyond the link and the solve, which virtual time would otherwise leave out (issue 23;
# medians of a traced real run of `nominal` on the project's 2-core machine, edge and agent processes, the relay
# between): each datagram's trip through its sender's and receiver's event loops, the sockets and the relay's
# forwarding (uplink 2.0 ms, downlink 1.4 ms beyond netem's delay), and the edge's hop of each solve to its thread
# pool and back to its event loop (0.36 + 0.31 ms).
HOP_S = 0.0017
DISPATCH_S = 0.0007


def agent_config_for(
    profile_name: str, policy: str, mission: str, duration: float, seed: int, fallback: str | None, plant: str
) -> AgentConfig:
    """The agent a scenario run flies (the flags `experiments.runner.uav_argv` gives `uav fly`): the mission by
    name, the policy and fallback, the plant's mismatch and gusts, Vicon-like noise, the SINR feed on."""
    from uav_agent.sim import PLANTS, Wind, mismatched
    from uavedge.missions import load_mission
    from uavedge.params import CRAZYFLIE

    pl = PLANTS[plant]
    return AgentConfig(
        mission=load_mission(mission),
        policy=policy,
        fallback=fallback,
        duration=duration,
        seed=seed,
        sinr_enabled=True,
        plant=mismatched(CRAZYFLIE, pl.mismatch) if pl.mismatch else None,
        wind=Wind(gust_std=pl.gust_std) if pl.gust_std > 0 else None,
    )


def run_virtual(
    cfg: Any,
    *,
    solve_time: SolveTime = DEFAULT_SOLVE_S,
    write: bool = True,
    progress: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Fly ``cfg`` (an :class:`experiments.runner.RunConfig`) in virtual time: the real agent core, the real
    edge core with the real NMPC, the profile's real link (:class:`netem_profiles.link.ProfileLink`, the relay's
    semantics and seeds), one virtual clock. Writes the run folder as `scenario run` does (telemetry.csv,
    summary.json with ``"clock": "virtual"``, plots) unless ``write`` is False; returns the summary."""
    from experiments.impairments import load_profile
    from experiments.results import write_run_summary
    from experiments.runner import default_out_dir
    from experiments.summary import telemetry_from_rows
    from netem_profiles.link import ProfileLink
    from uav_agent.telemetry import CsvLog

    if cfg.agent_args or cfg.edge_args:
        raise ValueError("--virtual: --agent-arg/--edge-arg are not supported in virtual time yet")
    profile = load_profile(cfg.profile)
    duration = float(cfg.duration_s if cfg.duration_s is not None else profile.duration_s)
    agent_cfg = agent_config_for(cfg.profile, cfg.policy, cfg.mission, duration, cfg.seed, cfg.fallback, cfg.plant)
    agent_cfg.edges = cfg.edges
    profile_links = [ProfileLink(profile, cfg.seed, i) for i in range(cfg.edges)]  # one per edge, own streams
    link = profile_links[0]
    for i, _ in cfg.kill_edges:
        if not 0 <= i < cfg.edges:
            raise ValueError(f"--kill-edge: edge {i} of {cfg.edges} (0..{cfg.edges - 1})")
    run_dir = Path(cfg.out_dir) if cfg.out_dir else default_out_dir(cfg.profile, cfg.policy)
    stream = None
    if write:
        run_dir.mkdir(parents=True, exist_ok=True)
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
            link,
            key=b"virtual-lab-key-".ljust(32, b"."),
            controller=mpc_factory(cfg.solver or "rti"),
            agent_offset=VIRTUAL_EPOCH - WARMUP_S,
            edge_offset=VIRTUAL_EPOCH - WARMUP_S,
            solve_s=solve_time,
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
    ok_exit = {"code": 0, "killed": False}
    core = res.agent
    counters = {
        "edge": {"event": "stats", **res.edge_stats},
        "relay": {"event": "stats", "service": "relay", **link.stats.as_dict()},
        "uav": core.stats.as_dict(policy=agent_cfg.policy, uav_id=agent_cfg.uav_id, rows=len(res.rows), mode=core.mode),
    }
    extra = {
        "clock": "virtual",
        "solve_time": solve_time,
        "host": {"hop_s": HOP_S, "dispatch_s": DISPATCH_S},
        "fallback": cfg.fallback,
        "plant": cfg.plant,
        "agent_args": [],
        "edge_args": [],
        "interrupted": False,
    }
    if cfg.edges > 1 or cfg.kill_edges:
        extra.update(edges=cfg.edges, kill_edges=[list(k) for k in cfg.kill_edges])
    killed = dict(cfg.kill_edges)
    staged = []
    if len(killed) == cfg.edges:  # every edge dies: from the last death on, no edge is left
        t_dead = max(killed.values())
        if t_dead < duration:
            staged.append({"t_start": t_dead, "t_end": duration, "kind": "edge", "label": "every edge down"})
    return write_run_summary(
        run_dir,
        impairments=staged,
        profile=profile,
        profile_name=cfg.profile,
        policy=cfg.policy,
        mission=cfg.mission,
        duration=duration,
        seed=cfg.seed,
        counters=counters,
        exits={"edge": ok_exit, "relay": ok_exit, "uav": ok_exit},
        errors=[],
        extra=extra,
        plots=cfg.plots,
        telemetry=telemetry_from_rows(res.rows),
        write=write,
    )
