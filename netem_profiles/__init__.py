"""netem_profiles: network impairment profiles and their two backends.

* profiles: TOML files in netem's own syntax (``profiles/*.toml``), :func:`load_profile`, :func:`list_profiles`;
* the sans-IO impairment engine (:class:`ImpairmentEngine`) implementing netem's semantics, the sans-IO Mahimahi
  trace engine (:mod:`netem_profiles.mahimahi`), and :class:`ProfileLink`, one UAV's link under a profile;
* the userspace UDP relay (:func:`run_relay`), the loopback backend, a thin shell over :class:`ProfileLink`;
* the tc renderer and timeline runner (:mod:`netem_profiles.tc`), the compose backend;
* the SINR link model (:mod:`netem_profiles.radio`) and the trace importers (:mod:`netem_profiles.trace`).

Imports only the shared kernel (``uavedge.modem_feed``, ``uavedge.netaddr``), never a service.
"""

from __future__ import annotations

from typing import Any

from netem_profiles.engine import ImpairmentEngine, Verdict
from netem_profiles.errors import ProfileError, TraceError
from netem_profiles.link import ProfileLink
from netem_profiles.profile import PhaseState, Profile, Segment, list_profiles, load_profile
from netem_profiles.spec import NetemSpec, SpecError, parse_netem, render_args


async def run_relay(
    profile: Profile | str,
    listen: Any,
    edge: Any,
    kpi_to: Any = None,
    seed: int | None = None,
    start_at: float | None = None,
    stop_event: Any = None,
    **kw: Any,
) -> dict[str, Any]:
    """See :func:`netem_profiles.relay.run_relay` (imported lazily: it pulls in asyncio sockets)."""
    from netem_profiles.relay import run_relay as _run

    return await _run(profile, listen, edge, kpi_to=kpi_to, seed=seed, start_at=start_at, stop_event=stop_event, **kw)


__all__ = [
    "ImpairmentEngine",
    "NetemSpec",
    "PhaseState",
    "Profile",
    "ProfileError",
    "ProfileLink",
    "Segment",
    "SpecError",
    "TraceError",
    "Verdict",
    "list_profiles",
    "load_profile",
    "parse_netem",
    "render_args",
    "run_relay",
]
