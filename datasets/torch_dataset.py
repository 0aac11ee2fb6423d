"""A PyTorch Dataset over the HDF5 shards of `robolabel export --format hdf5`.

torch is optional: this module imports without it, and only building a dataset needs it
(`pip install torch`, or the project's dev extra).

    from datasets.torch_dataset import H5FrameDataset, collate
    ds = H5FrameDataset("shards/", split="train")
    loader = torch.utils.data.DataLoader(ds, batch_size=8, num_workers=2, collate_fn=collate)
    sample = ds[0]
    sample["rgb"]             (3, H, W) uint8 tensor, RGB
    sample["depth"]           (1, H, W) float32 tensor, meters, 0 = no return
    sample["mask"]            (H, W) int64 tensor, 0 = background, k = k-th object below
    sample["confidence"]      (H, W) float32 tensor in [0, 1]
    sample["K"]               (3, 3) float32;  sample["T_world_camera"] (4, 4) float64
    sample["quality"]         float;  sample["object_ids"] (n,) int64 (export-wide ids)
    sample["object_names"]    list of n names;  sample["key"] "<session>__<round>__view-XX"

Shards are opened lazily in each worker process (h5py handles do not survive a fork). Shards
of the png layout are decoded here, in the worker (cv2.imdecode: ~20 ms per 640x480 APC frame
on one core, against ~9 ms to read the LZF array layout): use DataLoader workers.

Reading the shards with plain h5py and OpenCV, no torch (layouts: datasets/exporters/hdf5.py).
A shard's attrs["layout"] says how its images are stored: "png" (the default) keeps the
session's PNG bytes, one vlen uint8 entry per frame, decoded with cv2.imdecode; "array"
holds decoded pixels (older shards without the attribute are "array").

    import json, cv2, h5py, numpy as np
    index = json.load(open("shards/index.json"))
    for shard in index["splits"]["train"]["shards"]:
        with h5py.File("shards/" + shard["path"]) as f:
            png = f.attrs.get("layout", "array") == "png"
            def image(name, i):
                if not png:
                    return f[name][i]
                img = cv2.imdecode(f[name][i], cv2.IMREAD_UNCHANGED)
                return cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if img.ndim == 3 else img
            names = f["object_names"].asstr()[:]          # names[id], names[0] = "background"
            for i in range(f.attrs["frames"]):
                rgb = image("rgb", i)                      # (H, W, 3) uint8 RGB
                depth_m = image("depth", i) * f.attrs["depth_scale"]   # (H, W) float meters
                mask = image("mask", i)                    # (H, W) uint8
                confidence = image("confidence", i)        # (H, W) uint8 0..255
                ids = f["object_ids"][i]                   # mask value k -> ids[k - 1]
                K, T = f["K"][i], f["T_world_camera"][i]
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from datasets.errors import SessionError

try:  # torch is optional
    import torch
    from torch.utils.data import Dataset as _TorchDataset
except ImportError:  # pragma: no cover - exercised where torch is missing
    torch = None
    _TorchDataset = object


def _require_torch() -> None:
    if torch is None:
        raise SessionError(
            "H5FrameDataset needs PyTorch: pip install torch (or read the shards with h5py, "
            "see datasets/torch_dataset.py)"
        )


def shard_paths(root: Path, split: str) -> list[tuple[Path, int]]:
    """(shard path, frames) of one split, from OUT/index.json."""
    root = Path(root)
    index_path = root / "index.json"
    if not index_path.is_file():
        raise SessionError(
            f"{root}: no index.json; is this the output of `robolabel export --format hdf5`?"
        )
    index = json.loads(index_path.read_text())
    if index.get("format") != "hdf5":
        raise SessionError(
            f"{index_path}: expected an hdf5 export, got format {index.get('format')!r}"
        )
    if split not in index["splits"]:
        raise SessionError(
            f"{index_path}: no split {split!r} (splits: {', '.join(index['splits'])})"
        )
    return [(root / s["path"], int(s["frames"])) for s in index["splits"][split]["shards"]]


class H5FrameDataset(_TorchDataset):
    """Frames of one split of an HDF5 export, as tensors plus metadata."""

    def __init__(self, root: Path | str, split: str = "train", transform: Any = None):
        _require_torch()
        self.root = Path(root)
        self.split = split
        self.transform = transform
        self.shards = shard_paths(self.root, split)
        self._starts = np.cumsum([0] + [n for _, n in self.shards])
        self._open: dict[int, Any] = {}
        self._pid = os.getpid()

    def __len__(self) -> int:
        return int(self._starts[-1])

    def _file(self, shard: int):
        import h5py

        if os.getpid() != self._pid:  # in a new worker: never reuse the parent's handles
            self._open, self._pid = {}, os.getpid()
        if shard not in self._open:
            path = self.shards[shard][0]
            try:
                self._open[shard] = h5py.File(path, "r")
            except (OSError, FileNotFoundError) as e:
                raise SessionError(f"{path}: cannot open HDF5 shard ({e})") from None
        return self._open[shard]

    def locate(self, i: int) -> tuple[int, int]:
        if not 0 <= i < len(self):
            raise IndexError(f"frame {i} out of range for {len(self)} frames")
        shard = int(np.searchsorted(self._starts, i, side="right") - 1)
        return shard, int(i - self._starts[shard])

    def _image(self, f: Any, shard: int, name: str, j: int) -> np.ndarray:
        """Frame j of image dataset `name`, decoded when the shard stores PNG bytes: (H, W, 3)
        uint8 RGB for rgb, (H, W) uint16 for depth, (H, W) uint8 for mask and confidence."""
        if f.attrs.get("layout", "array") != "png":
            return f[name][j]
        import cv2

        img = cv2.imdecode(f[name][j], cv2.IMREAD_UNCHANGED)
        if img is None:
            raise SessionError(
                f"{self.shards[shard][0]}: {name}[{j}] is not a readable PNG (shard corrupt?)"
            )
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if img.ndim == 3 else img

    def __getitem__(self, i: int) -> dict[str, Any]:
        shard, j = self.locate(int(i))
        f = self._file(shard)
        names = f["object_names"].asstr()
        ids = np.asarray(f["object_ids"][j], np.int64)
        rgb = self._image(f, shard, "rgb", j)
        depth = self._image(f, shard, "depth", j)
        sample = {
            "rgb": torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1))),
            "depth": torch.from_numpy(
                (depth.astype(np.float32) * np.float32(f.attrs["depth_scale"]))[None]
            ),
            "mask": torch.from_numpy(self._image(f, shard, "mask", j).astype(np.int64)),
            "confidence": torch.from_numpy(
                self._image(f, shard, "confidence", j).astype(np.float32) / 255.0
            ),
            "K": torch.from_numpy(f["K"][j].astype(np.float32)),
            "T_world_camera": torch.from_numpy(f["T_world_camera"][j]),
            "quality": float(f["quality"][j]),
            "object_ids": torch.from_numpy(ids),
            "object_names": [str(names[int(k)]) for k in ids],
            "key": f["key"].asstr()[j],
        }
        return self.transform(sample) if self.transform is not None else sample

    def close(self) -> None:
        for f in self._open.values():
            f.close()
        self._open = {}

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_open"] = {}
        return state


def collate(batch: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack the fixed-size tensors; keep per-frame object lists and keys as lists."""
    _require_torch()
    out: dict[str, Any] = {}
    for k in batch[0]:
        values = [b[k] for b in batch]
        if k in ("object_ids", "object_names", "key"):
            out[k] = values
        elif k == "quality":
            out[k] = torch.tensor(values, dtype=torch.float32)
        else:
            out[k] = torch.stack(values)
    return out
