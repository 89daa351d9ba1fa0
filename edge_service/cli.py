"""``uavedge edge serve``: the edge service.

Importing this module must not import CasADi (the UAV image has none): the command imports the NMPC lazily.
"""

from __future__ import annotations

import json
import sys

import typer

from edge_service.control import SOLVERS
from edge_service.estimator import METHODS
from uavedge import flags
from uavedge.params import MPC_DT_S, MPC_HORIZON

app = typer.Typer(
    no_args_is_help=True,
    add_completion=False,
    help="The edge service: NMPC (Eq. 2) + delay-compensating estimator (Eq. 3-6) over UDP.",
)

SOLVER_HELP = (
    "NMPC solver: 'rti' (real-time path: one Gauss-Newton SQP iteration per sample, QP by HPIPM) "
    "or 'ipopt' (reference: full NLP solve)."
)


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
        help="Delay compensation (Eq. 4-6): 'model' (integrate Eq. 1 with the commands sent) or 'taylor' "
        "(the paper's Eq. 5-6).",
    ),
    lookahead: float = typer.Option(
        0.0,
        "--lookahead",
        help="Also predict this many seconds beyond the uplink delay (expected compute + downlink); 0 = the "
        "paper's Eq. 3-6.",
    ),
    no_plan: bool = typer.Option(False, "--no-plan", help="Do not send the planned input sequence."),
    log_level: str = typer.Option("WARNING", "--log-level", help="Logging level (stderr)."),
) -> None:
    """Serve NMPC commands to UAV agents over authenticated UDP until SIGTERM/SIGINT.

    Prints {"event": "ready", "bind": "HOST:PORT"} on stderr when listening, and one
    {"event": "stats", ...} line on exit.
    """
    from uavedge.keys import KeyError_, load_key
    from uavedge.runtime import run
    from uavedge.stats import setup_logging

    host_port = flags.hostport_flag(bind, "--bind")
    assert host_port is not None
    host, port = host_port
    flags.choice(solver, "--solver", SOLVERS)
    flags.in_range(horizon, "--horizon", 2, 200)
    flags.in_range(rate, "--rate", 1.0, 100.0, "Hz")
    flags.positive(idle_timeout, "--idle-timeout")
    flags.positive(workers, "--workers", allow_zero=True)
    flags.choice(estimator, "--estimator", METHODS)
    flags.in_range(lookahead, "--lookahead", 0.0, 1.0, "s")
    try:
        key = load_key(key_file)
    except KeyError_ as exc:
        flags.fail("--key-file", str(exc))
    setup_logging(log_level)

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

    def ready(bound: tuple[str, int]) -> None:
        h, p = bound
        shown = f"[{h}]:{p}" if ":" in h else f"{h}:{p}"
        event = {"event": "ready", "service": "edge", "bind": shown, "solver": solver, "horizon": horizon}
        sys.stderr.write(json.dumps({**event, "rate_hz": rate}) + "\n")
        sys.stderr.flush()

    try:
        server = run(serve(key, cfg, ready))
    except OSError as exc:
        flags.fail("--bind", f"cannot listen on {bind}: {exc.strerror or exc}")
    server.stats.emit(**server.stats_extra())
