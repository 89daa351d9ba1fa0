"""A telemetry log in memory: the columns of the agent's rows, whichever format they were read from (CSV by
:func:`experiments.summary.parse_telemetry`, MCAP by :func:`experiments.mcap_telemetry.read_mcap`, or the rows of
a virtual run by :func:`experiments.summary.telemetry_from_rows`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uavedge.telemetry import TEXT_COLUMNS


@dataclass
class Telemetry:
    """Columns of a telemetry log: floats (NaN where unknown) and the text columns ``mode``/``reason``."""

    cols: dict[str, np.ndarray]
    dropped_rows: int = 0  # rows of the file not read: a last row cut short (a killed agent), rows of wrong width

    def __len__(self) -> int:
        return len(self.cols.get("t", ()))

    def __getitem__(self, name: str) -> np.ndarray:
        if name in self.cols:
            return self.cols[name]
        if name in TEXT_COLUMNS:
            return np.array([""] * len(self), dtype=object)
        return np.full(len(self), np.nan)

    def has(self, name: str) -> bool:
        """True if the column exists and holds at least one known value."""
        col = self.cols.get(name)
        if col is None or len(col) == 0:
            return False
        if name in TEXT_COLUMNS:
            return any(bool(v) for v in col)
        return bool(np.isfinite(col).any())

    def select(self, mask: np.ndarray) -> Telemetry:
        return Telemetry({k: v[mask] for k, v in self.cols.items()}, self.dropped_rows)
