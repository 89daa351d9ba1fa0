"""A scenario run, described once: :class:`RunConfig` holds the agent's config, the edge's config, the link
profile (loaded once) and how the run is flown. :func:`run_config` builds it from a scenario's flags by the very
parsers of ``uav fly`` and ``edge serve`` (so ``--agent-arg '--dwell 2'`` means what it means there), and every
runner takes it from there:

* the real-time runner (:mod:`experiments.runner`) writes ``agent.json`` and ``edge.json`` into the run folder and
  hands them to its child processes (``uav fly --config``, ``edge serve --config``);
* the virtual-time lab (:func:`experiments.lab.run_virtual`) builds its cores from the same two objects;
* sweeps, comparisons and crosschecks make their runs with :func:`run_config` too.

``config.json`` in each run folder is :meth:`RunConfig.to_json`: what was flown, whatever flew it.
"""

from __future__ import annotations

import dataclasses
import functools
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from edge_service.server import EdgeConfig
from experiments.impairments import load_profile
from experiments.solve_time import DEFAULT_SOLVE_S  # the default solver's committed bench median
from netem_profiles.profile import Profile
from uav_agent.config import AgentConfig
from uav_agent.switch import DEFAULT_POLICY
from uav_agent.vehicles.sim import DEFAULT_PLANT
from uavedge import configs
from uavedge.params import MPC_DT_S

SolveTime = float | str  # seconds, "measured" (the solve's CPU time) or "wall" (its wall time)
SOLVE_TIME_MODES = ("measured", "wall")

# ``uav fly`` flags that place an agent (sockets, files, a real vehicle) or start it: none of them has a meaning
# in virtual time, where the lab is the network, the clock and the vehicle.
VIRTUAL_REFUSES = {
    "vehicle": "a real vehicle flies in real time only",
    "autopilot": "a real vehicle flies in real time only",
    "hover_thrust": "a real vehicle flies in real time only",
    "signing_key": "a real vehicle flies in real time only",
    "bind": "there are no sockets in virtual time",
    "rebind_after": "there are no sockets in virtual time",
    "kpi_port": "the lab feeds the SINR itself",
    "key_file": "the lab keys its own datagrams",
    "log_files": "the run folder's telemetry.csv is the log",
    "mcap_profile": "the run folder's telemetry.csv is the log",
    "live": "the lab flies faster than real time: watch a real-time run (scenario run --live) or open its log",
    "start_at": "the lab starts the mission",
    "config": "give the flags themselves",
}
EDGE_VIRTUAL_REFUSES = {"workers": "one edge process in virtual time", "bind": "there are no sockets in virtual time"}


@dataclass
class RunConfig:
    """One run: what flies (``agent``, ``edge``, the profile named ``profile``) and how (real time or virtual,
    where the results go). ``profile_obj`` is the profile, loaded once; names are for the log."""

    profile: str
    agent: AgentConfig
    edge: EdgeConfig
    seed: int = 1
    duration_s: float = 60.0
    mission: str = "circle"  # the mission's name, for the log (the mission itself is agent.mission)
    policy: str = DEFAULT_POLICY  # the policy's label, for the log (the policy itself is agent.policy)
    plant: str = DEFAULT_PLANT  # the simulated vehicle's name, for the log
    solve_time: SolveTime = DEFAULT_SOLVE_S  # virtual time: seconds a solve takes, "measured" or "wall"
    kill_edges: tuple[tuple[int, float], ...] = ()  # virtual time: (edge index, mission second it dies for good)
    out_dir: Path | None = None
    plots: bool = True
    start_delay_s: float = 5.0
    ready_timeout_s: float = 90.0
    stop_timeout_s: float = 10.0
    python: str = field(default_factory=lambda: sys.executable)
    cli: tuple[str, ...] | None = None  # the command prefix; default ``python -m experiments.cli`` (tests fake it)
    agent_args: tuple[str, ...] = ()  # the extra `uav fly` flags it was built with (for the log)
    live: str | None = None  # real time: `uav fly --live [HOST:]PORT`, the agent's live view (a placement)
    edge_args: tuple[str, ...] = ()  # the extra `edge serve` flags (for the log)
    profile_obj: Profile | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.profile_obj is None:
            self.profile_obj = load_profile(self.profile)
        configs.check_positive(self.duration_s, "duration_s")
        if isinstance(self.solve_time, str):
            if self.solve_time not in SOLVE_TIME_MODES:
                raise configs.ConfigError(
                    "solve_time", f"seconds, {' or '.join(SOLVE_TIME_MODES)}, got {self.solve_time!r}"
                )
        elif not 0.0 <= self.solve_time <= 1.0:
            raise configs.ConfigError("solve_time", f"0 to 1 s, got {self.solve_time}")
        for i, t in self.kill_edges:
            if not 0 <= i < self.agent.edges or not t >= 0:
                raise configs.ConfigError("kill_edges", f"edge {i} of {self.agent.edges} at {t} s")

    @property
    def loaded_profile(self) -> Profile:
        assert self.profile_obj is not None
        return self.profile_obj

    @property
    def edges(self) -> int:
        return self.agent.edges

    @property
    def fallback(self) -> str | None:
        return self.agent.fallback

    def to_json(self) -> dict[str, Any]:
        """What was flown, as JSON (``config.json`` of a run folder)."""
        out = {f.name: configs.to_json(getattr(self, f.name)) for f in dataclasses.fields(self) if f.name != "cli"}
        out.pop("profile_obj", None)
        out.pop("python", None)
        return out

    def replace(self, **changes: Any) -> RunConfig:
        return dataclasses.replace(self, **changes)


def run_config(
    profile: str,
    *,
    policy: str = DEFAULT_POLICY,
    mission: str = "circle",
    seed: int = 1,
    duration_s: float | None = None,
    fallback: str | None = None,
    plant: str = DEFAULT_PLANT,
    wind: str | None = None,
    gust: float | None = None,
    policy_file: str | Path | None = None,
    agent_args: tuple[str, ...] = (),
    edge_args: tuple[str, ...] = (),
    solver: str | None = None,
    edges: int = 1,
    virtual: bool = False,
    **run: Any,
) -> RunConfig:
    """A run from a scenario's flags: the agent's config built by ``uav fly``'s own parser from the scenario's
    flags and ``agent_args`` (they come after, so they override), the edge's by ``edge serve``'s from ``solver``
    and ``edge_args``, the profile loaded once. ``virtual``: refuse the flags that mean nothing there. Raises
    a typer.TyperException (a usage error naming the flag) or a ValueError (the profile, the run's fields)."""
    from edge_service.cli import config_from_argv as edge_from_argv
    from uav_agent.cli import config_from_argv as agent_from_argv

    prof = load_profile(profile)
    duration = float(duration_s if duration_s is not None else prof.duration_s)
    argv: list[str] = []
    for i in range(edges):
        argv += ["--edge", f"127.0.0.1:{9 + i}"]  # placeholders: the runner or the lab places the agent
    argv += ["--mission", mission, "--seed", str(seed), "--duration", repr(duration), "--plant", plant]
    argv += ["--kpi-port", "0"]  # every scenario run has the modem's SINR feed
    argv += ["--policy-file", str(policy_file)] if policy_file is not None else ["--policy", policy]
    if fallback is not None:
        argv += ["--fallback", fallback]
    if wind is not None:
        argv += ["--wind", wind]
    if gust is not None:
        argv += ["--gust", repr(gust)]
    agent, _ = agent_from_argv(argv + list(agent_args))
    edge, _ = edge_from_argv((["--solver", solver] if solver else []) + list(edge_args))
    if virtual:
        _refuse(agent_args, "fly", VIRTUAL_REFUSES, "--agent-arg")
        _refuse(edge_args, "serve", EDGE_VIRTUAL_REFUSES, "--edge-arg")
    problem = agent.policy.build().horizon_problem(edge.horizon * MPC_DT_S)  # what the agent checks at the welcome
    if problem is not None:
        raise configs.ConfigError("plan_margin", f"{problem} (edge --horizon {edge.horizon})")
    return RunConfig(
        profile=profile,
        agent=agent,
        edge=edge,
        seed=seed,
        duration_s=duration,
        mission=mission,
        policy=Path(policy_file).stem if policy_file is not None else policy,
        plant=plant,
        agent_args=tuple(agent_args),
        edge_args=tuple(edge_args),
        profile_obj=prof,
        **run,
    )


def _refuse(args: tuple[str, ...], command: str, refused: dict[str, str], flag: str) -> None:
    """A usage error naming ``flag`` if ``args`` (flags of ``uav fly`` or ``edge serve``) hold one of ``refused``."""
    import typer

    if not args:
        return
    names = _option_names(command)
    for token in args:
        name = names.get(token.split("=", 1)[0])
        if name in refused:
            raise typer.BadParameter(f"{token.split('=', 1)[0]}: not in virtual time: {refused[name]}", param_hint=flag)


@functools.cache
def _option_names(command: str) -> dict[str, str]:
    """Each option of ``uav fly`` or ``edge serve`` (long, short, --no- halves) -> its parameter's name."""
    from edge_service.cli import serve_command_object
    from uav_agent.cli import fly_command_object

    cmd = fly_command_object() if command == "fly" else serve_command_object()
    return {opt: p.name for p in cmd.params for opt in (*p.opts, *p.secondary_opts) if p.name}


def default_out_dir(profile: str, policy: str, root: str | Path = "runs") -> Path:
    """``runs/<time>-<profile>-<policy>`` (numbered if it exists)."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = Path(root) / f"{stamp}-{Path(profile).stem}-{policy}"
    p, n = base, 1
    while p.exists():
        n += 1
        p = base.with_name(f"{base.name}-{n}")
    return p


__all__ = ["DEFAULT_SOLVE_S", "RunConfig", "SolveTime", "default_out_dir", "run_config"]
