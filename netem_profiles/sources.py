"""The relay's table of UAV sources (one per source address): bounded, least recently used first, with expiry.

Sans-IO: every method takes ``now`` (any monotonic clock; the relay gives its event loop's). A source is *active* when
a datagram goes through its link in either direction; it is forgotten once it has been idle for longer than
``idle_s`` **and** nothing is still scheduled on its link (``busy_until``: the latest departure still to be sent, so
no datagram in flight is ever lost by forgetting its source). A UAV that moves to a fresh source port (``uav fly
--rebind-after``, a carrier NAT) thus leaves its old entry for at most ``idle_s`` after its last datagram.

The table holds at most ``capacity`` sources. A new source finds room after the idle ones are forgotten; if every
entry is still active (a flood of live sources), the newcomer is refused, never a live UAV evicted. Counted:
``seen`` (entries created), ``forgotten``, ``refused`` (datagrams of a source refused for lack of room), ``peak``.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Hashable, Iterator
from dataclasses import dataclass
from typing import Generic, TypeVar

K = TypeVar("K", bound=Hashable)
V = TypeVar("V")

MAX_SOURCES = 256
SOURCE_IDLE_S = 30.0


@dataclass
class _Entry(Generic[V]):
    value: V
    last: float  # when it was last active


class SourceTable(Generic[K, V]):
    """At most ``capacity`` sources, least recently active first; see the module docstring."""

    def __init__(self, capacity: int = MAX_SOURCES, idle_s: float = SOURCE_IDLE_S) -> None:
        if capacity < 1 or not idle_s > 0:
            raise ValueError(f"SourceTable: capacity >= 1 and idle_s > 0, got {capacity}, {idle_s}")
        self.capacity = capacity
        self.idle_s = idle_s
        self._entries: OrderedDict[K, _Entry[V]] = OrderedDict()
        self.seen = 0
        self.forgotten = 0
        self.refused = 0
        self.peak = 0

    def __len__(self) -> int:
        return len(self._entries)

    def __contains__(self, key: object) -> bool:
        return key in self._entries

    def values(self) -> Iterator[V]:
        return (e.value for e in self._entries.values())

    def get(self, key: K, now: float) -> V | None:
        """The source's value, marked active at ``now`` (None: not in the table)."""
        entry = self._entries.get(key)
        if entry is None:
            return None
        entry.last = max(entry.last, now)
        self._entries.move_to_end(key)
        return entry.value

    def add(
        self, key: K, make: Callable[[], V], now: float, busy_until: Callable[[V], float]
    ) -> tuple[V | None, list[V]]:
        """A new source: ``(value, forgotten)``, where ``value`` is ``make()`` (None: refused, the table is full of
        active sources) and ``forgotten`` the values of the idle sources forgotten to make room."""
        forgotten = self.expire(now, busy_until) if len(self._entries) >= self.capacity else []
        if len(self._entries) >= self.capacity:
            self.refused += 1
            return None, forgotten
        value = make()
        self._entries[key] = _Entry(value, now)
        self.seen += 1
        self.peak = max(self.peak, len(self._entries))
        return value, forgotten

    def expire(self, now: float, busy_until: Callable[[V], float]) -> list[V]:
        """Forget every source idle for longer than ``idle_s`` with nothing scheduled after ``now``; their values."""
        out: list[V] = []
        for key in list(self._entries):
            entry = self._entries[key]
            if now - entry.last <= self.idle_s:
                break  # least recently active first: the rest are more recent
            if busy_until(entry.value) > now:
                continue  # a datagram is still on its way through this link
            del self._entries[key]
            out.append(entry.value)
        self.forgotten += len(out)
        return out
