"""Telemetry writers: one CSV row per control tick, in the kernel's column contract
(:mod:`uavedge.telemetry`: the columns, then the extras)."""

from __future__ import annotations

import csv
from collections.abc import Mapping
from os import PathLike
from typing import Any, TextIO

from uavedge.telemetry import ALL_COLUMNS, COLUMNS, EXTRA_COLUMNS, format_cell

__all__ = ["ALL_COLUMNS", "COLUMNS", "EXTRA_COLUMNS", "CsvLog", "read_csv"]


class CsvLog:
    """Writes rows (dicts keyed by :data:`ALL_COLUMNS`; missing keys are empty cells)."""

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream
        self._w = csv.writer(stream, lineterminator="\n")
        self._w.writerow(ALL_COLUMNS)
        self.rows = 0

    def write(self, row: Mapping[str, Any]) -> None:
        self._w.writerow([format_cell(row.get(c)) for c in ALL_COLUMNS])
        self.rows += 1

    def flush(self) -> None:
        self.stream.flush()


def read_csv(path: str | PathLike[str]) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))
