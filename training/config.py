"""The training config: typed dataclasses, printed by `robolabel config show` ([train]).

Every field that changes the weights is recorded in model.json; `robolabel train --resume`
continues with the recorded config, so a resumed run trains exactly what the first one
started (only the device and the thread count may change).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from datasets.config_file import read_toml
from training.errors import TrainingError

INPUTS = ("rgb", "rgbd")
DEVICE_FIELDS = ("device", "threads")  # may change on --resume: they do not define the run


@dataclass
class AugmentConfig:
    """Random changes of each training frame, drawn from the epoch's seeded generator."""

    flip: bool = True  # mirror left-right with probability 1/2
    jitter: float = 0.2  # brightness, contrast and saturation scaled by U(1 - j, 1 + j)
    crop: float = 0.85  # crop U(crop, 1) of each side at a random place, resized back (1 = off)


@dataclass
class TrainConfig:
    """One training run. Sizes are the network's input (frames are resized to it)."""

    inputs: str = "rgb"  # rgb (3 channels) or rgbd (+ depth and its validity: 5 channels)
    binary: bool = False  # classes background/object instead of one class per object
    width: int = 160
    height: int = 120
    epochs: int = 12
    # batches per epoch; 0 = one pass over the training frames. A fixed number gives runs on
    # different amounts of data the same budget (bench train's data fractions).
    steps_per_epoch: int = 0
    batch_size: int = 12
    lr: float = 3e-3  # AdamW peak learning rate: linear warm-up, then cosine decay to 0
    warmup: float = 0.05  # share of all steps spent warming up
    weight_decay: float = 1e-4
    # a pixel's loss weight is its label confidence (0..1), at least this (so that no
    # labelled pixel is ignored entirely); exact (gt) labels have confidence 1
    min_weight: float = 0.2
    # class weights (share of the median class's pixels / the class's share) ** class_balance,
    # from the training frames' labels: 0 = off, 0.5 = the square root (rare classes, such as
    # small objects, count more than their pixel share)
    class_balance: float = 0.5
    channels: list[int] = field(default_factory=lambda: [12, 24, 48, 96, 192])
    fraction: float = 1.0  # train on this share of the frames: a seeded subset of the rounds
    split: str = "train"
    seed: int = 0
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    device: str = "cpu"  # or "cuda", "cuda:1" with a CUDA build of PyTorch
    threads: int = 0  # torch CPU threads; 0 = torch's default (one per core)

    def __post_init__(self) -> None:
        if isinstance(self.augment, dict):
            self.augment = AugmentConfig(**self.augment)
        self.channels = [int(c) for c in self.channels]
        checks = [
            (self.inputs in INPUTS, f"inputs must be one of {', '.join(INPUTS)}, got {self.inputs!r}"),
            (self.width >= 16 and self.height >= 16, f"input size must be at least 16x16, got {self.width}x{self.height}"),
            (self.epochs >= 1, f"epochs must be >= 1, got {self.epochs}"),
            (self.steps_per_epoch >= 0, f"steps per epoch must be >= 0, got {self.steps_per_epoch}"),
            (self.batch_size >= 1, f"batch size must be >= 1, got {self.batch_size}"),
            (self.lr > 0, f"learning rate must be > 0, got {self.lr}"),
            (0.0 <= self.warmup < 1.0, f"warmup must be in [0, 1), got {self.warmup}"),
            (0.0 <= self.min_weight <= 1.0, f"min weight must be in [0, 1], got {self.min_weight}"),
            (0.0 <= self.class_balance <= 1.0, f"class balance must be in [0, 1], got {self.class_balance}"),
            (0.0 < self.fraction <= 1.0, f"fraction must be in (0, 1], got {self.fraction}"),
            (len(self.channels) >= 2 and min(self.channels) >= 1, f"channels must list >= 2 positive widths, got {self.channels}"),
            (0.0 < self.augment.crop <= 1.0, f"augment crop must be in (0, 1], got {self.augment.crop}"),
            (0.0 <= self.augment.jitter < 1.0, f"augment jitter must be in [0, 1), got {self.augment.jitter}"),
        ]  # fmt: skip
        for ok, message in checks:
            if not ok:
                raise TrainingError(message)

    @property
    def in_channels(self) -> int:
        return 3 if self.inputs == "rgb" else 5

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise TrainingError(f"unknown train option(s) {unknown}; known: {sorted(known)}")
        return cls(**d)

    def run_hash(self) -> str:
        """sha256 of the options that define the weights (not device or threads)."""
        d = {k: v for k, v in self.to_dict().items() if k not in DEVICE_FIELDS}
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()


def load_config(path: Path | None, **overrides: Any) -> TrainConfig:
    """The defaults, updated by the [train] table of a TOML file (when given), then by
    `overrides` (the command line's options)."""
    d: dict[str, Any] = {}
    if path is not None:
        path = Path(path)
        data = read_toml(path, TrainingError)
        if not isinstance(data.get("train"), dict):
            raise TrainingError(f"{path}: expected a [train] table (see `robolabel config show`)")
        d = dict(data["train"])
    return TrainConfig.from_dict({**d, **overrides})
