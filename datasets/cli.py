"""Command line of datasets (the only module of datasets that knows Typer)."""

import typer

app = typer.Typer()
