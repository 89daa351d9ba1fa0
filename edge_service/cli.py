"""Placeholder: the edge command group (serve) and the bench group."""
import typer

app = typer.Typer(no_args_is_help=True)
bench_app = typer.Typer(no_args_is_help=True)
