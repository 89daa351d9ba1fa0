"""The agent's run description: :class:`AgentConfig`, typed and validated once, whatever built it (``uav fly``'s
flags, a scenario, a policy file, the JSON the scenario runner hands its child process). The real-time shell
(:func:`uav_agent.client.run_agent`) and the virtual-time lab (:func:`experiments.lab.simulate`) build their
:class:`~uav_agent.agent.AgentCore` from the very same object.

Every check is here, in ``__post_init__``, against the kernel's constants; a failure is a
:class:`~uavedge.configs.ConfigError` naming the field (:data:`FLAGS` maps it to ``uav fly``'s flag).
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from uav_agent.fallback import FALLBACKS
from uav_agent.kpi import LATENCIES
from uav_agent.peers import MAX_EDGES
from uav_agent.sinr import SILENT_TIMEOUT_S
from uav_agent.switch import PolicyError, PolicySpec
from uav_agent.vehicles.sim import PHYSICS_HZ, VICON_ATT_STD, VICON_POS_STD, VICON_VEL_STD, Wind
from uavedge import configs
from uavedge.configs import ConfigError, check_choice, check_positive, check_range
from uavedge.missions import Circle, Mission
from uavedge.params import CRAZYFLIE, MPC_DT_S, VehicleParams
from uavedge.wire import uav_id_problem

KPI_SPEEDS = ("measured", "reference", "max")  # v of Eq. 8-9, see AgentCore._kpi_speed
RATE_LIMITS_HZ = (1.0, 1000.0)  # sensor and control rates

# a field's flag where it is not "--" + the field's name with dashes
FLAGS = {"rate_hz": "--rate", "plant": "--plant-mismatch", "pos_noise": "--noise", "policy": "--policy"}


def flag_of(name: str) -> str:
    """The ``uav fly`` flag of a config field (for messages)."""
    top = name.split(".", 1)[0]
    return FLAGS.get(top, "--" + top.replace("_", "-"))


@dataclass
class AgentConfig:
    """One UAV agent: what it flies, how it switches, how it senses and talks. Times are seconds on the agent's
    clock; rates in Hz. ``policy`` may be given as a name (its default options)."""

    uav_id: str = "uav1"
    mission: Mission = field(default_factory=Circle)
    policy: PolicySpec = field(default_factory=PolicySpec)
    fallback: str | None = None  # None: the policy's default for the mission (PolicySpec.default_fallback)
    duration: float = 60.0  # mission seconds, then stop
    start_at: float | None = None  # mission t = 0 at this time on the agent's clock (None: at start)
    clock_offset: float = 0.0  # the agent's clock = unix time + clock_offset
    sensor_rate: float = 50.0
    control_rate: float = 50.0
    latency: str = "loop"
    kpi_speed: str = "max"  # v of Eq. 8-9: measured | reference | max (see AgentCore._kpi_speed)
    stale_bound: float | None = None  # s; None: the policy's (Policy.stale_bound: STALE_BOUND_S, bridge 0.2)
    t_exec: float = MPC_DT_S
    sinr_enabled: bool = False
    sinr_timeout: float = SILENT_TIMEOUT_S
    hello_period: float = 1.0
    time_sync_period: float = 0.1  # 10 Hz: time sync and the link's liveness evidence
    reopen_after: float = 1.0  # no command for this long: the session is presumed lost, say hello
    rate_hz: float | None = None  # command rate asked for in hello
    wind: Wind | None = None
    pos_noise: float = VICON_POS_STD
    vel_noise: float = VICON_VEL_STD
    att_noise: float = VICON_ATT_STD
    seed: int | None = None
    vehicle: VehicleParams = CRAZYFLIE  # what the onboard PID and the input bounds assume (the model)
    plant: VehicleParams | None = None  # the simulated vehicle's true parameters (None: exactly the model)
    physics_hz: float = PHYSICS_HZ
    edges: int = 1  # redundant edges (uav fly --edge A --edge B): each state goes to each
    safety_filter: bool = True  # the onboard PID keeps out of the mission's keep-out zones (uav_agent.safety)

    def __post_init__(self) -> None:
        if isinstance(self.policy, str):  # a name: the policy with its default options
            self.policy = resolve_policy(self.policy)
        if self.stale_bound is None:
            self.stale_bound = self.policy.kind.stale_bound
        problem = uav_id_problem(self.uav_id)
        if problem is not None:
            raise ConfigError("uav_id", problem)
        if self.fallback is not None:
            check_choice(self.fallback, "fallback", FALLBACKS)
        check_positive(self.duration, "duration")
        for name in ("sensor_rate", "control_rate"):
            check_range(getattr(self, name), name, *RATE_LIMITS_HZ, "Hz")
        check_choice(self.latency, "latency", LATENCIES)
        check_choice(self.kpi_speed, "kpi_speed", KPI_SPEEDS)
        for name in ("stale_bound", "t_exec", "sinr_timeout", "hello_period", "time_sync_period", "reopen_after"):
            check_positive(getattr(self, name), name)
        cap = float(self.policy.options.get("stale_cap", 0.0))
        if cap and self.stale_bound > cap:
            raise ConfigError(
                "stale_bound", f"{self.stale_bound:g} s is above the policy's stale_cap {cap:g} s (its ceiling)"
            )
        if self.rate_hz is not None:
            check_range(self.rate_hz, "rate_hz", 1.0, 100.0, "Hz")
        for name in ("pos_noise", "vel_noise", "att_noise"):
            check_positive(getattr(self, name), name, allow_zero=True)
        if self.wind is not None:
            check_positive(self.wind.gust_std, "wind.gust_std", allow_zero=True)
            check_positive(self.wind.gust_tau, "wind.gust_tau")
            for v in self.wind.mean:
                check_range(v, "wind.mean", -50.0, 50.0, "m/s")
        check_range(self.physics_hz, "physics_hz", 1.0, 10_000.0, "Hz")  # the benches fly many UAVs coarsely
        check_range(self.edges, "edges", 1, MAX_EDGES)

    @property
    def fallback_target(self) -> str:
        """The onboard target: ``fallback``, or the policy's default for this mission."""
        return self.fallback or self.policy.default_fallback(self.mission, self.safety_filter)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = configs.to_json(self)
        return out

    @classmethod
    def from_json(cls, data: Any) -> AgentConfig:
        """From parsed JSON (a ConfigError names the field that is wrong)."""
        return configs.from_json(data, cls)

    def replace(self, **changes: Any) -> AgentConfig:
        return dataclasses.replace(self, **changes)


def resolve_policy(name: str, options: dict[str, Any] | None = None) -> PolicySpec:
    """A policy by name with options; a ConfigError naming ``policy`` if it cannot be used."""
    try:
        return PolicySpec(name, dict(options or {}))
    except PolicyError as exc:
        raise ConfigError("policy", str(exc).removeprefix("policy: ")) from None


def load_policy_file(path: str | Path) -> PolicySpec:
    """A policy file: TOML with ``name`` (the policy) and ``[parameters]`` (its options), as ``scenario tune``
    writes it. Errors name the file and the field."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError("policy_file", f"{p}: not a readable TOML policy file: {exc}") from None
    unknown = sorted(set(data) - {"name", "parameters", "about"})
    if unknown:
        raise ConfigError("policy_file", f"{p}: unknown field {unknown[0]!r} (a policy file has name, parameters)")
    name, params = data.get("name"), data.get("parameters", {})
    if not isinstance(name, str):
        raise ConfigError("policy_file", f"{p}: name: the policy's name, a string, is missing")
    if not isinstance(params, dict):
        raise ConfigError("policy_file", f"{p}: parameters: must be a table of the policy's options")
    try:
        return PolicySpec(name, params)
    except PolicyError as exc:
        raise ConfigError("policy_file", f"{p}: {exc}") from None


def policy_file_text(spec: PolicySpec, about: str = "") -> str:
    """A policy file for ``spec`` (every option, so the file says all it flies with)."""
    lines = [f"# {line}" for line in about.splitlines()] if about else []
    lines += [f"name = {json.dumps(spec.name)}", "", "[parameters]"]
    for key, value in spec.options.items():
        lines.append(f"{key} = {str(value).lower() if isinstance(value, bool) else repr(value)}")
    return "\n".join(lines) + "\n"


__all__ = [
    "FLAGS",
    "KPI_SPEEDS",
    "AgentConfig",
    "ConfigError",
    "flag_of",
    "load_policy_file",
    "policy_file_text",
    "resolve_policy",
]
