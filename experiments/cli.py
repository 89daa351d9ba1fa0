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
    fleet: bool = typer.Option(
        False, "--fleet", help="Write a fleet secret (for the edge only): each UAV then gets its own derived key."
    ),
    uav: str | None = typer.Option(
        None, "--uav", help="Write the key of this uav_id, derived from the fleet secret given with --from."
    ),
    from_file: Path | None = typer.Option(None, "--from", help="The fleet secret to derive --uav's key from."),
) -> None:
    """Write a fresh random 256-bit shared key for authenticating datagrams (mode 0600); or, with --fleet, a
    fleet secret for the edge; or, with --uav ID --from FLEET, the key UAV ID flies with (HKDF-SHA256 of the
    fleet secret over its uav_id), which authenticates that uav_id only."""
    from uavedge import flags
    from uavedge.keys import KeyError_, write_fleet_secret, write_key, write_uav_key
    from uavedge.wire import uav_id_problem

    if fleet and (uav is not None or from_file is not None):
        flags.fail("--fleet", "writes a new fleet secret; derive a UAV's key with --uav ID --from FLEET instead")
    if (uav is None) != (from_file is None):
        flags.fail("--uav" if uav is None else "--from", "--uav ID and --from FLEET go together")
    if uav is not None and (problem := uav_id_problem(uav)) is not None:
        flags.fail("--uav", problem)
    try:
        if fleet:
            p, what = write_fleet_secret(path, overwrite=force), "fleet secret (for the edge only)"
        elif uav is not None and from_file is not None:
            p, what = write_uav_key(from_file, uav, path, overwrite=force), f"key of UAV {uav!r}"
        else:
            p, what = write_key(path, overwrite=force), "shared key"
    except FileExistsError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    except KeyError_ as exc:
        flags.fail("--from", str(exc))
    typer.echo(f"wrote {p}: {what} (mode 0600)")


def main() -> None:
    app()


if __name__ == "__main__":
    main()
