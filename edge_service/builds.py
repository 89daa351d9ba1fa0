"""The one controller factory: every session of a process shares one compiled NMPC per (solver, horizon, keep-out
setting), built once, with the lock its callers share. The edge server, the virtual-time lab and the benches all
take their controllers from :func:`controller_factory`.

A build takes ~60-100 ms (N = 40), so a session's setup is its cold start and nothing else; each session's
controller keeps only its own warm start. Builds are serialised (two concurrent CasADi builds crashed the
process), and so are the calls into one build (concurrent calls of one HPIPM conic or ipopt nlpsol crash it:
measured, see :class:`edge_service.mpc.CompiledNmpc`). Importing this module does not import CasADi; the first
build does.
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING

from edge_service.control import FAST, Controller, ControllerFactory
from uavedge.params import MPC_DT_S, MPC_HORIZON

if TYPE_CHECKING:
    from edge_service.mpc import CompiledNmpc

_BUILD_LOCK = threading.Lock()  # serialises builds: held for a whole build (seconds for a long ipopt horizon)
_TABLE_LOCK = threading.Lock()  # guards _BUILDS only, never held across a build
_BUILDS: dict[tuple[str, int, int], tuple[CompiledNmpc, threading.Lock]] = {}


def shared_build(solver: str, horizon: int, zones: int) -> tuple[CompiledNmpc, threading.Lock]:
    """This process's compiled NMPC for (solver, horizon, zones) and the lock its callers share: built once.

    Only builds wait for a build: the table has its own lock, so the readers of what was built (the edge's stats,
    every second on its event loop) never wait for one. (They once took the build lock: a zone mission's build
    stopped the worker's event loop, its datagrams, its other sessions and its heartbeat for as long as it ran, and
    on a loaded machine its supervisor killed it as hung.)"""
    key = (solver, horizon, 1 if zones else 0)
    with _TABLE_LOCK:
        found = _BUILDS.get(key)
    if found is not None:
        return found
    with _BUILD_LOCK:
        with _TABLE_LOCK:
            found = _BUILDS.get(key)
        if found is None:
            from edge_service.mpc import CompiledNmpc  # lazy: CasADi

            found = (CompiledNmpc(solver, horizon, MPC_DT_S, zones=key[2]), threading.Lock())
            with _TABLE_LOCK:
                _BUILDS[key] = found
        return found


def mpc_backend(solver: str, horizon: int) -> str | None:
    """How this process's NMPC builds for (solver, horizon) solve: "compiled" (the compiled C step), "sx" (CasADi's
    SX virtual machine: the rti-sx or ipopt path, or the fallback where no compiler was found), both joined by "+"
    if the builds differ; None before any build."""
    return _joined(solver, horizon, "backend")


def mpc_hpipm(solver: str, horizon: int) -> str | None:
    """The HPIPM/BLASFEO this process's compiled builds for (solver, horizon) link: "casadi" or the imported
    BLASFEO's target (:mod:`edge_service.hpipm`), joined by "+" if they differ; None without a compiled build."""
    return _joined(solver, horizon, "hpipm")


def _joined(solver: str, horizon: int, attr: str) -> str | None:
    """The distinct values of ``attr`` over this process's builds for (solver, horizon), sorted, joined by "+"."""
    with _TABLE_LOCK:
        found = {getattr(b, attr, None) for (s, h, _), (b, _) in _BUILDS.items() if (s, h) == (solver, horizon)}
    found.discard(None)
    return "+".join(sorted(str(v) for v in found)) or None


def controller_factory(solver: str = FAST, horizon: int = MPC_HORIZON) -> ControllerFactory:
    """Controllers on this process's shared builds: each session its own warm start, one lock per build."""

    def build(period_s: float, zones: int = 0) -> Controller:
        compiled, lock = shared_build(solver, horizon, zones)
        controller: Controller = compiled.controller(guard=lock)
        return controller

    return build
