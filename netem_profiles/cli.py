"""Placeholder: the netem command group (list, show, relay, apply, import-trace)."""
import typer

app = typer.Typer(no_args_is_help=True)
