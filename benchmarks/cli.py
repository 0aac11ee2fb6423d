"""`robolabel bench ...` commands that need the whole stack; each prints a table or JSON."""

import typer

bench = typer.Typer()
