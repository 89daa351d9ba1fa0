"""Command-line flag checks, defined once for every CLI: a bad value is a usage error (exit code 2) whose
message names the flag. Each returns the value it checked."""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import NoReturn, TypeVar

import typer

from uavedge.netaddr import hostport_flag

T = TypeVar("T", int, float)
S = TypeVar("S", bound=str)


def fail(flag: str, message: str) -> NoReturn:
    """Reject ``flag`` with ``message`` (typer prints the usage and the message, exit code 2)."""
    raise typer.BadParameter(message, param_hint=flag)


def positive(value: T, flag: str, *, allow_zero: bool = False) -> T:
    """``value > 0`` (``>= 0`` with ``allow_zero``), finite."""
    ok = math.isfinite(value) and (value > 0 or (allow_zero and value == 0))
    if not ok:
        fail(flag, f"must be {'>= 0' if allow_zero else '> 0'}, got {value}")
    return value


def in_range(value: T, flag: str, lo: float, hi: float, unit: str = "") -> T:
    """``lo <= value <= hi``, finite."""
    if not (math.isfinite(value) and lo <= value <= hi):
        fail(flag, f"must be between {lo:g} and {hi:g}{' ' + unit if unit else ''}, got {value}")
    return value


def choice(value: S, flag: str, choices: Iterable[str]) -> S:
    """``value`` is one of ``choices``."""
    options = tuple(choices)
    if value not in options:
        fail(flag, f"unknown value {value!r}; choose one of {', '.join(options)}")
    return value


__all__ = ["choice", "fail", "hostport_flag", "in_range", "positive"]
