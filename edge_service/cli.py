"""``uavedge edge serve``: the edge service.

Importing this module must not import CasADi (the UAV image has none): the command imports the NMPC lazily.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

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
    "NMPC solver: 'rti' (real-time path: one Gauss-Newton SQP iteration per sample as compiled C, QP by HPIPM; "
    "without a C compiler or cache it runs as 'rti-sx' and says so), 'rti-sx' (the same on CasADi's SX virtual "
    "machine and conic interface), 'rti-primal' (compiled, primal-only warm start) or 'ipopt' (reference: full NLP)."
)


@app.command("serve")
def serve_command(
    bind: str = typer.Option("127.0.0.1:9000", "--bind", help="UDP HOST:PORT to listen on (port 0: ephemeral)."),
    key_file: str | None = typer.Option(
        None, "--key-file", help="Key file: a shared key or a fleet secret (or set UAVEDGE_KEY)."
    ),
    solver: str = typer.Option("rti", "--solver", help=SOLVER_HELP),
    horizon: int = typer.Option(MPC_HORIZON, "--horizon", help="Prediction horizon N (steps of 50 ms)."),
    rate: float = typer.Option(
        1.0 / MPC_DT_S,
        "--rate",
        help="Control rate per session, Hz (a UAV's hello may ask for another, clamped to 1-100 Hz).",
    ),
    idle_timeout: float = typer.Option(10.0, "--idle-timeout", help="Close a session silent for this many s."),
    workers: int = typer.Option(
        0,
        "--workers",
        help="Edge processes on the one UDP port (SO_REUSEPORT: each UAV stays on one), under a supervisor that "
        "restarts a dead one; 0: one per CPU available; 1: a single process.",
    ),
    threads: int = typer.Option(
        0, "--threads", help="Solver threads per process (0: 2, one per shared NMPC build: without and with zones)."
    ),
    max_sessions: int = typer.Option(
        32,
        "--max-sessions",
        help="Sessions per process at most; a hello beyond that is refused (hello_rejected_cap) unless it can take "
        "the place of a session that never sent a state.",
    ),
    hello_rate: float = typer.Option(
        2.0, "--hello-rate", help="Hellos per second per source address (token bucket; a UAV sends at most 1/s)."
    ),
    hello_burst: int = typer.Option(5, "--hello-burst", help="The token bucket's size (hellos at once)."),
    allow: str | None = typer.Option(
        None, "--allow", help="File of the uav_ids allowed a session, one per line ('#' comments); default: any."
    ),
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

    Prints {"event": "ready", "bind": "HOST:PORT"} on stderr when listening, and one {"event": "stats", ...}
    line on exit (with --workers W: the sums over the W processes).

    --key-file takes a shared key or a fleet secret (`uavedge keygen --fleet`); with a fleet secret each UAV
    flies with its own key, derived for its uav_id (`uavedge keygen --uav ID --from FLEET`), which speaks for
    that uav_id only.
    """
    from uavedge.keys import KeyError_, load_keyring
    from uavedge.runtime import run
    from uavedge.stats import setup_logging

    host_port = flags.hostport_flag(bind, "--bind")
    assert host_port is not None
    host, port = host_port
    flags.choice(solver, "--solver", SOLVERS)
    flags.in_range(horizon, "--horizon", 2, 200)
    flags.in_range(rate, "--rate", 1.0, 100.0, "Hz")
    flags.positive(idle_timeout, "--idle-timeout")
    flags.in_range(workers, "--workers", 0, 256)
    flags.in_range(threads, "--threads", 0, 64)
    flags.in_range(max_sessions, "--max-sessions", 1, 100_000)
    flags.in_range(hello_rate, "--hello-rate", 0.01, 10_000.0, "Hz")
    flags.in_range(hello_burst, "--hello-burst", 1, 100_000)
    flags.choice(estimator, "--estimator", METHODS)
    flags.in_range(lookahead, "--lookahead", 0.0, 1.0, "s")
    try:
        keyring = load_keyring(key_file)
    except KeyError_ as exc:
        flags.fail("--key-file", str(exc))
    allowed = _allow_list(allow) if allow is not None else None
    setup_logging(log_level)

    from edge_service.server import EdgeConfig, serve
    from edge_service.supervisor import available_cpus, supervise

    cfg = EdgeConfig(
        host=host,
        port=port,
        solver=solver,
        horizon=horizon,
        rate_hz=rate,
        idle_timeout_s=idle_timeout,
        threads=threads,
        estimator=estimator,
        lookahead_s=lookahead,
        send_plan=not no_plan,
        max_sessions=max_sessions,
        hello_rate_hz=hello_rate,
        hello_burst=hello_burst,
        allow=allowed,
    )
    n_workers = workers or available_cpus()

    def ready(bound: tuple[str, int], pids: list[int]) -> None:
        h, p = bound
        shown = f"[{h}]:{p}" if ":" in h else f"{h}:{p}"
        event = {"event": "ready", "service": "edge", "bind": shown, "solver": solver, "horizon": horizon}
        event.update(rate_hz=rate, workers=n_workers, pids=pids, fleet_keys=keyring.fleet)
        sys.stderr.write(json.dumps(event) + "\n")
        sys.stderr.flush()

    try:
        if n_workers == 1:
            server = run(serve(keyring, cfg, lambda bound: ready(bound, [os.getpid()])))
            server.stats.emit(**server.stats_extra(), workers=1)
            return
        stats = run(supervise(cfg, n_workers, key_file, ready, log_level=log_level))
    except OSError as exc:
        flags.fail("--bind", f"cannot listen on {bind}: {exc.strerror or exc}")
    sys.stderr.write(json.dumps(stats) + "\n")
    sys.stderr.flush()
    if "error" in stats:
        raise typer.Exit(1)


@app.command("build-cache")
def build_cache_command(
    cache_dir: str | None = typer.Option(
        None, "--dir", help="The cache folder (default: $UAVEDGE_CACHE_DIR, else $XDG_CACHE_HOME/uavedge)."
    ),
    casadi_dir: str | None = typer.Option(
        None,
        "--casadi-dir",
        help="Where the edge that loads the cache finds casadi (its HPIPM libraries) at run time, if not where "
        "this one has it: an image's path, when its cache is built on the host.",
    ),
    horizon: list[int] = typer.Option([MPC_HORIZON], "--horizon", help="Horizons to build (repeat)."),
) -> None:
    """Compile the NMPC's RTI step ahead of time (for missions without and with keep-out zones) into the cache, so
    an edge without a C compiler (the edge image) loads it instead of falling back to the SX path. Prints one JSON
    line per entry."""
    for n in horizon:
        flags.in_range(n, "--horizon", 2, 200)
    from edge_service import codegen
    from edge_service.mpc import _Ocp
    from uavedge.params import CRAZYFLIE, DEFAULT_WEIGHTS

    folder = Path(cache_dir) if cache_dir else codegen.cache_dir()
    libdir = Path(casadi_dir) if casadi_dir else None
    for n in horizon:
        for zones in (0, 1):
            try:
                built = codegen.build_rti(_Ocp(n, MPC_DT_S, DEFAULT_WEIGHTS, CRAZYFLIE, zones), folder, libdir)
            except codegen.Unavailable as exc:
                flags.fail("--dir", f"cannot build the compiled step (N = {n}, zones = {zones}): {exc}")
            entry = {"horizon": n, "zones": zones, "path": str(built.path), "compiled": built.compiled}
            sys.stdout.write(json.dumps(entry) + "\n")


def _allow_list(path: str) -> frozenset[str]:
    """The uav_ids of an --allow file: one per line, blank lines and '#' comments ignored."""
    from uavedge.wire import MAX_UAV_ID_LEN

    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        flags.fail("--allow", f"cannot read {path}: {getattr(exc, 'strerror', None) or exc}")
    ids = set()
    for n, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        if len(line) > MAX_UAV_ID_LEN or any(c.isspace() for c in line):
            flags.fail("--allow", f"{path}:{n}: not a uav_id (1-{MAX_UAV_ID_LEN} characters, no spaces): {line!r}")
        ids.add(line)
    return frozenset(ids)
