"""HDF5 exports as training data: their class list, their identity, their frames.

An export is a folder written by `robolabel export --format hdf5` (index.json + shards).
Several exports can be trained on together when they name the same objects (the export's
object table: id k = k-th name, 0 = background), because the class of a pixel is the
export-wide object id of its mask value (`object_ids[k - 1]`); with `binary` every object is
class 1. Frames are read once, through datasets.torch_dataset.H5FrameDataset, and shrunk to
the network's input size in the reader's worker processes:

    rgb      (N, 3, h, w) uint8    RGB, area-averaged
    depth    (N, h, w)    float32  meters, the mean of the valid pixels under each output
                                   pixel (0 where none was valid)
    valid    (N, h, w)    uint8    share of valid depth pixels, 0..255
    target   (N, h, w)    uint8    class index, the majority class under each output pixel
    weight   (N, h, w)    uint8    label confidence 0..255, area-averaged
"""

from __future__ import annotations

import hashlib
import json
import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from datasets.errors import SessionError
from training.errors import TrainingError

BACKGROUND = "background"
BINARY_CLASSES = [BACKGROUND, "object"]


@dataclass
class Export:
    """One HDF5 export folder: its index.json, that file's sha256 and its object table."""

    root: Path
    index: dict[str, Any]
    index_sha256: str

    @property
    def objects(self) -> list[str]:
        """Names by export-wide object id: objects[0] = "background"."""
        table = {int(k): str(v) for k, v in self.index.get("objects", {}).items()}
        return [BACKGROUND] + [table.get(i, f"object-{i}") for i in range(1, len(table) + 1)]

    def frames(self, split: str) -> int:
        return int(self.index["splits"].get(split, {}).get("frames", 0))

    def describe(self) -> dict[str, Any]:
        """What model.json records of the export: where, which, and what it came from."""
        return {
            "path": str(self.root.resolve()),
            "index_sha256": self.index_sha256,
            "labels": self.index.get("options", {}).get("labels", "auto"),
            "min_quality": self.index.get("options", {}).get("min_quality"),
            "sources": [
                {k: s.get(k) for k in ("name", "session", "run", "config_hash", "labeler_version")}
                for s in self.index.get("sources", [])
            ],
        }


def open_export(root: Path) -> Export:
    """Read and check OUT/index.json of an HDF5 export (one clear line when it is not one)."""
    root = Path(root)
    path = root / "index.json"
    if not path.is_file():
        raise TrainingError(
            f"{root}: no index.json; expected the --out folder of `robolabel export --format hdf5`"
        )
    data = path.read_bytes()
    try:
        index = json.loads(data)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise TrainingError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(index, dict) or index.get("format") != "hdf5":
        got = index.get("format") if isinstance(index, dict) else type(index).__name__
        raise TrainingError(
            f"{path}: expected an hdf5 export, got format {got!r}; export with --format hdf5"
        )
    return Export(root, index, hashlib.sha256(data).hexdigest())


def open_exports(roots: list[Path]) -> list[Export]:
    """Open every export; they must name the same objects in the same order."""
    if not roots:
        raise TrainingError("no shards given; pass the --out folder(s) of `robolabel export`")
    exports = [open_export(r) for r in roots]
    first = exports[0]
    for e in exports[1:]:
        if e.objects != first.objects:
            raise TrainingError(
                f"{e.root / 'index.json'}: objects {e.objects[1:]} differ from "
                f"{first.objects[1:]} in {first.root / 'index.json'}; export the sessions "
                "together (one object table) to train on both"
            )
    return exports


def class_names(exports: list[Export], binary: bool) -> list[str]:
    return list(BINARY_CLASSES) if binary else exports[0].objects


def check_split(exports: list[Export], split: str) -> None:
    """The split must exist in every export and hold frames somewhere."""
    for e in exports:
        if split not in e.index.get("splits", {}):
            known = ", ".join(e.index.get("splits", {})) or "none"
            raise TrainingError(
                f"{e.root / 'index.json'}: no split {split!r} (splits: {known}); pass --split"
            )
    if not any(e.frames(split) for e in exports):
        f = exports[0].index.get("filtered", {})
        left = ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in f.items() if v)
        raise TrainingError(
            f"{exports[0].root / 'index.json'}: split {split!r} has no frames"
            + (f" (left out at export: {left})" if left else "")
            + "; export labeled sessions, or lower --min-quality"
        )


def check_shard_files(exports: list[Export], split: str) -> None:
    """Every shard of the split is present at the size index.json recorded (a truncated or
    rewritten shard is caught here, before any training)."""
    for e in exports:
        for s in e.index["splits"][split]["shards"]:
            path = e.root / s["path"]
            if not path.is_file():
                raise TrainingError(f"{path}: shard is missing (listed in {e.root / 'index.json'})")
            size, want = path.stat().st_size, s.get("bytes")
            if want is not None and size != int(want):
                raise TrainingError(
                    f"{path}: {size} bytes, index.json records {want} (truncated or changed); "
                    "export again"
                )


@dataclass
class Frames:
    """Training frames at the network's input size (shapes in the module docstring)."""

    rgb: np.ndarray
    depth: np.ndarray
    valid: np.ndarray
    target: np.ndarray
    weight: np.ndarray
    keys: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.keys)

    def subset(self, idx: np.ndarray) -> Frames:
        idx = np.asarray(idx)
        return Frames(
            self.rgb[idx], self.depth[idx], self.valid[idx], self.target[idx],
            self.weight[idx], [self.keys[i] for i in idx],
        )  # fmt: skip


def round_of(key: str) -> str:
    """The round (one placement) of a frame key "<session>__<round>__view-XX"."""
    return key.rsplit("__", 1)[0]


def fraction_indices(keys: list[str], fraction: float, seed: int) -> np.ndarray:
    """Frame indices (in frame order) of a seeded subset of the rounds that holds at least
    ceil(fraction * frames) frames: what a collection of that size would hold (a round's
    views see one placement, so a smaller collection has fewer placements, not fewer views)."""
    n = len(keys)
    want = max(1, math.ceil(fraction * n - 1e-9))
    if want >= n:
        return np.arange(n)
    by_round = Counter(round_of(k) for k in keys)
    rounds = sorted(by_round)
    chosen: set[str] = set()
    count = 0
    for i in np.random.default_rng(seed).permutation(len(rounds)):
        if count >= want:
            break
        chosen.add(rounds[i])
        count += by_round[rounds[i]]
    return np.array([i for i, k in enumerate(keys) if round_of(k) in chosen])


def shrink_labels(mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W) label values -> (h, w): the value covering most of each output pixel."""
    values = np.unique(mask)
    if len(values) == 1:
        return np.full(size[::-1], values[0], mask.dtype)
    shares = np.stack(
        [
            cv2.resize((mask == v).astype(np.float32), size, interpolation=cv2.INTER_AREA)
            for v in values
        ]
    )
    return values[np.argmax(shares, axis=0)].astype(mask.dtype)


def shrink_depth(depth_m: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) meters, 0 = no return -> (h, w) mean of the valid pixels, (h, w) valid share."""
    valid = (depth_m > 0).astype(np.float32)
    total = cv2.resize(depth_m.astype(np.float32), size, interpolation=cv2.INTER_AREA)
    share = cv2.resize(valid, size, interpolation=cv2.INTER_AREA)
    mean = np.where(share > 1e-6, total / np.maximum(share, 1e-6), 0.0).astype(np.float32)
    return mean, share


class _ShrunkFrames:
    """A map-style dataset over one export's split (runs in the loader's workers): each frame
    read by H5FrameDataset, shrunk to the network's input size, mask values mapped to class
    indices. A frame that cannot be read comes back as {"error": one line naming the shard}
    (an exception raised in a worker would arrive wrapped in its traceback)."""

    def __init__(self, export: Export, split: str, size: tuple[int, int], binary: bool):
        from datasets.torch_dataset import H5FrameDataset

        self.frames = H5FrameDataset(export.root, split)
        self.size = size
        self.binary = binary

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> dict[str, Any]:
        try:
            return self._shrink(self.frames[i])
        except SessionError as e:
            return {"error": str(e)}
        except (OSError, KeyError, ValueError, RuntimeError) as e:  # h5py on a damaged shard
            shard = self.frames.shards[self.frames.locate(i)[0]][0]
            return {
                "error": f"{shard}: frame {i} cannot be read ({type(e).__name__}: {e}); export again"
            }

    def _shrink(self, s: dict[str, Any]) -> dict[str, Any]:
        size = self.size
        rgb = cv2.resize(s["rgb"].numpy().transpose(1, 2, 0), size, interpolation=cv2.INTER_AREA)
        depth, share = shrink_depth(s["depth"][0].numpy(), size)
        mask = s["mask"].numpy()
        lut = np.zeros(256, np.uint8)  # mask value k -> class (export-wide id of object k)
        for k, object_id in enumerate(s["object_ids"].tolist(), start=1):
            lut[k] = 1 if self.binary else object_id
        target = shrink_labels(lut[np.clip(mask, 0, 255).astype(np.uint8)], size)
        conf = (s["confidence"].numpy() * 255.0).astype(np.float32)
        weight = cv2.resize(conf, size, interpolation=cv2.INTER_AREA)
        return {
            "rgb": np.ascontiguousarray(rgb.transpose(2, 0, 1)),
            "depth": depth,
            "valid": np.round(share * 255).astype(np.uint8),
            "target": target,
            "weight": np.round(weight).astype(np.uint8),
            "key": s["key"],
        }

    def close(self) -> None:
        self.frames.close()


def load_frames(
    exports: list[Export],
    split: str,
    size: tuple[int, int],
    binary: bool,
    workers: int = 0,
    on_frame: Any = None,
) -> Frames:
    """Read every frame of `split` from the exports, shrunk to size = (w, h). workers: reader
    processes (0 = this one). on_frame(done, total) is called as frames arrive."""
    import torch

    check_split(exports, split)
    check_shard_files(exports, split)
    w, h = size
    sets = [_ShrunkFrames(e, split, size, binary) for e in exports if e.frames(split)]
    total = sum(len(d) for d in sets)
    rgb = np.empty((total, 3, h, w), np.uint8)
    depth = np.empty((total, h, w), np.float32)
    valid = np.empty((total, h, w), np.uint8)
    target = np.empty((total, h, w), np.uint8)
    weight = np.empty((total, h, w), np.uint8)
    keys: list[str] = []
    n = 0
    for ds in sets:
        loader = torch.utils.data.DataLoader(
            ds, batch_size=None, num_workers=workers, collate_fn=_as_is
        )
        try:
            for s in loader:
                if "error" in s:
                    raise TrainingError(s["error"])
                rgb[n], depth[n], valid[n] = s["rgb"], s["depth"], s["valid"]
                target[n], weight[n] = s["target"], s["weight"]
                keys.append(s["key"])
                n += 1
                if on_frame is not None:
                    on_frame(n, total)
        finally:
            ds.close()
    return Frames(rgb, depth, valid, target, weight, keys)


def _as_is(sample: Any) -> Any:
    return sample
