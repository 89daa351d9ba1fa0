"""Telemetry writers: one CSV row per control tick, in the kernel's column contract
(:mod:`uavedge.telemetry`: the columns, then the extras).

A crash must cost at most a second of telemetry: the agent's shell flushes every log (:meth:`CsvLog.flush`: to the
kernel, which keeps it through a SIGKILL) at least every :data:`FLUSH_PERIOD_S` by time, not by a count of rows, and
then ``fsync``-s it (:meth:`CsvLog.sync`, for a power cut) in a worker thread, since an fsync can block for tens of
milliseconds on a busy disk and the control loop must not wait for it. A row the kill cut in half is detected and
dropped by the reader (:func:`experiments.summary.parse_telemetry`), never padded.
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

__all__ = ["ALL_COLUMNS", "COLUMNS", "EXTRA_COLUMNS", "FLUSH_PERIOD_S", "CsvLog", "fsync_stream", "read_csv"]

FLUSH_PERIOD_S = 0.5  # the agent's shell flushes every telemetry log at least this often


def fsync_stream(stream: IO[Any]) -> None:
    """``fsync`` the file under ``stream`` if it is a regular file (a pipe, a terminal or a StringIO: nothing to do).
    Blocks for as long as the disk takes; safe in another thread than the one writing (it touches only the fd)."""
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
        """Everything written so far to the file (the kernel's page cache: it survives a kill of the agent)."""
        self.stream.flush()

    def sync(self) -> None:
        """What was flushed, to the disk (:func:`fsync_stream`; the shell calls it off its event loop)."""
        fsync_stream(self.stream)


def read_csv(path: str | PathLike[str]) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))
