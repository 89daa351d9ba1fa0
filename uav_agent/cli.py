"""``uavedge uav fly``: the UAV agent service (simulated or real vehicle, onboard PID, KPI monitor, switch), and
``uavedge uav sim-autopilot``: the simulator behind a MAVLink endpoint, for ``uav fly --vehicle mavlink:...``."""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import sys
import time
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

from uav_agent.kpi import STALE_BOUND_S
from uav_agent.peers import MAX_EDGES, REBIND_AFTER_S
from uav_agent.sinr import SILENT_TIMEOUT_S
from uav_agent.switch import DEFAULT_POLICY, POLICIES, BridgeSwitch, option_defaults
from uav_agent.vehicles.sim import PLANTS, VICON_ATT_STD, VICON_POS_STD, VICON_VEL_STD
from uavedge import flags
from uavedge.configs import ConfigError
from uavedge.keys import KeyError_, load_key
from uavedge.mission_file import load_mission
from uavedge.missions import MISSIONS
from uavedge.params import MPC_DT_S
from uavedge.runtime import run
from uavedge.stats import setup_logging, write_event

_BRIDGE_STALE_CAP = option_defaults(BridgeSwitch)["stale_cap"]  # for --stale-bound's help

if TYPE_CHECKING:
    from uav_agent.agent import AgentCore
    from uav_agent.client import TelemetrySink
    from uav_agent.config import AgentConfig
    from uav_agent.switch import PolicySpec
    from uav_agent.vehicles.drivers import VehicleSpec
    from uav_agent.vehicles.sim import Wind
    from uavedge.params import VehicleParams

LOG_FORMATS = {"": "csv", ".csv": "csv", ".mcap": "mcap"}  # by suffix; '-' is CSV on stdout
MCAP_PROFILES = ("json", "ros2")  # --mcap-profile: JSON with JSON schemas (Foxglove's), or ROS 2 messages in CDR
LIVE_HOST = "127.0.0.1"  # --live PORT serves this host only; --live 0.0.0.0:PORT for a viewer elsewhere

app = typer.Typer(
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    help="The UAV agent: simulated vehicle, onboard PID, KPI monitor and the two-level switch.",
)


def _log_format(path: Path) -> str:
    """The telemetry format of a ``--log`` path (by its suffix); a usage error naming --log otherwise."""
    if str(path) == "-":
        return "csv"
    fmt = LOG_FORMATS.get(path.suffix.lower())
    if fmt is None:
        flags.fail(
            "--log", f"unknown format {path.suffix!r} of {str(path)!r}: use .csv or .mcap ('-' for CSV on stdout)"
        )
    if fmt == "mcap":
        import importlib.util

        if importlib.util.find_spec("mcap") is None:
            flags.fail("--log", f"{str(path)!r}: MCAP telemetry needs the mcap package: pip install 'uavedge[mcap]'")
    return fmt


def _mcap_profile(profile: str, logs: list[Path]) -> str:
    """``--mcap-profile``, checked against the ``--log`` files it applies to (every .mcap one)."""
    import importlib.util

    flags.choice(profile, "--mcap-profile", MCAP_PROFILES)
    if profile == "ros2":
        if not any(str(lp) != "-" and _log_format(lp) == "mcap" for lp in logs):
            flags.fail("--mcap-profile", "ros2 applies to an MCAP log: give --log FILE.mcap")
        if importlib.util.find_spec("mcap_ros2") is None:
            flags.fail("--mcap-profile", "ROS 2 messages need mcap-ros2-support: pip install 'uavedge[ros2]'")
    return profile


def live_flag(value: str | None, flag: str = "--live") -> tuple[str, int] | None:
    """``--live [HOST:]PORT`` (PORT alone: on 127.0.0.1), checked; the foxglove-sdk it needs must be installed."""
    if value is None:
        return None
    from uav_agent.live import missing

    text = value.strip()
    address = flags.hostport_flag(text if ":" in text else f"{LIVE_HOST}:{text}", flag)
    why = missing()
    if why is not None:
        flags.fail(flag, why)
    return address


def _signing_key(path: Path | None, flag: str) -> bytes | None:
    """A MAVLink 2 signing secret: a key file of 64 hex characters (``uavedge keygen PATH`` writes one)."""
    if path is None:
        return None
    from uav_agent.vehicles.mavlink import SIGNING_KEY_BYTES

    try:
        key = load_key(path)
    except KeyError_ as exc:
        flags.fail(flag, str(exc))
    if len(key) != SIGNING_KEY_BYTES:
        flags.fail(flag, f"a MAVLink 2 signing key has {SIGNING_KEY_BYTES} bytes (64 hex characters), got {len(key)}")
    return key


def _vehicle_spec(vehicle: str, autopilot: str, hover_thrust: float | None, signing_key: Path | None) -> VehicleSpec:
    """``--vehicle`` and the flags that go with it, checked; every complaint names its flag."""
    from uav_agent.vehicles.crazyflie import THRUST_MAX, THRUST_MIN
    from uav_agent.vehicles.drivers import AUTOPILOTS, missing_extra, parse_vehicle

    try:
        spec = parse_vehicle(vehicle)
    except ValueError as exc:
        flags.fail("--vehicle", str(exc))
    missing = missing_extra(spec.kind)
    if missing:
        flags.fail("--vehicle", missing)
    flags.choice(autopilot, "--autopilot", AUTOPILOTS)
    if autopilot != "auto" and spec.kind != "mavlink":
        flags.fail("--autopilot", "only with --vehicle mavlink:ENDPOINT")
    if signing_key is not None and spec.kind != "mavlink":
        flags.fail("--signing-key", "MAVLink 2 signing: only with --vehicle mavlink:ENDPOINT")
    if hover_thrust is not None:
        if spec.kind == "mavlink":
            flags.in_range(hover_thrust, "--hover-thrust", 0.01, 1.0, "(normalised thrust, as MPC_THR_HOVER)")
        elif spec.kind == "crazyflie":
            flags.in_range(hover_thrust, "--hover-thrust", THRUST_MIN, THRUST_MAX, "(cflib thrust)")
        else:
            flags.fail("--hover-thrust", "only with a real vehicle (--vehicle mavlink:... or crazyflie:...)")
    return dataclasses.replace(
        spec, autopilot=autopilot, hover_thrust=hover_thrust, signing_key=_signing_key(signing_key, "--signing-key")
    )


def _vec3(value: str, flag: str) -> tuple[float, float, float]:
    try:
        parts = tuple(float(v) for v in value.split(","))
    except ValueError:
        parts = ()
    if len(parts) != 3:
        raise typer.BadParameter(f"expected X,Y,Z in m/s, got {value!r}", param_hint=flag)
    return (parts[0], parts[1], parts[2])


def _plant_flags(
    plant: str, gust: float | None, plant_mismatch: float | None, wind: str | None
) -> tuple[Wind | None, VehicleParams | None]:
    """The simulated vehicle's flags (``--plant``, ``--gust``, ``--plant-mismatch``, ``--wind``), checked:
    the wind and the plant's parameters (None: exactly the model)."""
    from uav_agent.vehicles.sim import Wind, mismatched
    from uavedge.params import CRAZYFLIE

    flags.choice(plant, "--plant", PLANTS)
    gust_std = PLANTS[plant].gust_std if gust is None else flags.positive(gust, "--gust", allow_zero=True)
    mismatch = PLANTS[plant].mismatch if plant_mismatch is None else plant_mismatch
    flags.in_range(mismatch, "--plant-mismatch", 0.0, 1.0)
    wind_obj = None
    if wind is not None or gust_std > 0:
        wind_obj = Wind(mean=_vec3(wind, "--wind") if wind else (0.0, 0.0, 0.0), gust_std=gust_std)
    return wind_obj, (mismatched(CRAZYFLIE, mismatch) if mismatch else None)


# ``uav fly``'s flags that describe the agent (its config); the others place it (its shell). --start-at is when
# the mission starts, set by whoever launches the agent, so it may go beside --config.
CONFIG_PARAMS = frozenset(
    (
        "mission", "policy", "policy_file", "policy_opt", "fallback", "duration", "uav_id", "clock_offset", "seed",
        "sensor_rate", "control_rate", "latency", "kpi_speed", "stale_bound", "deadline", "dwell", "timeout",
        "rtt_threshold", "plan_deviation", "plan_margin", "sinr_timeout", "rate_hz", "wind", "plant", "gust",
        "plant_mismatch", "noise", "safety_filter",
    )
)  # fmt: skip
POLICY_FLAGS = {  # a policy option's own flag -> the option
    "deadline": "deadline",
    "dwell": "dwell",
    "timeout": "timeout",
    "rtt_threshold": "threshold",
    "plan_deviation": "plan_deviation",
    "plan_margin": "plan_margin",
}


def _option_value(text: str) -> float | bool:
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    try:
        return float(text)
    except ValueError:
        flags.fail("--policy-opt", f"expected NAME=VALUE with a number or true/false, got {text!r}")


def _policy(p: dict[str, Any], given: Collection[str]) -> PolicySpec:
    """``--policy`` / ``--policy-file``, with the options of ``--policy-opt NAME=VALUE`` and of the options' own
    flags (``--dwell`` ...): one :class:`~uav_agent.switch.PolicySpec`; an option the policy lacks is refused by
    the flag that gave it."""
    from uav_agent.config import load_policy_file
    from uav_agent.switch import PolicyError, PolicySpec, option_types

    base = None
    if p["policy_file"] is not None:
        try:
            base = load_policy_file(p["policy_file"])
        except ConfigError as exc:
            flags.fail("--policy-file", exc.message)
        if "policy" in given and p["policy"] != base.name:
            flags.fail("--policy", f"the policy file is {base.name!r}; give one of --policy and --policy-file")
    name = base.name if base is not None else p["policy"]
    flags.choice(name, "--policy", POLICIES)
    options: dict[str, Any] = dict(base.options) if base is not None else {}
    known = option_types(PolicySpec(name).kind)
    for param, option in POLICY_FLAGS.items():
        if p[param] is not None:
            flag = "--" + param.replace("_", "-")
            if option not in known:
                flags.fail(flag, f"{name} has no option {option!r} (its options: {', '.join(known) or 'none'})")
            options[option] = p[param]
    for item in p["policy_opt"] or ():
        key, sep, value = item.partition("=")
        if not sep or key.strip() not in known:
            flags.fail("--policy-opt", f"{item!r}: {name}'s options are {', '.join(known) or 'none'} (NAME=VALUE)")
        options[key.strip()] = _option_value(value)
    try:
        return PolicySpec(name, options)
    except PolicyError as exc:
        own = {o: "--" + f.replace("_", "-") for f, o in POLICY_FLAGS.items() if p[f] is not None}
        flags.fail(own.get(exc.option or "", "--policy-opt" if p["policy_opt"] else "--policy"), str(exc))


def agent_config(p: dict[str, Any], given: Collection[str] = ()) -> AgentConfig:
    """``uav fly``'s parameters ``p`` as the agent's config, checked once (each complaint names its flag). With
    ``--config FILE`` the config is the file's (JSON, as ``--print-config`` writes it) and a config flag beside it
    is refused rather than silently ignored; ``given``: the flags given on the command line."""
    from uav_agent.config import AgentConfig, flag_of

    if p["config"] is not None:
        clash = sorted(set(given) & CONFIG_PARAMS)
        if clash:
            flags.fail("--" + clash[0].replace("_", "-"), "goes in the --config file, not beside it")
        cfg = _read_config(p["config"])
        return cfg if p["start_at"] is None else cfg.replace(start_at=p["start_at"])
    try:
        mission = load_mission(p["mission"])
    except ValueError as exc:
        flags.fail("--mission", str(exc))
    wind, plant = _plant_flags(p["plant"], p["gust"], p["plant_mismatch"], p["wind"])
    noise = p["noise"]
    try:
        return AgentConfig(
            uav_id=p["uav_id"],
            mission=mission,
            policy=_policy(p, given),
            fallback=p["fallback"],
            duration=p["duration"],
            start_at=p["start_at"],
            clock_offset=p["clock_offset"],
            sensor_rate=p["sensor_rate"],
            control_rate=p["control_rate"],
            latency=p["latency"],
            kpi_speed=p["kpi_speed"],
            stale_bound=p["stale_bound"],
            sinr_enabled=p["kpi_port"] is not None,
            sinr_timeout=p["sinr_timeout"],
            rate_hz=p["rate_hz"],
            t_exec=1.0 / p["rate_hz"] if p["rate_hz"] else MPC_DT_S,
            wind=wind,
            pos_noise=VICON_POS_STD if noise else 0.0,
            vel_noise=VICON_VEL_STD if noise else 0.0,
            att_noise=VICON_ATT_STD if noise else 0.0,
            plant=plant,
            seed=p["seed"],
            edges=max(1, len(p["edge"] or ())),
            safety_filter=p["safety_filter"],
        )
    except ConfigError as exc:
        flags.fail(flag_of(exc.field), exc.message)


def _read_config(path: Path) -> AgentConfig:
    from uav_agent.config import AgentConfig

    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
        return AgentConfig.from_json(data)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        flags.fail("--config", f"{path}: not a readable JSON agent config: {exc}")
    except ConfigError as exc:
        flags.fail("--config", f"{path}: {exc}")


@dataclass
class Shell:
    """What places the agent, beside its config: the edges, the key, its sockets, its logs, the vehicle."""

    edges: list[tuple[str, int]]
    key: bytes
    bind: tuple[str, int] | None
    kpi_port: int | None
    logs: list[Path]
    vehicle: VehicleSpec
    rebind_after: float
    mcap_profile: str = "json"
    live: tuple[str, int] | None = None  # --live: where the live view listens


def fly_shell(p: dict[str, Any], cfg: AgentConfig) -> Shell:
    """``uav fly``'s placement flags, checked (each complaint names its flag)."""
    edges = [flags.hostport_flag(e, "--edge") for e in p["edge"]]
    if len(set(edges)) != len(edges):
        flags.fail("--edge", "the same edge given twice")
    if len(edges) > MAX_EDGES:
        flags.fail("--edge", f"at most {MAX_EDGES} edges, got {len(edges)}")
    if len(edges) != cfg.edges:
        flags.fail("--edge", f"the config flies {cfg.edges} edge(s), got {len(edges)} --edge")
    if p["kpi_port"] is not None:
        flags.in_range(p["kpi_port"], "--kpi-port", 0, 65535)
    elif cfg.sinr_enabled:
        flags.fail("--kpi-port", "the config listens to a modem SINR feed: give its port")
    logs = list(p["log_files"] or [])
    for path in logs:
        _log_format(path)
    if sum(str(lp) == "-" for lp in logs) > 1:
        flags.fail("--log", "'-' (stdout) given more than once")
    if cfg.start_at is not None and cfg.start_at - time.time() > 3600.0:
        flags.fail("--start-at", "more than an hour in the future")
    try:
        key = load_key(p["key_file"])
    except KeyError_ as exc:
        flags.fail("--key-file", str(exc))
    return Shell(
        edges=[a for a in edges if a is not None],
        key=key,
        bind=flags.hostport_flag(p["bind"], "--bind"),
        kpi_port=p["kpi_port"],
        logs=logs,
        vehicle=_vehicle_spec(p["vehicle"], p["autopilot"], p["hover_thrust"], p["signing_key"]),
        rebind_after=flags.positive(p["rebind_after"], "--rebind-after", allow_zero=True),
        mcap_profile=_mcap_profile(p["mcap_profile"], logs),
        live=live_flag(p["live"]),
    )


def given_flags(ctx: typer.Context) -> set[str]:
    """The parameters given on the command line (or in the environment), not left at their defaults."""
    given = {"COMMANDLINE", "ENVIRONMENT"}
    return {name for name in ctx.params if getattr(ctx.get_parameter_source(name), "name", None) in given}


@functools.cache
def fly_command_object() -> Any:
    """``fly``'s click command, built once (typer builds the whole group's tree on each call: ~9 ms)."""
    command = typer.main.get_command(app)
    return getattr(command, "commands", {}).get("fly", command)  # a one-command app is that command


def config_from_argv(argv: Sequence[str]) -> tuple[AgentConfig, set[str]]:
    """``uav fly`` ARGV as the agent's config, exactly as ``uav fly`` builds it (a scenario's agent flags), and the
    flags given; a typer.TyperException (a usage error naming the flag) if they cannot be used."""
    with fly_command_object().make_context("fly", list(argv)) as ctx:
        given = given_flags(ctx)
        return agent_config(ctx.params, given), given


@app.command("fly")
def fly(
    ctx: typer.Context,
    edge: list[str] = typer.Option(
        ...,
        "--edge",
        help="The edge (or the netem relay in front of it) as HOST:PORT. Repeat for redundant edges: each state "
        "goes to each, the freshest valid command of any is applied, onboard only when no edge is good.",
    ),
    rebind_after: float = typer.Option(
        REBIND_AFTER_S,
        "--rebind-after",
        help="After this many seconds without a datagram from an edge, move that edge's socket to a fresh "
        "source port (a stale conntrack entry can black-hole a UDP flow to a Kubernetes Service after a pod "
        "restart); 0: never.",
    ),
    key_file: Path | None = typer.Option(
        None, "--key-file", help="Shared datagram key (else $UAVEDGE_KEY); make one with `uavedge keygen PATH`."
    ),
    bind: str | None = typer.Option(
        None, "--bind", help="Local HOST:PORT of the agent's socket (default: any address, a free port)."
    ),
    kpi_port: int | None = typer.Option(
        None,
        "--kpi-port",
        help="Listen for modem SINR feed datagrams on 127.0.0.1:PORT. "
        "Without it the SINR is unknown and the SINR switch stays "
        "closed; with it, a feed silent for --sinr-timeout is bad signal.",
    ),
    mission: str = typer.Option(
        "circle",
        "--mission",
        help=f"Mission: {', '.join(MISSIONS)}, or the path of a .json/.toml mission spec (kind, its fields, and "
        "optional keep-out zones: [{center: [x, y], radius: r}]).",
    ),
    policy: str = typer.Option(
        DEFAULT_POLICY,
        "--policy",
        help="Switch policy: plan (default: judges gaps by their effect on the edge's plan), resilient (the paper's "
        "switch with a dead-link deadline), paper, timeout, rtt, edge-only, onboard-only.",
    ),
    fallback: str | None = typer.Option(
        None,
        "--fallback",
        help="Onboard target: continue (fly the mission with the PID), home "
        "(p_home, as the paper's Fig. 4) or hold. Default: hold for a mission with keep-out zones (the PID knows "
        "nothing of them), home for --policy paper, continue otherwise.",
    ),
    duration: float = typer.Option(60.0, "--duration", help="Mission seconds to fly, then stop."),
    log_files: list[Path] | None = typer.Option(
        None,
        "--log",
        help="Telemetry, one row per control tick: FILE.csv (CSV), FILE.mcap (MCAP, Foxglove-ready channels) or "
        "'-' (CSV on stdout). May be given more than once; the suffix picks the format.",
    ),
    mcap_profile: str = typer.Option(
        "json",
        "--mcap-profile",
        help="The messages of every .mcap --log: json (JSON with JSON schemas, Foxglove's; default) or ros2 (ROS 2 "
        "messages in CDR with their definitions: geometry_msgs PoseStamped and TwistStamped, nav_msgs Path for the "
        "plan, uavedge_msgs for mode and KPIs; for ros2 bag and rosbags).",
    ),
    live: str | None = typer.Option(
        None,
        "--live",
        help="Serve the flight live over Foxglove's WebSocket protocol on [HOST:]PORT (PORT alone: 127.0.0.1; "
        "0.0.0.0:PORT for a viewer elsewhere): the log's channels and a 3D scene. In Foxglove: Open connection -> "
        "Foxglove WebSocket -> ws://HOST:PORT. Needs pip install 'uavedge[live]'. Off by default.",
    ),
    vehicle: str = typer.Option(
        "sim",
        "--vehicle",
        help="What flies: sim (the simulator, default), mavlink:ENDPOINT (a PX4 or ArduPilot autopilot, e.g. "
        "mavlink:udpin:0.0.0.0:14540) or crazyflie:URI (e.g. crazyflie:radio://0/80/2M/E7E7E7E7E7). With a real "
        "vehicle the simulator flags (--plant, --wind, --gust, --noise) do not apply. See docs/vehicles.md.",
    ),
    autopilot: str = typer.Option(
        "auto",
        "--autopilot",
        help="mavlink: whose conventions, px4 (offboard) or ardupilot (guided); auto: from the autopilot's HEARTBEAT.",
    ),
    hover_thrust: float | None = typer.Option(
        None,
        "--hover-thrust",
        help="The vehicle's hover command, through which thrust maps linearly: mavlink a normalised thrust "
        "(default: the autopilot's MPC_THR_HOVER / MOT_THST_HOVER, read over MAVLink); crazyflie a cflib thrust "
        "in 10001-60000 (default 36000, the firmware's hover base thrust).",
    ),
    signing_key: Path | None = typer.Option(
        None,
        "--signing-key",
        help="mavlink: sign every message with this MAVLink 2 secret and accept only signed ones (a key file of "
        "64 hex characters; `uavedge keygen PATH` writes one).",
    ),
    uav_id: str = typer.Option("uav1", "--uav-id", help="This UAV's id (1-64 bytes of UTF-8)."),
    start_at: float | None = typer.Option(
        None,
        "--start-at",
        help="Unix time of mission t = 0 (hover at the start point until then); default: when the agent starts.",
    ),
    clock_offset: float = typer.Option(
        0.0, "--clock-offset", help="Skew the agent's own clock by S seconds (KPIs must survive it)."
    ),
    seed: int | None = typer.Option(None, "--seed", help="Seed of the sensor noise and wind."),
    sensor_rate: float = typer.Option(50.0, "--sensor-rate", help="Odometry rate and state stream rate, Hz."),
    control_rate: float = typer.Option(50.0, "--control-rate", help="Control tick rate (PID, switch, log), Hz."),
    latency: str = typer.Option(
        "loop",
        "--latency",
        help="Latency in e_d: loop (default; t'_i - t_capture + t_exec k, sees uplink "
        "congestion without clock sync) or downlink (Eq. 9 with the time-sync "
        "offset).",
    ),
    kpi_speed: str = typer.Option(
        "max", "--kpi-speed", help="v in Eq. 8-9: measured, reference (mission speed) or max (default)."
    ),
    stale_bound: float | None = typer.Option(
        None,
        "--stale-bound",
        help="Commands whose state is older than this (s) are never applied (default: the policy's, "
        f"{STALE_BOUND_S:g} s; bridge's {BridgeSwitch.stale_bound:g} s, for a cellular link's round trip, which "
        f"then follows the link's loop age up to its stale_cap option, {_BRIDGE_STALE_CAP:g} s).",
    ),
    deadline: float | None = typer.Option(
        None,
        "--deadline",
        help="resilient: onboard after this long (s) without a fresh command (default 3 command periods = 0.15 s).",
    ),
    dwell: float | None = typer.Option(
        None,
        "--dwell",
        help="resilient, plan: KPIs must stay good this long (s) before returning to the edge (default 1).",
    ),
    timeout: float | None = typer.Option(None, "--timeout", help="timeout policy: COM_OF_LOSS_T (s, default 1)."),
    rtt_threshold: float | None = typer.Option(
        None, "--rtt-threshold", help="rtt policy: latency threshold (s, default 0.25)."
    ),
    plan_deviation: float | None = typer.Option(
        None,
        "--plan-deviation",
        help="plan policy: go onboard when the flight leaves the edge's plan by more than this (m, default 0.05).",
    ),
    plan_margin: float | None = typer.Option(
        None,
        "--plan-margin",
        help="plan policy: go onboard when less than this much of the plan's horizon is left (s, default 0.5).",
    ),
    sinr_timeout: float = typer.Option(
        SILENT_TIMEOUT_S, "--sinr-timeout", help="A KPI feed without a SINR value for this long (s) is bad signal."
    ),
    rate_hz: float | None = typer.Option(None, "--rate", help="Command rate to ask the edge for (Hz)."),
    wind: str | None = typer.Option(None, "--wind", help="Steady wind X,Y,Z in m/s (default: none)."),
    plant: str = typer.Option(
        "ideal",
        "--plant",
        help="The simulated vehicle: " + "; ".join(f"'{k}': {v.about}" for k, v in PLANTS.items()) + ". "
        "--plant-mismatch and --gust override its values.",
    ),
    gust: float | None = typer.Option(None, "--gust", help="Wind gust standard deviation, m/s (default: the plant's)."),
    plant_mismatch: float | None = typer.Option(
        None,
        "--plant-mismatch",
        help="Make the simulated vehicle differ from the model: attitude time "
        "constants x(1+F), drag x(1+2F); 0 = exactly the model (default: the plant's).",
    ),
    noise: bool = typer.Option(True, "--noise/--no-noise", help="Vicon-like odometry noise (2 mm, 5 mm/s)."),
    safety_filter: bool = typer.Option(
        True,
        "--safety-filter/--no-safety-filter",
        help="Keep the onboard PID out of the mission's keep-out zones with a control barrier function on its "
        "commanded acceleration (no effect without zones).",
    ),
    policy_file: Path | None = typer.Option(
        None,
        "--policy-file",
        help="A policy file (TOML: name and [parameters], as `scenario tune` writes it) instead of --policy.",
    ),
    policy_opt: list[str] | None = typer.Option(
        None,
        "--policy-opt",
        help="A policy option NAME=VALUE (repeatable), e.g. --policy-opt dwell=2; unknown options are refused.",
    ),
    config: Path | None = typer.Option(
        None,
        "--config",
        help="The agent's whole config as JSON (what --print-config writes; what `scenario run` hands its agent): "
        "the config flags then stay unset; the placement flags (--edge, --key-file, --log, ...) still apply.",
    ),
    print_config: bool = typer.Option(
        False, "--print-config", help="Print the agent's config as one JSON line and exit without flying."
    ),
    log_level: str = typer.Option("WARNING", "--log-level", help="Logging level (stderr)."),
) -> None:
    """Fly a mission: stream state to the edge, apply its commands, switch to the onboard PID when the KPIs
    say so. Emits a ready JSON line on start and the stats JSON line on exit (stderr). The flags become one
    config (``--print-config`` shows it, ``--config`` takes it back) and a placement; then the agent flies."""
    setup_logging(log_level)
    cfg = agent_config(ctx.params, given_flags(ctx))
    if print_config:
        typer.echo(json.dumps(cfg.to_json(), sort_keys=True))
        raise typer.Exit(0)
    raise typer.Exit(_run(cfg, fly_shell(ctx.params, cfg)))


def _open_logs(stack: contextlib.ExitStack, paths: list[Path], profile: str = "json") -> list[TelemetrySink]:
    """One sink per ``--log`` (opened now, closed, and an MCAP file finished, when ``stack`` closes); an MCAP file
    in ``profile`` (``--mcap-profile``)."""
    from uav_agent.telemetry import CsvLog

    sinks: list[TelemetrySink] = []
    for path in paths:
        if str(path) == "-":
            sinks.append(CsvLog(sys.stdout))
        elif _log_format(path) == "mcap":
            from uav_agent.mcap_log import McapLog
            from uav_agent.ros2_log import Ros2McapLog

            stream = stack.enter_context(open(path, "wb"))  # noqa: SIM115 - closed by the stack
            mcap = Ros2McapLog(stream) if profile == "ros2" else McapLog(stream)
            stack.callback(mcap.close)
            sinks.append(mcap)
        else:
            sinks.append(CsvLog(stack.enter_context(open(path, "w", newline=""))))  # noqa: SIM115
    return sinks


def _open_live(stack: contextlib.ExitStack, cfg: AgentConfig, address: tuple[str, int]) -> TelemetrySink:
    """The live view on ``address`` (``--live``), serving now, stopped when ``stack`` closes; announced as a
    ``{"event": "live", "url": "ws://HOST:PORT"}`` line (the port it got, for ``--live 0``)."""
    from uav_agent.live import LiveView

    view = LiveView(*address, zones=cfg.mission.zones, name=f"uavedge {cfg.uav_id}")
    stack.callback(view.close)
    write_event({"event": "live", "service": "uav", "url": view.url, "port": view.port})
    return view


def _watch_plans(sinks: Sequence[TelemetrySink]) -> Callable[[AgentCore], None]:
    """Once the core exists: the sinks that draw the edge's plan (``watch``) see its newest one."""

    def on_core(core: AgentCore) -> None:
        for sink in sinks:
            watch = getattr(sink, "watch", None)
            if watch is not None:
                watch(lambda: core.plans.plan)

    return on_core


def _run(cfg: AgentConfig, shell: Shell) -> int:
    from uav_agent.client import run_agent
    from uav_agent.vehicles.drivers import VehicleError

    def ready(info: dict[str, Any]) -> None:
        write_event(info)

    with contextlib.ExitStack() as stack:
        try:
            sinks = _open_logs(stack, shell.logs, shell.mcap_profile)
        except OSError as exc:
            typer.echo(f"error: --log: cannot open: {exc}", err=True)
            return 1
        if shell.live is not None:
            try:
                sinks.append(_open_live(stack, cfg, shell.live))
            except RuntimeError as exc:  # the SDK's "cannot listen"
                typer.echo(f"error: --live {shell.live[0]}:{shell.live[1]}: cannot serve: {exc}", err=True)
                return 1
        try:
            result = run(
                run_agent(
                    cfg,
                    shell.key,
                    shell.edges,
                    bind=shell.bind,
                    kpi_port=shell.kpi_port,
                    logs=sinks,
                    ready=ready,
                    vehicle=shell.vehicle,
                    rebind_after=shell.rebind_after,
                    on_event=ready,
                    on_core=_watch_plans(sinks),
                )
            )
        except VehicleError as exc:
            typer.echo(f"error: {exc}", err=True)
            return 1
        except OSError as exc:
            typer.echo(f"error: cannot open socket: {exc}", err=True)
            return 1
    core = result.core
    extra: dict[str, Any] = {"vehicle": result.vehicle, "setpoints_tx": result.setpoints_tx}
    if result.vehicle_stats:
        extra["vehicle_stats"] = result.vehicle_stats
    if core.refused is not None:
        extra["refused"] = core.refused
    core.stats.emit(
        policy=cfg.policy.name,
        uav_id=cfg.uav_id,
        epoch=core.sealer.epoch,
        rows=result.rows,
        rmse_m=result.rmse_m,
        max_error_m=result.max_error_m,
        signal=result.stopped_by_signal,
        mode=core.mode,
        edges=core.summary()["edges"],
        **extra,
    )
    if core.refused is not None:  # stopped before it flew: a configuration the edge cannot serve
        typer.echo(f"error: refused to fly: {core.refused}", err=True)
        return 1
    return 0


@app.command("sim-autopilot")
def sim_autopilot(
    mavlink: str = typer.Option(
        ...,
        "--mavlink",
        help="The MAVLink endpoint: udpout:HOST:PORT (send to an agent listening with "
        "--vehicle mavlink:udpin:HOST:PORT) or udpin:HOST:PORT (listen; answer whoever speaks).",
    ),
    rate: float = typer.Option(50.0, "--rate", help="Odometry rate (the sensor rate), Hz."),
    signing_key: Path | None = typer.Option(
        None,
        "--signing-key",
        help="Sign every message with this MAVLink 2 secret and drop unsigned or badly signed ones "
        "(64 hex characters; `uavedge keygen PATH`).",
    ),
    seed: int | None = typer.Option(None, "--seed", help="Seed of the sensor noise and wind (as `uav fly --seed`)."),
    mission: str = typer.Option("circle", "--mission", help="Start hovering at this mission's start point."),
    start_at: float | None = typer.Option(
        None,
        "--start-at",
        help="Unix time of mission t = 0 (give the agent's): gusts and sensor noise are functions of the seed and "
        "the mission time, so the same --seed and --start-at give the simulator flight's (default: now).",
    ),
    autopilot: str = typer.Option(
        "px4", "--autopilot", help="Act as px4 (offboard, MPC_THR_HOVER) or ardupilot (guided, MOT_THST_HOVER)."
    ),
    hover_thrust: float | None = typer.Option(
        None, "--hover-thrust", help="The hover parameter it reports and applies (default 0.5 PX4, 0.35 ArduPilot)."
    ),
    odometry: str | None = typer.Option(
        None,
        "--odometry",
        help="odometry (ODOMETRY, velocity in the body frame; PX4's default here) or local-position "
        "(LOCAL_POSITION_NED + ATTITUDE; ArduPilot's default here).",
    ),
    offboard_timeout: float = typer.Option(
        1.0,
        "--offboard-timeout",
        help="Hold position after this long without a setpoint (s), as PX4's COM_OF_LOSS_T (default 1).",
    ),
    latency_ms: float = typer.Option(
        0.0,
        "--latency-ms",
        help="Send each odometry this long after it was measured, stamped with the measurement's time, as a real "
        "autopilot's estimator output lags (ms, default 0). The agent's loop age includes it once TIMESYNC converges.",
    ),
    wind: str | None = typer.Option(None, "--wind", help="Steady wind X,Y,Z in m/s (default: none)."),
    plant: str = typer.Option(
        "ideal",
        "--plant",
        help="The simulated vehicle: " + "; ".join(f"'{k}': {v.about}" for k, v in PLANTS.items()) + ".",
    ),
    gust: float | None = typer.Option(None, "--gust", help="Wind gust standard deviation, m/s (default: the plant's)."),
    plant_mismatch: float | None = typer.Option(
        None, "--plant-mismatch", help="Attitude time constants x(1+F), drag x(1+2F) (default: the plant's)."
    ),
    noise: bool = typer.Option(True, "--noise/--no-noise", help="Vicon-like odometry noise (2 mm, 5 mm/s)."),
    log_level: str = typer.Option("WARNING", "--log-level", help="Logging level (stderr)."),
) -> None:
    """Our simulated vehicle behind a MAVLink endpoint, as a PX4 or ArduPilot autopilot: HEARTBEAT at 1 Hz,
    odometry in NED at --rate, SET_ATTITUDE_TARGET applied, parameters answered. Runs until SIGTERM/SIGINT;
    a ready JSON line on start, the stats JSON line (setpoints_rx, ...) on exit (stderr)."""
    from uav_agent.config import AgentConfig
    from uav_agent.vehicles.drivers import missing_extra
    from uav_agent.vehicles.mavlink import parse_endpoint
    from uav_agent.vehicles.sim_autopilot import MAX_LATENCY_S, ODOMETRY_FORMS, build, run_sim_autopilot

    setup_logging(log_level)
    missing = missing_extra("mavlink")
    if missing:
        flags.fail("--mavlink", missing.replace("--vehicle mavlink:...", "sim-autopilot"))
    try:
        endpoint = parse_endpoint(mavlink)
    except ValueError as exc:
        flags.fail("--mavlink", str(exc))
    flags.in_range(rate, "--rate", 1, 1000, "Hz")
    try:
        mission_obj = load_mission(mission)
    except ValueError as exc:
        flags.fail("--mission", str(exc))
    flags.choice(autopilot, "--autopilot", ("px4", "ardupilot"))
    if hover_thrust is not None:
        flags.in_range(hover_thrust, "--hover-thrust", 0.01, 1.0, "(normalised thrust)")
    if odometry is not None:
        flags.choice(odometry, "--odometry", ODOMETRY_FORMS)
    flags.positive(offboard_timeout, "--offboard-timeout")
    flags.in_range(latency_ms, "--latency-ms", 0.0, MAX_LATENCY_S * 1e3, "ms")
    if start_at is not None and start_at - time.time() > 3600:
        flags.fail("--start-at", "more than an hour in the future")
    wind_obj, plant_params = _plant_flags(plant, gust, plant_mismatch, wind)
    key = _signing_key(signing_key, "--signing-key")
    cfg = AgentConfig(
        mission=mission_obj,
        sensor_rate=rate,
        wind=wind_obj,
        pos_noise=VICON_POS_STD if noise else 0.0,
        vel_noise=VICON_VEL_STD if noise else 0.0,
        att_noise=VICON_ATT_STD if noise else 0.0,
        plant=plant_params,
        seed=seed,
        start_at=start_at,
    )
    core = build(
        time.time(),
        cfg=cfg,
        kind=autopilot,
        hover_thrust=hover_thrust,
        odometry=odometry,
        signing_key=key,
        offboard_timeout=offboard_timeout,
        latency=latency_ms / 1e3,
    )

    def ready(info: dict[str, Any]) -> None:
        write_event(info)

    try:
        stats = run(run_sim_autopilot(core, endpoint, ready=ready))
    except OSError as exc:
        typer.echo(f"error: --mavlink {endpoint}: cannot open socket: {exc}", err=True)
        raise typer.Exit(1) from None
    write_event(stats)
