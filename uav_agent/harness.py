"""A fast virtual-time harness: the sans-IO :class:`AgentCore`, a simple impaired link and a PD "edge"
(:class:`FakeEdge`, speaking the real wire protocol), with no sockets and no CasADi. A 60 s mission runs in
about a second, so policies can be compared over whole scenarios in tests.

Time: one virtual clock ``s`` (seconds from the start). The agent's clock is ``s + agent_offset``, the
edge's ``s + edge_offset`` (they never agree unless told to).
"""

from __future__ import annotations

import heapq
import itertools
import math
import random
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from uav_agent.agent import AgentConfig, AgentCore
from uav_agent.pid import PidGains, PositionPid
from uavedge import missions, modem_feed, wire
from uavedge.missions import Reference
from uavedge.params import MPC_DT_S


@dataclass(frozen=True)
class Phase:
    """Link conditions from ``start`` to ``end`` (virtual seconds). Delays in seconds, loss in [0, 1].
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
class VirtualLink:
    default: Phase = field(default_factory=Phase)
    phases: list[Phase] = field(default_factory=list)

    def at(self, s: float) -> Phase:
        for ph in self.phases:
            if ph.start <= s < ph.end:
                return ph
        return self.default

    def up_delay(self, s: float, rng: random.Random) -> float | None:
        ph = self.at(s)
        if rng.random() < ph.up_loss:
            return None
        ramp = min(ph.up_ramp * (s - ph.start), ph.up_cap) if ph.up_ramp else 0.0
        return max(0.0, ph.up_delay + ramp + rng.gauss(0.0, ph.up_jitter))

    def down_delay(self, s: float, rng: random.Random) -> float | None:
        ph = self.at(s)
        if rng.random() < ph.down_loss:
            return None
        return max(0.0, ph.down_delay + rng.gauss(0.0, ph.down_jitter))


def nominal() -> VirtualLink:
    return VirtualLink()


def blackout(start: float = 10.0, end: float = 13.0) -> VirtualLink:
    return VirtualLink(phases=[Phase(start, end, up_loss=1.0, down_loss=1.0)])


def sinr_dips(dips=((10.0, 14.0), (24.0, 28.0), (38.0, 42.0)), low: float = 2.0) -> VirtualLink:
    return VirtualLink(phases=[Phase(a, b, sinr_db=low) for a, b in dips])


def congestion(start: float = 18.5, end: float = 38.5) -> VirtualLink:
    """Like the paper-latency profile: uplink queue builds 0.2 s/s to 0.84 s, some loss; downlink degrades."""
    return VirtualLink(
        phases=[Phase(start, end, up_ramp=0.2, up_loss=0.03, down_delay=0.06, down_jitter=0.04, down_loss=0.05)]
    )


def flapping(start: float = 10.0, end: float = 40.0, on: float = 0.6, off: float = 0.6) -> VirtualLink:
    """Blackouts of ``on`` seconds every ``on + off`` seconds (bursty loss)."""
    phases, s = [], start
    while s < end:
        phases.append(Phase(s, s + on, up_loss=1.0, down_loss=1.0))
        s += on + off
    return VirtualLink(phases=phases)


class FakeEdge:
    """A sans-IO stand-in for the edge service: real wire protocol, a PD controller instead of the MPC.

    Answers hello with welcome, time_sync requests with {t1, t2, t3}, and at each tick sends a command for the
    newest state (delay-compensated with the state's offset, Eq. 3-6 in their simplest form). ``fail_every``
    makes every n-th solve report ``failed``; ``plan`` adds a constant plan of ``plan`` inputs.
    """

    def __init__(
        self, key: bytes, rate_hz: float = 1.0 / MPC_DT_S, epoch: int | None = None, fail_every: int = 0, plan: int = 0
    ) -> None:
        self.opener = wire.Opener(key, wire.UAV_TO_EDGE)
        self.sealer = wire.Sealer(key, "edge", epoch)
        self.rate_hz = rate_hz
        self.fail_every, self.plan = fail_every, plan
        self.pd = PositionPid(PidGains(ki=(0.0, 0.0, 0.0)))
        self.uav_id: str | None = None
        self.uav_epoch: int | None = None
        self.mission: missions.Mission | None = None
        self.state: wire.Message | None = None
        self.cmd_seq = 0
        self.rejected = 0
        self.received: list[wire.Message] = []

    def on_datagram(self, data: bytes, now: float) -> list[bytes]:
        """Replies to send back (welcome, time_sync)."""
        try:
            msg = self.opener.open(data)
        except wire.Rejected:
            self.rejected += 1
            return []
        self.received.append(msg)
        if msg.type == wire.HELLO:
            if self.uav_epoch is None or msg.epoch >= self.uav_epoch:
                if msg.epoch != self.uav_epoch:
                    self.cmd_seq, self.state = 0, None
                self.uav_id, self.uav_epoch = msg.uav_id, msg.epoch
                self.mission = missions.from_spec(msg.body["mission"])
                return [
                    self.sealer.seal(
                        wire.WELCOME,
                        {"echo": msg.epoch, "rate_hz": self.rate_hz, "solver": "fake-pd"},
                        now,
                        uav_id=msg.uav_id,
                    )
                ]
        elif msg.type == wire.TIME_SYNC:
            return [
                self.sealer.seal(wire.TIME_SYNC, {"t1": msg.body["t1"], "t2": now, "t3": now}, now, uav_id=msg.uav_id)
            ]
        elif msg.type == wire.STATE and msg.epoch == self.uav_epoch:
            if self.state is None or msg.seq > self.state.seq:
                self.state = msg
        elif msg.type == wire.BYE and msg.epoch == self.uav_epoch:
            self.uav_epoch, self.state = None, None
        return []

    def tick(self, now: float) -> bytes | None:
        """One control tick: a command for the newest state, or None without a session/state."""
        st = self.state
        if st is None or self.mission is None:
            return None
        x = np.array(st.body["x"])
        l_u = 0.0
        if "offset" in st.body:
            l_u = min(max(0.0, now - (st.body["t_capture"] + st.body["offset"])), 1.0)
        # Eq. 5-6 simplest form: p += v l_u
        x[:3] = x[:3] + x[3:6] * l_u
        ref: Reference = self.mission.reference(st.body["t_mission"] + l_u + 1.0 / self.rate_hz)
        u = self.pd.update(1.0 / self.rate_hz, x, ref)
        self.cmd_seq += 1
        status = "failed" if self.fail_every and self.cmd_seq % self.fail_every == 0 else "ok"
        body = {
            "u": [float(v) for v in u],
            "cmd_seq": self.cmd_seq,
            "t_gen": now,
            "state_seq": st.seq,
            "t_capture": st.body["t_capture"],
            "echo": self.uav_epoch,
            "solve_ms": 1.0,
            "status": status,
            "t_mission": st.body["t_mission"],
        }
        if self.plan:
            body["plan"] = [list(body["u"])] * self.plan
        return self.sealer.seal(wire.COMMAND, body, now, uav_id=st.uav_id)


@dataclass
class SimResult:
    rows: list[dict[str, Any]]
    stats: dict[str, Any]
    agent: AgentCore

    def switch_times(self, to: str = "onboard") -> list[float]:
        """Mission times of switches to ``to`` (the first edge engagement is not a switch)."""
        out = []
        for a, b in zip(self.rows, self.rows[1:]):
            if a["mode"] != b["mode"] and b["mode"] == to and b["reason"] != "engaged":
                out.append(b["t"])
        return out

    def column(self, name: str) -> np.ndarray:
        return np.array([np.nan if r.get(name) is None else r[name] for r in self.rows], dtype=float)


def simulate(
    cfg: AgentConfig,
    link: VirtualLink | None = None,
    *,
    key: bytes = b"k" * 32,
    agent_offset: float = 0.0,
    edge_offset: float = 1000.0,
    edge_rate: float = 20.0,
    solve_s: float = 0.005,
    warmup: float = 1.0,
    seed: int = 0,
    edge: FakeEdge | None = None,
    edge_down: tuple[float, float] | None = None,
    edge_stalls: tuple[tuple[float, float], ...] = (),
) -> SimResult:
    """Run one mission in virtual time. Mission t = 0 is at virtual ``warmup`` (the agent hovers before);
    ``link`` phases are in mission time. ``edge_down = (a, b)``: the edge is dead from a to b and comes back
    as a fresh process (new epoch). ``edge_stalls``: windows of mission time in which the edge is alive (it
    answers time sync) but produces no commands (a loaded edge skipping ticks)."""
    link = link or nominal()
    rng = random.Random(seed)
    cfg.clock_offset = agent_offset
    cfg.start_at = warmup + agent_offset
    agent = AgentCore(cfg, key, now=agent_offset)
    edge = edge or FakeEdge(key, rate_hz=edge_rate)
    period = 1.0 / max(cfg.sensor_rate, cfg.control_rate)
    events: list[tuple[float, int, str, Any]] = []
    seq = itertools.count()

    def push(s, kind, data=None):
        heapq.heappush(events, (s, next(seq), kind, data))

    push(0.0, "agent")
    push(0.0, "edge_tick")
    push(0.0, "sinr")
    end = warmup + cfg.duration
    rows: list[dict[str, Any]] = []
    edge_alive = True
    while events:
        s, _, kind, data = heapq.heappop(events)
        if s > end + 1e-9:
            break
        t_m = s - warmup
        if edge_down is not None:
            dead = edge_down[0] <= t_m < edge_down[1]
            if edge_alive and dead:
                edge_alive = False
            elif not edge_alive and not dead:
                edge_alive = True
                edge = FakeEdge(key, rate_hz=edge_rate)  # a restarted edge: new epoch, no session
        if kind == "agent":
            out, row = agent.step(s + agent_offset)
            for d in out:
                dl = link.up_delay(t_m, rng)
                if dl is not None:
                    push(s + dl, "to_edge", d)
            if row is not None and row["t"] >= 0:
                rows.append(row)
            push(s + period, "agent")
        elif kind == "edge_tick":
            if edge_alive and not any(a <= t_m < b for a, b in edge_stalls):
                d = edge.tick(s + edge_offset)
                if d is not None:
                    dl = link.down_delay(t_m, rng)
                    if dl is not None:
                        push(s + solve_s + dl, "to_agent", d)
            push(s + 1.0 / edge_rate, "edge_tick")
        elif kind == "to_edge":
            if edge_alive:
                for reply in edge.on_datagram(data, s + edge_offset):
                    dl = link.down_delay(t_m, rng)
                    if dl is not None:
                        push(s + dl, "to_agent", reply)
        elif kind == "to_agent":
            agent.on_datagram(data, s + agent_offset)
        elif kind == "sinr":
            if cfg.sinr_enabled:
                ph = link.at(t_m)
                agent.on_sinr(modem_feed.encode(ph.sinr_db, s), s + agent_offset)
            push(s + modem_feed.FEED_PERIOD_S, "sinr")
    return SimResult(rows, agent.stats.as_dict(), agent)
