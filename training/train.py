"""The training loop: shards in, a model folder out (see training/model_dir.py).

    result = train([Path("shards/")], Path("model/"), TrainConfig(epochs=10))
    result = resume(Path("model/"))      # after a crash or Ctrl-C: same weights as no break

Loss: per-pixel cross-entropy weighted by the label's confidence (at least
config.min_weight), summed over the batch and divided by the summed weights. AdamW with a
linear warm-up and a cosine decay to 0 over all steps. Each epoch draws its frame order and
its augmentation from a generator seeded by (seed, epoch) alone, and the weights start from
torch.manual_seed(seed): on the CPU a run is deterministic, and a resumed run (weights and
optimiser state from the last checkpoint) ends with the same weights as an uninterrupted one.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from training.augment import augment
from training.config import TrainConfig
from training.errors import TrainingError
from training.model_dir import (
    CHECKPOINT,
    SCHEMA,
    build_net,
    check_classes,
    load_checkpoint,
    read_record,
    refuse_existing,
    save_epoch,
    write_record,
)
from training.net import UNet, parameter_count, prepare_input
from training.progress import NoProgress
from training.shards import Export, Frames, class_names, fraction_indices, load_frames, open_exports


@dataclass
class TrainResult:
    out: Path
    record: dict[str, Any]
    seconds: float  # wall time of this call's epochs
    cpu_seconds: float  # process CPU time of this call's epochs

    @property
    def loss(self) -> float:
        return float(self.record["history"][-1]["loss"])


def _device(config: TrainConfig) -> torch.device:
    dev = torch.device(config.device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise TrainingError(
            f"--device {config.device}: this PyTorch ({torch.__version__}) has no CUDA device; "
            "install a CUDA build of torch (README: training on a GPU) or use --device cpu"
        )
    return dev


def lr_at(step: int, total: int, config: TrainConfig) -> float:
    warm = max(1, round(config.warmup * total))
    if step < warm:
        return config.lr * (step + 1) / warm
    t = (step - warm) / max(1, total - warm)
    return config.lr * 0.5 * (1.0 + math.cos(math.pi * t))


def epoch_order(n: int, steps: int, batch: int, g: torch.Generator) -> list[torch.Tensor]:
    """The epoch's batches of frame indices: one shuffled pass (steps = 0), or `steps`
    batches drawn from as many shuffled passes as they need."""
    if steps == 0:
        return list(torch.randperm(n, generator=g).split(batch))
    need = steps * batch
    order = torch.cat([torch.randperm(n, generator=g) for _ in range(-(-need // n))])
    return list(order[:need].split(batch))


def _batch(frames: Frames, idx: torch.Tensor, dev: torch.device) -> dict:
    i = idx.numpy()
    return {
        "rgb": torch.from_numpy(frames.rgb[i]).to(dev).float() / 255.0,
        "depth": torch.from_numpy(frames.depth[i]).to(dev),
        "valid": torch.from_numpy(frames.valid[i]).to(dev).float() / 255.0,
        "target": torch.from_numpy(frames.target[i]).to(dev).long(),
        "weight": torch.from_numpy(frames.weight[i]).to(dev).float() / 255.0,
    }


def class_weights(target: np.ndarray, classes: int, balance: float) -> torch.Tensor:
    """(classes,) weights from the label pixels (N, h, w): (median share / share) ** balance
    over the classes present (absent classes get 1)."""
    counts = np.bincount(target.ravel(), minlength=classes).astype(np.float64)
    w = np.ones(classes)
    present = counts > 0
    if balance > 0 and present.any():
        share = counts[present] / counts.sum()
        w[present] = (np.median(share) / share) ** balance
    return torch.tensor(w, dtype=torch.float32)


def weighted_loss(
    logits: torch.Tensor,
    target: torch.Tensor,
    weight: torch.Tensor,
    min_weight: float,
    per_class: torch.Tensor | None = None,
) -> torch.Tensor:
    """Cross-entropy per pixel, weighted by max(confidence, min_weight) times the weight of
    the pixel's class; divided by the summed weights."""
    w = weight.clamp(min=min_weight)
    if per_class is not None:
        w = w * per_class[target]
    ce = F.cross_entropy(logits, target, reduction="none")
    return (ce * w).sum() / w.sum().clamp(min=1e-6)


def _record(
    config: TrainConfig,
    classes: list[str],
    exports: list[Export],
    frames: int,
    used: int,
    params: int,
) -> dict[str, Any]:
    sources = [s for e in exports for s in e.describe()["sources"]]
    return {
        "schema": SCHEMA,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "torch_version": torch.__version__,
        "classes": classes,
        "binary": config.binary,
        "inputs": config.inputs,
        "input_size": {"width": config.width, "height": config.height},
        "architecture": {"name": "unet", "in_channels": config.in_channels, "channels": list(config.channels), "parameters": params},
        "config": config.to_dict(),
        "config_hash": config.run_hash(),
        "shards": [e.describe() for e in exports],
        "labels": {
            "runs": sorted({str(s["run"]) for s in sources if s.get("run")}),
            "config_hashes": sorted({str(s["config_hash"]) for s in sources if s.get("config_hash")}),
        },
        "frames": {"split": config.split, "available": frames, "used": used},
        "epochs_done": 0,
        "complete": False,
        "history": [],
    }  # fmt: skip


def fit(
    frames: Frames,
    classes: list[str],
    exports: list[Export],
    out: Path,
    config: TrainConfig,
    progress: NoProgress | None = None,
    resume_from: dict[str, Any] | None = None,
) -> TrainResult:
    """Train on frames already read (see shards.load_frames) into the model folder `out`."""
    progress = progress or NoProgress()
    dev = _device(config)
    if config.threads:
        torch.set_num_threads(config.threads)
    idx = fraction_indices(frames.keys, config.fraction, config.seed)
    data = frames if len(idx) == len(frames) else frames.subset(idx)
    torch.manual_seed(config.seed)  # the initial weights
    if resume_from:
        record = resume_from["record"]
        net = build_net(record)
    else:
        net = UNet(config.in_channels, len(classes), config.channels)
        record = _record(config, classes, exports, len(frames), len(data), parameter_count(net))
    net = net.to(dev)
    opt = torch.optim.AdamW(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    start_epoch = 0
    last = resume_from["checkpoint"] if resume_from else None
    if last is not None:
        net.load_state_dict(last["model"])
        opt.load_state_dict(last["optimizer"])
        start_epoch = int(last["epoch"]) + 1
        record["history"] = list(last["history"])
    per_class = class_weights(data.target, len(classes), config.class_balance).to(dev)
    record["class_weights"] = [round(float(v), 4) for v in per_class]
    steps = config.steps_per_epoch or -(-len(data) // config.batch_size)
    total = steps * config.epochs
    Path(out).mkdir(parents=True, exist_ok=True)
    write_record(out, record)  # before the first epoch: --resume knows the run from the start
    rgbd = config.inputs == "rgbd"
    t0, c0 = time.perf_counter(), time.process_time()
    progress.start(total, start_epoch * steps, config.epochs)
    try:
        for epoch in range(start_epoch, config.epochs):
            net.train()
            g = torch.Generator().manual_seed(config.seed * 1_000_003 + epoch)
            te, ce = time.perf_counter(), time.process_time()
            loss_sum = weight_sum = 0.0
            seen = 0
            for i, batch_idx in enumerate(
                epoch_order(len(data), config.steps_per_epoch, config.batch_size, g)
            ):
                step = epoch * steps + i
                for group in opt.param_groups:
                    group["lr"] = lr_at(step, total, config)
                b = augment(_batch(data, batch_idx, dev), config.augment, g)
                x = (
                    prepare_input(b["rgb"], b["depth"], b["valid"])
                    if rgbd
                    else prepare_input(b["rgb"])
                )
                loss = weighted_loss(net(x), b["target"], b["weight"], config.min_weight, per_class)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                loss_sum += float(loss.detach()) * len(batch_idx)
                weight_sum += len(batch_idx)
                seen += len(batch_idx)
                progress.step(
                    epoch, loss_sum / weight_sum, seen / max(time.perf_counter() - te, 1e-9)
                )
            seconds = time.perf_counter() - te
            history = {
                "epoch": epoch,
                "loss": loss_sum / max(weight_sum, 1),
                "frames": seen,
                "seconds": round(seconds, 3),
                "cpu_seconds": round(time.process_time() - ce, 3),
                "frames_per_s": round(seen / max(seconds, 1e-9), 2),
                "lr_end": lr_at(min(step, total - 1), total, config),
            }
            record["history"].append(history)
            record["epochs_done"] = epoch + 1
            record["complete"] = epoch + 1 == config.epochs
            record["config"] = config.to_dict()  # device and threads as last used
            state = {k: v.detach().cpu() for k, v in net.state_dict().items()}
            ckpt = {
                "epoch": epoch,
                "model": state,
                "optimizer": opt.state_dict(),
                "history": record["history"],
            }
            save_epoch(out, ckpt, record)
            progress.epoch_done(history)
    finally:
        progress.stop()
    return TrainResult(Path(out), record, time.perf_counter() - t0, time.process_time() - c0)


def train(
    shards: list[Path],
    out: Path,
    config: TrainConfig | None = None,
    progress: NoProgress | None = None,
    workers: int = 0,
) -> TrainResult:
    """A new training run on the HDF5 exports `shards` into the new folder `out`."""
    config = config or TrainConfig()
    refuse_existing(out)
    _device(config)  # a missing CUDA device fails before the shards are read
    exports = open_exports([Path(s) for s in shards])
    classes = class_names(exports, config.binary)
    frames = _load(exports, config, workers, progress)
    return fit(frames, classes, exports, Path(out), config, progress)


def resume(
    out: Path,
    progress: NoProgress | None = None,
    device: str | None = None,
    threads: int | None = None,
    shards: list[Path] | None = None,
    workers: int = 0,
) -> TrainResult:
    """Continue the run in `out` from its last checkpoint, with the config and shards that
    model.json records (shards may be given when they moved; they must be the same files
    and name the same classes)."""
    out = Path(out)
    record = read_record(out)
    d = dict(record["config"])
    for k, v in (("device", device), ("threads", threads)):
        if v is not None:
            d[k] = v
    config = TrainConfig.from_dict(d)
    _device(config)
    if config.run_hash() != record.get("config_hash"):
        raise TrainingError(
            f"{out / 'model.json'}: its config does not match its config_hash (edited?); start a new run"
        )
    paths = [Path(s) for s in shards] if shards else [Path(s["path"]) for s in record["shards"]]
    if len(paths) != len(record["shards"]):
        raise TrainingError(
            f"{out / 'model.json'}: trained on {len(record['shards'])} export(s), {len(paths)} given"
        )
    exports = open_exports(paths)
    check_classes(record, class_names(exports, config.binary), f"{paths[0]}", out)
    for e, want in zip(exports, record["shards"], strict=True):
        if e.index_sha256 != want["index_sha256"]:
            raise TrainingError(
                f"{e.root / 'index.json'}: sha256 {e.index_sha256[:12]} differs from "
                f"{want['index_sha256'][:12]} in {out / 'model.json'} (another export); "
                "resume on the shards the run started with"
            )
    # no checkpoint yet: the run stopped in its first epoch and starts again from its seed
    ckpt = load_checkpoint(out) if (out / CHECKPOINT).is_file() or record["epochs_done"] else None
    if ckpt is not None and int(ckpt["epoch"]) + 1 >= config.epochs:
        raise TrainingError(f"{out}: all {config.epochs} epochs are done; nothing to resume")
    frames = _load(exports, config, workers, progress)
    if len(frames) != record["frames"]["available"]:
        raise TrainingError(
            f"{out / 'model.json'}: trained on {record['frames']['available']} frames, the shards hold {len(frames)}"
        )
    return fit(
        frames,
        record["classes"],
        exports,
        out,
        config,
        progress,
        {"record": record, "checkpoint": ckpt},
    )


def _load(exports: Any, config: TrainConfig, workers: int, progress: Any) -> Any:
    """The exports' frames at the config's split, input size and classes."""
    loading = getattr(progress, "loading", None)
    return load_frames(
        exports, config.split, (config.width, config.height), config.binary, workers, loading
    )
