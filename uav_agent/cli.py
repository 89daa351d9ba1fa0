"""``uavedge uav fly``: the UAV agent service (simulated vehicle, onboard PID, KPI monitor, switch)."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

from uav_agent.kpi import STALE_BOUND_S
from uav_agent.sim import PLANTS, VICON_ATT_STD, VICON_POS_STD, VICON_VEL_STD
from uav_agent.sinr import SILENT_TIMEOUT_S
from uavedge import flags
from uavedge.keys import KeyError_, load_key
from uavedge.missions import MISSIONS, by_name
from uavedge.runtime import run
from uavedge.stats import setup_logging

if TYPE_CHECKING:
    from uav_agent.agent import AgentConfig

app = typer.Typer(
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    help="The UAV agent: simulated vehicle, onboard PID, KPI monitor and the two-level switch.",
)


def _vec3(value: str, flag: str) -> tuple[float, float, float]:
    try:
        parts = tuple(float(v) for v in value.split(","))
    except ValueError:
        parts = ()
    if len(parts) != 3:
        raise typer.BadParameter(f"expected X,Y,Z in m/s, got {value!r}", param_hint=flag)
    return parts  # type: ignore[return-value]


@app.command("fly")
def fly(
    edge: str = typer.Option(..., "--edge", help="The edge (or the netem relay in front of it) as HOST:PORT."),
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
    mission: str = typer.Option("circle", "--mission", help=f"Mission: {', '.join(MISSIONS)}."),
    policy: str = typer.Option(
        "resilient",
        "--policy",
        help="Switch policy: resilient (default), paper, timeout, rtt, edge-only, onboard-only.",
    ),
    fallback: str | None = typer.Option(
        None,
        "--fallback",
        help="Onboard target: continue (fly the mission with the PID), home "
        "(p_home, as the paper's Fig. 4) or hold. Default: home for "
        "--policy paper, continue otherwise.",
    ),
    duration: float = typer.Option(60.0, "--duration", help="Mission seconds to fly, then stop."),
    log_file: Path | None = typer.Option(
        None, "--log", help="Telemetry CSV, one row per control tick ('-' for stdout)."
    ),
    uav_id: str = typer.Option("uav1", "--uav-id", help="This UAV's id (1-64 characters)."),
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
    stale_bound: float = typer.Option(
        STALE_BOUND_S, "--stale-bound", help="Commands whose state is older than this (s) are never applied."
    ),
    deadline: float | None = typer.Option(
        None,
        "--deadline",
        help="resilient: onboard after this long (s) without a fresh command (default 3 command periods = 0.15 s).",
    ),
    dwell: float | None = typer.Option(
        None, "--dwell", help="resilient: KPIs must stay good this long (s) before returning to the edge (default 1)."
    ),
    timeout: float | None = typer.Option(None, "--timeout", help="timeout policy: COM_OF_LOSS_T (s, default 1)."),
    rtt_threshold: float | None = typer.Option(
        None, "--rtt-threshold", help="rtt policy: latency threshold (s, default 0.25)."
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
    log_level: str = typer.Option("WARNING", "--log-level", help="Logging level (stderr)."),
) -> None:
    """Fly a mission: stream state to the edge, apply its commands, switch to the onboard PID when the KPIs
    say so. Emits a ready JSON line on start and the stats JSON line on exit (stderr)."""
    from uav_agent.agent import KPI_SPEEDS, AgentConfig
    from uav_agent.kpi import LATENCIES
    from uav_agent.planner import TARGETS
    from uav_agent.sim import Wind, mismatched
    from uav_agent.switch import POLICIES
    from uavedge.params import CRAZYFLIE

    setup_logging(log_level)
    edge_addr = flags.hostport_flag(edge, "--edge")
    assert edge_addr is not None
    bind_addr = flags.hostport_flag(bind, "--bind")
    if kpi_port is not None:
        flags.in_range(kpi_port, "--kpi-port", 0, 65535)
    try:
        mission_obj = by_name(mission)
    except ValueError as exc:
        flags.fail("--mission", str(exc))
    flags.choice(policy, "--policy", POLICIES)
    if fallback is not None:
        flags.choice(fallback, "--fallback", TARGETS)
    flags.choice(latency, "--latency", LATENCIES)
    flags.choice(kpi_speed, "--kpi-speed", KPI_SPEEDS)
    if not 0 < len(uav_id) <= 64:
        flags.fail("--uav-id", "must be 1 to 64 characters")
    flags.positive(duration, "--duration")
    flags.positive(stale_bound, "--stale-bound")
    flags.positive(sinr_timeout, "--sinr-timeout")
    flags.choice(plant, "--plant", PLANTS)
    gust = PLANTS[plant].gust_std if gust is None else flags.positive(gust, "--gust", allow_zero=True)
    mismatch = PLANTS[plant].mismatch if plant_mismatch is None else plant_mismatch
    flags.in_range(mismatch, "--plant-mismatch", 0.0, 1.0)
    for name, val in (
        ("--deadline", deadline),
        ("--timeout", timeout),
        ("--rtt-threshold", rtt_threshold),
        ("--rate", rate_hz),
    ):
        if val is not None:
            flags.positive(val, name)
    if dwell is not None:
        flags.positive(dwell, "--dwell", allow_zero=True)
    flags.in_range(sensor_rate, "--sensor-rate", 1, 1000, "Hz")
    flags.in_range(control_rate, "--control-rate", 1, 1000, "Hz")
    wind_obj = None
    if wind is not None or gust > 0:
        wind_obj = Wind(mean=_vec3(wind, "--wind") if wind else (0.0, 0.0, 0.0), gust_std=gust)
    try:
        key = load_key(key_file)
    except KeyError_ as exc:
        flags.fail("--key-file", str(exc))
    if start_at is not None and start_at - time.time() > 3600:
        flags.fail("--start-at", "more than an hour in the future")
    opts = {"deadline": deadline, "dwell": dwell, "timeout": timeout, "threshold": rtt_threshold}
    cfg = AgentConfig(
        uav_id=uav_id,
        mission=mission_obj,
        policy=policy,
        policy_opts=opts,
        fallback=fallback,
        duration=duration,
        start_at=start_at,
        clock_offset=clock_offset,
        sensor_rate=sensor_rate,
        control_rate=control_rate,
        latency=latency,
        kpi_speed=kpi_speed,
        stale_bound=stale_bound,
        sinr_enabled=kpi_port is not None,
        sinr_timeout=sinr_timeout,
        rate_hz=rate_hz,
        wind=wind_obj,
        pos_noise=VICON_POS_STD if noise else 0.0,
        vel_noise=VICON_VEL_STD if noise else 0.0,
        att_noise=VICON_ATT_STD if noise else 0.0,
        plant=mismatched(CRAZYFLIE, mismatch) if mismatch else None,
        seed=seed,
    )
    if rate_hz:
        cfg.t_exec = 1.0 / rate_hz
    raise typer.Exit(_run(cfg, key, edge_addr, bind_addr, kpi_port, log_file))


def _run(
    cfg: AgentConfig,
    key: bytes,
    edge_addr: tuple[str, int],
    bind_addr: tuple[str, int] | None,
    kpi_port: int | None,
    log_file: Path | None,
) -> int:
    from uav_agent.client import run_agent

    def ready(info: dict[str, Any]) -> None:
        sys.stderr.write(json.dumps(info) + "\n")
        sys.stderr.flush()

    stream = None
    try:
        if log_file is not None:
            stream = sys.stdout if str(log_file) == "-" else open(log_file, "w", newline="")  # noqa: SIM115 - closed below
        try:
            result = run(
                run_agent(cfg, key, edge_addr, bind=bind_addr, kpi_port=kpi_port, log_stream=stream, ready=ready)
            )
        except OSError as exc:
            typer.echo(f"error: cannot open socket: {exc}", err=True)
            return 1
    finally:
        if stream is not None and stream is not sys.stdout:
            stream.close()
    core = result.core
    core.stats.emit(
        policy=cfg.policy,
        uav_id=cfg.uav_id,
        epoch=core.sealer.epoch,
        rows=result.rows,
        rmse_m=result.rmse_m,
        max_error_m=result.max_error_m,
        signal=result.stopped_by_signal,
        mode=core.mode,
    )
    return 0
