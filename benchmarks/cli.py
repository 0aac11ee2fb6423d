"""`robolabel bench ...` commands that need the whole stack; each prints a table or JSON."""

import json
from typing import Annotated

import typer

bench = typer.Typer()


@bench.command("export")
def bench_export_cmd(
    frames: Annotated[int, typer.Option(help="Frames per throughput run.")] = 150,
    memory_frames: Annotated[
        str, typer.Option("--memory-frames", help="Two archive sizes for the peak-RSS runs.")
    ] = "60,600",
    shard_size: Annotated[int, typer.Option("--shard-size", help="Frames per shard.")] = 50,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Export throughput per format on one core at 640x480, and peak memory.

    Frames/s of the whole export and of the writer alone, and peak RSS for two archive
    sizes (memory must not grow with the frame count)."""
    from benchmarks.export import bench_export

    try:
        small, large = (int(v) for v in memory_frames.split(","))
    except ValueError:
        raise typer.BadParameter(
            "expected two frame counts like 60,600", param_hint="--memory-frames"
        ) from None
    result = bench_export(frames=frames, memory_frames=(small, large), shard_size=shard_size)
    if as_json:
        typer.echo(json.dumps(result, indent=2))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table("format", "fps (export)", "fps (writer)", "bytes/frame", title=(
        f"export, one core, {result['width']}x{result['height']}: {result['input']}"))  # fmt: skip
    for name, r in result["formats"].items():
        table.add_row(name, f"{r['fps']:.0f}", f"{r['write_fps']:.0f}", f"{r['bytes_per_frame']:,}")
    console = Console()
    console.print(table)
    runs = next(iter(result["memory"].values()), {})
    mem = Table("format", *runs, title="export memory: peak RSS MB (export's own MB)")
    for name, m in result["memory"].items():
        mem.add_row(name, *(f"{v['peak_rss_mb']:.0f} ({v['export_mb']:+.1f})" for v in m.values()))
    console.print(mem)


@bench.command("relabel")
def bench_relabel_cmd(
    frames: Annotated[int, typer.Option(help="Object frames in the generated archive.")] = 600,
    archive: Annotated[
        str | None, typer.Option(help="Folder for the cached archive (default ~/.cache/robolabel).")
    ] = None,
    repeat: Annotated[
        int, typer.Option(help="Interleaved rounds; each configuration's fastest is kept.")
    ] = 1,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Relabel throughput: 1 and 2 local workers and a 2-worker Dask LocalCluster.

    One run on the same archive: frames/s, the ratios, peak RSS per worker, and the
    projected time for the paper's 136,575 frames."""
    from pathlib import Path

    from benchmarks.relabel import bench_relabel

    if frames < 1:
        raise typer.BadParameter(f"expected >= 1 frames, got {frames}", param_hint="--frames")
    if repeat < 1:
        raise typer.BadParameter(f"expected >= 1 rounds, got {repeat}", param_hint="--repeat")
    result = bench_relabel(frames=frames, archive=Path(archive) if archive else None,
                           repeat=repeat)  # fmt: skip
    if as_json:
        typer.echo(json.dumps(result, indent=2))
        return
    from rich.console import Console
    from rich.table import Table

    console = Console()
    title = (f"relabel {result['frames']} frames ({result['sessions']} sessions, "
             f"{result['resolution']}), {result['cpus']} CPUs")  # fmt: skip
    table = Table("run", "workers", "fps", "steady fps", "CPU ms/frame", "wall s", "load",
                  title=title)  # fmt: skip
    mem = Table("run", "worker", "tasks", "peak MB first task", "last task", "max",
                title="peak RSS per worker (VmHWM per task)")  # fmt: skip
    for name, r in result["runs"].items():
        table.add_row(name, str(r["workers"]), f"{r['fps']:.2f}", f"{r['label_fps']:.2f}",
                      f"{r['cpu_ms_per_frame']:.0f}", f"{r['wall_s']:.1f}",
                      f"{r['loadavg_1min_after']:.1f}")  # fmt: skip
        for m in r["memory"]:
            mem.add_row(name, m["worker"], str(m["tasks"]), f"{m['first_task_peak_mb']:.0f}",
                        f"{m['last_task_peak_mb']:.0f}", f"{m['max_peak_mb']:.0f}")  # fmt: skip
    console.print(table)
    console.print(mem)
    ratios, proj = result["ratios"], result["projection"]
    console.print(f"2 workers / 1 worker: {ratios['pool2_over_pool1']:.2f}x, steady "
                  f"{ratios['steady_pool2_over_pool1']:.2f}x (target >= 1.8)")  # fmt: skip
    console.print(f"LocalCluster / pool: {ratios['cluster2_over_pool2']:.2f}, steady "
                  f"{ratios['steady_cluster2_over_pool2']:.2f} (target within 10%)")  # fmt: skip
    console.print(f"136,575 frames here at {proj['at_fps']:.2f} frames/s: {proj['hours']:.1f} h")
