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
    merge.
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
    return out
