"""MCAP telemetry -> :class:`experiments.telemetry.Telemetry`, the same columns as the CSV reader gives, so the
summaries, reports and plots read either format unchanged.

The channel layout is the writer's (:data:`uav_agent.mcap_log.CHANNELS`): each row is one message on every
channel, with the row's index as the message sequence and its ``unix_t`` as the log time. A file cut short
(the agent killed before it wrote the summary) is read as far as it goes.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from experiments.telemetry import Telemetry
from uav_agent.mcap_log import CHANNELS, TIME_COLUMN
from uavedge.telemetry import ALL_COLUMNS, TEXT_COLUMNS
from uavedge.telemetry import COLUMNS as TELEMETRY_COLUMNS


def _messages(path: Path) -> list[tuple[str, int, int, bytes]]:
    """(topic, sequence, log_time, data) of every message, in file order, as far as the file is readable."""
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader, make_reader

    out: list[tuple[str, int, int, bytes]] = []
    with open(path, "rb") as fh:
        try:
            for _, channel, msg in make_reader(fh).iter_messages(log_time_order=False):
                out.append((channel.topic, msg.sequence, msg.log_time, msg.data))
            return out
        except (McapError, EOFError, ValueError, OSError):
            out.clear()  # no usable summary (cut short): read the records linearly
        fh.seek(0)
        try:
            for _, channel, msg in NonSeekingReader(fh).iter_messages(log_time_order=False):
                out.append((channel.topic, msg.sequence, msg.log_time, msg.data))
        except Exception:  # the truncated tail: keep what came before it
            pass
    return out


def read_mcap(path: str | Path) -> Telemetry:
    """The telemetry rows of an MCAP file written by ``uav fly --log FILE.mcap``."""
    by_topic = {spec.topic: spec for spec in CHANNELS}
    rows: dict[int, dict[str, Any]] = {}
    for topic, seq, log_time, data in _messages(Path(path)):
        spec = by_topic.get(topic)
        if spec is None:
            continue
        try:
            message = json.loads(data)
        except ValueError:
            continue
        if not isinstance(message, dict):
            continue
        row = rows.setdefault(seq, {TIME_COLUMN: log_time / 1e9})
        row.update(spec.decode(message))
    ordered = [rows[k] for k in sorted(rows)]
    names = list(TELEMETRY_COLUMNS) + [c for c in ALL_COLUMNS if c not in TELEMETRY_COLUMNS]
    cols: dict[str, np.ndarray] = {}
    for name in names:
        values = [r.get(name) for r in ordered]
        if name in TEXT_COLUMNS:
            cols[name] = np.array(["" if v is None else str(v) for v in values], dtype=object)
        else:  # as the CSV reader: every other column is a number (text there becomes NaN too)
            cols[name] = np.array([_float(v) for v in values], dtype=float)
    tel = Telemetry(cols)
    return tel.select(np.isfinite(cols["t"])) if len(tel) else tel


def _float(v: Any) -> float:
    if v is None or isinstance(v, (str, bool)):
        return math.nan
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


__all__ = ["read_mcap"]
