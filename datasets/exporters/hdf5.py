"""HDF5 shards: OUT/<split>/shard-NNNNNN.h5, chunked one frame per chunk, LZF-compressed.

Datasets of a shard with N frames of H x W pixels (read them with plain h5py, see
datasets/torch_dataset.py for an example):

    rgb             (N, H, W, 3) uint8    RGB
    depth           (N, H, W)    uint16   units of attrs["depth_scale"] meters; 0 = no return
    mask            (N, H, W)    uint8    0 = background, k = the frame's k-th object
    confidence      (N, H, W)    uint8    0..255 confidence of the mask decision
    K               (N, 3, 3)    float64  color intrinsics (pixels)
    T_world_camera  (N, 4, 4)    float64  camera-to-world pose (meters)
    quality         (N,)         float64  the labeler's quality score
    object_ids      (N,)         vlen int32: object_ids[n][k-1] = export-wide id of mask value k
    key             (N,)         str      "<session>__<round>__view-XX"
    session, pass   (N,)         str;     view (N,) int16
    object_names    (M + 1,)     str      object_names[id]; object_names[0] = "background"
    attrs: schema, split, depth_scale, width, height, frames, objects (JSON {id: name})

rgb/depth/mask/confidence are LZF-compressed (depth with the shuffle filter): LZF is what
keeps writing near memory speed; gzip would halve throughput for ~20% smaller rgb.
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from datasets.exporters import register_exporter
from datasets.exporters.base import ExportOptions, ObjectTable, Sample, discard, publish, tmp_name

SCHEMA = "robolabel.hdf5/1"


@register_exporter("hdf5")
class HDF5Writer:
    shard_per_round = False

    def __init__(self, out: Path, objects: ObjectTable, options: ExportOptions):
        self.out = Path(out)
        self.objects = objects
        self.capacity = options.shard_size
        self._file: h5py.File | None = None
        self._tmp: Path | None = None
        self._final: Path | None = None
        self._n = 0
        self._shape: tuple[int, int] | None = None
        self._depth_scale: float | None = None
        self._split = ""

    def prepare(self, s: Sample) -> dict[str, Any]:
        return {
            "rgb": s.color(),
            "depth": s.depth_units(),
            "mask": s.mask(),
            "confidence": s.confidence(),
            "K": s.K,
            "T_world_camera": s.T_world_camera,
            "quality": s.quality,
            "object_ids": np.array([o["id"] for o in s.objects], np.int32),
            "key": s.key,
            "session": s.unit.session_name,
            "pass": s.pass_name,
            "view": s.view,
            "depth_scale": s.depth_scale,
        }

    def fits(self, p: dict[str, Any]) -> bool:
        return p["mask"].shape == self._shape and p["depth_scale"] == self._depth_scale

    def open_shard(self, split: str, index: int) -> None:
        d = self.out / split
        d.mkdir(parents=True, exist_ok=True)
        self._final = d / f"shard-{index:06d}.h5"
        self._tmp = tmp_name(self._final)
        self._file = h5py.File(self._tmp, "w")
        self._n = 0
        self._shape = None
        self._split = split

    def _create(self, p: dict[str, Any]) -> None:
        f = self._file
        h, w = p["mask"].shape
        cap = self.capacity

        def ds(name, shape, dtype, compress=False, shuffle=False):
            kw = {"compression": "lzf", "shuffle": shuffle} if compress else {}
            f.create_dataset(
                name, (cap, *shape), dtype, maxshape=(None, *shape), chunks=(1, *shape), **kw
            )

        ds("rgb", (h, w, 3), np.uint8, True)
        ds("depth", (h, w), np.uint16, True, True)
        ds("mask", (h, w), np.uint8, True)
        ds("confidence", (h, w), np.uint8, True)
        small = {"chunks": True, "maxshape": (None,)}
        f.create_dataset("K", (cap, 3, 3), np.float64, maxshape=(None, 3, 3), chunks=(64, 3, 3))
        f.create_dataset(
            "T_world_camera", (cap, 4, 4), np.float64, maxshape=(None, 4, 4), chunks=(64, 4, 4)
        )
        f.create_dataset("quality", (cap,), np.float64, **small)
        f.create_dataset("object_ids", (cap,), h5py.vlen_dtype(np.int32), **small)
        for name in ("key", "session", "pass"):
            f.create_dataset(name, (cap,), h5py.string_dtype(), **small)
        f.create_dataset("view", (cap,), np.int16, **small)
        self._shape = (h, w)
        self._depth_scale = p["depth_scale"]

    def write(self, p: dict[str, Any]) -> None:
        if self._shape is None:
            self._create(p)
        f, i = self._file, self._n
        if i >= f["rgb"].shape[0]:
            for name in f:
                f[name].resize(i + 64, axis=0)
        f["rgb"][i] = p["rgb"]
        f["depth"][i] = p["depth"]
        f["mask"][i] = p["mask"]
        f["confidence"][i] = p["confidence"]
        f["K"][i] = p["K"]
        f["T_world_camera"][i] = p["T_world_camera"]
        f["quality"][i] = p["quality"]
        f["object_ids"][i] = p["object_ids"]
        f["key"][i] = p["key"]
        f["session"][i] = p["session"]
        f["pass"][i] = p["pass"]
        f["view"][i] = p["view"]
        self._n += 1

    def close_shard(self) -> dict[str, Any]:
        f, n = self._file, self._n
        for name in list(f):
            f[name].resize(n, axis=0)
        names = self.objects.names()
        f.create_dataset(
            "object_names", data=np.array(names, dtype=object), dtype=h5py.string_dtype()
        )
        f.attrs["schema"] = SCHEMA
        f.attrs["split"] = self._split
        f.attrs["frames"] = n
        f.attrs["depth_scale"] = float(self._depth_scale)
        f.attrs["height"], f.attrs["width"] = self._shape
        f.attrs["objects"] = json.dumps(self.objects.to_json())
        f.close()
        self._file = None
        publish(self._tmp, self._final)
        rec = {
            "path": str(self._final.relative_to(self.out)),
            "frames": n,
            "bytes": self._final.stat().st_size,
        }
        self._tmp = None
        return rec

    def abort_shard(self) -> None:
        if self._file is not None:
            with contextlib.suppress(Exception):  # the shard is being thrown away
                self._file.close()
            self._file = None
        discard(self._tmp)
        self._tmp = None

    def finish(self, index: dict[str, Any]) -> None:
        index["hdf5"] = {"schema": SCHEMA, "layout": "see datasets/exporters/hdf5.py"}
