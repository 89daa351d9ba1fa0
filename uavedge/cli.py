"""The ``uavedge`` command line (typer).

Each service owns its sub-command group in its own ``cli.py``; this module only mounts them.
The edge group imports CasADi lazily inside its commands, so ``uavedge uav ...`` and
``uavedge netem ...`` run on a UAV image that has no CasADi.
"""

from __future__ import annotations

import typer

from edge_service.cli import app as edge_app
from edge_service.cli import bench_app
from netem_profiles.cli import app as netem_app
from uav_agent.cli import app as uav_app
from uavedge.keys import keygen_command
from uavedge.scenario_cli import app as scenario_app
from uavedge.scenario_cli import report_command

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
app.command("keygen")(keygen_command)
app.command("report")(report_command)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
