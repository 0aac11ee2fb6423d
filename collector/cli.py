"""Command line of collector (the only module of collector that knows Typer)."""

import typer

app = typer.Typer()
