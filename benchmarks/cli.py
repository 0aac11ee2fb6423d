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
    runs: Annotated[
        int, typer.Option("--runs", help="Runs per format; the rates are their median.")
    ] = 3,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Export throughput per format on one core at 640x480, and peak memory.

    Frames/s of the whole export and of the writer alone (the median of --runs runs, the
    formats in turn), and peak RSS for two archive sizes (memory must not grow with the
    frame count)."""
    from benchmarks.export import bench_export

    try:
        small, large = (int(v) for v in memory_frames.split(","))
    except ValueError:
        raise typer.BadParameter(
            "expected two frame counts like 60,600", param_hint="--memory-frames"
        ) from None
    if runs < 1:
        raise typer.BadParameter(f"expected at least 1, got {runs}", param_hint="--runs")
    result = bench_export(
        frames=frames, memory_frames=(small, large), shard_size=shard_size, runs=runs
    )
    if as_json:
        typer.echo(json.dumps(result, indent=2))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table("format", "fps (export)", "target", "fps (writer)", "bytes/frame", title=(
        f"export, one core, {result['width']}x{result['height']}, median of {runs} runs: "
        f"{result['input']}"))  # fmt: skip
    targets, met = result["target"]["formats_fps"], result["target"]["met_formats_fps"]
    for name, r in result["formats"].items():
        want = "" if name not in targets else (
            f"{'[green]' if met[name] else '[red]'}>= {targets[name]}[/]")  # fmt: skip
        table.add_row(name, f"{r['fps']:.0f}", want, f"{r['write_fps']:.0f}",
                      f"{r['bytes_per_frame']:,}")  # fmt: skip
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
        int,
        typer.Option(
            help="Rounds, alternately forward and reversed; the ratios are the geometric "
            "mean of each round's ratios, the rates each configuration's fastest round."
        ),
    ] = 4,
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
             f"{result['resolution']}, {result['cpus']} CPUs): fastest of "
             f"{len(result['round_ratios'])} rounds")  # fmt: skip
    table = Table("run", "workers", "fps", "steady fps", "CPU ms/frame", "wall s", "load",
                  title=title)  # fmt: skip
    mem = Table("run", "worker", "batches", "peak MB at batch 1, 2, 4, ...", "last", "max",
                title="peak RSS per worker (VmHWM per task)")  # fmt: skip
    for name, r in result["runs"].items():
        table.add_row(name, str(r["workers"]), f"{r['fps']:.2f}", f"{r['label_fps']:.2f}",
                      f"{r['cpu_ms_per_frame']:.0f}", f"{r['wall_s']:.1f}",
                      f"{r['loadavg_1min_after']:.1f}")  # fmt: skip
        for m in r["memory"]:
            series = " ".join(f"{v:.0f}" for v in m["peak_mb_at_batch"].values())
            mem.add_row(name, m["worker"], str(m["batches"]), series,
                        f"{m['last_task_peak_mb']:.0f}", f"{m['max_peak_mb']:.0f}")  # fmt: skip
    console.print(table)
    stages = Table("run", *(f"{k} ms" for k in result["stages_ms"]), "CPU ms/frame",
                   title="where a worker's time goes, per labeled frame: wall (CPU)")  # fmt: skip
    for name, r in result["runs"].items():
        wall, cpu = r["stages_ms"], r["stages_cpu_ms"]
        stages.add_row(name, *(f"{wall[k]:.1f} ({cpu.get(k, 0.0):.1f})" for k in wall),
                       f"{r['cpu_ms_per_frame']:.1f}")  # fmt: skip
    console.print(stages)
    console.print(mem)
    ratios, spread, proj = result["ratios"], result["ratio_spread"], result["projection"]

    def shown(key: str, unit: str = "") -> str:
        lo, hi = spread[key]
        return f"{ratios[key]:.2f}{unit} (rounds {lo:.2f}-{hi:.2f})"

    console.print(f"ratios, geometric mean of {len(result['round_ratios'])} round(s):")
    console.print(f"  2 workers / 1 worker: {shown('pool2_over_pool1', 'x')}, steady "
                  f"{shown('steady_pool2_over_pool1', 'x')}; target >= 1.8")  # fmt: skip
    console.print(f"  LocalCluster / pool: {shown('cluster2_over_pool2')}, steady "
                  f"{shown('steady_cluster2_over_pool2')}; target within 10%")  # fmt: skip
    console.print(f"136,575 frames here at {proj['at_fps']:.2f} frames/s: {proj['hours']:.1f} h "
                  f"(the batches at {proj['batches_fps']:.2f} frames/s, then the round consensus "
                  f"at {proj['consensus_ms_per_frame']:.1f} ms per frame)")  # fmt: skip


@bench.command("accuracy")
def bench_accuracy_cmd(
    seed: Annotated[int, typer.Option(help="First placement seed (seeds N, N+1, ...).")] = 0,
    seeds: Annotated[int, typer.Option(help="How many seeds of sessions.")] = 2,
    conditions: Annotated[
        str | None,
        typer.Option(help="Comma list of conditions (default: all; an unknown name lists them)."),
    ] = None,
    objects: Annotated[
        str | None, typer.Option(help="Comma list of objects (default: every benchmark object).")
    ] = None,
    grid: Annotated[
        str | None,
        typer.Option(
            help="Viewpoint subset (default: five of the shelf bin; ten of the tote with --clutter)."
        ),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON (with every frame).")] = False,
    clutter: Annotated[
        bool,
        typer.Option(
            "--clutter",
            help="Cluttered tote sessions instead: per-instance IoU by occlusion (clutter.* keys).",
        ),
    ] = False,
    own_rig: Annotated[
        bool,
        typer.Option(
            "--own-rig",
            help="Label each condition's session as a user's own rig would be: written as an "
            "image folder with intrinsics only (no poses, no workcell), imported, labeled "
            "(own_rig.* keys).",
        ),
    ] = False,
) -> None:
    """Label fresh simulated sessions; IoU and F of 2D, 3D, fused per category and condition.

    With --clutter: objects added one per round without clearing (collect --clutter), each
    instance scored against the simulator's visible mask, in rows by its true occlusion.
    With --own-rig: per condition, the labeled mask of each frame against the truth when the
    labeler has only what a real pair of frames gives (first seed only)."""
    from rich.console import Console

    from benchmarks.accuracy import CONDITIONS, bench_accuracy, check_targets

    if clutter:
        objs = [o.strip() for o in objects.split(",")] if objects else None
        _bench_clutter(seed, seeds, objs, grid or "ten", as_json)
        return
    grid = grid or "five"

    conds = [c.strip() for c in conditions.split(",")] if conditions else None
    for c in conds or []:
        if c not in CONDITIONS:
            raise typer.BadParameter(
                f"unknown condition {c!r}; known: {', '.join(CONDITIONS)}",
                param_hint="--conditions",
            )
    objs = [o.strip() for o in objects.split(",")] if objects else None
    if own_rig:
        _bench_own_rig(seed, conds, objs, grid, as_json)
        return
    console = Console(stderr=as_json)
    with console.status("bench accuracy ...") as status:
        result = bench_accuracy(
            seed=seed, seeds=seeds, conditions=conds, objects=objs, grid=grid,
            progress=status.update,
        )  # fmt: skip
    if as_json:
        typer.echo(json.dumps({**result.to_dict(), "misses": check_targets(result)}, indent=2))
        return
    print_accuracy(result, console)


def _bench_clutter(seed: int, seeds: int, objects, grid: str, as_json: bool) -> None:
    from rich.table import Table

    from benchmarks.clutter import BINS, bench_clutter, bin_name, check_clutter_targets

    console, result = _run_with_status("bench accuracy --clutter ...", as_json, lambda p: bench_clutter(
        seed=seed, seeds=seeds, objects=objects, grid=grid, progress=p))  # fmt: skip
    if as_json:
        return
    fig = result.figures()
    table = Table("occlusion (simulator truth)", "instances", "IoU", title=(
        f"bench accuracy --clutter: seeds {result.seeds}, tote, {grid} grid, "
        f"{len(result.objects)} objects added one per round"))  # fmt: skip
    for lo, hi in BINS:
        row = fig[bin_name(lo, hi)]
        iou = "n/a" if row["iou"] is None else f"{row['iou']:.3f}"
        table.add_row(f"{lo:.0%}-{hi:.0%}", str(row["instances"]), iou)
    table.add_section()
    table.add_row("all", str(fig["instances"]), f"{fig['mean_iou']:.3f}")
    console.print(table)
    console.print(
        f"names right: {fig['names_right']} of {fig['names_total']} instances; frames accepted "
        f"{fig['accepted']:.0%}; hidden (< 100 px) instances {fig['hidden_instances']}; collect "
        f"{result.seconds['collect']} s, label and score {result.seconds['label_and_score']} s"
    )
    _print_misses(console, check_clutter_targets(result), "all clutter targets met")


def _bench_own_rig(seed: int, conditions, objects, grid: str, as_json: bool) -> None:
    from rich.table import Table

    from benchmarks.own_rig import bench_own_rig, check_own_rig_targets

    console, result = _run_with_status("bench accuracy --own-rig ...", as_json, lambda p: bench_own_rig(
        seed=seed, conditions=conditions, objects=objects, grid=grid, progress=p))  # fmt: skip
    if as_json:
        return
    rows = result.rows()
    table = Table("condition", "frames", "mean IoU", "worst", "accepted", "worst object", title=(
        f"bench accuracy --own-rig: seed {seed}, shelf bin, {grid} grid, labeled from "
        "intrinsics only (no poses, no workcell)"))  # fmt: skip
    for cond, row in rows.items():
        if row["mean_iou"] is None:
            table.add_row(cond, "0", "n/a", "n/a", "n/a", "")
            continue
        worst = min(row["objects"], key=row["objects"].get)
        table.add_row(cond, str(row["frames"]), f"{row['mean_iou']:.3f}", f"{row['min_iou']:.3f}",
                      f"{row['accepted']:.0%}", f"{worst} {row['objects'][worst]:.3f}")  # fmt: skip
    console.print(table)
    console.print(f"collect {result.seconds['collect']} s, label and score "
                  f"{result.seconds['label_and_score']} s")  # fmt: skip
    _print_misses(console, check_own_rig_targets(result), "all own-rig targets met")


def _run_with_status(title: str, as_json: bool, run):
    """Run a benchmark under a status line (on stderr with --json, whose result it prints as
    JSON): (the console for the table, the result)."""
    from rich.console import Console

    console = Console(stderr=as_json)
    with console.status(title) as status:
        result = run(status.update)
    if as_json:
        typer.echo(json.dumps(result.to_dict(), indent=2))
    return console, result


def _print_misses(console, misses: list[str], all_met: str) -> None:
    for m in misses:
        console.print(f"[red]missed:[/] {m}")
    if not misses:
        console.print(f"[green]{all_met}[/]")


def print_accuracy(result, console) -> None:
    from rich.table import Table

    from benchmarks.accuracy import BAD_IOU, GOOD_IOU, MIN_VISIBLE_PX, check_targets

    table = Table(
        "row", "frames", "IoU 2D", "IoU 3D", "IoU fused", "IoU consensus", "F 2D", "F 3D",
        "F fused", "rejected", "rejected consensus",
        title=f"bench accuracy: seeds {result.seeds}, shelf bin, {result.describe()} "
        f"(objects showing >= {MIN_VISIBLE_PX} px)",
    )  # fmt: skip
    last = None
    for r in result.rows():
        if last is not None and r["group"] != last:
            table.add_section()
        last = r["group"]
        best = max(r["iou_2d"], r["iou_3d"])
        fused = f"{r['iou_fused']:.3f}" + ("" if r["iou_fused"] >= best else " [red]<[/]")
        table.add_row(
            r["name"], str(r["frames"]), f"{r['iou_2d']:.3f}", f"{r['iou_3d']:.3f}", fused,
            f"{r['iou_consensus']:.3f}", f"{r['f_2d']:.3f}", f"{r['f_3d']:.3f}",
            f"{r['f_fused']:.3f}", f"{r['rejected']:.0%}", f"{r['rejected_consensus']:.0%}",
        )  # fmt: skip
    console.print(table)
    q = result.quality_score()
    h = result.hidden()

    def pct(v) -> str:
        return "n/a" if v is None else f"{v:.0%}"

    console.print(
        f"quality score: rejects {pct(q['bad_rejected'])} of the {q['bad_frames']} frames with "
        f"fused IoU < {BAD_IOU} (target >= 80%), {pct(q['good_rejected'])} of the "
        f"{q['good_frames']} with IoU >= {GOOD_IOU} (target <= 10%); accepted frames' mean "
        f"IoU {q['accepted_mean_iou']:.3f}"
    )
    console.print(
        f"object (nearly) hidden (< {h['min_visible_px']} px) in {h['frames']} more frames, "
        f"{h['rejected']} of them rejected; fused IoU over every frame incl. those: "
        f"{h['fused_iou_all_frames']:.3f}; collect {result.seconds['collect']} s, label and "
        f"score {result.seconds['label_and_score']} s"
    )
    misses = check_targets(result)
    if misses:
        for m in misses:
            console.print(f"[red]missed:[/] {m}")
    else:
        console.print("[green]all accuracy targets met[/]")


def split_names(spec: str, known: list[str]) -> list[str]:
    """The names of a comma list, where a known name may hold commas itself ("rows 40-440,
    columns 40-600"): at each place the longest known name that runs to the next comma or to
    the end. Raises ValueError with the first piece that is none (quoted)."""
    names, rest = [], spec.strip()
    while rest:
        fits = [n for n in known if rest == n or rest.startswith(n + ",")]
        if not fits:
            raise ValueError(repr(rest.split(",")[0].strip()))
        name = max(fits, key=len)
        names.append(name)
        rest = rest[len(name) :].lstrip(",").strip()
    return names


@bench.command("real-pair")
def bench_real_pair_cmd(
    framings: Annotated[
        str | None,
        typer.Option(
            help="Comma list of framings (a name keeps its own commas; default: all; an "
            "unknown name lists them)."
        ),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Label the real ARC 2017 tote pair as a user would, in the framings another rig gives.

    The pair in tests/data/arc2017-suction (an SR300, intrinsics only) imported and labeled
    with the default config, cut to 16:9 or to narrower columns, scaled, turned, through a
    distorting lens, brighter, noisier, in half the light, with a box outside the tote in
    either frame, its background 2 px off, a shadow over half the frame, no depth along its
    lower edge, the frame's depth 1-2 % off, a grey tote, its depth in whole millimetres (as
    OpenNI2 gives it) or in a structured-light sensor's disparity steps: per framing the
    share of the hand-drawn item cores the mask covers (every item must be found) and the
    largest share of an empty region (tote walls, neighbouring tote, floor outside) it
    covers."""
    from rich.table import Table

    from benchmarks.real_pair import FRAMINGS, bench_real_pair

    chosen = None
    if framings:
        known = {f.name: f for f in FRAMINGS}
        try:
            chosen = [known[n] for n in split_names(framings, list(known))]
        except ValueError as e:
            raise typer.BadParameter(
                f"unknown framing {e}; known: {', '.join(known)}", param_hint="--framings"
            ) from None
    console, result = _run_with_status("bench real-pair ...", as_json, lambda p: bench_real_pair(
        chosen, progress=p))  # fmt: skip
    if as_json:
        return
    table = Table("framing", "accepted", "item cores: mean", "min", "empty: max", "(where)",
                  "reason", title="bench real-pair: the ARC 2017 SR300 tote pair, default config")  # fmt: skip
    for name, f in result.to_dict()["framings"].items():
        table.add_row(
            name, "yes" if f["accepted"] else "no", f"{f['items_mean']:.3f}",
            f"{f['items_min']:.3f}", f"{f['empty_max']:.3f}", f["empty_worst"] or "",
            f["reason"] or "",
        )  # fmt: skip
    console.print(table)


@bench.command("speed")
def bench_speed_cmd(
    frames: Annotated[int, typer.Option(help="Object frames to label.")] = 60,
    reference_frames: Annotated[
        int,
        typer.Option(
            "--reference-frames", help="Frames of each session also run through the reference."
        ),
    ] = 12,
    moved_frames: Annotated[
        int | None,
        typer.Option(
            "--moved-frames",
            help="Frames of the background-moved session (default half of --frames; 0: none).",
        ),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Labeler frames/s per core at 640x480: per stage, whole and end to end.

    End to end includes the write; on nominal and background-moved frames, beside the
    reference on the same frames."""
    from rich.console import Console
    from rich.table import Table

    from benchmarks.speed import bench_speed

    console = Console(stderr=as_json)
    with console.status("bench speed: collecting a session, then labeling on one core ..."):
        r = bench_speed(frames=frames, reference_frames=reference_frames, moved_frames=moved_frames)
    if as_json:
        typer.echo(json.dumps(r, indent=2))
        return
    table = Table(
        "stage", "ms / frame", "frames/s",
        title=f"bench speed: one core (cpu {r['cpu']}), {r['width']}x{r['height']} PNG session, "
        f"{r['frames']} frames (median)",
    )  # fmt: skip
    names = {
        "read": "read frame PNGs (decode + sha256)",
        "align3d": "3D: points, distance field, ICP check",
        "register": "2D: ECC registration (160 -> 320)",
        "coarse": "coarse pass (every 4th pixel of every 4th row)",
        "fine": "full-resolution crop pass",
        "quality": "quality score",
        "label_frame": "label_frame (all stages)",
    }
    for k, label in names.items():
        ms = r["stages_ms"].get(k)
        if ms:
            table.add_row(label, f"{ms:.1f}", f"{1000 / ms:.0f}")
    table.add_section()
    table.add_row(
        "[bold]whole label (read + label_frame)[/]",
        f"{r['whole_ms']:.1f}",
        f"[bold]{r['whole_fps']:.1f}[/]",
    )
    table.add_row(
        f"reference: full-res ECC, KD-tree distances ({r['reference_frames']} frames)",
        f"{r['reference_ms']:.1f}", f"{r['reference_fps']:.1f}",
    )  # fmt: skip
    table.add_row("[bold]speed-up over the reference[/]", "", f"[bold]{r['ratio']:.1f}x[/]")
    table.add_section()
    table.add_row(
        "write label files (PNG + JSON, durable per batch of 8)",
        f"{r['write_ms']:.1f}",
        f"{1000 / r['write_ms']:.0f}",
    )
    table.add_row(
        "[bold]end to end (read + label_frame + write)[/]",
        f"{r['end_to_end_ms']:.1f}",
        f"[bold]{r['end_to_end_fps']:.1f}[/]",
    )
    table.add_row("background frame read (once per view)", f"{r['background_read_ms']:.1f}", "")
    if r.get("consensus_round_ms") is not None:
        table.add_section()
        table.add_row(
            f"round consensus (per round of {r['consensus_views_per_round']} views; "
            f"{r['consensus_rounds']} rounds)",
            f"{r['consensus_round_ms']:.1f}",
            "",
        )
    console.print(table)
    rows = Table(
        "condition", "frames", "ICP", "whole fps", "(CPU ms)", "end-to-end fps", "(CPU ms)",
        "reference ms", "ratio (same frames)", "reference ~ fast (IoU)",
        title="per condition (median per frame; the reference aligns where ICP ran)",
    )  # fmt: skip
    for name, x in r["rows"].items():
        rows.add_row(
            name, str(x["frames"]), str(x["icp_frames"]), f"{x['whole_fps']:.1f}",
            f"{x['whole_cpu_ms']:.1f}", f"{x['end_to_end_fps']:.1f}",
            f"{x['end_to_end_cpu_ms']:.1f}",
            f"{x['reference_ms']:.0f} ({x['reference_frames']})", f"{x['ratio']:.1f}x",
            f"{x['reference_agreement_iou']:.3f}",
        )  # fmt: skip
    console.print(rows)
    if r.get("consensus_share") is not None:
        console.print(
            f"round consensus: {r['consensus_share']:.0%} of a round's labeling time by the "
            f"wall clock, {r['consensus_share_cpu']:.0%} by CPU time (target <= 20%; medians "
            f"over the rounds; by CPU per round: "
            f"{', '.join(f'{x:.0%}' for x in r.get('consensus_round_shares_cpu', []))})"
        )
    console.print(
        f"background model: {r['model_points']} points, built in {r['model_build_s']} s once per "
        f"session (KD-tree of the reference: {r['kdtree_build_s']} s); ICP ran on "
        f"{r['icp_frames']} frames; load average {', '.join(f'{v:.1f}' for v in r['load_average'])}"
    )
    for target, met in r["targets"].items():
        console.print(f"{'[green]met[/]' if met else '[red]missed[/]'}: {target}")


@bench.command("train")
def bench_train_cmd(
    train_sessions: Annotated[
        int, typer.Option("--train-sessions", help="Labeled simulated sessions to train on.")
    ] = 6,
    test_sessions: Annotated[
        int, typer.Option("--test-sessions", help="Held-out sessions (other seeds) to score on.")
    ] = 2,
    objects: Annotated[
        str | None, typer.Option(help="Comma list of objects (default: every benchmark object).")
    ] = None,
    epochs: Annotated[int | None, typer.Option(help="Epochs of every run (default 10).")] = None,
    size: Annotated[
        str | None, typer.Option(help="Network input WIDTHxHEIGHT (default: train's 160x120).")
    ] = None,
    inputs: Annotated[str, typer.Option(help="rgb or rgbd.")] = "rgb",
    binary: Annotated[
        bool,
        typer.Option(
            "--binary/--per-object",
            help="Object/background (default: it fits the 10-minute budget), or one class per "
            "object (needs ~4x the epochs to learn 18 objects apart).",
        ),
    ] = True,
    min_quality: Annotated[
        float, typer.Option("--min-quality", help="export --min-quality of both exports.")
    ] = 0.8,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Train the same network on auto-labels and on ground truth; F-scores on held-out scenes.

    Simulated sessions are labeled and exported twice (auto-labels, --labels gt); each
    export trains the same network (same seed and steps) on 100 % and 10 % of its frames;
    every model is scored against ground truth on held-out sessions, and the auto-label
    model on the real APC 2016 sample frames."""
    from rich.console import Console

    from benchmarks.train import BenchTrainConfig, bench_train
    from training.errors import TrainingError

    train: dict = {**BenchTrainConfig().train, "inputs": inputs, "binary": binary}
    if epochs is not None:
        train["epochs"] = epochs
    if size is not None:
        w, sep, h = size.lower().partition("x")
        if not (sep and w.isdigit() and h.isdigit()):
            raise TrainingError(f"--size: expected WIDTHxHEIGHT like 160x120, got {size!r}")
        train.update(width=int(w), height=int(h))
    config = BenchTrainConfig(train_sessions=train_sessions, test_sessions=test_sessions,
                              min_quality=min_quality, train=train)  # fmt: skip
    if objects:
        config.objects = [o.strip() for o in objects.split(",") if o.strip()]
    console = Console(stderr=as_json)
    s = config.train_config()
    console.print(
        f"bench train: {train_sessions} + {test_sessions} sessions x {len(config.objects)} objects "
        f"x 5 views; network input {s.width}x{s.height} {s.inputs}, {s.epochs} epochs, "
        f"{'binary' if s.binary else 'one class per object'}"
    )
    with console.status("bench train ...") as status:
        result = bench_train(config, progress=status.update)
    if as_json:
        typer.echo(json.dumps(result, indent=2))
        return
    print_bench_train(result, console)


def print_bench_train(r: dict, console) -> None:
    from rich.table import Table

    def f(v) -> str:
        return "n/a" if v is None else f"{v:.3f}"

    setup = r["setup"]
    table = Table("row", "frames", "F auto-labels", "F ground truth", "auto / gt", title=(
        f"bench train: F-score on {r['test_frames']} held-out frames, trained on {r['frames']} "
        f"frames at {setup['resolution']} ({setup['epochs']} epochs x {setup['steps_per_epoch']} "
        f"steps, {setup['classes']} classes)"))  # fmt: skip
    table.add_row("[bold]all[/]", str(r["test_frames"]), f(r["auto"]["f_score"]),
                  f(r["gt"]["f_score"]), f"[bold]{r['ratio']:.3f}[/]")  # fmt: skip
    table.add_section()
    for name, row in r["rows"].items():
        ratio = row["auto_f"] / row["gt_f"] if row["auto_f"] is not None and row["gt_f"] else None
        table.add_row(name, str(row["frames"]), f(row["auto_f"]), f(row["gt_f"]), f(ratio))
    table.add_section()
    for frac, row in r["data_fraction"].items():
        table.add_row(
            f"{float(frac):.0%} of the frames ({row['frames']})",
            "",
            f(row["auto_f"]),
            f(row["gt_f"]),
            "",
        )
    console.print(table)
    console.print(
        f"foreground F (any object class): auto {r['auto']['f_foreground']:.3f}, gt {r['gt']['f_foreground']:.3f}"
    )
    apc = r["real_apc2016"]
    if apc:
        console.print(f"real APC 2016 scene-0000, trained on simulated auto-labels only: foreground F "
                      f"{apc['f_score']:.3f} over {apc['frames']} frames against segm (the sim-to-real gap)")  # fmt: skip
    s, c = r["seconds"], r["cpu_seconds"]
    console.print(
        f"time: {s['total']:.0f} s wall, {c['total']:.0f} s CPU ({r['cpus']} CPUs, load average "
        f"{r['load_average'][0]:.1f}): sessions {s['sessions']:.0f} s, export {s['export']:.0f} s, "
        f"reading shards {s['read_shards']:.0f} s, 4 runs + scoring {s['train_and_score']:.0f} s "
        f"({c['train_and_score']:.0f} s CPU); one run trains in {r['train_s']:.0f} s ({r['train_cpu_s']:.0f} s CPU)"
    )
    for target, met in r["targets"].items():
        console.print(f"{'[green]met[/]' if met else '[red]missed[/]'}: {target}")


@bench.command("soak")
def bench_soak_cmd(
    captures: Annotated[int, typer.Option(help="Simulated captures to journal in all.")] = 1000,
    seed: Annotated[int, typer.Option(help="Seed of the sessions and their faults.")] = 0,
    workdir: Annotated[
        str | None, typer.Option(help="Folder for the sessions (deleted afterwards).")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Collection under random faults and kills: nothing lost, repeated or corrupt.

    Simulated sessions (63 captures each) get frame faults (drop, stall, blur, black,
    nodepth), a camera disconnect, a protective stop, and a kill or a full disk; each is
    resumed until complete, then verified against its plan (sha256 of every file) and the
    simulator's record of the faults. Exits 1 when anything was lost, repeated, corrupt or
    journaled unchecked."""
    from pathlib import Path

    from benchmarks.soak import bench_soak

    if captures < 1:
        raise typer.BadParameter(f"expected >= 1 captures, got {captures}", param_hint="--captures")
    from rich.console import Console

    console = Console(stderr=True)
    result = bench_soak(captures=captures, seed=seed, workdir=Path(workdir) if workdir else None,
                        progress=None if as_json else console.print)  # fmt: skip
    if as_json:
        typer.echo(json.dumps(result, indent=2))
    else:
        from rich.table import Table

        table = Table("figure", "value", title=(
            f"soak: {len(result['sessions'])} simulated sessions, {result['wall_s']} s wall, "
            f"{result['cpu_s']} s CPU (shared machine: load {result['load_average'][0]:.1f})"))  # fmt: skip
        for key in ("captures", "faults_injected", "lost", "repeated", "corrupt", "resumes",
                    "recaptured", "unreported", "skipped"):  # fmt: skip
            table.add_row(key, str(result[key]))
        table.add_row(
            "injected, by kind", ", ".join(f"{k} {v}" for k, v in result["injected"].items())
        )
        Console().print(table)
    if not result["ok"]:
        raise typer.Exit(code=1)


@bench.command("calibration")
def bench_calibration_cmd(
    workcell: Annotated[
        str, typer.Option(help="shelf_bin or tote (the board lies inside).")
    ] = "tote",
    seed: Annotated[int, typer.Option(help="Simulator seed.")] = 0,
    grid: Annotated[
        str, typer.Option(help="Viewpoint subset of the two labeled sessions.")
    ] = "full",
    label: Annotated[
        bool, typer.Option("--label/--no-label", help="Collect and label the two sessions.")
    ] = True,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Calibrate a simulated rig and score it against its truth.

    Intrinsics, hand-eye (every method), workcell pose, and the fused IoU of a session
    collected with the calibrated files beside the same session collected with the truth
    (and with the nominal values of an uncalibrated rig)."""
    from rich.console import Console
    from rich.table import Table

    from benchmarks.calibration import bench_calibration

    console = Console(stderr=as_json)
    with console.status("bench calibration ...") as status:
        r = bench_calibration(seed=seed, workcell=workcell, grid=grid, label=label,
                              progress=status.update)  # fmt: skip
    if as_json:
        typer.echo(json.dumps(r, indent=2))
        return
    table = Table("figure", "value", "target", "", title=(
        f"bench calibration: simulated {workcell}, {r['stations']} stations, board "
        f"{r['board']} (sensor noise and arm repeatability on)"))  # fmt: skip
    shown = {
        "intrinsics.fx_rel_err": ("fx relative error", "{:.3%}"),
        "intrinsics.fy_rel_err": ("fy relative error", "{:.3%}"),
        "intrinsics.cx_err_px": ("cx error (px)", "{:.2f}"),
        "intrinsics.cy_err_px": ("cy error (px)", "{:.2f}"),
        "hand_eye.t_err_mm": (f"hand-eye translation ({r['hand_eye']['method']}, mm)", "{:.2f}"),
        "hand_eye.r_err_deg": ("hand-eye rotation (deg)", "{:.3f}"),
        "workcell.t_err_mm": ("workcell translation (mm)", "{:.2f}"),
        "workcell.r_err_deg": ("workcell rotation (deg)", "{:.3f}"),
        "session.accepted_iou_diff": (
            "fused IoU of the frames both accept: |calibrated - truth|",
            "{:.4f}",
        ),
    }
    for key, (name, fmt) in shown.items():
        t = r["targets"].get(key)
        if t is None:
            continue
        bound = f"{t['bound']:.1%}" if "rel_err" in key else f"{t['bound']}"
        table.add_row(name, fmt.format(t["value"]), f"<= {bound}",
                      "[green]met[/]" if t["met"] else "[red]missed[/]")  # fmt: skip
    table.add_row("RMS reprojection (px)", f"{r['intrinsics']['rms_px']:.3f}", "", "")
    console.print(table)
    methods = Table("method", "t err mm", "r err deg", "held-out mm", title="hand-eye methods")
    for m, v in r["hand_eye"]["methods"].items():
        methods.add_row(m + (" (chosen)" if m == r["hand_eye"]["method"] else ""),
                        f"{v['t_err_mm']:.3f}", f"{v['r_err_deg']:.4f}", f"{v['held_out_mm']:.3f}")  # fmt: skip
    console.print(methods)
    if "session" in r:
        s = r["session"]
        console.print(f"fused IoU over {s['frames']} frames: truth {s['fused_iou_truth']:.4f}, "
                      f"calibrated {s['fused_iou_calibrated']:.4f}, uncalibrated (nominal "
                      f"values) {s['fused_iou_nominal']:.4f}")  # fmt: skip
        console.print(f"fused IoU over the {s['accepted_frames']} frames both accept: truth "
                      f"{s['accepted_iou_truth']:.4f}, calibrated {s['accepted_iou_calibrated']:.4f}")  # fmt: skip
    for name, sp in r["spread"].items():
        console.print(f"background spread ({name} files): max {sp['max_mm']:.2f} mm, implied "
                      f"mount offset {sp['mount_offset_mm']:.2f} mm"
                      + (f"; [yellow]{sp['warnings'][0]}[/]" if sp["warnings"] else ""))  # fmt: skip
    console.print(f"seconds: {r['seconds']}")
