"""``uavedge edge serve`` and ``uavedge bench mpc|edge``.

Importing this module must not import CasADi (the UAV image has none): every command imports the edge
modules inside its body.
"""

from __future__ import annotations

import json
import sys

import typer

from uavedge.params import MPC_DT_S, MPC_HORIZON

app = typer.Typer(
    no_args_is_help=True,
    add_completion=False,
    help="The edge service: NMPC (Eq. 2) + delay-compensating estimator (Eq. 3-6) over UDP.",
)
bench_app = typer.Typer(
    no_args_is_help=True, add_completion=False, help="Benchmarks that print their figures (and JSON with --json)."
)

SOLVER_HELP = (
    "NMPC solver: 'rti' (real-time path: one Gauss-Newton SQP iteration per sample, QP by HPIPM) "
    "or 'ipopt' (reference: full NLP solve)."
)


def _fail(flag_msg: str) -> None:
    typer.echo(f"error: {flag_msg}", err=True)
    raise typer.Exit(2)


@app.command("serve")
def serve_command(
    bind: str = typer.Option("127.0.0.1:9000", "--bind", help="UDP HOST:PORT to listen on (port 0: ephemeral)."),
    key_file: str | None = typer.Option(None, "--key-file", help="Shared key file (or set UAVEDGE_KEY)."),
    solver: str = typer.Option("rti", "--solver", help=SOLVER_HELP),
    horizon: int = typer.Option(MPC_HORIZON, "--horizon", help="Prediction horizon N (steps of 50 ms)."),
    rate: float = typer.Option(
        1.0 / MPC_DT_S,
        "--rate",
        help="Control rate per session, Hz (a UAV's hello may ask for another, clamped to 1-100 Hz).",
    ),
    idle_timeout: float = typer.Option(10.0, "--idle-timeout", help="Close a session silent for this many s."),
    workers: int = typer.Option(0, "--workers", help="Solver threads (0: one per CPU)."),
    estimator: str = typer.Option(
        "model",
        "--estimator",
        help="Delay compensation (Eq. 4-6): 'model' "
        "(integrate Eq. 1 with the commands sent) or 'taylor' (the paper's Eq. 5-6).",
    ),
    lookahead: float = typer.Option(
        0.0,
        "--lookahead",
        help="Also predict this many seconds beyond the uplink "
        "delay (expected compute + downlink); 0 = the paper's Eq. 3-6.",
    ),
    no_plan: bool = typer.Option(False, "--no-plan", help="Do not send the planned input sequence."),
    log_level: str = typer.Option("WARNING", "--log-level", help="Logging level (stderr)."),
) -> None:
    """Serve NMPC commands to UAV agents over authenticated UDP until SIGTERM/SIGINT.

    Prints {"event": "ready", "bind": "HOST:PORT"} on stderr when listening, and one
    {"event": "stats", ...} line on exit.
    """
    from uavedge.keys import KeyError_, load_key
    from uavedge.netaddr import parse_hostport
    from uavedge.stats import setup_logging

    try:
        host, port = parse_hostport(bind, field="--bind")
    except ValueError as exc:
        _fail(str(exc))
    if solver not in ("rti", "ipopt"):
        _fail(f"--solver: unknown solver {solver!r}; choose rti or ipopt")
    if horizon < 2 or horizon > 200:
        _fail("--horizon: must be between 2 and 200")
    if not 1.0 <= rate <= 100.0:
        _fail("--rate: must be between 1 and 100 Hz")
    if idle_timeout <= 0:
        _fail("--idle-timeout: must be > 0")
    if workers < 0:
        _fail("--workers: must be >= 0")
    if estimator not in ("model", "taylor"):
        _fail(f"--estimator: unknown method {estimator!r}; choose model or taylor")
    if lookahead < 0 or lookahead > 1.0:
        _fail("--lookahead: must be between 0 and 1 s")
    try:
        key = load_key(key_file)
    except KeyError_ as exc:
        _fail(str(exc))
    setup_logging(log_level)

    import asyncio

    from edge_service.server import EdgeConfig, serve

    cfg = EdgeConfig(
        host=host,
        port=port,
        solver=solver,
        horizon=horizon,
        rate_hz=rate,
        idle_timeout_s=idle_timeout,
        workers=workers,
        estimator=estimator,
        lookahead_s=lookahead,
        send_plan=not no_plan,
    )

    def ready(bound) -> None:
        h, p = bound
        shown = f"[{h}]:{p}" if ":" in h else f"{h}:{p}"
        sys.stderr.write(
            json.dumps(
                {
                    "event": "ready",
                    "service": "edge",
                    "bind": shown,
                    "solver": solver,
                    "horizon": horizon,
                    "rate_hz": rate,
                }
            )
            + "\n"
        )
        sys.stderr.flush()

    try:
        import uvloop

        runner = uvloop.run
    except ImportError:  # pragma: no cover - uvloop is a dependency on Linux
        runner = asyncio.run
    server = None
    try:
        server = runner(serve(key, cfg, ready))
    except OSError as exc:
        _fail(f"--bind: cannot listen on {bind}: {exc.strerror or exc}")
    except KeyboardInterrupt:  # pragma: no cover - SIGINT is handled by the loop
        pass
    if server is not None:
        server.stats.emit(**server.stats_extra())


@bench_app.command("mpc")
def bench_mpc_command(
    horizon: int = typer.Option(MPC_HORIZON, "--horizon", help="Prediction horizon N."),
    seconds: float = typer.Option(30.0, "--seconds", help="Closed-loop circle duration (s of simulated time)."),
    solvers: str = typer.Option("rti,ipopt", "--solvers", help="Comma-separated solver names to compare."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object instead of a table."),
) -> None:
    """Solve times (median, p99, max) and circle tracking RMSE of each solver, same closed loop, same process."""
    if horizon < 2 or horizon > 200:
        _fail("--horizon: must be between 2 and 200")
    if seconds <= 6.0:
        _fail("--seconds: must be > 6 (the circle's lead-in)")
    names = [s.strip() for s in solvers.split(",") if s.strip()]
    for n in names:
        if n not in ("rti", "ipopt"):
            _fail(f"--solvers: unknown solver {n!r}; choose from rti, ipopt")
    from edge_service.bench import bench_mpc, format_mpc

    result = bench_mpc(names, horizon, seconds)
    typer.echo(json.dumps(result) if as_json else format_mpc(result))


@bench_app.command("edge")
def bench_edge_command(
    uavs: int = typer.Option(20, "--uavs", help="Number of simulated UAV clients."),
    seconds: float = typer.Option(10.0, "--seconds", help="Measurement duration per run (s)."),
    solver: str = typer.Option("rti", "--solver", help=SOLVER_HELP),
    horizon: int = typer.Option(MPC_HORIZON, "--horizon", help="Prediction horizon N."),
    find_max: bool = typer.Option(False, "--find-max", help="Search the largest M with < 1% missed deadlines."),
    max_uavs: int = typer.Option(64, "--max-uavs", help="Upper bound of the --find-max search."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object instead of a table."),
) -> None:
    """Drive M simulated UAVs at 20 Hz over loopback UDP against one `uavedge edge serve` subprocess."""
    if uavs < 1 or uavs > 500:
        _fail("--uavs: must be between 1 and 500")
    if seconds <= 0:
        _fail("--seconds: must be > 0")
    if solver not in ("rti", "ipopt"):
        _fail(f"--solver: unknown solver {solver!r}; choose rti or ipopt")
    from edge_service.bench import bench_edge, find_max_uavs, format_edge

    if find_max:
        result = find_max_uavs(seconds, solver, horizon, max_uavs)
    else:
        result = bench_edge(uavs, seconds, solver, horizon)
    typer.echo(json.dumps(result) if as_json else format_edge(result))
