"""Placeholder: the scenario command group and `uavedge report`."""
import typer

app = typer.Typer(no_args_is_help=True)


def report_command(run_dir: str) -> None:
    """Regenerate the plots of a run folder."""
    raise typer.Exit(2)
