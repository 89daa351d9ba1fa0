"""Telemetry writers: one CSV row per control tick, in the kernel's column contract
(:mod:`uavedge.telemetry`: the columns, then the extras).

A crash must cost at most a second of telemetry: the agent's shell flushes every log at least every
:data:`FLUSH_PERIOD_S` by time (not by a count of rows), and a flush of a log in a regular file also ``fsync``-s it,
so a SIGKILL (or a power cut) loses at most that. A row the kill cut in half is detected and dropped by the reader
(:func:`experiments.summary.parse_telemetry`), never padded.
"""

from __future__ import annotations

import contextlib
import csv
import os
import stat
from collections.abc import Mapping
from os import PathLike
from typing import IO, Any, TextIO

from uavedge.telemetry import ALL_COLUMNS, COLUMNS, EXTRA_COLUMNS, format_cell

__all__ = ["ALL_COLUMNS", "COLUMNS", "EXTRA_COLUMNS", "FLUSH_PERIOD_S", "CsvLog", "read_csv", "sync_stream"]

FLUSH_PERIOD_S = 0.5  # the agent's shell flushes every telemetry log at least this often


def sync_stream(stream: IO[Any]) -> None:
    """Flush ``stream`` and, if it is a regular file, ``fsync`` it (a pipe or a terminal is only flushed)."""
    stream.flush()
    with contextlib.suppress(OSError, ValueError, AttributeError):  # no fileno (a StringIO), closed
        fd = stream.fileno()
        if stat.S_ISREG(os.fstat(fd).st_mode):
            os.fsync(fd)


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
        """Everything written so far to the file (and to the disk: :func:`sync_stream`)."""
        sync_stream(self.stream)


def read_csv(path: str | PathLike[str]) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))
