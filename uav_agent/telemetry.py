"""Telemetry: one CSV row per control tick, with a header (the contract's columns, then extras)."""

from __future__ import annotations

import csv
import math
from typing import Any, TextIO

COLUMNS = (
    "t",
    "unix_t",
    "px",
    "py",
    "pz",
    "ref_x",
    "ref_y",
    "ref_z",
    "vx",
    "vy",
    "vz",
    "mode",
    "reason",
    "thrust",
    "roll",
    "pitch",
    "l_c",
    "l_d",
    "l_loop",
    "k",
    "e_c",
    "e_d",
    "e",
    "e_window",
    "sinr_db",
    "error_m",
    "target_x",
    "target_y",
    "target_z",
)
EXTRA_COLUMNS = ("u_source", "verdict", "cmd_seq", "e_short", "e_pending", "offset", "since_fresh")
ALL_COLUMNS = COLUMNS + EXTRA_COLUMNS


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        if not math.isfinite(v):
            return ""
        return f"{v:.6f}" if abs(v) < 1e6 else f"{v:.3f}"
    return str(v)


class CsvLog:
    """Writes rows (dicts keyed by :data:`ALL_COLUMNS`; missing keys are empty cells)."""

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream
        self._w = csv.writer(stream, lineterminator="\n")
        self._w.writerow(ALL_COLUMNS)
        self.rows = 0

    def write(self, row: dict[str, Any]) -> None:
        self._w.writerow([_cell(row.get(c)) for c in ALL_COLUMNS])
        self.rows += 1

    def flush(self) -> None:
        self.stream.flush()


def read_csv(path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))
