"""``uavedge bench mpc|edge|lab|wire|live``: benchmarks that print their figures (and JSON with --json)."""

from __future__ import annotations

import json

import typer

from edge_service.control import SOLVERS
from uavedge import flags
from uavedge.params import MPC_HORIZON
from uavedge.wire import MAX_PLAN_ROWS

app = typer.Typer(
    no_args_is_help=True, add_completion=False, help="Benchmarks that print their figures (and JSON with --json)."
)

SOLVER_HELP = (
    "NMPC solver: 'rti' (real-time path: one Gauss-Newton SQP iteration per sample as compiled C, QP by HPIPM), "
    "'rti-sx' (the same on CasADi's SX virtual machine and conic interface: the baseline), 'rti-primal' (compiled, "
    "primal-only warm start) or 'ipopt' (reference: full NLP solve)."
)


@app.command("mpc")
def bench_mpc_command(
    horizon: int = typer.Option(MPC_HORIZON, "--horizon", help="Prediction horizon N."),
    seconds: float | None = typer.Option(
        None, "--seconds", help="Closed-loop duration (s of simulated time; default 30, obstacles 55: its whole route)."
    ),
    solvers: str = typer.Option(
        "rti,rti-primal,rti-sx,ipopt", "--solvers", help="Comma-separated solver names to compare (same run)."
    ),
    mission: str = typer.Option(
        "circle", "--mission", help="circle, figure8 (most of the tilt authority), obstacles (keep-out zones), ..."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object instead of a table."),
) -> None:
    """Solve times (median, p99, max) and tracking RMSE of each solver, same closed loop, same process."""
    from uavedge.mission_file import load_mission

    flags.in_range(horizon, "--horizon", 2, MAX_PLAN_ROWS)
    try:
        m = load_mission(mission)
    except ValueError as exc:
        flags.fail("--mission", str(exc))
    if seconds is not None and not seconds > m.lead_in_s:
        flags.fail("--seconds", f"must be > {m.lead_in_s:g} (the mission's lead-in)")
    names = [s.strip() for s in solvers.split(",") if s.strip()]
    for n in names:
        flags.choice(n, "--solvers", SOLVERS)
    from experiments.bench import bench_mpc, format_mpc

    result = bench_mpc(names, horizon, seconds, mission)
    typer.echo(json.dumps(result) if as_json else format_mpc(result))


@app.command("edge")
def bench_edge_command(
    uavs: int = typer.Option(20, "--uavs", help="Number of simulated UAV agents."),
    seconds: float = typer.Option(10.0, "--seconds", help="Measurement duration per run (s)."),
    solver: str = typer.Option("rti", "--solver", help=SOLVER_HELP),
    horizon: int = typer.Option(MPC_HORIZON, "--horizon", help="Prediction horizon N."),
    workers: int = typer.Option(1, "--workers", help="`edge serve --workers W`: edge processes on the one port."),
    compare_workers: str | None = typer.Option(
        None,
        "--compare-workers",
        help="Comma-separated W values (1,2): the same fleet against each, side by side.",
    ),
    threads: int | None = typer.Option(None, "--threads", help="`edge serve --threads`: solver threads per process."),
    find_max: bool = typer.Option(False, "--find-max", help="Search the largest M with < 1% missed deadlines."),
    compare_solvers: str | None = typer.Option(
        None,
        "--compare-solvers",
        help="Comma-separated solvers (rti,rti-sx): the same fleet against each, runs interleaved; the last is "
        "the baseline of the CPU ratios. SOLVER:WHERE runs it with `edge serve --solves WHERE` (rti:pool).",
    ),
    repeat: int = typer.Option(
        1, "--repeat", help="Run the configuration R times (a fresh edge each): the median and spread over them."
    ),
    max_uavs: int = typer.Option(64, "--max-uavs", help="Upper bound of the --find-max search."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object instead of a table."),
) -> None:
    """Drive M real UAV agents at 20 Hz over loopback UDP against one `uavedge edge serve` subprocess (with W
    worker processes): commands/s, missed deadlines, the edge's CPU per command and the UAVs per core it implies."""
    flags.in_range(uavs, "--uavs", 1, 500)
    flags.positive(seconds, "--seconds")
    flags.choice(solver, "--solver", SOLVERS)
    flags.in_range(horizon, "--horizon", 2, MAX_PLAN_ROWS)
    flags.in_range(max_uavs, "--max-uavs", 1, 500)
    flags.in_range(workers, "--workers", 1, 64)
    flags.in_range(repeat, "--repeat", 1, 100)
    if threads is not None:
        flags.in_range(threads, "--threads", 0, 64)
    compare: list[int] = []
    if compare_workers is not None:
        try:
            compare = [int(w) for w in compare_workers.split(",") if w.strip()]
        except ValueError:
            flags.fail("--compare-workers", f"not a comma-separated list of integers: {compare_workers!r}")
        if not compare:
            flags.fail("--compare-workers", "give at least one W")
        for w in compare:
            flags.in_range(w, "--compare-workers", 1, 64)
        if find_max:
            flags.fail("--compare-workers", "use --find-max with --workers W, one W per invocation")
    solvers: list[str] = []
    if compare_solvers is not None:
        solvers = [x.strip() for x in compare_solvers.split(",") if x.strip()]
        if len(solvers) < 2:
            flags.fail("--compare-solvers", "give at least two solvers")
        from edge_service.server import SOLVES_ON

        for x in solvers:
            name, colon, where = x.partition(":")
            flags.choice(name, "--compare-solvers", SOLVERS)
            if colon:
                flags.choice(where, "--compare-solvers", SOLVES_ON)
        if len(set(solvers)) < len(solvers):
            flags.fail("--compare-solvers", "a solver is given twice")
        if find_max or compare:
            flags.fail("--compare-solvers", "not with --find-max or --compare-workers")
    if find_max and repeat > 1:
        flags.fail("--repeat", "not with --find-max (each step of the search is one run)")
    from experiments.bench import bench_edge, find_max_uavs, format_edge, repeat_edge
    from experiments.bench import compare_solvers as compare_solver_runs
    from experiments.bench import compare_workers as compare_runs

    if solvers:
        result = compare_solver_runs(uavs, seconds, solvers, horizon, repeat, workers=workers, threads=threads)
    elif compare:
        result = compare_runs(uavs, seconds, solver, horizon, compare, threads, repeat=repeat)
    elif find_max:
        result = find_max_uavs(seconds, solver, horizon, max_uavs, workers, threads)
    elif repeat > 1:
        result = repeat_edge(uavs, seconds, solver, horizon, repeat, workers=workers, threads=threads)
    else:
        result = bench_edge(uavs, seconds, solver, horizon, workers=workers, threads=threads)
    typer.echo(json.dumps(result) if as_json else format_edge(result))


@app.command("lab")
def bench_lab_command(
    profile: str = typer.Option("paper-latency", "--profile", help="The profile of the timed run."),
    policy: str = typer.Option("resilient", "--policy", help="The policy of the timed run."),
    sweep_runs: int = typer.Option(4, "--sweep-runs", help="Runs of the small sweep timed at each --jobs."),
    jobs: list[int] = typer.Option([1, 2], "--jobs", help="Process-pool sizes to time the sweep with (repeat)."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object instead of a table."),
) -> None:
    """The virtual-time lab's speed: one whole run with the real RTI MPC (wall and CPU time), then a sweep's
    throughput at each --jobs, side by side in this process."""
    from experiments.bench import bench_lab, format_lab

    flags.in_range(sweep_runs, "--sweep-runs", 1, 1000)
    for j in jobs:
        flags.in_range(j, "--jobs", 1, 256)
    result = bench_lab(profile, policy, sweep_runs, tuple(jobs))
    typer.echo(json.dumps(result) if as_json else format_lab(result))


@app.command("wire")
def bench_wire_command(
    datagrams: int = typer.Option(2000, "--datagrams", help="Forged datagrams per round (state-sized; 8 KB: a tenth)."),
    rounds: int = typer.Option(7, "--rounds", help="Interleaved rounds (before, after, ...); the median is reported."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object instead of a table."),
) -> None:
    """What a forged datagram costs an edge with a fleet secret: wire version 2's order (decode, derive and cache,
    then the tag; the baseline, as on main before issue 20) against version 3's (the tag first), same process."""
    from experiments.bench_wire import bench_wire, format_wire

    flags.in_range(datagrams, "--datagrams", 100, 1_000_000)
    flags.in_range(rounds, "--rounds", 1, 1000)
    result = bench_wire(datagrams, rounds)
    typer.echo(json.dumps(result) if as_json else format_wire(result))


@app.command("live")
def bench_live_command(
    seconds: float = typer.Option(10.0, "--seconds", help="Mission seconds of each flight."),
    rounds: int = typer.Option(3, "--rounds", help="Rounds of the three flights (none, reader, stalled)."),
    rate: float = typer.Option(50.0, "--rate", help="The agent's control (and sensor) rate, Hz."),
    mission: str = typer.Option("circle", "--mission", help="The mission flown (a named one or a file)."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object instead of a table."),
) -> None:
    """What the live view costs the control loop: real `uav fly` flights against one real edge with no live view,
    with a Foxglove client that reads everything and with one that never reads, interleaved in rounds; the p99
    control tick jitter of each side by side (from the agents' logs), their CPU and memory."""
    from uav_agent.cli import live_flag
    from uavedge.mission_file import load_mission

    flags.positive(seconds, "--seconds")
    flags.in_range(rounds, "--rounds", 1, 100)
    flags.in_range(rate, "--rate", 1, 500, "Hz")
    try:
        load_mission(mission)
    except ValueError as exc:
        flags.fail("--mission", str(exc))
    live_flag("0", "--live")  # the SDK the flights need (a usage error naming what to install)
    from experiments.bench_live import bench_live, format_live

    result = bench_live(seconds, rounds, rate, mission)
    typer.echo(json.dumps(result) if as_json else format_live(result))
