"""`uavedge scenario run|list|compare` and `uavedge report DIR`."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

from experiments.solve_time import DEFAULT_SOLVE_S
from experiments.solve_time import SOURCE as SOLVE_TIME_SOURCE
from netem_profiles.profile import Profile
from uav_agent.peers import MAX_EDGES
from uav_agent.switch import DEFAULT_POLICY, POLICIES
from uavedge import atomic, flags
from uavedge.configs import ConfigError

if TYPE_CHECKING:
    from experiments.config import RunConfig

app = typer.Typer(no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False)


def _profile_or_exit(name: str, flag: str = "PROFILE") -> Profile:
    from experiments.impairments import load_profile
    from netem_profiles.profile import ProfileError

    try:
        return load_profile(name)
    except ProfileError as exc:
        flags.fail(flag, str(exc))


def _check_common(
    mission: str, duration: float | None, policies: list[str] | None = None, fallback: str | None = None
) -> None:
    from uav_agent.fallback import FALLBACKS
    from uav_agent.switch import POLICIES
    from uavedge.mission_file import load_mission

    try:
        load_mission(mission)
    except ValueError as exc:
        flags.fail("--mission", str(exc))
    if duration is not None:
        flags.positive(duration, "--duration")
    for p in policies or ():
        flags.choice(p, "--policy", POLICIES)
    if fallback is not None:
        flags.choice(fallback, "--fallback", FALLBACKS)


def _solve_time(value: str) -> float | str:
    """--solve-time: seconds a solve takes in virtual time, 'measured' (its CPU time) or 'wall' (its wall time)."""
    if value in ("measured", "wall"):
        return value
    try:
        v = float(value)
    except ValueError:
        flags.fail("--solve-time", f"expected seconds, 'measured' or 'wall', got {value!r}")
    return flags.in_range(v, "--solve-time", 0.0, 1.0, "s")


MISSION_HELP = (
    "A mission: hover, circle (the paper's), waypoints, figure8 (fast, needs most of the tilt authority) or "
    "obstacles (a route through keep-out zones), or the path of a .json/.toml mission spec file."
)
COMPARE_POLICIES = (
    "edge-only",
    "onboard-only",
    "paper",
    "resilient",
    "plan",
    "bridge",
)  # both pure strategies, the switches

_VIRTUAL = typer.Option(
    False,
    "--virtual",
    help="Fly in virtual time: the real agent core, edge core, NMPC and the profile's link, on one virtual "
    'clock, no sockets, no sleeping (seconds instead of minutes; summary.json says "clock": "virtual").',
)
_SOLVE_TIME = typer.Option(
    str(DEFAULT_SOLVE_S),
    "--solve-time",
    help=f"With --virtual: the virtual seconds a solve takes (default: {SOLVE_TIME_SOURCE}, committed in "
    "docs/lab/bench/), 'measured' to charge each solve's measured CPU "
    "time (a slower machine), or 'wall' its wall time (a loaded machine too: the lab is preempted as the real edge "
    "is); neither is reproducible to the bit.",
)


def _check_solver(solver: str | None) -> str | None:
    from edge_service.control import SOLVERS  # CasADi-free

    return None if solver is None else flags.choice(solver, "--solver", SOLVERS)


def _check_plant(plant: str) -> str:
    from uav_agent.vehicles.sim import PLANTS

    return flags.choice(plant, "--plant", PLANTS)


_PLANT = typer.Option(
    "realistic",
    "--plant",
    help="The simulated vehicle: 'realistic' (not exactly the MPC's "
    "model: attitude 20% slower, drag 40% larger, 0.3 m/s gusts) or 'ideal' (the model itself).",
)
_WIND = typer.Option(None, "--wind", help="Steady wind X,Y,Z m/s for the simulated vehicle (uav fly --wind).")
_GUST = typer.Option(None, "--gust", help="Wind gust standard deviation, m/s (uav fly --gust).")
_AGENT_ARG = typer.Option([], "--agent-arg", help="Extra `uav fly` flags, quoted (e.g. '--dwell 2'); repeatable.")
_EDGE_ARG = typer.Option(
    [], "--edge-arg", help="Extra `edge serve` flags, quoted (e.g. '--estimator taylor'); repeatable."
)
_EDGES = typer.Option(
    1,
    "--edges",
    help="Redundant edges, each with its own link (the profile's, own random streams): the agent sends each "
    "state to each and applies the freshest command (uav fly --edge A --edge B). Virtual time only.",
)
_POLICY_FILE = typer.Option(
    None, "--policy-file", help="A policy file (TOML: name and [parameters], as `scenario tune` writes it)."
)
_KILL_EDGE = typer.Option(
    [], "--kill-edge", help="I@T: edge I (0-based) dies for good at mission second T (SIGKILL). Virtual; repeatable."
)


def _edges_flags(edges: int, kill_edge: list[str], virtual: bool = True) -> tuple[int, tuple[tuple[int, float], ...]]:
    """--edges and --kill-edge, checked: (edges, ((index, t), ...))."""
    flags.in_range(edges, "--edges", 1, MAX_EDGES)
    kills: list[tuple[int, float]] = []
    for k in kill_edge:
        i, sep, t = k.partition("@")
        try:
            idx, when = int(i), float(t)
        except ValueError:
            idx, when = -1, float("nan")
        if not sep or not 0 <= idx < edges or not when >= 0:
            flags.fail("--kill-edge", f"expected I@T with 0 <= I < --edges ({edges}) and T >= 0 s, got {k!r}")
        kills.append((idx, when))
    if (edges > 1 or kills) and not virtual:
        flags.fail(
            "--edges",
            "redundant and killed edges run in virtual time (--virtual); with real processes, start the edges "
            "and fly `uav fly --edge A --edge B`",
        )
    return edges, tuple(kills)


@app.command("run")
def run_command(
    profile: str = typer.Argument(..., help="A shipped netem profile (see `uavedge netem list`) or a TOML path."),
    policy: str = typer.Option(
        DEFAULT_POLICY,
        "--policy",
        help=f"The agent's switch policy ({DEFAULT_POLICY}, the default; "
        + ", ".join(p for p in POLICIES if p != DEFAULT_POLICY)
        + ").",
    ),
    mission: str = typer.Option("circle", "--mission", help=MISSION_HELP),
    duration: float | None = typer.Option(None, "--duration", help="Mission seconds (default: the profile's)."),
    seed: int = typer.Option(1, "--seed", help="Seed of the relay's impairments and the agent's noise."),
    out: Path | None = typer.Option(None, "--out", help="Run folder (default runs/<time>-<profile>-<policy>/)."),
    solver: str | None = typer.Option(None, "--solver", help="The edge's NMPC solver (edge serve --solver)."),
    fallback: str | None = typer.Option(None, "--fallback", help="The agent's fallback: continue, home, hold."),
    start_delay: float = typer.Option(
        5.0,
        "--start-delay",
        help="Seconds from the edge's ready line to the mission start T0 (time for the agent to connect).",
    ),
    no_plots: bool = typer.Option(False, "--no-plots", help="Skip the plots (regenerate with `uavedge report`)."),
    plant: str = _PLANT,
    wind: str | None = _WIND,
    gust: float | None = _GUST,
    agent_arg: list[str] = _AGENT_ARG,
    edge_arg: list[str] = _EDGE_ARG,
    quiet: bool = typer.Option(False, "--quiet", help="No progress line."),
    virtual: bool = _VIRTUAL,
    solve_time: str = _SOLVE_TIME,
    edges: int = _EDGES,
    kill_edge: list[str] = _KILL_EDGE,
    policy_file: Path | None = _POLICY_FILE,
    live: str | None = typer.Option(
        None,
        "--live",
        help="Serve the flight live over Foxglove's WebSocket protocol on [HOST:]PORT (uav fly --live; real time "
        "only). In Foxglove: Open connection -> Foxglove WebSocket -> ws://HOST:PORT.",
    ),
) -> None:
    """Fly one scenario: edge serve, netem relay and uav fly as separate processes over loopback UDP (or, with
    --virtual, the same parts in virtual time).

    Writes telemetry.csv, the three logs, summary.json and plots/ to the run folder and prints a summary.
    Exits 0 if every process exited cleanly, 1 if not, 130 if interrupted.
    """
    from experiments.runner import run_sync, summary_table

    _check_common(mission, duration, [policy], fallback)
    flags.positive(start_delay, "--start-delay", allow_zero=True)
    n_edges, kills = _edges_flags(edges, kill_edge, virtual)
    _check_live(live, virtual)
    cfg = _run_config(
        profile,
        virtual=virtual,
        policy=policy,
        policy_file=policy_file,
        live=live,
        mission=mission,
        duration_s=duration,
        seed=seed,
        out_dir=out,
        solver=_check_solver(solver),
        fallback=fallback,
        start_delay_s=start_delay,
        plots=not no_plots,
        plant=_check_plant(plant),
        wind=wind,
        gust=gust,
        agent_args=_split(agent_arg),
        edge_args=_split(edge_arg),
        edges=n_edges,
        kill_edges=kills,
        solve_time=_solve_time(solve_time),
    )
    summary = _run_virtual(cfg, quiet) if virtual else run_sync(cfg, progress=not quiet)
    typer.echo(summary_table(summary))
    if summary.get("interrupted"):
        raise typer.Exit(130)
    raise typer.Exit(0 if summary.get("ok") else 1)


def _check_live(live: str | None, virtual: bool) -> None:
    """``scenario run --live``: real time only (the reason is VIRTUAL_REFUSES'), and a live view that can run."""
    if live is None:
        return
    from experiments.config import VIRTUAL_REFUSES
    from uav_agent.cli import live_flag

    if virtual:
        flags.fail("--live", f"not in virtual time: {VIRTUAL_REFUSES['live']}")
    live_flag(live)


def _split(args: list[str]) -> tuple[str, ...]:
    """Quoted repeatable flags ('--dwell 2') as one argv."""
    return tuple(w for a in args for w in a.split())


def _run_config(profile: str, *, virtual: bool, **kw: Any) -> RunConfig:
    """:func:`experiments.config.run_config`, its complaints as usage errors naming the flag."""
    from experiments.config import run_config
    from netem_profiles.profile import ProfileError

    try:
        return run_config(profile, virtual=virtual, **kw)
    except ProfileError as exc:
        flags.fail("PROFILE", str(exc))
    except typer.TyperException as exc:
        hint = getattr(exc, "param_hint", None)
        # its own message, not format_message(): that already says "Invalid value for HINT", which fail says again
        message = exc.message if isinstance(hint, str) else exc.format_message()
        flags.fail(hint if isinstance(hint, str) else "--agent-arg/--edge-arg", message)
    except ConfigError as exc:
        flags.fail("--" + exc.field.replace("_", "-"), exc.message)


def _run_virtual(cfg: RunConfig, quiet: bool) -> dict[str, Any]:
    from experiments.lab import run_virtual
    from experiments.progress import Display, ProgressTracker

    display = Display(not quiet)
    tracker = ProgressTracker(cfg.duration_s)
    rows = [0]

    def progress(row: dict[str, Any]) -> None:
        rows[0] += 1
        if rows[0] % 250 == 0:
            tracker.last = {k: str(v) for k, v in row.items()}
            display.show(tracker.line(), time.monotonic())

    summary = run_virtual(cfg, progress=progress)
    display.done()
    return summary


@app.command("list")
def list_command() -> None:
    """The named scenarios: the paper's experiments and ours, with profile, policies, duration and target."""
    from experiments.catalog import SCENARIOS
    from experiments.impairments import load_profile

    def duration(profile: str) -> str:
        try:
            return f"{load_profile(profile).duration_s:g} s"
        except ValueError:
            return "?"

    rows = [(s.name, s.profile, ",".join(s.policies), duration(s.profile), s.shows) for s in SCENARIOS.values()]
    head = ("scenario", "profile", "policies", "duration", "must show")
    widths = [max(len(r[i]) for r in rows + [head]) for i in range(4)]
    for r in [head] + rows:
        typer.echo("  ".join(c.ljust(w) for c, w in zip(r[:4], widths)) + "  " + r[4])
    typer.echo(
        "\nrun one with `uavedge scenario run PROFILE --policy POLICY`; "
        "all of one with `uavedge scenario compare --profile P --policy A --policy B`"
    )


@app.command("compare")
def compare_command(
    profile: list[str] = typer.Option([], "--profile", help="A profile to run (repeat for more)."),
    policy: list[str] = typer.Option(
        [],
        "--policy",
        help="A policy to run on every --profile (repeat for more; default: edge-only, onboard-only, paper and "
        "resilient, side by side).",
    ),
    scenario: list[str] = typer.Option(
        [],
        "--scenario",
        help="A named scenario (see `scenario list`): its "
        "profile with each of its policies (repeat for more; 'paper' = the "
        "paper's four experiments).",
    ),
    seeds: int = typer.Option(1, "--seeds", help="Seeds per combination (1..N)."),
    duration: float | None = typer.Option(None, "--duration", help="Mission seconds (default: each profile's)."),
    mission: str = typer.Option("circle", "--mission", help=MISSION_HELP),
    out: Path | None = typer.Option(
        None, "--out", help="Folder for the runs and the tables (default runs/<time>-compare/)."
    ),
    solver: str | None = typer.Option(None, "--solver", help="The edge's NMPC solver."),
    plant: str = _PLANT,
    wind: str | None = _WIND,
    gust: float | None = _GUST,
    agent_arg: list[str] = _AGENT_ARG,
    edge_arg: list[str] = _EDGE_ARG,
    quiet: bool = typer.Option(False, "--quiet", help="No progress line."),
    virtual: bool = _VIRTUAL,
    solve_time: str = _SOLVE_TIME,
    jobs: int = typer.Option(0, "--jobs", help="With --virtual: runs in parallel (0: one per CPU)."),
) -> None:
    """Run every profile x policy x seed one after another; write compare.md and compare.csv. With --virtual,
    the same combinations in the virtual-time lab, in parallel, with 95 % confidence intervals (sweep.md).

    Example: `uavedge scenario compare --profile paper-latency --policy resilient --policy edge-only`.
    """
    from experiments.catalog import PAPER_EXPERIMENTS, SCENARIOS
    from experiments.compare import combinations, run_compare, to_markdown
    from experiments.runner import summary_table

    _check_common(mission, duration, list(policy))
    flags.in_range(seeds, "--seeds", 1, 10_000)
    names: list[str] = []
    for s in scenario:
        if s == "paper":
            names += list(PAPER_EXPERIMENTS)
        elif s in SCENARIOS:
            names.append(s)
        else:
            flags.fail("--scenario", f"unknown scenario {s!r}; choose paper or one of {', '.join(SCENARIOS)}")
    if policy and not profile:
        flags.fail("--policy", "goes with --profile (the policies to fly on each profile)")
    if profile and not policy:
        policy = list(COMPARE_POLICIES)  # both pure strategies against the three switches
    if not profile and not names:
        flags.fail("--profile/--policy or --scenario", "nothing to run")
    for p in profile:
        _profile_or_exit(p, "--profile")
    out_dir = out or Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}-compare"
    kw: dict[str, Any] = {
        "duration_s": duration,
        "mission": mission,
        "solver": _check_solver(solver),
        "plant": _check_plant(plant),
        "wind": wind,
        "gust": gust,
        "agent_args": _split(agent_arg),
        "edge_args": _split(edge_arg),
    }
    combos = combinations(list(profile), list(policy), names)
    _run_config(combos[0][0], virtual=virtual, policy=combos[0][1], **kw)  # every flag checked before a run starts
    if virtual:
        _compare_virtual(combos, seeds, out_dir, jobs, quiet, solve_time=_solve_time(solve_time), **kw)
    rows = run_compare(
        combos, seeds, out_dir, progress=not quiet, on_result=lambda s: typer.echo(summary_table(s) + "\n"), **kw
    )
    typer.echo(to_markdown(rows))
    typer.echo(f"tables: {out_dir / 'compare.md'}, {out_dir / 'compare.csv'}")
    raise typer.Exit(0 if all(r["ok"] for r in rows) else 1)


def _compare_virtual(
    combos: list[tuple[str, str]], seeds: int, out_dir: Path, jobs: int, quiet: bool, **kw: Any
) -> None:
    from experiments.progress import Display
    from experiments.sweep import run_sweep, to_markdown, write_outputs

    specs = [
        _run_config(p, virtual=True, policy=q, seed=s, plots=False, **kw)
        for p, q in combos
        for s in range(1, seeds + 1)
    ]
    display = Display(not quiet)
    result = run_sweep(
        specs,
        jobs=jobs or os.cpu_count() or 1,
        on_run=lambda r, done, total: display.show(f"{done}/{total} virtual runs", time.monotonic()),
    )
    display.done()
    paths = write_outputs(result, out_dir)
    typer.echo(to_markdown(result))
    typer.echo(f"tables: {paths['md']}, {paths['csv']}, {paths['json']}")
    raise typer.Exit(0 if all(r["error"] is None and r["ok"] for r in result["runs"]) else 1)


def report_command(
    run_dir: Path = typer.Argument(
        ..., help="A run folder (with telemetry.csv), as written by `scenario run`; or a telemetry .csv/.mcap file."
    ),
) -> None:
    """Regenerate the plots of a run folder: Fig. 3-7 of the paper and SINR against s_th (the first line says
    what telemetry was read: rows, time span, rows cut short by a crash)."""
    from experiments.report import describe_telemetry, report_run

    try:
        paths = report_run(run_dir, on_read=lambda p, tel: typer.echo(describe_telemetry(p, tel)))
    except FileNotFoundError as exc:
        typer.echo(f"error: RUN_DIR: {exc}", err=True)
        raise typer.Exit(2) from None
    for p in paths:
        typer.echo(str(p))


COMPOSE_SERVICES = ("edge", "relay", "netem-uplink", "netem-downlink", "uav")


@app.command("summarize")
def summarize_command(
    run_dir: Path = typer.Argument(..., help="The run folder (telemetry.csv and each service's NAME.log)."),
    profile: str = typer.Option(..., "--profile", help="The profile the run flew."),
    policy: str = typer.Option(..., "--policy", help="The agent's switch policy."),
    mission: str = typer.Option("circle", "--mission", help="The mission flown."),
    duration: float = typer.Option(..., "--duration", help="Mission seconds flown."),
    seed: int | None = typer.Option(None, "--seed", help="The run's seed."),
    exits: Path | None = typer.Option(None, "--exits", help="A folder of NAME files holding each service's exit code."),
    interrupted: bool = typer.Option(False, "--interrupted", help="The flight was stopped before --duration."),
    runner: str = typer.Option("docker compose", "--runner", help="What ran the services (recorded in the summary)."),
) -> None:
    """Write summary.json for a run whose services were started by something else (docker compose): the same
    summary and target checks as `scenario run`, from the telemetry and the services' logs. Exits 0 if ok."""
    from experiments.results import collect_service_logs, write_run_summary
    from uavedge.mission_file import load_mission

    prof = _profile_or_exit(profile, "--profile")
    flags.positive(duration, "--duration")
    try:
        mission_obj = load_mission(mission)
    except ValueError as exc:
        flags.fail("--mission", str(exc))
    exit_codes, counters, errors = collect_service_logs(run_dir, exits, COMPOSE_SERVICES)
    summary = write_run_summary(
        run_dir,
        profile=prof,
        profile_name=profile,
        policy=policy,
        mission=mission,
        mission_obj=mission_obj,
        duration=duration,
        seed=seed,
        counters=counters,
        exits=exit_codes,
        errors=errors,
        extra={"runner": runner, "interrupted": interrupted},
        plots=False,
    )
    failed = [c["name"] for c in summary["checks"] if not c["passed"]]
    typer.echo(
        f"summary: {run_dir / 'summary.json'}: ok={summary['ok']}, rmse {summary['tracking'].get('rmse_m')} m, "
        f"{len(summary['switches'])} switches"
        + (f"; failed checks: {', '.join(failed)}" if failed else "; all checks passed"),
        err=True,
    )
    raise typer.Exit(0 if summary["ok"] else 1)


@app.command("sweep")
def sweep_command(
    profile: list[str] = typer.Option(..., "--profile", help="A profile (repeat for more)."),
    policy: list[str] = typer.Option(
        list(COMPARE_POLICIES),
        "--policy",
        help="A policy (repeat for more; default: both pure strategies and the three switches).",
    ),
    mission: list[str] = typer.Option(["circle"], "--mission", help="A mission (repeat for more; default circle)."),
    seeds: int = typer.Option(20, "--seeds", help="Seeds per combination: 1..N."),
    jobs: int = typer.Option(0, "--jobs", help="Runs in parallel in a local process pool (0: one per CPU)."),
    scheduler: str | None = typer.Option(
        None, "--scheduler", help="A Dask distributed scheduler, tcp://HOST:PORT, for sweeps bigger than one machine."
    ),
    duration: float | None = typer.Option(None, "--duration", help="Mission seconds (default: each profile's)."),
    plant: str = _PLANT,
    fallback: str | None = typer.Option(None, "--fallback", help="The agent's fallback: continue, home, hold."),
    solve_time: str = _SOLVE_TIME,
    out: Path | None = typer.Option(None, "--out", help="Folder for the tables (default runs/<time>-sweep/)."),
    no_plots: bool = typer.Option(False, "--no-plots", help="Skip the distribution plots."),
    as_json: bool = typer.Option(False, "--json", help="Print sweep.json's groups and runs_per_s as one JSON line."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
    edges: int = _EDGES,
    kill_edge: list[str] = _KILL_EDGE,
    policy_file: list[Path] = typer.Option(
        [], "--policy-file", help="A policy file to fly beside the --policy ones (repeatable; its name is its label)."
    ),
    wind: str | None = _WIND,
    gust: float | None = _GUST,
    agent_arg: list[str] = _AGENT_ARG,
    edge_arg: list[str] = _EDGE_ARG,
    resume: bool = typer.Option(
        False,
        "--resume",
        help="Go on with the sweep in --out: the runs its runs.jsonl already holds are not flown again (a log "
        "written by other code is refused; failed runs are flown again). More --seeds extends a sweep.",
    ),
) -> None:
    """Every profile x policy x mission for N seeds in virtual time, in parallel: the mean and 95 % bootstrap
    confidence interval of each metric per combination, and the share of runs that met the targets.

    Writes sweep.json, sweep.csv, sweep.md and plots/ (a metric's distribution per combination), and each run
    to runs.jsonl as it ends (a stopped sweep loses only the runs in flight: --resume goes on). Exits 1 if a run
    failed (each failed run is listed with its seed).
    """
    from experiments.sweep import specs_for, to_markdown, write_outputs

    for p in profile:
        _profile_or_exit(p, "--profile")
    for m in mission:
        _check_common(m, duration, policy, fallback)
    flags.in_range(seeds, "--seeds", 1, 100_000)
    flags.positive(jobs, "--jobs", allow_zero=True)
    if scheduler is not None and not scheduler.startswith(("tcp://", "tls://", "inproc://", "ucx://")):
        flags.fail("--scheduler", f"expected tcp://HOST:PORT, got {scheduler!r}")
    st = _solve_time(solve_time)
    n_edges, kills = _edges_flags(edges, kill_edge)
    kw: dict[str, Any] = {
        "duration_s": duration,
        "plant": _check_plant(plant),
        "solve_time": st,
        "fallback": fallback,
        "edges": n_edges,
        "kill_edges": kills,
        "wind": wind,
        "gust": gust,
        "agent_args": _split(agent_arg),
        "edge_args": _split(edge_arg),
    }
    policies = list(policy) + [str(f) for f in policy_file]
    _run_config(profile[0], virtual=True, policy=policies[0], mission=mission[0], **kw)  # usage errors first
    try:
        specs = specs_for(list(profile), policies, list(mission), seeds, **kw)
    except ConfigError as exc:
        flags.fail("--policy-file", str(exc))
    if resume and out is None:
        flags.fail("--resume", "needs --out, the folder of the sweep to go on with")
    out_dir = out or Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}-sweep"
    result, failed = _fly_sweep(specs, out_dir, resume, jobs or os.cpu_count() or 1, scheduler, quiet)
    paths = write_outputs(result, out_dir, plots=not no_plots)
    if as_json:
        typer.echo(
            json.dumps(
                {
                    "groups": result["groups"],
                    "runs_per_s": result["runs_per_s"],
                    "runs": len(result["runs"]),
                    "wall_s": result["wall_s"],
                    "jobs": result["jobs"],
                }
            )
        )
    else:
        typer.echo(to_markdown(result))
        typer.echo(f"tables: {paths['md']}, {paths['csv']}, {paths['json']}")
    for f in failed:
        typer.echo(f"failed: {f}", err=True)
    raise typer.Exit(1 if failed else 0)


def _fly_sweep(
    specs: list[Any], out_dir: Path, resume: bool, n_jobs: int, scheduler: str | None, quiet: bool
) -> tuple[dict[str, Any], list[str]]:
    """Fly a sweep's runs with a progress bar, each run logged to ``out_dir``/runs.jsonl as it ends (resumed from
    it with ``resume``); the result and the failed runs. Ctrl-C or SIGTERM stops it, keeping the runs flown."""
    from experiments.progress import Display
    from experiments.runlog import RunLog, RunLogError
    from experiments.sweep import run_sweep

    try:
        log = RunLog.open(out_dir, resume)
    except RunLogError as exc:
        flags.fail("--resume", str(exc))
    display = Display(not quiet)
    t0 = time.monotonic()
    failed: list[str] = []

    def on_run(r: dict[str, Any], done: int, total: int) -> None:
        if r["error"]:
            failed.append(f"{r['profile']} / {r['policy']} / {r['mission']} seed {r['seed']}: {r['error']}")
        elapsed = time.monotonic() - t0
        rate = done / elapsed if elapsed > 0 else 0.0
        eta = (total - done) / rate if rate > 0 else float("nan")
        bar = "#" * int(20 * done / total) + "." * (20 - int(20 * done / total))
        display.show(
            f"[{bar}] {done}/{total} runs, {rate:.2f} runs/s, ETA {eta:.0f} s, {len(failed)} failed",
            time.monotonic() if done < total else float("inf"),
        )

    held = f" ({len(log.done)} already in {log.path})" if resume else ""
    display.note(f"sweep: {len(specs)} virtual runs{held} on {scheduler or f'{n_jobs} local processes'}")
    from experiments.pool import stop_signals

    try:
        with stop_signals("sweep") as stop:  # SIGTERM stops the sweep as Ctrl-C does
            result = run_sweep(specs, jobs=n_jobs, scheduler=scheduler, on_run=stop.after(on_run), log=log)
    except KeyboardInterrupt:
        display.done()
        typer.echo(f"stopped: {len(log.done)} runs kept in {log.path} (the same command with --resume goes on)")
        raise typer.Exit(130) from None
    finally:
        log.close()
    display.done()
    return result, failed


@app.command("crosscheck")
def crosscheck_command(
    profile: str = typer.Argument(..., help="A profile (see `uavedge netem list`)."),
    policy: list[str] = typer.Option(
        [],
        "--policy",
        help=f"The agent's switch policy (default {DEFAULT_POLICY}); repeat for more: one crosscheck each, and the "
        "regret of each policy among them in real time beside the lab's (regret.md).",
    ),
    seeds: int = typer.Option(3, "--seeds", help="Seeds 1..K, each flown for real and in virtual time."),
    mission: list[str] = typer.Option(
        [], "--mission", help="The mission (default circle); repeat for more: one crosscheck each, one table."
    ),
    duration: float | None = typer.Option(None, "--duration", help="Mission seconds (default: the profile's)."),
    plant: str = _PLANT,
    solve_time: str = _SOLVE_TIME,
    out: Path | None = typer.Option(
        None, "--out", help="Folder for the runs and the table (default runs/<time>-crosscheck/)."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print crosscheck.json instead of the table."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress line."),
) -> None:
    """K real-time UDP runs and K virtual runs of the same seeds, side by side: the difference of the medians
    per metric, and whether the lab stays within its fidelity bounds (onset to switch 60 ms, RMSE and max error
    15 %, lag growth 10 ms), and whether the lag behind the reference grows by more than 10 ms in any real run.
    The real runs take the profile's duration each. With several missions, each has its crosscheck in
    <out>/<mission>/ and the table has a row per mission; with several policies, in <out>/[<mission>/]<policy>/,
    and <out>/regret.md has each policy's regret among them, in real time and in virtual time (the same seeds)."""
    from experiments.crosscheck import (
        TABLE_HEADER,
        regret_groups,
        regret_markdown,
        run_crosscheck,
        table_row,
        to_markdown,
    )

    _profile_or_exit(profile)
    missions = list(mission) or ["circle"]
    policies = list(policy) or [DEFAULT_POLICY]
    for m in missions:
        _check_common(m, duration, policies)
    for name, values in (("--mission", missions), ("--policy", policies)):
        if len(set(values)) != len(values):
            flags.fail(name, "each once")
    flags.in_range(seeds, "--seeds", 1, 1000)
    out_dir = out or Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}-crosscheck"

    def folder(m: str, p: str) -> Path:
        where = out_dir if len(missions) == 1 else out_dir / Path(m).stem
        return where if len(policies) == 1 else where / p

    results = [
        run_crosscheck(
            profile,
            p,
            seeds,
            folder(m, p),
            mission=m,
            duration_s=duration,
            plant=_check_plant(plant),
            solve_time=_solve_time(solve_time),
            progress=not quiet,
        )
        for m in missions
        for p in policies
    ]
    if len(policies) > 1:
        regrets = {side: regret_groups(results, side) for side in ("real", "virtual")}
        atomic.write_json(out_dir / "regret.json", regrets, indent=1)
        atomic.write_text(out_dir / "regret.md", regret_markdown(results))
    if len(results) == 1:
        typer.echo(json.dumps(results[0]) if as_json else to_markdown(results[0]))
        if not as_json:
            typer.echo(f"table: {out_dir / 'crosscheck.md'}")
    else:
        table = TABLE_HEADER + "\n" + "\n".join(table_row(r) for r in results) + "\n"
        atomic.write_json(out_dir / "crosscheck.json", {"crosschecks": results}, indent=1)
        atomic.write_text(out_dir / "crosscheck.md", table + "\n" + "\n".join(to_markdown(r) for r in results))
        typer.echo(json.dumps({"crosschecks": results}) if as_json else table)
        if not as_json:
            typer.echo(f"tables: {out_dir / 'crosscheck.md'}")
            if len(policies) > 1:
                typer.echo(f"regret: {out_dir / 'regret.md'}")
    ok = all(r["ok"] for res in results for r in res["real"] + res["virtual"])
    raise typer.Exit(0 if ok else 1)


@app.command("tune")
def tune_command(
    policy: str = typer.Option(..., "--policy", help="The policy whose options are tuned (its switch's options)."),
    profile: list[str] = typer.Option(..., "--profile", help="A profile to tune on (repeat for more)."),
    mission: list[str] = typer.Option(["circle"], "--mission", help="A mission to tune on (repeat for more)."),
    seeds: int = typer.Option(5, "--seeds", help="Seeds 1..K of each tuned cell (profile x mission)."),
    trials: int = typer.Option(20, "--trials", help="TPE trials after the default (trial 0)."),
    holdout: list[str] = typer.Option(
        [], "--holdout", help="A profile never tuned on, flown with the result on fresh seeds (repeat for more)."
    ),
    holdout_seeds: int | None = typer.Option(
        None, "--holdout-seeds", help="N fresh seeds 1001..1000+N for the check (default: --seeds)."
    ),
    against: list[str] = typer.Option(
        [], "--against", help="A competitor policy or policy file (repeat; default: every other shipped policy)."
    ),
    space: Path | None = typer.Option(
        None, "--space", help="A TOML search space ([space] NAME = {low, high, log} | {choices} | VALUE)."
    ),
    sampler_seed: int = typer.Option(0, "--sampler-seed", help="The TPE sampler's seed."),
    jobs: int = typer.Option(0, "--jobs", help="Runs in parallel in one local process pool (0: one per CPU)."),
    duration: float | None = typer.Option(None, "--duration", help="Mission seconds (default: each profile's)."),
    plant: str = _PLANT,
    fallback: str | None = typer.Option(None, "--fallback", help="The agent's fallback: continue, home, hold."),
    solve_time: str = _SOLVE_TIME,
    out: Path | None = typer.Option(None, "--out", help="Folder for the results (default runs/<time>-tune-<policy>/)."),
    allow_flaps: bool = typer.Option(
        False, "--allow-flaps", help="Score a candidate that flaps (default: a flap in any run makes it infeasible)."
    ),
    quiet: bool = typer.Option(False, "--quiet", help="No progress lines."),
) -> None:
    """Tune a switch policy's options in virtual time (optuna's TPE, seeded) to minimise its worst-cell regret
    against the other policies over profiles x missions; then fly the best on fresh seeds, on the tuned and the
    held-out profiles. Writes <policy>-tuned.toml (for --policy-file), tune.json and tune.md."""
    from experiments.progress import Display
    from experiments.tune import TuneError, TuneRunError, make_setup, run_tune, to_markdown, write_outputs

    for p in (*profile, *holdout):
        _profile_or_exit(p, "--holdout" if p in holdout else "--profile")
    for m in mission:
        _check_common(m, duration, None, fallback)
    kw: dict[str, Any] = {"duration_s": duration, "plant": _check_plant(plant), "solve_time": _solve_time(solve_time)}
    kw["fallback"] = fallback
    try:
        setup = make_setup(
            policy, list(profile), list(mission), seeds=seeds, trials=trials, holdout=list(holdout),
            holdout_seeds=holdout_seeds, against=list(against), space_file=space, sampler_seed=sampler_seed,
            jobs=flags.positive(jobs, "--jobs", allow_zero=True) or os.cpu_count() or 1, allow_flaps=allow_flaps,
            **kw,
        )  # fmt: skip
    except TuneError as exc:
        flags.fail(exc.flag, exc.message)
    _run_config(profile[0], virtual=True, policy=policy, mission=mission[0], **kw)  # the run flags, checked first
    display = Display(not quiet)
    best_text = ["-"]

    def on_run(what: str, done: int, total: int) -> None:
        bar = "#" * int(20 * done / total) + "." * (20 - int(20 * done / total))
        display.show(f"[{bar}] {what}: {done}/{total} runs; best so far {best_text[0]}", time.monotonic())

    def on_trial(rec: dict[str, Any], best: dict[str, Any] | None) -> None:
        if best is not None:
            best_text[0] = f"{best['objective']:.3f} (trial {best['trial']})"
        value = f"{rec['objective']:.3f} (worst {rec['worst_bound_use']:.3f})" if "objective" in rec else ""
        value = value or f"{rec['state']}: {rec.get('error')}"
        value += f" ({rec['state']}: infeasible)" if "objective" in rec and rec["state"] != "complete" else ""
        n = f"{rec['flown']}/{setup.trials}" if rec["flown"] is not None else "(refused, not flown)"
        display.note(f"trial {rec['trial']} {n if rec['trial'] else '(the default)'}: {value}; best {best_text[0]}")

    display.note(f"tune {policy}: {setup.trials} trials against {', '.join(setup.against)} with --jobs {setup.jobs}")
    from experiments.pool import stop_signals

    try:
        with stop_signals("tune") as stop:  # SIGTERM stops the search as Ctrl-C does: nothing lost
            result = run_tune(setup, on_run=stop.after(on_run), on_trial=on_trial)
    except TuneRunError as exc:
        display.done()
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    except KeyboardInterrupt:  # while the competitors flew, before the first trial: nothing to keep yet
        display.done()
        typer.echo("stopped before the first trial (while the competitors flew): nothing written", err=True)
        raise typer.Exit(130) from None
    display.done()
    paths = write_outputs(result, out or Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}-tune-{policy}")
    typer.echo(to_markdown(result))
    typer.echo(f"policy file: {paths.get('policy', '- (no feasible trial)')}; report: {paths['md']}, {paths['json']}")
    for e in result["errors"]:
        typer.echo(f"error: {e}", err=True)
    raise typer.Exit(130 if result["interrupted"] else 1 if result["errors"] else 0)
