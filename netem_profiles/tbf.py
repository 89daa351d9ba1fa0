"""The tbf backend: the rate and queue parts of a profile as a Linux token bucket, for kernels without ``sch_netem``.

netem's rate-limited queue (``rate R limit N``) is a FIFO of at most ``N`` *packets* that sends each packet when its
serialisation at ``R`` is complete (``sch_netem.c``: ``time_to_send = max(now + delay, last) + len / R``; a packet is
counted in ``limit`` until it has left). The kernel's ``tbf`` is a token bucket in front of a child queue; by default
that child is a ``bfifo`` whose ``limit`` counts *bytes*. The backend makes tbf hold netem's queue as closely as tbf
can:

* **limit in packets, exactly**: tbf's default byte FIFO is replaced by a ``pfifo limit N`` child (handle ``10:``
  under class ``1:1``), so the queue counts packets as netem's does (a 142-byte state datagram takes one of the
  ``N`` places, as a 1400-byte bulk packet does). A byte limit of ``N x 1400`` would hold ten times more small
  packets than netem and change both the delay and the drops of mixed traffic. While the child is a pfifo, tbf
  hands its own ``limit`` to it (``tbf_change`` calls ``fifo_set_limit``), so every change restates ``limit N``;
  only the command that creates the tbf gives a byte limit (``N`` full frames, for the instant before the pfifo is
  grafted).
* **no burst beyond what the bucket needs**: netem has no bucket (after an idle period a packet still waits for its
  own serialisation); tbf lets ``burst`` bytes through at once after an idle period. The bucket is
  :data:`BURST_FRAMES` full frames deep (or :data:`BURST_S` of the rate if that is more): enough to pass a full
  frame and to catch up a late kernel timer (a bucket of exactly one frame would lose the capacity of every late
  wake-up, which netem's absolute schedule never does), and only ~12 ms of the rate at 2 Mbit/s.
* **the same bytes**: the qdisc of an Ethernet-like device (eth, veth) sees each packet with its 14-byte Ethernet
  header, which a profile's rate does not mean (the radio link's rate is at IP level, and the relay's modelled bulk
  packets are 1400-byte IP packets): ``stab overhead`` removes ``header_bytes`` (default
  :data:`ETH_HEADER_BYTES`) and adds netem's ``PACKETOVERHEAD`` (``rate 2mbit 20``). netem's cell size and cell
  overhead have no tbf equivalent and are reported as not applied.
* **the end of a rate phase**: netem's change keeps the held packets at their departure times, so the backlog
  drains at the old rate; tbf cannot keep a queue without a rate, so the runner waits until the queue is empty
  (at most the time a full queue of frames takes at the old rate, and never past the next change) before it deletes
  the qdisc. A packet arriving during that drain waits behind the backlog (FIFO), where netem would let it overtake.
  Between two rate phases the qdisc is changed in place: the backlog then drains at the new rate (netem's held
  packets keep the old one).

Everything else of a netem string (delay, jitter, distribution, loss models, duplicate, reorder, corrupt, ecn) is
not applied: :func:`split_spec` says exactly which parts were and were not, in netem's own words, and the timeline
runner prints it with every step. Those still need netem or the userspace relay.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from netem_profiles.spec import DEFAULT_LIMIT, NetemSpec, _pct, _rate, _time

TBF_HANDLE = "1:"
FIFO_PARENT = "1:1"
FIFO_HANDLE = "10:"
ETH_HEADER_BYTES = 14  # what the qdisc of an eth/veth device sees beyond the IP packet
MAX_FRAME_BYTES = 1514  # a full Ethernet frame (1500-byte MTU), the largest packet tbf's bucket must pass
BURST_FRAMES = 2
BURST_S = 0.004


@dataclass(frozen=True)
class TbfParts:
    """What the tbf backend applies of one netem spec, and what it cannot (both in netem's words, "" = nothing).

    ``queue`` is the applied part as a netem spec of its own (rate, packet overhead, limit; everything else at
    netem's defaults): what a userspace engine must be given to model the same queue."""

    queue: NetemSpec
    applied: str
    not_applied: str

    @property
    def has_queue(self) -> bool:
        """Whether there is a rate, i.e. something for tbf to apply."""
        return self.queue.rate_bps > 0


def _delay_words(s: NetemSpec) -> list[str]:
    if not (s.delay_s or s.jitter_s):
        return []
    out = ["delay", _time(s.delay_s)]
    if s.jitter_s or s.delay_corr:
        out.append(_time(s.jitter_s))
    if s.delay_corr:
        out.append(_pct(s.delay_corr))
    if s.distribution:
        out += ["distribution", s.distribution]
    return out


def _loss_words(s: NetemSpec) -> list[str]:
    if s.loss_model != "random":
        return ["loss", s.loss_model, *(_pct(p) for p in s.loss_params)]
    if not s.loss:
        return []
    return ["loss", _pct(s.loss), *([_pct(s.loss_corr)] if s.loss_corr else [])]


def _pct_words(word: str, p: float, corr: float) -> list[str]:
    return [word, _pct(p), *([_pct(corr)] if corr else [])] if p else []


def not_applied_words(s: NetemSpec) -> list[str]:
    """The parameters of ``s`` tbf cannot apply, in netem's words (only those that differ from netem's defaults)."""
    out = _delay_words(s) + _loss_words(s)
    out += _pct_words("duplicate", s.duplicate, s.duplicate_corr)
    if s.reorder:
        out += [*_pct_words("reorder", s.reorder, s.reorder_corr), "gap", str(s.gap)]
    out += _pct_words("corrupt", s.corrupt, s.corrupt_corr)
    out += ["ecn"] if s.ecn else []
    if s.rate_bps and (s.cell_size or s.cell_overhead):
        out += ["cellsize", str(s.cell_size), "celloverhead", str(s.cell_overhead)]  # tc-netem's names, of the rate
    if not s.rate_bps and s.limit != DEFAULT_LIMIT:
        out += ["limit", str(s.limit)]  # a limit without a rate only bounds netem's delay line
    return out


def split_spec(spec: NetemSpec) -> TbfParts:
    """Split ``spec`` into what tbf applies (rate, its packet overhead, limit) and the rest."""
    applied: list[str] = []
    queue = NetemSpec()
    if spec.rate_bps:
        applied = ["rate", _rate(spec.rate_bps)]
        if spec.packet_overhead:
            applied.append(str(spec.packet_overhead))
        applied += ["limit", str(spec.limit)]
        queue = NetemSpec(rate_bps=spec.rate_bps, packet_overhead=spec.packet_overhead, limit=spec.limit)
    return TbfParts(queue, " ".join(applied), " ".join(not_applied_words(spec)))


def burst_bytes(rate_bps: float) -> int:
    """The bucket depth for ``rate_bps`` (see the module docstring)."""
    return max(BURST_FRAMES * MAX_FRAME_BYTES, math.ceil(rate_bps / 8.0 * BURST_S))


def drain_s(spec: NetemSpec) -> float:
    """The longest a full queue of ``spec`` takes to drain at its rate (``limit`` full frames)."""
    return spec.limit * MAX_FRAME_BYTES * 8.0 / spec.rate_bps if spec.rate_bps else 0.0


def tbf_args(spec: NetemSpec, *, create: bool, header_bytes: int = ETH_HEADER_BYTES) -> list[str]:
    """``root handle 1: stab overhead N tbf rate R burst B limit L``: the root tbf of ``spec`` (which has a rate).

    ``create``: the command that makes the tbf (its child is then tbf's byte FIFO, so ``limit`` is given in bytes,
    ``limit`` full frames); otherwise the child is the pfifo and ``limit`` is its packet count.
    """
    if not spec.rate_bps:
        raise ValueError("tbf_args: the spec has no rate (nothing for tbf to apply)")
    limit = spec.limit * MAX_FRAME_BYTES if create else spec.limit
    out = ["root", "handle", TBF_HANDLE]
    overhead = spec.packet_overhead - header_bytes
    if overhead:
        out += ["stab", "overhead", str(overhead)]
    return out + ["tbf", "rate", _rate(spec.rate_bps), "burst", str(burst_bytes(spec.rate_bps)), "limit", str(limit)]


def fifo_args(spec: NetemSpec) -> list[str]:
    """``parent 1:1 handle 10: pfifo limit N``: the packet FIFO under the tbf (netem's ``limit``)."""
    return ["parent", FIFO_PARENT, "handle", FIFO_HANDLE, "pfifo", "limit", str(spec.limit)]
