"""The ``uavedge`` command line (typer).

Each service owns its sub-command group in its own ``cli.py``; this module mounts them with the orchestration's
own groups (scenario, bench, report, keygen). The edge group imports CasADi lazily inside its commands, so
``uavedge uav ...`` and ``uavedge netem ...`` run on a UAV image that has no CasADi.

``main`` mounts only the group its command line names (``uavedge uav fly ...`` never imports the edge's, the
scenarios' or the benches' command modules: mounting takes 0.26 s of CPU instead of 0.33 for ``uav``, 0.15 for
``edge``, 0.08 for ``netem``, means of 5 here); ``app`` (and ``uavedge --help``, or a command that is not a group)
has them all.
"""

from __future__ import annotations

import functools
import importlib
import sys
from collections.abc import Sequence
from pathlib import Path

import typer

# name -> (the module whose ``app`` is the group, its help line)
GROUPS = {
    "edge": ("edge_service.cli", "The edge service: NMPC + delay-compensating estimator over UDP."),
    "uav": ("uav_agent.cli", "The UAV agent: simulated vehicle, onboard PID, KPI monitor, switch."),
    "netem": ("netem_profiles.cli", "Network impairment profiles: list, show, relay (userspace), apply (tc)."),
    "scenario": ("experiments.cli_scenario", "Run, list and compare end-to-end scenarios."),
    "bench": ("experiments.cli_bench", "Benchmarks that print their figures (and JSON with --json)."),
}


def root(groups: Sequence[str] = tuple(GROUPS), report: bool = True) -> typer.Typer:
    """The ``uavedge`` command with these groups mounted (and ``report``), ``keygen`` always."""
    cli = typer.Typer(
        name="uavedge",
        help="Resilient edge control for 5G-connected drones: edge NMPC, onboard PID, KPI-driven switching.",
        no_args_is_help=True,
        add_completion=False,
        pretty_exceptions_enable=False,
    )
    cli.callback()(_group)  # a group even with one command mounted (``uavedge keygen PATH``, not ``uavedge PATH``)
    for name in groups:
        module, help_ = GROUPS[name]
        cli.add_typer(importlib.import_module(module).app, name=name, help=help_)
    if report:
        from experiments.cli_scenario import report_command

        cli.command("report")(report_command)
    cli.command("keygen")(keygen_command)
    return cli


def _group() -> None:
    pass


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


@functools.cache
def _whole() -> typer.Typer:
    return root()


def __getattr__(name: str) -> typer.Typer:
    """``app``: the whole command (built on first use, so that ``main`` imports only the group it runs)."""
    if name != "app":
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return _whole()


def main() -> None:
    first = sys.argv[1] if len(sys.argv) > 1 else None
    if first in GROUPS:
        root([first], report=False)()
    elif first == "keygen":
        root([], report=False)()
    else:
        root()()


if __name__ == "__main__":
    main()
