"""The ``uavedge`` command line (typer).

Each service owns its sub-command group in its own ``cli.py``; this module mounts them with the orchestration's
own groups (scenario, bench, report, keygen). The edge group imports CasADi lazily inside its commands, so
``uavedge uav ...`` and ``uavedge netem ...`` run on a UAV image that has no CasADi.
"""

from __future__ import annotations

from pathlib import Path

import typer

from edge_service.cli import app as edge_app
from experiments.cli_bench import app as bench_app
from experiments.cli_scenario import app as scenario_app
from experiments.cli_scenario import report_command
from netem_profiles.cli import app as netem_app
from uav_agent.cli import app as uav_app

app = typer.Typer(
    name="uavedge",
    help="Resilient edge control for 5G-connected drones: edge NMPC, onboard PID, KPI-driven switching.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
app.add_typer(edge_app, name="edge", help="The edge service: NMPC + delay-compensating estimator over UDP.")
app.add_typer(uav_app, name="uav", help="The UAV agent: simulated vehicle, onboard PID, KPI monitor, switch.")
app.add_typer(netem_app, name="netem", help="Network impairment profiles: list, show, relay (userspace), apply (tc).")
app.add_typer(scenario_app, name="scenario", help="Run, list and compare end-to-end scenarios.")
app.add_typer(bench_app, name="bench", help="Benchmarks that print their figures (and JSON with --json).")
app.command("report")(report_command)


@app.command("keygen")
def keygen_command(
    path: Path = typer.Argument(..., help="Where to write the key (created with mode 0600)."),
    force: bool = typer.Option(False, "--force", help="Replace an existing file."),
) -> None:
    """Write a fresh random 256-bit key for authenticating datagrams (mode 0600)."""
    from uavedge.keys import write_key

    try:
        p = write_key(path, overwrite=force)
    except FileExistsError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    typer.echo(f"wrote {p} (mode 0600)")


def main() -> None:
    app()


if __name__ == "__main__":
    main()
