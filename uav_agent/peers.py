"""One edge as the agent sees it (sans-IO): its session, incarnation, anti-replay window, KPI monitor (Eq. 8-10)
and clock offset. ``uav fly --edge A --edge B`` gives the agent one :class:`EdgePeer` per edge; each state goes
to every edge, the KPIs are kept per edge, and the freshest valid command of any edge is applied
(:class:`uav_agent.agent.AgentCore`).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

from uav_agent.kpi import KpiMonitor, KpiSample
from uavedge import wire
from uavedge.clock import TimeSyncFilter

MAX_EDGES = 8  # uav fly --edge, at most this many
REBIND_AFTER_S = 2.0  # an edge silent this long gets a fresh source port (uav fly --rebind-after)
PEER_COUNTERS = (
    "commands_rx",
    "commands_fresh",
    "commands_adopted",
    "ticks_driven",
    "sessions",
    "rebinds",
    "sessions_refused",
)


@dataclass
class EdgePeer:
    """The agent's state for one edge. ``name`` is how the logs call it (its address)."""

    index: int
    opener: wire.Opener
    kpi: KpiMonitor
    name: str = ""
    sync: TimeSyncFilter = field(default_factory=TimeSyncFilter)
    offset: float | None = None  # time-sync estimate, this edge's clock - the agent's clock
    epoch: int | None = None  # the edge incarnation of the open session
    session_open: bool = False
    last_link_ok: float | None = None  # a fast time-sync round trip: link and edge alive
    last_queued: float | None = None  # a time-sync round trip far slower than the link's best: a queue on the path
    last_rx: float | None = None  # the newest authenticated datagram from this edge
    next_hello: float = 0.0
    next_sync: float = 0.0
    tick_sample: KpiSample | None = None  # the newest KPI sample since the previous control tick
    tick_verdict: str | None = None
    stale_run: int = 0  # stale commands from this edge since its last fresh one (a congested uplink: several)
    refused: str | None = None  # why this incarnation's session was refused (its welcome), if it was
    counters: Counter[str] = field(default_factory=lambda: Counter(dict.fromkeys(PEER_COUNTERS, 0)))

    def adopt(self, epoch: int) -> bool | None:
        """Track the edge incarnation: True for the current one, None for a newer one (a new session: k starts
        over, and its clock offset too, since a new edge may run on another host), False for an older one."""
        if self.epoch == epoch:
            return True
        if self.epoch is not None and epoch < self.epoch:
            return False
        self.epoch = epoch
        self.kpi.reset_session()
        self.sync = TimeSyncFilter()
        self.offset = None
        self.refused = None
        self.counters["sessions"] += 1
        return None

    def since_rx(self, now: float, since: float) -> float:
        """Seconds without an authenticated datagram from this edge (counted from ``since`` if none ever)."""
        return now - (since if self.last_rx is None else self.last_rx)

    def since_link_ok(self, now: float) -> float:
        return math.inf if self.last_link_ok is None else now - self.last_link_ok

    def since_queued(self, now: float) -> float:
        return math.inf if self.last_queued is None else now - self.last_queued

    def summary(self) -> dict[str, object]:
        return {"edge": self.name or str(self.index), "epoch": self.epoch, **dict(self.counters)}
