"""One UAV's impaired radio link under a profile, both directions, as a sans-IO class: :class:`ProfileLink`.

This is the relay's semantics, once: ``uavedge netem relay`` keeps one :class:`ProfileLink` per UAV source address
and only moves datagrams and fires timers around it, and the virtual-time lab drives the same class with no
sockets. The contract, which both rely on:

* **Time** is *profile time*: seconds from the profile's origin (the relay's ``--start-at``), negative before it.
  Every call takes ``t``; departures come back on the same axis. Calls (``uplink``, ``downlink``, ``advance``)
  must come with non-decreasing ``t`` over both directions together (a ``ValueError`` otherwise). The relay maps
  profile time to its event loop's monotonic clock once, at start (``loop_time = t + offset``), so a step of the
  wall clock does not move the phases.
* **Start**: the link comes up at its first call, in the state ``profile.at(t)`` of that moment, as the relay
  creates a UAV's link when that UAV's first datagram arrives. Its engines are built then.
* **Phases**: every change time of the profile (:meth:`Profile.change_times`, with the ``[default]`` state before 0
  and from ``duration_s`` on) crossed since the previous call is applied at its exact time, in order, before the
  packet of the call: ``set_spec`` of each netem direction (``tc qdisc change``: held packets keep their departure
  times) and ``set_bulk`` of the uplink. So the bulk source starts exactly at its phase start even when no packet
  arrives, and the same seed with the same arrival times gives the same departures, whatever the timers did.
* **Netem directions**: :class:`netem_profiles.engine.ImpairmentEngine` (``netem_enqueue``'s decisions), seeded
  ``f"{seed}/{index}/uplink"`` and ``f"{seed}/{index}/downlink"``, ``index`` = the UAV's rank by first arrival
  (0, 1, ...). The uplink carries the modelled bulk source (``uplink_bulk_kbit``, 1400-byte packets).
* **Mahimahi directions** (a profile whose ``[mahimahi]`` table names a trace for that direction):
  :class:`netem_profiles.mahimahi.MahimahiLink`, ``mm-delay D mm-link UP DOWN``'s semantics, deterministic (no
  seed); its cycle 0 starts at profile time 0. Phases do not change it (a profile may not give a netem string for
  it); the bulk source still joins the uplink's queue at the phase times.
* **Sizes** are UDP payload bytes (what the relay receives). A verdict's ``departures`` is empty for a drop
  (``reason`` ``"loss"``, ``"corrupt"`` or ``"limit"``) and has two times for a netem duplicate; a departure at or
  before ``t`` means "send now".
* **SINR** (the modem KPI feed, every 0.25 s in the relay): :meth:`ProfileLink.sinr_db` = :func:`feed_sinr_db` =
  ``profile.at(t).sinr_db`` (``None``: the feed reports no value).
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field
from typing import Protocol

from netem_profiles.constants import BULK_PACKET_BYTES
from netem_profiles.engine import EngineStats, ImpairmentEngine, Verdict
from netem_profiles.profile import PhaseState, Profile


class DirectionEngine(Protocol):
    """What :class:`ProfileLink` needs of one direction's engine (netem or Mahimahi)."""

    stats: EngineStats

    def submit(self, now: float, size: int) -> Verdict: ...

    def set_bulk(self, kbit: float, now: float) -> None: ...

    def held(self, now: float) -> int: ...


def feed_sinr_db(profile: Profile, t: float) -> float | None:
    """The SINR the modem KPI feed reports at profile time ``t`` (``None``: no value)."""
    return profile.at(t).sinr_db


@dataclass
class LinkStats:
    """Each direction's engine counters."""

    uplink: EngineStats = field(default_factory=EngineStats)
    downlink: EngineStats = field(default_factory=EngineStats)

    def as_dict(self) -> dict[str, dict[str, int]]:
        return {"uplink": self.uplink.as_dict(), "downlink": self.downlink.as_dict()}


class ProfileLink:
    """Both directions of one UAV's link under ``profile`` (see the module docstring for the contract)."""

    def __init__(self, profile: Profile, seed: int | str, index: int = 0) -> None:
        self.profile = profile
        self.seed = seed
        self.index = index
        self._changes = profile.change_times()
        self._next = 0  # index in _changes of the first change time not yet applied
        self._t: float | None = None  # time of the latest call
        self._up: DirectionEngine | None = None
        self._down: DirectionEngine | None = None
        self._netem: dict[str, ImpairmentEngine] = {}

    def __repr__(self) -> str:
        return f"ProfileLink({self.profile.name!r}, seed={self.seed!r}, index={self.index}, t={self._t})"

    # ------------------------------------------------------------------ engines
    def _engine(self, direction: str, st: PhaseState) -> DirectionEngine:
        mm = self.profile.mahimahi
        if mm is not None and mm.trace(direction) is not None:
            return mm.engine(direction, bulk_packet_bytes=BULK_PACKET_BYTES)
        eng = ImpairmentEngine(
            getattr(st, direction), seed=f"{self.seed}/{self.index}/{direction}", bulk_packet_bytes=BULK_PACKET_BYTES
        )
        self._netem[direction] = eng
        return eng

    def _start(self, t: float) -> tuple[DirectionEngine, DirectionEngine]:
        st = self.profile.at(t)
        up, down = self._engine("uplink", st), self._engine("downlink", st)
        up.set_bulk(st.uplink_bulk_kbit, t)
        self._up, self._down = up, down
        self._next = bisect.bisect_right(self._changes, t)  # the state at t already holds those
        self._t = t
        return up, down

    def _apply(self, st: PhaseState, t: float) -> None:
        for direction, eng in self._netem.items():
            eng.set_spec(getattr(st, direction), t)
        assert self._up is not None
        self._up.set_bulk(st.uplink_bulk_kbit, t)

    def _cross(self, t: float) -> tuple[DirectionEngine, DirectionEngine]:
        """Bring the link to ``t``: start it, or apply every change time in (previous call, t] at its time."""
        if self._up is None or self._down is None or self._t is None:
            return self._start(t)
        if t < self._t:
            raise ValueError(f"ProfileLink: time went back from {self._t!r} to {t!r} (calls must not go back)")
        changes = self._changes
        while self._next < len(changes) and changes[self._next] <= t:
            c = changes[self._next]
            self._apply(self.profile.at(c), c)
            self._next += 1
        self._t = t
        return self._up, self._down

    # ------------------------------------------------------------------ the API
    def uplink(self, t: float, size: int) -> Verdict:
        """A UAV-to-edge datagram of ``size`` bytes arrives at profile time ``t``."""
        up, _ = self._cross(t)
        return up.submit(t, size)

    def downlink(self, t: float, size: int) -> Verdict:
        """An edge-to-UAV datagram of ``size`` bytes arrives at profile time ``t``."""
        _, down = self._cross(t)
        return down.submit(t, size)

    def advance(self, t: float) -> None:
        """Bring the link to ``t`` with no packet (phases, bulk source, counters), e.g. before reading ``stats``."""
        up, down = self._cross(t)
        up.held(t)
        down.held(t)

    def sinr_db(self, t: float) -> float | None:
        """The SINR the modem KPI feed reports at ``t`` (:func:`feed_sinr_db`)."""
        return feed_sinr_db(self.profile, t)

    def state(self, t: float) -> PhaseState:
        """The profile's state at ``t`` (what the link is set to once it has been brought to ``t``)."""
        return self.profile.at(t)

    @property
    def started(self) -> bool:
        return self._t is not None

    @property
    def stats(self) -> LinkStats:
        """Each direction's counters (zeros before the first call)."""
        return LinkStats(
            self._up.stats if self._up is not None else EngineStats(),
            self._down.stats if self._down is not None else EngineStats(),
        )
