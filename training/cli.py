"""Command line of training (the only module of training that knows Typer): train, predict.
Commands parse, call the library and print; torch is imported only when one runs."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from training.config import TrainConfig, load_config

app = typer.Typer()
_D = TrainConfig()  # the defaults the help texts name


def config_sections() -> dict[str, object]:
    return {"train": TrainConfig()}


def require_torch() -> None:
    from training.errors import TrainingError

    try:
        import torch  # noqa: F401
    except ImportError:
        raise TrainingError(
            "training needs PyTorch: `make setup` installs the CPU build (torch==2.13.0), or "
            "see the README's training section for a CUDA build"
        ) from None


@app.command("train")
def train_cmd(
    shards: Annotated[
        list[Path] | None,
        typer.Argument(help="Output folders of `robolabel export --format hdf5` (same objects)."),
    ] = None,
    out: Annotated[
        Path | None, typer.Option("--out", help="A new (or empty) model folder.")
    ] = None,
    resume: Annotated[
        Path | None,
        typer.Option(
            "--resume",
            help="Continue the run in this model folder from its last epoch, with the options "
            "and shards its model.json records (only --device and --threads may change).",
        ),
    ] = None,
    inputs: Annotated[
        str | None, typer.Option(help="rgb or rgbd (+ depth and its validity).")
    ] = None,
    binary: Annotated[
        bool | None,
        typer.Option(
            "--binary/--per-object", help="Classes background/object, or one per object (default)."
        ),
    ] = None,
    size: Annotated[
        str | None,
        typer.Option(
            help=f"Network input WIDTHxHEIGHT (frames are resized), default {_D.width}x{_D.height}."
        ),
    ] = None,
    epochs: Annotated[
        int | None, typer.Option(help=f"Passes over the frames (default {_D.epochs}).")
    ] = None,
    steps_per_epoch: Annotated[
        int | None,
        typer.Option("--steps-per-epoch", help="Batches per epoch (0: one pass over the frames)."),
    ] = None,
    batch_size: Annotated[
        int | None, typer.Option("--batch-size", help=f"Frames per step (default {_D.batch_size}).")
    ] = None,
    lr: Annotated[
        float | None, typer.Option(help=f"Peak learning rate of AdamW (default {_D.lr:g}).")
    ] = None,
    fraction: Annotated[
        float | None,
        typer.Option(help="Train on this share of the frames: a seeded subset of the rounds."),
    ] = None,
    split: Annotated[
        str | None, typer.Option(help="Split of the shards to train on (default train).")
    ] = None,
    seed: Annotated[
        int | None, typer.Option(help="Seed of the weights, frame order and augmentation.")
    ] = None,
    device: Annotated[
        str | None, typer.Option(help="cpu (default) or cuda with a CUDA build of PyTorch.")
    ] = None,
    threads: Annotated[
        int | None, typer.Option(help="CPU threads of torch (default one per core).")
    ] = None,
    config: Annotated[
        Path | None, typer.Option(help="TOML file with a [train] table (options override it).")
    ] = None,
    workers: Annotated[int, typer.Option(help="Processes that read and shrink the frames.")] = 2,
) -> None:
    """Train a small U-Net segmenter on exported HDF5 shards (CPU by default).

    One class per object plus background (or --binary), pixels weighted by their label
    confidence, flips / colour jitter / small crops, a checkpoint every epoch. Writes
    MODEL_DIR/model.json, model.pt and checkpoint.pt."""
    require_torch()
    from training.errors import TrainingError
    from training.progress import RichProgress
    from training.train import resume as resume_run
    from training.train import train

    options = {
        "inputs": inputs, "binary": binary, "epochs": epochs, "steps_per_epoch": steps_per_epoch,
        "batch_size": batch_size, "lr": lr, "fraction": fraction, "split": split, "seed": seed,
    }  # fmt: skip
    if size is not None:
        w, sep, h = size.lower().partition("x")
        if not (sep and w.isdigit() and h.isdigit()):
            raise TrainingError(f"--size: expected WIDTHxHEIGHT like 160x120, got {size!r}")
        options.update(width=int(w), height=int(h))
    given = {k: v for k, v in options.items() if v is not None}
    progress = RichProgress()
    if resume is not None:
        if out is not None or given:
            extra = ", ".join(
                ["--out"] * (out is not None) + [f"--{k.replace('_', '-')}" for k in given]
            )
            raise TrainingError(
                f"--resume takes its options from {resume / 'model.json'}; drop {extra} "
                "(only --device and --threads may change)"
            )
        result = resume_run(resume, progress, device, threads, shards or None, workers)
    else:
        if not shards or out is None:
            raise TrainingError("give the shards and --out MODEL_DIR (or --resume MODEL_DIR)")
        for k, v in (("device", device), ("threads", threads)):
            if v is not None:
                given[k] = v
        result = train(shards, out, load_config(config, **given), progress, workers)
    r = result.record
    typer.echo(
        f"{result.out}: {r['epochs_done']}/{r['config']['epochs']} epochs on {r['frames']['used']} "
        f"frames at {r['input_size']['width']}x{r['input_size']['height']}, "
        f"{len(r['classes'])} classes, {r['architecture']['parameters']:,} parameters; final loss "
        f"{result.loss:.4f}; {result.seconds:.0f} s ({result.cpu_seconds:.0f} s CPU)"
    )


@app.command("predict")
def predict_cmd(
    model: Annotated[Path, typer.Argument(help="A model folder written by `robolabel train`.")],
    source: Annotated[
        Path,
        typer.Argument(
            help="A session, or a folder of images (color/depth pairs or colour images)."
        ),
    ],
    out: Annotated[
        Path, typer.Option("--out", help="A new (or empty) folder for the predictions.")
    ],
    device: Annotated[str, typer.Option(help="cpu or cuda.")] = "cpu",
) -> None:
    """Predict masks, per-class probability maps and overlay sheets for every frame.

    Writes OUT/masks/NAME.png (class index per pixel), OUT/probs/NAME.npz ((C, H, W) uint8
    probabilities), OUT/overlays/*.png and OUT/predictions.json."""
    require_torch()
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    from training.predict import predict

    bar = Progress(
        TextColumn("predict"),
        BarColumn(),
        MofNCompleteColumn(),
        console=Console(stderr=True),
        transient=True,
    )
    with bar:
        task = bar.add_task("frames", total=None)
        summary = predict(
            model,
            source,
            out,
            device,
            lambda done, total: bar.update(task, completed=done, total=total),
        )
    typer.echo(f"{len(summary.frames)} frames predicted in {summary.seconds:.1f} s")
    for sheet in summary.sheets:
        typer.echo(f"  overlay sheet {sheet}")
    typer.echo(f"wrote {out / 'predictions.json'}")
