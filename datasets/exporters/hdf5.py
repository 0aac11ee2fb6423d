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

Images are chunked one frame per chunk. depth, mask and confidence are LZF-compressed (depth
with the shuffle filter): ~3.5x smaller depth, ~30x smaller masks, at ~1 ms/frame. rgb is
LZF-compressed by default; sensor RGB compresses little (real APC frames: 11% with LZF at
~7 ms/frame, 27% with gzip-1 at ~17 ms/frame), so `rgb_compression` (export option, CLI
`--rgb-compression`) picks lzf (default), gzip or none (fastest; attrs["rgb_compression"]
says which). Every HDF5 reader decodes LZF through h5py; gzip works in any HDF5 tool.
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from datasets.errors import SessionError
from datasets.exporters import register_exporter
from datasets.exporters.base import ExportOptions, ObjectTable, Sample, discard, publish, tmp_name

SCHEMA = "robolabel.hdf5/1"
RGB_COMPRESSIONS = ("lzf", "gzip", "none")
_META = ("K", "T_world_camera", "quality", "object_ids", "key", "session", "pass", "view")


@register_exporter("hdf5")
class HDF5Writer:
    shard_per_round = False

    def __init__(self, out: Path, objects: ObjectTable, options: ExportOptions):
        self.out = Path(out)
        self.objects = objects
        self.capacity = options.shard_size
        rgb = options.format_options.get("rgb_compression", "lzf")
        if rgb not in RGB_COMPRESSIONS:
            raise SessionError(
                f"hdf5 rgb compression must be one of {', '.join(RGB_COMPRESSIONS)}, got {rgb!r}"
            )
        self.rgb_compression = None if rgb == "none" else rgb
        self._images: dict[str, Any] = {}
        self._meta: dict[str, list] = {k: [] for k in _META}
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
        # No chunk cache: each frame's chunks are compressed and written as they come.
        self._file = h5py.File(self._tmp, "w", rdcc_nbytes=0)
        self._n = 0
        self._shape = None
        self._split = split
        self._meta = {k: [] for k in _META}

    def _create(self, p: dict[str, Any]) -> None:
        f = self._file
        h, w = p["mask"].shape
        cap = self.capacity

        def image(name, shape, dtype, compression, shuffle=False):
            kw = {"compression": compression, "shuffle": shuffle} if compression else {}
            if compression == "gzip":
                kw["compression_opts"] = 1
            return f.create_dataset(
                name, (cap, *shape), dtype, maxshape=(None, *shape), chunks=(1, *shape), **kw
            )

        self._images = {
            "rgb": image("rgb", (h, w, 3), np.uint8, self.rgb_compression),
            "depth": image("depth", (h, w), np.uint16, "lzf", True),
            "mask": image("mask", (h, w), np.uint8, "lzf"),
            "confidence": image("confidence", (h, w), np.uint8, "lzf"),
        }
        self._shape = (h, w)
        self._depth_scale = p["depth_scale"]

    def write(self, p: dict[str, Any]) -> None:
        if self._shape is None:
            self._create(p)
        i = self._n
        if i >= self._images["rgb"].shape[0]:
            for d in self._images.values():
                d.resize(i + 64, axis=0)
        for name, d in self._images.items():
            d[i] = p[name]
        for k in _META:  # small per-frame fields: written once per shard, at close
            self._meta[k].append(p[k])
        self._n += 1

    def close_shard(self) -> dict[str, Any]:
        f, n, m = self._file, self._n, self._meta
        for d in self._images.values():
            d.resize(n, axis=0)
        f.create_dataset("K", data=np.array(m["K"], np.float64).reshape(n, 3, 3))
        f.create_dataset(
            "T_world_camera", data=np.array(m["T_world_camera"], np.float64).reshape(n, 4, 4)
        )
        f.create_dataset("quality", data=np.array(m["quality"], np.float64))
        ids = f.create_dataset("object_ids", (n,), h5py.vlen_dtype(np.int32))
        for i, v in enumerate(m["object_ids"]):
            ids[i] = v
        for k in ("key", "session", "pass"):
            f.create_dataset(k, data=np.array(m[k], dtype=object), dtype=h5py.string_dtype())
        f.create_dataset("view", data=np.array(m["view"], np.int16))
        f.create_dataset(
            "object_names",
            data=np.array(self.objects.names(), dtype=object),
            dtype=h5py.string_dtype(),
        )
        f.attrs["schema"] = SCHEMA
        f.attrs["split"] = self._split
        f.attrs["frames"] = n
        f.attrs["depth_scale"] = float(self._depth_scale)
        f.attrs["height"], f.attrs["width"] = self._shape
        f.attrs["objects"] = json.dumps(self.objects.to_json())
        f.attrs["rgb_compression"] = self.rgb_compression or "none"
        f.close()
        self._file = None
        publish(self._tmp, self._final)
        rec = {
            "path": str(self._final.relative_to(self.out)),
            "frames": n,
            "bytes": self._final.stat().st_size,
        }
        self._tmp = None
        self._meta = {k: [] for k in _META}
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
