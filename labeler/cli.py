"""Command line of labeler (the only module of labeler that knows Typer)."""

import typer

app = typer.Typer()
