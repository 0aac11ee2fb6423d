"""Command line of datasets (the only module of datasets that knows Typer)."""

from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer()


@app.command("review")
def review(
    session: Annotated[Path, typer.Argument(help="The session folder to review.")],
    out: Annotated[Path, typer.Option("--out", help="Folder for the report (index.html).")],
    run: Annotated[
        str | None, typer.Option("--run", help="Labels run; default the newest.")
    ] = None,
) -> None:
    """Write a static HTML review of a labels run: overlays, rejections, statistics, IoU."""
    from datasets.review import build_report, summary_line

    index = build_report(session, out, run)
    typer.echo(f"{summary_line(index)}\nopen {index}")
