"""MCAP telemetry -> :class:`experiments.telemetry.Telemetry`, the same columns as the CSV reader gives, so the
summaries, reports and plots read either format unchanged.

The channel layout is the writer's (:data:`uav_agent.mcap_log.CHANNELS`): each row is one message on every
channel, with the row's index as the message sequence and its ``unix_t`` as the log time. Either profile of
``uav fly --mcap-profile``: ``json`` (JSON messages, :meth:`uav_agent.mcap_log.ChannelSpec.decode`) or ``ros2`` (ROS 2
messages in CDR, decoded by mcap-ros2-support from the definitions in the file, :func:`uav_agent.ros2_log.decode`);
each channel is read by its own message encoding. A file cut short (the agent killed before it wrote the summary)
is read as far as it goes.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from experiments.telemetry import Telemetry
from uav_agent.mcap_log import CHANNELS, TIME_COLUMN, ChannelSpec
from uavedge.telemetry import ALL_COLUMNS, TEXT_COLUMNS
from uavedge.telemetry import COLUMNS as TELEMETRY_COLUMNS

Message = tuple[Any, Any, Any]  # mcap's (schema, channel, message) records


def _messages(path: Path) -> list[Message]:
    """(schema, channel, message) of every message, in file order, as far as the file is readable."""
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader, make_reader

    out: list[Message] = []
    with open(path, "rb") as fh:
        try:
            out.extend(make_reader(fh).iter_messages(log_time_order=False))
            return out
        except (McapError, EOFError, ValueError, OSError):
            out.clear()  # no usable summary (cut short): read the records linearly
        fh.seek(0)
        try:
            for record in NonSeekingReader(fh).iter_messages(log_time_order=False):
                out.append(record)
        except Exception:  # the truncated tail: keep what came before it
            pass
    return out


class _Decoder:
    """One message's columns, by its channel's encoding: JSON (the ``json`` profile) or CDR (``ros2``)."""

    def __init__(self) -> None:
        self._cdr: dict[int, Callable[[bytes], Any]] = {}

    def columns(self, spec: ChannelSpec, schema: Any, channel: Any, data: bytes) -> dict[str, Any] | None:
        if channel.message_encoding == "cdr":
            from uav_agent.ros2_log import decode

            return decode(spec, self._ros2(schema, channel)(data))
        try:
            message = json.loads(data)
        except ValueError:
            return None
        return spec.decode(message) if isinstance(message, dict) else None

    def _ros2(self, schema: Any, channel: Any) -> Callable[[bytes], Any]:
        fn = self._cdr.get(schema.id)
        if fn is None:
            try:
                from mcap_ros2.decoder import DecoderFactory
            except ImportError:
                raise RuntimeError(
                    "a ROS 2 profile MCAP (uav fly --mcap-profile ros2): reading it needs mcap-ros2-support: "
                    "pip install 'uavedge[ros2]'"
                ) from None
            decoder = DecoderFactory().decoder_for(channel.message_encoding, schema)
            if decoder is None:
                raise ValueError(f"{channel.topic}: no ROS 2 definition for {schema.name!r} in the file")
            fn = self._cdr[schema.id] = decoder
        return fn


def read_mcap(path: str | Path) -> Telemetry:
    """The telemetry rows of an MCAP file written by ``uav fly --log FILE.mcap`` (either ``--mcap-profile``)."""
    by_topic = {spec.topic: spec for spec in CHANNELS}
    rows: dict[int, dict[str, Any]] = {}
    decoder = _Decoder()
    for schema, channel, msg in _messages(Path(path)):
        spec = by_topic.get(channel.topic)
        if spec is None:  # another channel (the ros2 profile's /plan/path)
            continue
        columns = decoder.columns(spec, schema, channel, msg.data)
        if columns is None:
            continue
        row = rows.setdefault(msg.sequence, {TIME_COLUMN: msg.log_time / 1e9})
        row.update(columns)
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
