"""Mission spec files: a named mission, or a ``.json``/``.toml`` file holding one spec (the fields of
:func:`uavedge.missions.from_spec`). The missions themselves (:mod:`uavedge.missions`) are pure: this is where a
file is read, once, by whoever loads it (a CLI)."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

from uavedge.missions import MISSIONS, Mission, by_name, from_spec


def load_mission(name_or_path: str) -> Mission:
    """A named mission (:data:`MISSIONS`) or a spec file: ``.json`` or ``.toml`` holding one spec (the fields of
    :func:`from_spec`). Errors are ``ValueError`` naming the file and the field."""
    if name_or_path in MISSIONS:
        return by_name(name_or_path)
    path = Path(name_or_path)
    if path.suffix.lower() not in (".json", ".toml"):
        raise ValueError(
            f"--mission: unknown mission {name_or_path!r}; choose one of {', '.join(MISSIONS)}, "
            f"or give a .json or .toml spec file"
        )
    try:
        if not path.is_file():
            raise ValueError(f"{path}: no such mission file")
        if path.stat().st_size > 1 << 20:
            raise ValueError(f"{path}: larger than 1 MiB, not a mission spec")
        text = path.read_text(encoding="utf-8")
        data = json.loads(text) if path.suffix.lower() == ".json" else tomllib.loads(text)
    except (OSError, ValueError, RecursionError) as exc:  # ValueError: JSON/TOML/UTF-8 errors, 4300+ digit numbers
        raise ValueError(f"{path}: not a readable {path.suffix[1:].upper()} mission spec: {exc}") from None
    try:
        return from_spec(data)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
