"""`uavedge scenario run|list|compare` and `uavedge report DIR`."""

from __future__ import annotations

import time
from pathlib import Path

import typer

app = typer.Typer(no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False)


def _profile_or_exit(name: str, flag: str = "PROFILE"):
    from netem_profiles.profile import ProfileError
    from uavedge.scenario import load_profile

    try:
        return load_profile(name)
    except ProfileError as exc:
        typer.echo(f"error: {flag}: {exc}", err=True)
        raise typer.Exit(2) from None


def _check_common(mission: str, duration: float | None) -> None:
    from uavedge.missions import MISSIONS

    if mission not in MISSIONS:
        typer.echo(f"error: --mission: unknown mission {mission!r}; choose one of {', '.join(MISSIONS)}", err=True)
        raise typer.Exit(2)
    if duration is not None and duration <= 0:
        typer.echo("error: --duration: must be > 0 seconds", err=True)
        raise typer.Exit(2)


def _check_plant(plant: str) -> str:
    from uavedge.scenario import PLANTS

    if plant not in PLANTS:
        typer.echo(f"error: --plant: unknown plant {plant!r}; choose one of {', '.join(PLANTS)}", err=True)
        raise typer.Exit(2)
    return plant


def _extra_args(wind: str | None, gust: float | None, agent_arg: list[str]) -> tuple[str, ...]:
    """Agent flags that come after the plant's own (so --gust overrides the plant's gusts)."""
    out: list[str] = []
    if wind is not None:
        out += ["--wind", wind]
    if gust is not None:
        if gust < 0:
            typer.echo("error: --gust: must be >= 0", err=True)
            raise typer.Exit(2)
        out += ["--gust", f"{gust:g}"]
    for a in agent_arg:
        out += a.split()
    return tuple(out)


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


@app.command("run")
def run_command(
    profile: str = typer.Argument(..., help="A shipped netem profile (see `uavedge netem list`) or a TOML path."),
    policy: str = typer.Option(
        "resilient", "--policy", help="The agent's switch policy (e.g. resilient, paper, edge-only, timeout)."
    ),
    mission: str = typer.Option("circle", "--mission", help="hover, circle (the paper's) or waypoints."),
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
) -> None:
    """Fly one scenario: edge serve, netem relay and uav fly as separate processes over loopback UDP.

    Writes telemetry.csv, the three logs, summary.json and plots/ to the run folder and prints a summary.
    Exits 0 if every process exited cleanly, 1 if not, 130 if interrupted.
    """
    from uavedge.scenario import RunConfig, run_sync, summary_table

    _check_common(mission, duration)
    _profile_or_exit(profile)
    if start_delay < 0:
        typer.echo("error: --start-delay: must be >= 0", err=True)
        raise typer.Exit(2)
    cfg = RunConfig(
        profile=profile,
        policy=policy,
        mission=mission,
        duration_s=duration,
        seed=seed,
        out_dir=out,
        solver=solver,
        fallback=fallback,
        start_delay_s=start_delay,
        plots=not no_plots,
        plant=_check_plant(plant),
        agent_args=_extra_args(wind, gust, agent_arg),
        edge_args=tuple(w for a in edge_arg for w in a.split()),
    )
    summary = run_sync(cfg, progress=not quiet)
    typer.echo(summary_table(summary))
    if summary.get("interrupted"):
        raise typer.Exit(130)
    raise typer.Exit(0 if summary.get("ok") else 1)


@app.command("list")
def list_command() -> None:
    """The named scenarios: the paper's experiments and ours, with profile, policies, duration and target."""
    from uavedge.scenario import SCENARIOS, load_profile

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
    policy: list[str] = typer.Option([], "--policy", help="A policy to run on every --profile (repeat for more)."),
    scenario: list[str] = typer.Option(
        [],
        "--scenario",
        help="A named scenario (see `scenario list`): its "
        "profile with each of its policies (repeat for more; 'paper' = the "
        "paper's four experiments).",
    ),
    seeds: int = typer.Option(1, "--seeds", help="Seeds per combination (1..N)."),
    duration: float | None = typer.Option(None, "--duration", help="Mission seconds (default: each profile's)."),
    mission: str = typer.Option("circle", "--mission", help="hover, circle or waypoints."),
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
) -> None:
    """Run every profile x policy x seed one after another; write compare.md and compare.csv.

    Example: `uavedge scenario compare --profile paper-latency --policy resilient --policy edge-only`.
    """
    from uavedge.compare import combinations, run_compare, to_markdown
    from uavedge.scenario import PAPER_EXPERIMENTS, SCENARIOS, summary_table

    _check_common(mission, duration)
    if seeds < 1:
        typer.echo("error: --seeds: must be >= 1", err=True)
        raise typer.Exit(2)
    names: list[str] = []
    for s in scenario:
        if s == "paper":
            names += list(PAPER_EXPERIMENTS)
        elif s in SCENARIOS:
            names.append(s)
        else:
            typer.echo(
                f"error: --scenario: unknown scenario {s!r}; choose paper or one of {', '.join(SCENARIOS)}", err=True
            )
            raise typer.Exit(2)
    if bool(profile) != bool(policy):
        typer.echo("error: --profile and --policy go together (give at least one of each)", err=True)
        raise typer.Exit(2)
    if not profile and not names:
        typer.echo("error: --profile/--policy or --scenario: nothing to run", err=True)
        raise typer.Exit(2)
    for p in profile:
        _profile_or_exit(p, "--profile")
    out_dir = out or Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}-compare"
    rows = run_compare(
        combinations(list(profile), list(policy), names),
        seeds,
        out_dir,
        duration_s=duration,
        mission=mission,
        solver=solver,
        progress=not quiet,
        plant=_check_plant(plant),
        agent_args=_extra_args(wind, gust, agent_arg),
        edge_args=tuple(w for a in edge_arg for w in a.split()),
        on_result=lambda s: typer.echo(summary_table(s) + "\n"),
    )
    typer.echo(to_markdown(rows))
    typer.echo(f"tables: {out_dir / 'compare.md'}, {out_dir / 'compare.csv'}")
    raise typer.Exit(0 if all(r["ok"] for r in rows) else 1)


def report_command(
    run_dir: Path = typer.Argument(..., help="A run folder (with telemetry.csv), as written by `scenario run`."),
) -> None:
    """Regenerate the plots of a run folder: Fig. 3-7 of the paper and SINR against s_th."""
    from uavedge.report import report_run

    try:
        paths = report_run(run_dir)
    except FileNotFoundError as exc:
        typer.echo(f"error: RUN_DIR: {exc}", err=True)
        raise typer.Exit(2) from None
    for p in paths:
        typer.echo(str(p))
