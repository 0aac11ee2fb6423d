"""Command line of labeler (the only module of labeler that knows Typer)."""

from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer()

MODEL_HELP = (
    "A pre-scanned background model: a colored point cloud (.ply/.pcd) of the empty "
    "workcell in workcell coordinates, for sessions without a background pass (placed with "
    "the session's workcell pose; the background of each view is rendered from it)."
)


NO_CONSENSUS_HELP = (
    "Keep the per-view labels alone: no round consensus (it runs by default on rounds whose "
    "views have camera poses)."
)


def _config(config: Path | None, model: Path | None, no_consensus: bool = False):
    """The labeler config of a command: the TOML file's [label] table, then --model and
    --no-consensus."""
    from labeler.config import load_config

    cfg = load_config(config)
    if no_consensus:
        cfg.consensus.enabled = False
    if model is not None:
        if not model.is_file():
            raise typer.BadParameter(f"{model}: no such model file", param_hint="--model")
        cfg.model_file = str(model.resolve())
    return cfg


@app.command("relabel")
def relabel_cmd(
    archives: Annotated[
        list[Path], typer.Argument(help="Sessions, or folders of sessions, to relabel.")
    ],
    run: Annotated[
        str | None,
        typer.Option(help="Labels run to write (default: relabel-VERSION-CONFIG-METHOD)."),
    ] = None,
    config: Annotated[
        Path | None,
        typer.Option(help="TOML file with a \\[label] table (see `robolabel config show`)."),
    ] = None,
    workers: Annotated[
        int | None, typer.Option(help="Local worker processes (default: one per core).")
    ] = None,
    scheduler: Annotated[
        str | None, typer.Option(help="Address of a running Dask scheduler, tcp://HOST:PORT.")
    ] = None,
    local_cluster: Annotated[
        bool, typer.Option("--local-cluster", help="Start a Dask LocalCluster for this run.")
    ] = False,
    skip_bad: Annotated[
        bool, typer.Option("--skip-bad", help="Report unreadable frames and label the rest.")
    ] = False,
    batch_size: Annotated[
        int,
        typer.Option(
            "--batch-size",
            help="Frames per task; where rounds get a consensus, whole rounds per task (as "
            "many as fit, at least one).",
        ),
    ] = 8,
    model: Annotated[Path | None, typer.Option("--model", help=MODEL_HELP)] = None,
    no_consensus: Annotated[bool, typer.Option("--no-consensus", help=NO_CONSENSUS_HELP)] = False,
) -> None:
    """Relabel sessions into a labels run, on every core or on a Dask cluster.

    Frames already labeled with the same config and inputs are skipped, so a killed run
    resumes with the same command."""
    from rich.console import Console

    from labeler.batch import RichRelabelProgress, print_summary, relabel

    if scheduler and local_cluster:
        raise typer.BadParameter("give --scheduler or --local-cluster, not both")
    console = Console()
    try:
        summary = relabel(
            archives, run, _config(config, model, no_consensus), workers, scheduler, local_cluster, skip_bad,
            RichRelabelProgress(console), batch_size,
        )  # fmt: skip
    except KeyboardInterrupt:
        console.print("[yellow]interrupted; the same command labels what is still missing[/]")
        raise typer.Exit(code=130) from None
    print_summary(summary, console)


@app.command("label")
def label_cmd(
    session: Annotated[Path, typer.Argument(help="Session folder to label.")],
    run: Annotated[
        str | None, typer.Option(help="Name of the new labels run (default: run-DATE-TIME).")
    ] = None,
    config: Annotated[
        Path | None,
        typer.Option(help="TOML file with a \\[label] table (see `robolabel config show`)."),
    ] = None,
    model: Annotated[Path | None, typer.Option("--model", help=MODEL_HELP)] = None,
    no_consensus: Annotated[bool, typer.Option("--no-consensus", help=NO_CONSENSUS_HELP)] = False,
) -> None:
    """Label every object frame of a session into a new labels run.

    Writes SESSION/labels/RUN/<pass>/view-NN/{mask.png, confidence.png, label.json} beside
    the captures and never overwrites a run; rejected frames are listed with their reason.
    Look at the result with `robolabel review SESSION --out report/`."""
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeRemainingColumn,
    )

    from labeler.run import label_session

    console = Console()
    cfg = _config(config, model, no_consensus)
    from labeler.calibration_check import calibration_check

    figures, warnings = calibration_check(session)
    console.print(figures)
    for w in warnings:
        console.print(f"[yellow]warning:[/] {w}")
    with Progress(
        TextColumn("[bold]label[/] {task.fields[frame]}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("rejected {task.fields[rejected]}"),
        TimeRemainingColumn(),
        console=console,
    ) as progress:
        task = progress.add_task("label", total=None, frame="building background model", rejected=0)
        rejected = 0

        def on_frame(result, i, total):
            nonlocal rejected
            where = f"{result.pass_name} view-{result.view:02d}"
            if result.bad_input:
                progress.console.print(f"[red]bad input[/] {where}: {result.bad_input}")
            elif not result.accepted:
                rejected += 1
                progress.console.print(f"[yellow]rejected[/] {where}: {result.reason}")
            progress.update(task, completed=i, total=total, frame=where, rejected=rejected)

        summary = label_session(session, run, cfg, on_frame)
    console.print(
        f"[green]labeled[/] {summary.labeled} frames into {summary.run_dir}: "
        f"{summary.accepted} accepted, {len(summary.rejected)} rejected, "
        f"{len(summary.bad_inputs)} bad inputs, {summary.seconds:.1f} s"
    )
    c = summary.consensus
    if "skipped" in c:
        console.print(f"round consensus skipped: {c['skipped']}")
    else:
        console.print(f"round consensus: {c.get('rounds', 0)} rounds, {c.get('seconds', 0):.1f} s")
    if summary.overlays is not None:
        console.print(f"mask overlays (one sheet per round): {summary.overlays}")


def config_sections() -> dict[str, object]:
    from labeler.config import LabelerConfig

    cfg = LabelerConfig()
    sections: dict[str, object] = {
        "label": {
            "model_file": cfg.model_file,
            "interior": cfg.interior,
            "open_faces_margin_m": cfg.open_faces_margin_m,
            "require_background_frame": cfg.require_background_frame,
        }
    }
    for name in ("pipeline2d", "pipeline3d", "fuse", "quality", "consensus"):
        sections[f"label.{name}"] = getattr(cfg, name)
    return sections
