"""Links for virtual-time tests, written as profiles (netem's own words), flown by the real
:class:`netem_profiles.link.ProfileLink` with the relay's semantics: no second link model."""

from __future__ import annotations

from netem_profiles.link import ProfileLink
from netem_profiles.profile import parse_profile

QUIET = "delay 4ms 1ms"


def link(phases=(), *, seed=0, duration=600.0, sinr_db=20.0, name="test"):
    """A ProfileLink of ``phases``: (start, end, fields) with netem ``uplink``/``downlink`` specs, ``sinr_db``..."""
    data = {
        "name": name,
        "description": "a test link",
        "duration_s": duration,
        "default": {"uplink": QUIET, "downlink": QUIET, "sinr_db": sinr_db, "uplink_bulk_kbit": 0},
        "phase": [{"name": f"p{i}", "start_s": a, "end_s": b, **fields} for i, (a, b, fields) in enumerate(phases)],
    }
    return ProfileLink(parse_profile(data, name), seed)


def nominal(seed=0):
    return link(seed=seed)


def outages(windows, seed=0):
    """Total loss both ways in each (start, end) window; the SINR stays good (a dead link, not a fade)."""
    lost = {"uplink": QUIET + " loss 100%", "downlink": QUIET + " loss 100%"}
    return link([(a, b, lost) for a, b in windows], seed=seed)


def blackout(start=10.0, end=13.0, seed=0):
    return outages([(start, end)], seed)


def sinr_dips(dips=((10.0, 14.0), (24.0, 28.0), (38.0, 42.0)), low=2.0, seed=0):
    return link([(a, b, {"sinr_db": low}) for a, b in dips], seed=seed)


def congestion(start=18.5, end=38.5, seed=0):
    """The paper's congestion: the UAV's own bulk traffic at twice the uplink's rate fills its queue (to ~1.4 s,
    then limit drops); the downlink degrades too (as the paper-latency profile)."""
    phase = {
        "uplink": QUIET + " rate 2mbit limit 250",
        "uplink_bulk_kbit": 4000,
        "downlink": "delay 60ms 40ms distribution normal loss 5%",
    }
    return link([(start, end, phase)], seed=seed)


def flapping(start=10.0, end=40.0, on=0.6, off=0.6, seed=0):
    """Outages of ``on`` seconds every ``on + off`` seconds (bursty loss)."""
    windows, s = [], start
    while s < end:
        windows.append((s, s + on))
        s += on + off
    return outages(windows, seed)
