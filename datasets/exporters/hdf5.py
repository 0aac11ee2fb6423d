"""HDF5 shards: OUT/<split>/shard-NNNNNN.h5, in one of two layouts (attrs["layout"]).

layout "png" (the default, `--hdf5-layout png`): the images are the session's own PNG files,
stored as they are (checked against the journal's sha256 and for PNG structure, never
decoded or re-encoded), one variable-length uint8 entry per frame:

    rgb             (N,)  vlen uint8  the bytes of an 8-bit RGB PNG (cv2.imdecode gives BGR)
    depth           (N,)  vlen uint8  a 16-bit gray PNG: units of attrs["depth_scale"] meters
    mask            (N,)  vlen uint8  an 8-bit gray PNG: 0 = background, k = k-th object
    confidence      (N,)  vlen uint8  an 8-bit gray PNG: 0..255 (all 255 when the labeler
                                      wrote no confidence map)

layout "array" (`--hdf5-layout array`): decoded pixels, chunked one frame per chunk:

    rgb             (N, H, W, 3) uint8    RGB; LZF by default, `--rgb-compression` lzf|gzip|none
    depth           (N, H, W)    uint16   units of attrs["depth_scale"] meters; 0 = no return
    mask            (N, H, W)    uint8    0 = background, k = the frame's k-th object
    confidence      (N, H, W)    uint8    0..255 confidence of the mask decision

Both layouts carry the same per-frame metadata, chunked and gzip-compressed (any HDF5 tool
reads it):

    K               (N, 3, 3)    float64  color intrinsics (pixels)
    dist            (N, 5)       float64  lens distortion k1 k2 p1 p2 k3 (OpenCV); the images
                                          are as captured (distorted): cv2.undistort(img, K, dist)
    T_world_camera  (N, 4, 4)    float64  camera-to-world pose (meters)
    quality         (N,)         float64  the labeler's quality score
    object_ids      (N,)         vlen int32: object_ids[n][k-1] = export-wide id of mask value k
    key             (N,)         str      "<session>__<round>__view-XX"
    session, pass   (N,)         str;     view (N,) int16
    object_names    (M + 1,)     str      object_names[id]; object_names[0] = "background"
    attrs: schema, layout, split, depth_scale, width, height, frames, objects (JSON {id: name}),
           rgb_compression (array layout only)

index.json records the layout and depth_scale under "hdf5" and in each shard's record. How to
read either layout with plain h5py (and cv2): datasets/torch_dataset.py.

Cost per 640x480 frame (real APC frames, one core): the png layout reads, hashes and copies
~0.7 MB of PNG bytes, no pixel work (export ~450 frames/s; PNG bytes are buffered and
written 8 frames at a time); shards are the size of the session's files, and a reader
decodes the PNGs (~20 ms/frame with cv2). The array layout decodes the PNGs at export
(~16 ms) and LZF-compresses the pixels (rgb ~7 ms, only ~11% smaller; gzip-1 27% smaller
at ~17 ms): ~35 frames/s, ~1 MB/frame, but a reader gets pixels without decoding (~9 ms).
"""

from __future__ import annotations

import contextlib
import json
import struct
import zlib
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from datasets.errors import SessionError
from datasets.exporters import register_exporter
from datasets.exporters.base import (
    ExportOptions,
    ObjectTable,
    Sample,
    check_png,
    discard,
    publish,
    tmp_name,
)
from datasets.png import encode_png

SCHEMA = "robolabel.hdf5/2"
LAYOUTS = ("png", "array")
DEFAULT_LAYOUT = "png"
RGB_COMPRESSIONS = ("lzf", "gzip", "none")
IMAGES = ("rgb", "depth", "mask", "confidence")
_META = ("K", "dist", "T_world_camera", "quality", "object_ids", "key", "session", "pass", "view")
_FORMAT_OPTIONS = ("layout", "rgb_compression")
# png layout: PNG bytes are buffered and written to the shard in blocks of at most this many
# frames or bytes (one HDF5 write per block and image kind instead of one per frame).
FLUSH_FRAMES = 8
FLUSH_BYTES = 8 * 2**20
META_CHUNK = 256  # frames per chunk of the metadata datasets


def check_png_crc(data: bytes, source: Path) -> None:
    """Verify the CRC of every PNG chunk (cheap: no inflate), for PNG files that have no
    journal sha256 (the labeler's mask and confidence): corruption anywhere is caught."""
    pos, n = 8, len(data)
    while pos + 12 <= n:
        (length,) = struct.unpack_from(">I", data, pos)
        end = pos + 12 + length
        if end > n:
            break
        (crc,) = struct.unpack_from(">I", data, end - 4)
        if zlib.crc32(data[pos + 4 : end - 4]) != crc:
            raise SessionError(f"{source}: not a readable PNG (chunk CRC mismatch: corrupt)")
        if data[pos + 4 : pos + 8] == b"IEND":
            return
        pos = end
    raise SessionError(f"{source}: not a readable PNG (truncated or corrupt)")


def _options(options: ExportOptions) -> tuple[str, str | None]:
    fo = options.format_options
    unknown = sorted(set(fo) - set(_FORMAT_OPTIONS))
    if unknown:
        raise SessionError(
            f"hdf5: unknown format option(s) {', '.join(unknown)}; known: {', '.join(_FORMAT_OPTIONS)}"
        )
    layout = fo.get("layout") or DEFAULT_LAYOUT
    if layout not in LAYOUTS:
        raise SessionError(f"--hdf5-layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
    rgb = fo.get("rgb_compression")
    if rgb is not None and rgb not in RGB_COMPRESSIONS:
        raise SessionError(
            f"hdf5 rgb compression must be one of {', '.join(RGB_COMPRESSIONS)}, got {rgb!r}"
        )
    if rgb is not None and layout != "array":
        raise SessionError(
            f"--rgb-compression {rgb} applies to --hdf5-layout array; the {layout} layout "
            "stores the session's PNG files as they are"
        )
    return layout, rgb or "lzf"


@register_exporter("hdf5")
class HDF5Writer:
    shard_per_round = False

    def __init__(self, out: Path, objects: ObjectTable, options: ExportOptions):
        self.out = Path(out)
        self.objects = objects
        self.capacity = options.shard_size
        self.layout, rgb = _options(options)
        self.rgb_compression = None if rgb == "none" else rgb
        self._images: dict[str, Any] = {}
        self._pending: dict[str, list[bytes]] = {k: [] for k in IMAGES}
        self._pending_bytes = 0
        self._meta: dict[str, list] = {k: [] for k in _META}
        self._file: h5py.File | None = None
        self._tmp: Path | None = None
        self._final: Path | None = None
        self._n = 0
        self._shape: tuple[int, int] | None = None
        self._depth_scale: float | None = None
        self._depth_scales: set[float] = set()
        self._split = ""
        self._full_confidence: dict[tuple[int, int], bytes] = {}

    # ---- prepare: every read and check ---------------------------------------------------

    def prepare(self, s: Sample) -> dict[str, Any]:
        p = self._prepare_png(s) if self.layout == "png" else self._prepare_array(s)
        p.update(
            K=s.K,
            dist=np.asarray(s.dist, np.float64),
            T_world_camera=s.T_world_camera,
            quality=s.quality,
            object_ids=np.array([o["id"] for o in s.objects], np.int32),
            key=s.key,
            session=s.unit.session_name,
            view=s.view,
            depth_scale=s.depth_scale,
            shape=(s.height, s.width),
        )
        p["pass"] = s.pass_name
        return p

    def _prepare_array(self, s: Sample) -> dict[str, Any]:
        return {
            "rgb": s.color(),
            "depth": s.depth_units(),
            "mask": s.mask(),
            "confidence": s.confidence(),
        }

    def _prepare_png(self, s: Sample) -> dict[str, Any]:
        w, h = s.width, s.height
        mask = s.mask_png()
        check_png(mask, s.mask_path, w, h, 8, 0)
        check_png_crc(mask, s.mask_path)
        conf = s.confidence_png()
        if conf is None:  # no confidence map: all 255, as the array layout stores it
            conf = self._full_confidence.get((h, w))
            if conf is None:
                conf = encode_png(np.full((h, w), 255, np.uint8), 9)
                self._full_confidence[(h, w)] = conf
        else:
            check_png(conf, s.lf.confidence_path, w, h, 8, 0)
            check_png_crc(conf, s.lf.confidence_path)
        return {"rgb": s.color_png(), "depth": s.depth_png(), "mask": mask, "confidence": conf}

    def fits(self, p: dict[str, Any]) -> bool:
        return p["shape"] == self._shape and p["depth_scale"] == self._depth_scale

    # ---- shards --------------------------------------------------------------------------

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
        self._pending = {k: [] for k in IMAGES}
        self._pending_bytes = 0

    def _create(self, p: dict[str, Any]) -> None:
        f = self._file
        h, w = p["shape"]
        if self.layout == "png":
            vlen = h5py.vlen_dtype(np.uint8)
            self._images = {
                k: f.create_dataset(k, (0,), vlen, maxshape=(None,), chunks=(64,)) for k in IMAGES
            }
        else:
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
        if self.layout == "png":
            for k in IMAGES:
                self._pending[k].append(p[k])
                self._pending_bytes += len(p[k])
            if len(self._pending["rgb"]) >= FLUSH_FRAMES or self._pending_bytes >= FLUSH_BYTES:
                self._flush()
        else:
            i = self._n
            if i >= self._images["rgb"].shape[0]:
                for d in self._images.values():
                    d.resize(i + 64, axis=0)
            for name, d in self._images.items():
                d[i] = p[name]
        for k in _META:  # small per-frame fields: written once per shard, at close
            self._meta[k].append(p[k])
        self._n += 1

    def _flush(self) -> None:
        """Append the buffered PNG entries to the vlen datasets, one write per kind."""
        count = len(self._pending["rgb"])
        if not count:
            return
        for k in IMAGES:
            _append_vlen(self._images[k], self._pending[k])
        self._pending = {k: [] for k in IMAGES}
        self._pending_bytes = 0

    def close_shard(self) -> dict[str, Any]:
        f, n, m = self._file, self._n, self._meta
        if self.layout == "png":
            self._flush()
        else:
            for d in self._images.values():
                d.resize(n, axis=0)

        def meta(name, data, dtype=None):
            data = np.asarray(data) if dtype is None else data
            chunks = (min(n, META_CHUNK), *data.shape[1:])
            kw = {} if dtype is None else {"dtype": dtype}
            f.create_dataset(name, data=data, chunks=chunks, compression="gzip", shuffle=True, **kw)

        meta("K", np.array(m["K"], np.float64).reshape(n, 3, 3))
        meta("dist", np.array(m["dist"], np.float64).reshape(n, 5))
        meta("T_world_camera", np.array(m["T_world_camera"], np.float64).reshape(n, 4, 4))
        meta("quality", np.array(m["quality"], np.float64))
        ids = f.create_dataset("object_ids", (n,), h5py.vlen_dtype(np.int32))
        _write_vlen(ids, 0, m["object_ids"])
        for k in ("key", "session", "pass"):
            meta(k, np.array(m[k], dtype=object), h5py.string_dtype())
        meta("view", np.array(m["view"], np.int16))
        f.create_dataset(
            "object_names",
            data=np.array(self.objects.names(), dtype=object),
            dtype=h5py.string_dtype(),
        )
        f.attrs["schema"] = SCHEMA
        f.attrs["layout"] = self.layout
        f.attrs["split"] = self._split
        f.attrs["frames"] = n
        f.attrs["depth_scale"] = float(self._depth_scale)
        f.attrs["height"], f.attrs["width"] = self._shape
        f.attrs["objects"] = json.dumps(self.objects.to_json())
        if self.layout == "array":
            f.attrs["rgb_compression"] = self.rgb_compression or "none"
        f.close()
        self._file = None
        publish(self._tmp, self._final)
        rec = {
            "path": str(self._final.relative_to(self.out)),
            "frames": n,
            "bytes": self._final.stat().st_size,
            "layout": self.layout,
            "depth_scale": float(self._depth_scale),
        }
        self._depth_scales.add(float(self._depth_scale))
        self._tmp = None
        self._meta = {k: [] for k in _META}
        return rec

    def abort_shard(self) -> None:
        self._pending = {k: [] for k in IMAGES}
        if self._file is not None:
            with contextlib.suppress(Exception):  # the shard is being thrown away
                self._file.close()
            self._file = None
        discard(self._tmp)
        self._tmp = None

    def finish(self, index: dict[str, Any]) -> None:
        scales = sorted(self._depth_scales)
        index["hdf5"] = {
            "schema": SCHEMA,
            "layout": self.layout,
            # meters per depth unit; when sessions differ, each shard's record says its own
            "depth_scale": scales[0] if len(scales) == 1 else None,
            "depth_scales": scales,
            "doc": "datasets/exporters/hdf5.py; reading: datasets/torch_dataset.py",
        }


def _write_vlen(ds: h5py.Dataset, start: int, items: list) -> None:
    """Write `items` (bytes or 1-D arrays) to ds[start : start + len(items)] in one HDF5
    call (h5py's slice assignment would turn equal-length items into a 2-D array)."""
    if not items:
        return
    base = h5py.check_vlen_dtype(ds.dtype)
    data = np.empty(len(items), object)
    for i, item in enumerate(items):
        data[i] = (
            np.frombuffer(item, np.uint8) if isinstance(item, bytes) else np.asarray(item, base)
        )
    mspace = h5py.h5s.create_simple((len(items),))
    fspace = ds.id.get_space()
    fspace.select_hyperslab((start,), (len(items),))
    ds.id.write(mspace, fspace, data)


def _append_vlen(ds: h5py.Dataset, items: list[bytes]) -> None:
    start = ds.shape[0]
    ds.resize((start + len(items),))
    _write_vlen(ds, start, items)
