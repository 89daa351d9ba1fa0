"""A profile's degrading windows, the onsets the summary measures switch delays from."""

from __future__ import annotations

from typing import Any

from netem_profiles.profile import Profile, load_profile
from uavedge.params import S_TH_DB

__all__ = ["load_profile", "profile_impairments"]


def profile_impairments(profile: Profile, duration_s: float) -> list[dict[str, Any]]:
    """The degrading windows of a profile inside [0, duration_s]: ``{"t_start", "t_end", "kind", "label"}``.

    A segment of the profile's timeline degrades if its SINR is below s_th (kind ``sinr``), or else if its
    links or bulk traffic differ from the ``[default]`` state (kind ``link``). Adjacent segments of one kind
    merge. A Mahimahi trace's coverage holes (no delivery opportunity for at least ``MAHIMAHI_GAP_MS``, in
    either direction, repeated with the trace's period) are ``link`` windows too.
    """
    default = profile.default
    out: list[dict[str, Any]] = []
    for seg in profile.timeline():
        st = seg.state
        if seg.start_s >= duration_s:
            break
        if st.sinr_db is not None and st.sinr_db < S_TH_DB:
            kind = "sinr"
        elif (
            st.uplink != default.uplink
            or st.downlink != default.downlink
            or st.uplink_bulk_kbit > default.uplink_bulk_kbit
        ):
            kind = "link"
        else:
            continue
        end = min(seg.end_s, duration_s)
        if out and out[-1]["kind"] == kind and abs(out[-1]["t_end"] - seg.start_s) < 1e-9:
            out[-1]["t_end"] = end
        else:
            out.append({"t_start": seg.start_s, "t_end": end, "kind": kind, "label": st.label})
    holes = _mahimahi_holes(profile, duration_s)
    return sorted(out + holes, key=lambda w: w["t_start"]) if holes else out


MAHIMAHI_GAP_MS = 200  # a hole shorter than this is a scheduling gap, not an outage (4 command periods)


def _mahimahi_holes(profile: Profile, duration_s: float) -> list[dict[str, Any]]:
    if profile.mahimahi is None:
        return []
    spans: list[tuple[float, float]] = []
    for direction in profile.mahimahi.directions():
        trace = profile.mahimahi.trace(direction)
        assert trace is not None
        period = trace.period_ms / 1000.0
        for a, b in trace.gaps(MAHIMAHI_GAP_MS):
            k = 0
            while k * period + a / 1000.0 < duration_s:
                spans.append((k * period + a / 1000.0, min(k * period + b / 1000.0, duration_s)))
                k += 1
    merged: list[list[float]] = []
    for start, end in sorted(spans):
        if merged and start <= merged[-1][1] + 1e-9:
            merged[-1][1] = max(merged[-1][1], end)
        else:
            merged.append([start, end])
    return [{"t_start": a, "t_end": b, "kind": "link", "label": "mahimahi coverage hole"} for a, b in merged]
