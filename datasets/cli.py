"""Command line of datasets (the only module of datasets that knows Typer): import, export,
review. Commands parse, call the library and print."""

from pathlib import Path
from typing import Annotated

import typer

from calibration.cli import calibrate as calibrate_app

app = typer.Typer()


@app.command("import")
def import_cmd(
    fmt: Annotated[str, typer.Argument(metavar="FORMAT", help="apc2016 or images.")],
    src: Annotated[Path, typer.Argument(help="The folder to import.")],
    out: Annotated[Path, typer.Option("--out", help="The new session folder.")],
    background: Annotated[
        Path | None,
        typer.Option(
            help="Folder of empty-workcell frames of the same viewpoints (the background pass)."
        ),
    ] = None,
    objects: Annotated[
        list[str] | None,
        typer.Option("--object", help="images: an object placed in the frames (repeat)."),
    ] = None,
    camera: Annotated[
        Path | None,
        typer.Option(
            help="images: the camera file (e.g. from `robolabel calibrate intrinsics`, or a "
            "plain-text 3x3 K) instead of SRC/camera.json."
        ),
    ] = None,
    depth_scale: Annotated[
        float | None,
        typer.Option(
            "--depth-scale",
            help="images: meters per unit of the depth PNGs (0.001 = mm, 0.0001 = 0.1 mm); "
            "default: the camera file's, else 0.001.",
        ),
    ] = None,
    depth_range: Annotated[
        tuple[float, float] | None,
        typer.Option(
            "--depth-range",
            metavar="MIN MAX",
            help="images: meters where the first frame's median depth must lie (a check of "
            "the depth unit; default 0.1 5). The session stores depth up to 6.55 m.",
        ),
    ] = None,
) -> None:
    """Import another archive as a session (apc2016 scenes, or images: image pairs).

    apc2016: an APC 2016 scene folder (or a folder of scenes); images: a folder of color
    (PNG or JPEG) and 16-bit depth PNG pairs with a camera file (camera.json or .yaml,
    ROS's camera_info.yaml, a 3x3 K in camera.txt; datasets/importers/images.py lists the
    layouts)."""
    from datasets.errors import SessionError
    from datasets.importers import import_archive
    from datasets.session import Session

    options = {}
    if background is not None:
        options["background"] = background
    if objects:
        if fmt != "images":
            raise SessionError(
                f"--object applies to the images format; {fmt} reads its object list from the source"
            )
        options["objects"] = list(objects)
    if camera is not None:
        if fmt != "images":
            raise SessionError(f"--camera applies to the images format; {fmt} has its own")
        options["camera"] = camera
    if depth_scale is not None:
        if fmt != "images":
            raise SessionError(f"--depth-scale applies to the images format; {fmt} has its own")
        options["depth_scale"] = depth_scale
    if depth_range is not None:
        if fmt != "images":
            raise SessionError(f"--depth-range applies to the images format; {fmt} has its own")
        options["depth_range"] = tuple(depth_range)
    if camera is not None:  # the folder need not hold a camera file of its own
        from datasets.importers.images import import_images

        path = import_images(src, out, **options)
    else:
        path = import_archive(fmt, src, out, **options)
    sessions = (
        [path]
        if Session.is_session(path)
        else sorted(p for p in path.iterdir() if Session.is_session(p))
    )
    for p in sessions:
        s = Session.open(p)
        n_bg = len(s.captures("background"))
        typer.echo(
            f"{p}: {len(s.object_captures())} object frames in {len(s.round_passes())} round(s), "
            f"{n_bg} background frames, objects: {', '.join(s.meta.get('objects', [])) or 'none'}"
        )


@app.command("export")
def export_cmd(
    sessions: Annotated[
        list[Path], typer.Argument(help="Session folders, or folders of sessions.")
    ],
    fmt: Annotated[str, typer.Option("--format", help="hdf5, webdataset, bop or coco.")],
    out: Annotated[Path, typer.Option("--out", help="A new (or empty) folder for the shards.")],
    run: Annotated[
        str | None, typer.Option(help="Labels run; default the newest of each session.")
    ] = None,
    min_quality: Annotated[
        float | None,
        typer.Option("--min-quality", help="Leave out accepted frames of lower quality."),
    ] = None,
    split: Annotated[
        str,
        typer.Option(
            help="Fractions of rounds per split, e.g. train=0.9,val=0.1 (split by round)."
        ),
    ] = "train=1",
    shard_size: Annotated[int, typer.Option("--shard-size", help="Frames per shard.")] = 1000,
    skip_bad: Annotated[
        bool,
        typer.Option("--skip-bad", help="Go on past unreadable frames or sessions and list them."),
    ] = False,
    hdf5_layout: Annotated[
        str | None,
        typer.Option(
            "--hdf5-layout",
            help="hdf5 images: png (default; the session's PNG bytes as they are, fastest) or "
            "array (decoded pixels, no decode on read).",
        ),
    ] = None,
    rgb_compression: Annotated[
        str | None,
        typer.Option(
            "--rgb-compression",
            help="hdf5 --hdf5-layout array rgb: lzf (default), gzip (smaller, slower), none "
            "(fastest; sensor RGB compresses ~10%).",
        ),
    ] = None,
    labels: Annotated[
        str,
        typer.Option(
            "--labels",
            help="auto: the labels run's masks; gt (simulator sessions): the same frames with "
            "the simulator's exact masks from gt/ and full confidence.",
        ),
    ] = "auto",
) -> None:
    """Export the accepted frames of labeled sessions as training shards (streaming)."""
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeRemainingColumn,
    )

    from datasets.exporters import ExportOptions, export, get_exporter, parse_split

    get_exporter(fmt)  # an unknown format fails before any work
    options = ExportOptions(
        run=run,
        min_quality=min_quality,
        split=parse_split(split),
        shard_size=shard_size,
        skip_bad=skip_bad,
        labels=labels,
        format_options={
            k: v
            for k, v in (("layout", hdf5_layout), ("rgb_compression", rgb_compression))
            if v is not None and fmt == "hdf5"
        },
    )

    class _Bar:
        def __init__(self) -> None:
            self.p = Progress(
                TextColumn(f"export {fmt}"),
                BarColumn(),
                MofNCompleteColumn(),
                TimeRemainingColumn(),
                console=Console(stderr=True),
                transient=True,
            )

        def start(self, total: int) -> None:
            self.p.start()
            self.task = self.p.add_task("frames", total=total)

        def advance(self, n: int = 1) -> None:
            self.p.advance(self.task, n)

        def stop(self) -> None:
            self.p.stop()

    result = export(sessions, fmt, out, options, _Bar())
    index = result.index
    for name, info in index["splits"].items():
        typer.echo(
            f"{name}: {info['frames']} frames from {len(info['rounds'])} rounds in {len(info['shards'])} shards"
        )
    f = index["filtered"]
    typer.echo(
        f"left out: {f['rejected']} rejected, {f['below_min_quality']} below --min-quality, {f['unlabeled']} unlabeled"
    )
    if index["skipped"]:
        typer.echo(f"skipped {len(index['skipped'])} bad input(s):")
        for s in index["skipped"]:
            typer.echo(f"  {s['what']}: {s['reason']}")
    typer.echo(f"wrote {out / 'index.json'}")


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


@calibrate_app.command("workcell")
def calibrate_workcell_cmd(
    session: Annotated[Path, typer.Argument(help="A session with a background pass.")],
    model: Annotated[
        str,
        typer.Option(
            help="The workcell model: sim (the simulator's), box (the interior box of the "
            "session's workcell size), box:W,D,H (m), or a pre-scanned .ply/.pcd in workcell "
            "coordinates."
        ),
    ] = "sim",
    out: Annotated[
        Path | None, typer.Option(help="Also write a workcell pose file (collect --workcell-pose).")
    ] = None,
    dry_run: Annotated[
        bool, typer.Option("--dry-run", help="Print the figures, write nothing.")
    ] = False,
) -> None:
    """The workcell's pose from a session's background pass, written into the session.

    Registers the workcell model to the background cloud fused from every background view
    (global registration, then ICP from the session's pose), prints the fitness and the
    residual, and writes the pose as a new session version (the old pose is kept in the
    journal). Also prints the background spread (how far the same walls lie in different
    views) and warns when it points at a calibration to redo. Label the session afterwards."""
    from rich.console import Console

    from datasets.workcell_pose import calibrate_session_workcell

    console = Console()
    result = calibrate_session_workcell(session, model, out, dry_run)
    console.print(result.fit.describe())
    console.print(result.spread.describe())
    for w in result.spread.warnings():
        console.print(f"[yellow]warning:[/] {w}")
    T = result.fit.T_world_workcell
    where = "nothing written (--dry-run)" if dry_run else f"session version {result.version}"
    console.print(
        f"[green]workcell pose[/] t = {[round(v, 4) for v in T[:3, 3].tolist()]} m: {where}"
        + (f", and {out}" if out and not dry_run else "")
    )
