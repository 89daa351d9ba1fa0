"""netem_profiles: network impairment profiles and their two backends.

* profiles: TOML files in netem's own syntax (``profiles/*.toml``), :func:`load_profile`, :func:`list_profiles`;
* the sans-IO impairment engine (:class:`ImpairmentEngine`) implementing netem's semantics;
* the userspace UDP relay (:func:`run_relay`), the loopback backend;
* the tc renderer and timeline runner (:mod:`netem_profiles.tc`), the compose backend;
* the SINR link model (:mod:`netem_profiles.radio`) and the trace importer (:mod:`netem_profiles.trace`).

Imports only the shared kernel (``uavedge.modem_feed``, ``uavedge.netaddr``), never a service.
"""

from netem_profiles.engine import ImpairmentEngine, Verdict
from netem_profiles.profile import PhaseState, Profile, ProfileError, Segment, list_profiles, load_profile
from netem_profiles.spec import NetemSpec, SpecError, parse_netem, render_args


async def run_relay(profile, listen, edge, kpi_to=None, seed=None, start_at=None, stop_event=None, **kw):
    """See :func:`netem_profiles.relay.run_relay` (imported lazily: it pulls in asyncio sockets)."""
    from netem_profiles.relay import run_relay as _run

    return await _run(profile, listen, edge, kpi_to=kpi_to, seed=seed, start_at=start_at, stop_event=stop_event, **kw)


__all__ = [
    "ImpairmentEngine",
    "NetemSpec",
    "PhaseState",
    "Profile",
    "ProfileError",
    "Segment",
    "SpecError",
    "Verdict",
    "list_profiles",
    "load_profile",
    "parse_netem",
    "render_args",
    "run_relay",
]
