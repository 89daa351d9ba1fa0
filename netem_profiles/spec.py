"""netem parameters in netem's own words: parse what a user types after ``tc qdisc ... netem``.

The grammar is iproute2's (``man tc-netem``, ``tc/q_netem.c``)::

    [ limit PACKETS ]
    [ delay TIME [ JITTER [ CORRELATION ]]] [ distribution {uniform|normal|pareto|paretonormal} ]
    [ loss [random] PERCENT [ CORRELATION ] | loss state P13 [P31 [P32 [P23 [P14]]]]
      | loss gemodel P [R [1-H [1-K]]] ]
    [ corrupt PERCENT [ CORRELATION ]] [ duplicate PERCENT [ CORRELATION ]]
    [ reorder PERCENT [ CORRELATION ] [ gap DISTANCE ]] [ ecn ]
    [ rate RATE [ PACKETOVERHEAD [ CELLSIZE [ CELLOVERHEAD ]]]]

Units follow tc(8): a bare time is microseconds (``s``, ``ms``, ``us``, ``ns`` suffixes), a bare rate is
bits/s (``kbit``, ``mbit``, ``gbit``, ``kibit`` ...; ``bps``/``kbps``/``mbps`` are *bytes* per second), a
percentage may be written ``25%`` or ``25``. Defaults are iproute2's: ``limit 1000``; for ``loss state``
``p31 = 1 - p13, p32 = 0, p23 = 1, p14 = 0``; for ``loss gemodel`` ``r = 1 - p, 1-h = 1, 1-k = 0``;
``reorder`` needs a ``delay`` and sets ``gap 1`` unless told; ``distribution`` needs delay and jitter.
``slot`` is not supported (rejected with a message). Every number is checked against its bound in
:mod:`netem_profiles.bounds` (delay and jitter at most an hour, rate at most 1 Tbit/s, ``limit`` at most 10^6
packets, ...; tc itself allows more), the error naming the keyword.

:func:`render_args` writes a spec back in canonical form, restating every parameter because
``tc qdisc replace ... netem`` keeps (rate, reorder, corrupt, correlation) or resets (loss model) what it
is not told.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

from netem_profiles import bounds
from netem_profiles.bounds import Bound

DISTRIBUTIONS = ("uniform", "normal", "pareto", "paretonormal")
DEFAULT_LIMIT = 1000

_TIME_UNITS = {
    "s": 1.0,
    "sec": 1.0,
    "secs": 1.0,
    "ms": 1e-3,
    "msec": 1e-3,
    "msecs": 1e-3,
    "us": 1e-6,
    "usec": 1e-6,
    "usecs": 1e-6,
    "": 1e-6,
    "ns": 1e-9,
    "nsec": 1e-9,
    "nsecs": 1e-9,
}
# tc(8) "RATES": bit suffixes are bits/s, bps suffixes are bytes/s. Values here are bits/s per unit.
_RATE_UNITS = {
    "": 1.0,
    "bit": 1.0,
    "kbit": 1e3,
    "mbit": 1e6,
    "gbit": 1e9,
    "tbit": 1e12,
    "kibit": 1024.0,
    "mibit": 1024.0**2,
    "gibit": 1024.0**3,
    "tibit": 1024.0**4,
    "bps": 8.0,
    "kbps": 8e3,
    "mbps": 8e6,
    "gbps": 8e9,
    "tbps": 8e12,
    "kibps": 8 * 1024.0,
    "mibps": 8 * 1024.0**2,
    "gibps": 8 * 1024.0**3,
    "tibps": 8 * 1024.0**4,
}
_NUM = re.compile(r"^([+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)([a-zA-Z%]*)$")


class SpecError(ValueError):
    """A netem string that iproute2 would reject (or that the relay cannot honour)."""


@dataclass(frozen=True)
class NetemSpec:
    """One direction's netem parameters. Times in seconds, probabilities in [0, 1], rate in bits/s."""

    delay_s: float = 0.0
    jitter_s: float = 0.0
    delay_corr: float = 0.0
    distribution: str | None = None  # None = uniform jitter (netem's default)
    loss_model: str = "random"  # "random" | "state" | "gemodel"
    loss: float = 0.0  # random model
    loss_corr: float = 0.0
    loss_params: tuple[float, ...] = ()  # state: (p13, p31, p32, p23, p14); gemodel: (p, r, 1-h, 1-k)
    duplicate: float = 0.0
    duplicate_corr: float = 0.0
    reorder: float = 0.0
    reorder_corr: float = 0.0
    gap: int = 0
    corrupt: float = 0.0
    corrupt_corr: float = 0.0
    ecn: bool = False
    rate_bps: float = 0.0  # bits per second, 0 = unlimited
    packet_overhead: int = 0
    cell_size: int = 0
    cell_overhead: int = 0
    limit: int = DEFAULT_LIMIT
    text: str = field(default="", compare=False)  # what the user typed

    @property
    def has_loss(self) -> bool:
        return self.loss_model != "random" or self.loss > 0

    def with_(self, **changes: Any) -> NetemSpec:
        return replace(self, **changes)


def _split_num(tok: str, what: str) -> tuple[float, str]:
    m = _NUM.match(tok)
    if not m:
        raise SpecError(f"{what}: expected a number, got {tok!r}")
    value = float(m.group(1))
    if not math.isfinite(value):
        raise SpecError(f"{what}: {tok!r} is not a finite number")
    return value, m.group(2).lower()


def _check(bound: Bound, value: float, what: str, tok: str) -> None:
    problem = bound.problem(value)
    if problem is not None:
        raise SpecError(f"{what}: {tok!r}: {problem}")


def parse_time(tok: str, what: str = "time") -> float:
    value, unit = _split_num(tok, what)
    if unit not in _TIME_UNITS:
        raise SpecError(f"{what}: unknown time unit {unit!r} in {tok!r} (use s, ms, us)")
    if value < 0:
        raise SpecError(f"{what}: must not be negative, got {tok!r}")
    seconds = value * _TIME_UNITS[unit]
    _check(bounds.DELAY_S, seconds, what, tok)
    return seconds


def parse_percent(tok: str, what: str = "percent") -> float:
    value, unit = _split_num(tok, what)
    if unit not in ("", "%"):
        raise SpecError(f"{what}: expected a percentage like 25%, got {tok!r}")
    if not bounds.PERCENT.contains(value):
        raise SpecError(f"{what}: {tok!r} is outside 0-100%")
    return value / 100.0


def parse_rate(tok: str, what: str = "rate") -> float:
    value, unit = _split_num(tok, what)
    if unit not in _RATE_UNITS:
        raise SpecError(f"{what}: unknown rate unit {unit!r} in {tok!r} (use bit, kbit, mbit, gbit, bps)")
    if value < 0:
        raise SpecError(f"{what}: must not be negative, got {tok!r}")
    bps = round(value * _RATE_UNITS[unit], 3)
    _check(bounds.RATE_BPS, bps, what, tok)
    return bps


def _is_number(tok: str | None) -> bool:
    return tok is not None and bool(_NUM.match(tok)) and tok[0] in "+-.0123456789"


def _int(tok: str, what: str, bound: Bound) -> int:
    if len(tok) > 24:  # also keeps int() away from its 4300-digit limit
        raise SpecError(f"{what}: {tok[:24]}...: must be {bound.describe()}")
    try:
        v = int(tok)
    except ValueError:
        raise SpecError(f"{what}: expected an integer, got {tok!r}") from None
    _check(bound, v, what, tok)
    return v


class _Tokens:
    """A cursor over netem's argument words: ``word`` is the current one, :meth:`value` takes the next."""

    def __init__(self, toks: list[str]) -> None:
        self.toks, self.i = toks, 0

    @property
    def word(self) -> str:
        return self.toks[self.i]

    def value(self, what: str) -> str:
        self.i += 1
        if self.i >= len(self.toks):
            raise SpecError(f"{what}: missing value")
        return self.toks[self.i]

    def number_next(self) -> bool:
        return self.i + 1 < len(self.toks) and _is_number(self.toks[self.i + 1])

    def integer_next(self) -> bool:
        return self.i + 1 < len(self.toks) and re.match(r"^[+-]?\d+$", self.toks[self.i + 1]) is not None

    def percent(self, what: str) -> float:
        return parse_percent(self.value(what), what)


def _parse_delay(t: _Tokens, kw: dict[str, Any]) -> None:
    kw["delay_s"] = parse_time(t.value("delay"), "delay")
    if t.number_next():
        kw["jitter_s"] = parse_time(t.value("delay jitter"), "delay jitter")
        if t.number_next():
            kw["delay_corr"] = t.percent("delay correlation")


def _parse_distribution(t: _Tokens, kw: dict[str, Any]) -> None:
    d = t.value("distribution")
    if d not in DISTRIBUTIONS:
        raise SpecError(f"distribution: unknown {d!r} (use one of {', '.join(DISTRIBUTIONS)})")
    kw["distribution"] = None if d == "uniform" else d
    kw["_dist_named"] = d


def _parse_more(t: _Tokens, vals: list[float], kind: str, names: tuple[str, ...]) -> tuple[float, ...]:
    """A loss model's optional parameters after its first: each of ``names`` while numbers follow."""
    for k, name in enumerate(names, start=1):
        if not t.number_next():
            break
        vals[k] = t.percent(f"loss {kind} {name}")
    return tuple(vals)


def _parse_loss(t: _Tokens, kw: dict[str, Any]) -> None:
    sub = t.value("loss")
    if sub == "random" or _is_number(sub):
        if sub == "random":
            sub = t.value("loss random")
        kw["loss_model"], kw["loss"] = "random", parse_percent(sub, "loss")
        if t.number_next():
            kw["loss_corr"] = t.percent("loss correlation")
    elif sub == "state":
        p13 = t.percent("loss state p13")
        kw["loss_model"] = "state"
        kw["loss_params"] = _parse_more(t, [p13, 1.0 - p13, 0.0, 1.0, 0.0], "state", ("p31", "p32", "p23", "p14"))
    elif sub == "gemodel":
        p = t.percent("loss gemodel p")
        kw["loss_model"] = "gemodel"
        kw["loss_params"] = _parse_more(t, [p, 1.0 - p, 1.0, 0.0], "gemodel", ("r", "1-h", "1-k"))
    else:
        raise SpecError(f"loss: expected a percentage, 'random', 'state' or 'gemodel', got {sub!r}")


def _parse_percent_corr(t: _Tokens, kw: dict[str, Any]) -> None:
    """``duplicate``, ``corrupt``, ``reorder``: a percentage and an optional correlation."""
    word = t.word
    kw[word] = t.percent(word)
    if t.number_next():
        kw[f"{word}_corr"] = t.percent(f"{word} correlation")


def _parse_rate(t: _Tokens, kw: dict[str, Any]) -> None:
    kw["rate_bps"] = parse_rate(t.value("rate"), "rate")
    for name, key in (
        ("packet overhead", "packet_overhead"),
        ("cell size", "cell_size"),
        ("cell overhead", "cell_overhead"),
    ):
        if not t.integer_next():
            break
        bound = bounds.OVERHEAD_BYTES if "overhead" in key else bounds.CELL_SIZE_BYTES
        kw[key] = _int(t.value(f"rate {name}"), f"rate {name}", bound)
    if not kw["rate_bps"]:  # rate 0 is no rate limit: its per-packet overheads mean nothing (tc drops them)
        kw.update(packet_overhead=0, cell_size=0, cell_overhead=0)


def _parse_slot(t: _Tokens, kw: dict[str, Any]) -> None:
    raise SpecError("slot: not supported by this project (neither the relay nor the profiles use it)")


KEYWORDS: dict[str, Callable[[_Tokens, dict[str, Any]], None]] = {
    "delay": _parse_delay,
    "latency": _parse_delay,
    "distribution": _parse_distribution,
    "loss": _parse_loss,
    "duplicate": _parse_percent_corr,
    "corrupt": _parse_percent_corr,
    "reorder": _parse_percent_corr,
    "gap": lambda t, kw: kw.update(gap=_int(t.value("gap"), "gap", bounds.GAP)),
    "ecn": lambda t, kw: kw.update(ecn=True),
    "rate": _parse_rate,
    "limit": lambda t, kw: kw.update(limit=_int(t.value("limit"), "limit", bounds.LIMIT_PACKETS)),
    "slot": _parse_slot,
}


def parse_netem(text: str) -> NetemSpec:
    """Parse netem arguments (``"delay 120ms 30ms 25% distribution normal loss 2%"``)."""
    if not isinstance(text, str):
        raise SpecError(f"expected a string of netem arguments, got {type(text).__name__}")
    toks = text.split()
    if toks and toks[0] == "netem":
        toks = toks[1:]
    kw: dict[str, Any] = {}
    seen: set[str] = set()
    t = _Tokens(toks)
    while t.i < len(toks):
        word = t.word
        if word in seen and word not in ("gap",):
            raise SpecError(f"{word!r} given twice")
        seen.add(word)
        parse = KEYWORDS.get(word)
        if parse is None:
            raise SpecError(f"unknown netem keyword {word!r}")
        parse(t, kw)
        t.i += 1
    named = kw.pop("_dist_named", None)
    return _consistent(NetemSpec(text=" ".join(toks), **kw), named)


def _consistent(spec: NetemSpec, named: str | None) -> NetemSpec:
    """iproute2's checks across keywords, and the gap netem implies."""
    if named is not None and named != "uniform" and (spec.delay_s == 0 or spec.jitter_s == 0):
        raise SpecError(
            "distribution: needs a delay with a jitter (as iproute2: 'distribution specified but "
            "no latency and jitter values')"
        )
    if spec.reorder > 0 and spec.delay_s == 0:
        raise SpecError("reorder: needs a delay (iproute2: 'reordering not possible without specifying some delay')")
    if spec.reorder > 0 and spec.gap == 0:
        spec = spec.with_(gap=1)
    if spec.reorder == 0 and spec.gap:  # a gap without reordering does nothing (and is not rendered back)
        spec = spec.with_(gap=0)
    if spec.ecn and not spec.has_loss:
        raise SpecError("ecn: needs a loss model (iproute2: 'ecn requested without loss model')")
    return spec


def _pct(x: float) -> str:
    s = f"{x * 100:.6f}".rstrip("0").rstrip(".")
    return f"{s}%"


def _plain(x: float) -> str:
    """A decimal with up to 3 decimals and no exponent (``%g`` would keep only 6 significant digits)."""
    return f"{x:.3f}".rstrip("0").rstrip(".")


def _time(x: float) -> str:
    us = round(x * 1e6, 3)
    if us == 0:
        return "0ms"
    if us % 1000 == 0:
        return f"{int(us // 1000)}ms"
    return f"{_plain(us)}us"


def _rate(bps: float) -> str:
    if bps == 0:
        return "0bit"
    for unit, scale in (("gbit", 1e9), ("mbit", 1e6), ("kbit", 1e3)):
        if bps >= scale and (bps / scale) == round(bps / scale, 3):
            return f"{_plain(bps / scale)}{unit}"
    return f"{bps:.0f}bit"


def render_args(spec: NetemSpec) -> list[str]:
    """Canonical netem arguments restating every parameter (valid ``tc`` syntax, tested against real tc).

    A uniform jitter cannot be restated (iproute2 has no ``uniform.dist``); the tc runner deletes the
    qdisc before a phase that drops a distribution, see :mod:`netem_profiles.tc`.
    """
    out = ["delay", _time(spec.delay_s), _time(spec.jitter_s), _pct(spec.delay_corr)]
    if spec.distribution:
        out += ["distribution", spec.distribution]
    if spec.loss_model == "random":
        out += ["loss", "random", _pct(spec.loss), _pct(spec.loss_corr)]
    else:
        out += ["loss", spec.loss_model] + [_pct(p) for p in spec.loss_params]
    out += ["duplicate", _pct(spec.duplicate), _pct(spec.duplicate_corr)]
    out += ["reorder", _pct(spec.reorder), _pct(spec.reorder_corr)]
    if spec.reorder > 0:
        out += ["gap", str(spec.gap)]
    out += ["corrupt", _pct(spec.corrupt), _pct(spec.corrupt_corr)]
    if spec.ecn:
        out += ["ecn"]
    out += ["rate", _rate(spec.rate_bps)]
    if spec.rate_bps and (spec.packet_overhead or spec.cell_size or spec.cell_overhead):
        out += [str(spec.packet_overhead)]
        if spec.cell_size or spec.cell_overhead:
            out += [str(spec.cell_size), str(spec.cell_overhead)]
    out += ["limit", str(spec.limit)]
    return out
