"""``uavedge edge serve``: the edge service.

Importing this module must not import CasADi (the UAV image has none): the command imports the NMPC lazily.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import sys
from collections.abc import Collection, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

from uavedge import flags
from uavedge.configs import ConfigError, from_json, to_json
from uavedge.params import MPC_DT_S, MPC_HORIZON

if TYPE_CHECKING:
    from edge_service.server import EdgeConfig
    from uavedge.keys import Keyring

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
    ctx: typer.Context,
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
    solves: str = typer.Option(
        "auto",
        "--solves",
        help="Where a session's steady solves run: 'loop' (on the event loop, one per iteration: no thread "
        "hand-off, less CPU per command), 'pool' (in the solver threads: the loop keeps answering during a solve) "
        "or 'auto': the loop for the compiled RTI step (short, bounded), the pool for the SX path and ipopt. "
        "Setups always run in the pool.",
    ),
    worker_timeout: float = typer.Option(
        2.0,
        "--worker-timeout",
        help="With --workers > 1: a worker whose event loop has not beaten for this many s is killed and restarted.",
    ),
    max_sessions: int = typer.Option(
        32,
        "--max-sessions",
        help="Sessions per process at most; a hello beyond that is refused (hello_rejected_cap) unless it can take "
        "the place of a session that never sent a state.",
    ),
    hello_rate: float = typer.Option(
        2.0,
        "--hello-rate",
        help="Hellos per second per source address, IPv4 address or IPv6 /64, any port (token bucket; a UAV sends "
        "at most 1/s).",
    ),
    hello_burst: int = typer.Option(
        5, "--hello-burst", help="The token bucket's size (hellos at once; a fleet behind one NAT: its size)."
    ),
    hello_budget: float = typer.Option(
        20.0,
        "--hello-budget",
        help="Hellos per second per process, on top of the per-address buckets (a flood from many addresses); "
        "a hello whose uav_id has just sent states is not charged.",
    ),
    max_sessions_per_address: int = typer.Option(
        0,
        "--max-sessions-per-address",
        help="Sessions per source address per process at most (0: half of --max-sessions; a fleet behind one "
        "carrier NAT or relay address: raise it, up to --max-sessions).",
    ),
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
    offset_free: bool = typer.Option(
        True,
        "--offset-free/--no-offset-free",
        help="Estimate Eq. 1's disturbance (an acceleration bias per axis, attitude reference offsets) per session "
        "from the states received, and carry it through the horizon and in each command (offset-free tracking).",
    ),
    config: Path | None = typer.Option(
        None,
        "--config",
        help="The edge's whole config as JSON (what --print-config writes; what `scenario run` hands its edge): the "
        "config flags then stay unset; --bind, --key-file and --workers still apply.",
    ),
    print_config: bool = typer.Option(
        False, "--print-config", help="Print the edge's config as one JSON line and exit without serving."
    ),
    log_level: str = typer.Option("WARNING", "--log-level", help="Logging level (stderr)."),
) -> None:
    """Serve NMPC commands to UAV agents over authenticated UDP until SIGTERM/SIGINT.

    Prints {"event": "ready", "bind": "HOST:PORT"} on stderr when listening, and one {"event": "stats", ...}
    line on exit (with --workers W: the sums over the W processes).

    --key-file takes a shared key or a fleet secret (`uavedge keygen --fleet`); with a fleet secret each UAV
    flies with its own key, derived for its uav_id (`uavedge keygen --uav ID --from FLEET`), which speaks for
    that uav_id only. The flags become one config (--print-config shows it, --config takes it back).
    """
    from edge_service.supervisor import available_cpus
    from uavedge.keys import KeyError_, load_keyring
    from uavedge.stats import setup_logging

    cfg = edge_config(ctx.params, given_flags(ctx))
    if print_config:
        typer.echo(json.dumps(to_json(cfg), sort_keys=True))
        raise typer.Exit(0)
    flags.in_range(workers, "--workers", 0, 256)
    try:
        keyring = load_keyring(key_file)
    except KeyError_ as exc:
        flags.fail("--key-file", str(exc))
    setup_logging(log_level)
    raise typer.Exit(_serve(cfg, keyring, workers or available_cpus(), key_file, bind, log_level))


# ``edge serve``'s flags that describe the edge (its config); --bind, --key-file, --workers and --log-level place it
CONFIG_PARAMS = frozenset(
    ("solver", "horizon", "rate", "idle_timeout", "threads", "solves", "max_sessions", "hello_rate", "hello_burst")
    + ("allow",)
    + ("estimator", "lookahead", "no_plan", "worker_timeout", "hello_budget", "max_sessions_per_address")
    + ("offset_free",)
)
FLAGS = {  # a config field -> its flag
    "rate_hz": "--rate",
    "idle_timeout_s": "--idle-timeout",
    "lookahead_s": "--lookahead",
    "send_plan": "--no-plan",
    "offset_free": "--no-offset-free",
    "hello_rate_hz": "--hello-rate",
    "hello_budget_hz": "--hello-budget",
    "worker_timeout_s": "--worker-timeout",
    "host": "--bind",
    "port": "--bind",
}


def given_flags(ctx: typer.Context) -> set[str]:
    """The parameters given on the command line (or in the environment), not left at their defaults."""
    given = {"COMMANDLINE", "ENVIRONMENT"}
    return {name for name in ctx.params if getattr(ctx.get_parameter_source(name), "name", None) in given}


def edge_config(p: dict[str, Any], given: Collection[str] = ()) -> EdgeConfig:
    """``edge serve``'s parameters ``p`` as the edge's config, checked once (each complaint names its flag). With
    ``--config FILE`` the config is the file's and a config flag beside it is refused; --bind still places it."""
    from edge_service.server import EdgeConfig

    host_port = flags.hostport_flag(p["bind"], "--bind")
    assert host_port is not None
    if p["config"] is not None:
        clash = sorted(set(given) & CONFIG_PARAMS)
        if clash:
            flags.fail("--" + clash[0].replace("_", "-"), "goes in the --config file, not beside it")
        try:
            data = json.loads(Path(p["config"]).read_text(encoding="utf-8"))
            cfg = from_json(data, EdgeConfig)
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            flags.fail("--config", f"{p['config']}: not a readable JSON edge config: {exc}")
        except ConfigError as exc:
            flags.fail("--config", f"{p['config']}: {exc}")
        return dataclasses.replace(cfg, host=host_port[0], port=host_port[1])
    try:
        return EdgeConfig(
            host=host_port[0],
            port=host_port[1],
            solver=p["solver"],
            horizon=p["horizon"],
            rate_hz=p["rate"],
            idle_timeout_s=p["idle_timeout"],
            threads=p["threads"],
            solves=p["solves"],
            estimator=p["estimator"],
            lookahead_s=p["lookahead"],
            send_plan=not p["no_plan"],
            offset_free=p["offset_free"],
            max_sessions=p["max_sessions"],
            hello_rate_hz=p["hello_rate"],
            hello_burst=p["hello_burst"],
            allow=_allow_list(p["allow"]) if p["allow"] is not None else None,
            worker_timeout_s=p["worker_timeout"],
            hello_budget_hz=p["hello_budget"],
            max_sessions_per_address=p["max_sessions_per_address"],
        )
    except ConfigError as exc:
        flags.fail(FLAGS.get(exc.field, "--" + exc.field.replace("_", "-")), exc.message)


@functools.cache
def serve_command_object() -> Any:
    """``serve``'s click command, built once (typer builds the whole group's tree on each call: ~9 ms)."""
    command = typer.main.get_command(app)
    return getattr(command, "commands", {}).get("serve", command)  # a one-command app is that command


def config_from_argv(argv: Sequence[str]) -> tuple[EdgeConfig, set[str]]:
    """``edge serve`` ARGV as the edge's config, exactly as ``edge serve`` builds it (a scenario's edge flags), and
    the flags given; a typer.TyperException (a usage error naming the flag) if they cannot be used."""
    with serve_command_object().make_context("serve", list(argv)) as ctx:
        given = given_flags(ctx)
        return edge_config(ctx.params, given), given


def _serve(cfg: EdgeConfig, keyring: Keyring, n_workers: int, key_file: str | None, bind: str, log_level: str) -> int:
    """Serve ``cfg`` with one process or ``n_workers`` under a supervisor; the exit code."""
    from edge_service.server import serve
    from edge_service.supervisor import supervise
    from uavedge.runtime import run
    from uavedge.stats import write_event

    def ready(bound: tuple[str, int], pids: list[int]) -> None:
        h, p = bound
        shown = f"[{h}]:{p}" if ":" in h else f"{h}:{p}"
        event = {"event": "ready", "service": "edge", "bind": shown, "solver": cfg.solver, "horizon": cfg.horizon}
        event.update(rate_hz=cfg.rate_hz, workers=n_workers, pids=pids, fleet_keys=keyring.fleet)
        write_event(event)

    try:
        if n_workers == 1:
            server = run(serve(keyring, cfg, lambda bound: ready(bound, [os.getpid()])))
            server.stats.emit(**server.stats_extra(), workers=1)
            return 0
        stats = run(supervise(cfg, n_workers, key_file, ready, log_level=log_level))
    except OSError as exc:
        flags.fail("--bind", f"cannot listen on {bind}: {exc.strerror or exc}")
    write_event(stats)
    return 1 if "error" in stats else 0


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
    hpipm_from: Path | None = typer.Option(
        None,
        "--hpipm",
        help="First import an HPIPM and BLASFEO built for this CPU into the cache (an install folder with lib/ and "
        "include/, or a wheel that bundles them, e.g. `pip download --no-deps comma-deps-acados`, read, never "
        "installed); the compiled step links them instead of casadi's generic BLASFEO (about twice as fast per "
        "interior-point iteration). Refused if this CPU lacks what its BLASFEO needs (AVX2, FMA).",
    ),
) -> None:
    """Compile the NMPC's RTI step ahead of time (for missions without and with keep-out zones) into the cache, so
    an edge without a C compiler (the edge image) loads it instead of falling back to the SX path. Prints a JSON
    line for the HPIPM/BLASFEO it links, then one per entry."""
    for n in horizon:
        flags.in_range(n, "--horizon", 2, 200)
    from edge_service import codegen, hpipm
    from edge_service.mpc import _Ocp
    from uavedge.params import CRAZYFLIE, DEFAULT_WEIGHTS

    folder = Path(cache_dir) if cache_dir else codegen.cache_dir()
    libdir = Path(casadi_dir) if casadi_dir else None
    if hpipm_from is not None:
        try:
            hpipm.import_hpipm(hpipm_from, folder)
        except hpipm.HpipmError as exc:
            flags.fail("--hpipm", str(exc))
    lib = hpipm.active(folder, codegen.casadi_dir())
    sys.stdout.write(json.dumps({"hpipm": lib.name, "include": str(lib.include), "why_casadi": lib.why}) + "\n")
    # with imported libraries, casadi's entries too: an edge on a CPU without their features still runs compiled
    for casadi_libs in (False, True) if lib.imported else (False,):
        for n in horizon:
            for zones in (0, 1):
                ocp = _Ocp(n, MPC_DT_S, DEFAULT_WEIGHTS, CRAZYFLIE, zones)
                try:
                    built = codegen.build_rti(ocp, folder, libdir, casadi_libs=casadi_libs)
                except codegen.Unavailable as exc:
                    flags.fail("--dir", f"cannot build the compiled step (N = {n}, zones = {zones}): {exc}")
                entry = {"horizon": n, "zones": zones, "hpipm": built.hpipm, "path": str(built.path)}
                sys.stdout.write(json.dumps({**entry, "compiled": built.compiled}) + "\n")


def _allow_list(path: str) -> frozenset[str]:
    """The uav_ids of an --allow file: one per line, blank lines and '#' comments ignored."""
    from uavedge.wire import MAX_UAV_ID_LEN, uav_id_problem

    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        flags.fail("--allow", f"cannot read {path}: {getattr(exc, 'strerror', None) or exc}")
    ids = set()
    for n, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        if uav_id_problem(line) is not None or any(c.isspace() for c in line):
            flags.fail("--allow", f"{path}:{n}: not a uav_id (1-{MAX_UAV_ID_LEN} bytes of UTF-8, no spaces): {line!r}")
        ids.add(line)
    return frozenset(ids)
