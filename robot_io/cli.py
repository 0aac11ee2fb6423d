"""Command line of robot_io (the only module of robot_io that knows Typer)."""

import typer

app = typer.Typer()
