"""Typed, validated run descriptions, defined once for every side: the checks a config's ``__post_init__`` makes
(each failure a :class:`ConfigError` naming the field) and the JSON round trip (msgspec: every field converted
to its annotated type, nested dataclasses included; an unknown field is refused by name, as a wrong type is).

A config travels as JSON to a child process (the scenario runner hands ``uav fly`` and ``edge serve`` theirs,
the edge supervisor its workers), so what a process runs is exactly what was described, once. Missions travel as
their spec (:meth:`uavedge.missions.Mission.spec`); a CLI maps a field back to its flag for its messages.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, TypeVar

import msgspec

from uavedge import missions

T = TypeVar("T")
N = TypeVar("N", int, float)


class ConfigError(ValueError):
    """A config field that cannot be used. ``field`` is its name (a CLI names the flag it came from)."""

    def __init__(self, field: str, message: str) -> None:
        self.field, self.message = field, message
        super().__init__(f"{field}: {message}")


def check_range(value: N, field: str, lo: float, hi: float, unit: str = "") -> N:
    """``lo <= value <= hi``, finite."""
    if not (isinstance(value, int | float) and math.isfinite(value) and lo <= value <= hi):
        raise ConfigError(field, f"must be between {lo:g} and {hi:g}{' ' + unit if unit else ''}, got {value!r}")
    return value


def check_positive(value: N, field: str, *, allow_zero: bool = False) -> N:
    """``value > 0`` (``>= 0`` with ``allow_zero``), finite."""
    ok = isinstance(value, int | float) and math.isfinite(value) and (value > 0 or (allow_zero and value == 0))
    if not ok:
        raise ConfigError(field, f"must be {'>= 0' if allow_zero else '> 0'}, got {value!r}")
    return value


def check_choice(value: str, field: str, choices: Iterable[str]) -> str:
    options = tuple(choices)
    if value not in options:
        raise ConfigError(field, f"unknown value {value!r}; choose one of {', '.join(options)}")
    return value


def to_json(cfg: Any) -> Any:
    """A config (a dataclass; nested ones, missions as their spec) as plain JSON-able data."""
    if isinstance(cfg, missions.Mission):
        return cfg.spec()
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        return {f.name: to_json(getattr(cfg, f.name)) for f in dataclasses.fields(cfg) if f.init}
    if isinstance(cfg, frozenset | set):
        return sorted(to_json(v) for v in cfg)
    if isinstance(cfg, list | tuple):
        return [to_json(v) for v in cfg]
    if isinstance(cfg, dict):
        return {str(k): to_json(v) for k, v in cfg.items()}
    if isinstance(cfg, Path):
        return str(cfg)
    return cfg


def from_json(data: Any, kind: type[T], path: str = "") -> T:
    """``data`` (parsed JSON or TOML) as the config dataclass ``kind``: each field converted to its annotated type
    (msgspec), nested dataclasses and missions (from their spec) too, then ``__post_init__``'s checks; a
    :class:`ConfigError` names the first field that is wrong or unknown (``wind.mean``)."""
    if not isinstance(data, Mapping):
        raise ConfigError(path.rstrip(".") or "config", f"expected a table of fields, got {type(data).__name__}")
    hints = typing.get_type_hints(kind)
    fields = {f.name for f in dataclasses.fields(kind) if f.init}  # type: ignore[arg-type]
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in fields:
            raise ConfigError(f"{path}{key}", "unknown field")
        kwargs[key] = _field(value, hints[key], f"{path}{key}")
    try:
        return kind(**kwargs)
    except ConfigError as exc:
        raise ConfigError(f"{path}{exc.field}", exc.message) from None
    except (TypeError, ValueError) as exc:
        raise ConfigError(path.rstrip(".") or "config", str(exc)) from None


def _field(value: Any, hint: Any, path: str) -> Any:
    arms = typing.get_args(hint) if typing.get_origin(hint) in (typing.Union, types.UnionType) else (hint,)
    if value is None and type(None) in arms:
        return None
    for arm in arms:
        if isinstance(arm, type) and issubclass(arm, missions.Mission):
            try:
                return missions.from_spec(value)
            except ValueError as exc:
                raise ConfigError(path, str(exc).removeprefix("mission: ")) from None
        if isinstance(arm, type) and dataclasses.is_dataclass(arm):
            return from_json(value, arm, path + ".")
    try:
        return msgspec.convert(value, hint)
    except msgspec.ValidationError as exc:
        message, _, where = str(exc).partition(" - at `$")
        raise ConfigError(path + where.rstrip("`"), message) from None


__all__ = ["ConfigError", "check_choice", "check_positive", "check_range", "from_json", "to_json"]
