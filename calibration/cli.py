"""Command line of calibration (the only module of calibration that knows Typer)."""

import typer

app = typer.Typer()
