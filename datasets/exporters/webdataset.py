"""WebDataset shards: OUT/<split>/shard-NNNNNN.tar, readable by the `webdataset` package.

Each sample is a group of tar members sharing the key "<session>__<round>__view-XX":

    KEY.rgb.png         8-bit RGB (the session's PNG, passed through)
    KEY.depth.png       16-bit, units of json["depth_scale"] meters, 0 = no return
    KEY.mask.png        8-bit, 0 = background, k = json["objects"][k-1] (value k)
    KEY.confidence.png  8-bit 0..255 (when the labeler wrote one)
    KEY.json            key, session, pass, view, split, width, height, K, dist, T_world_camera,
                        depth_scale, quality, objects [{value, id, name, pixels}], run, ...

    import webdataset as wds
    from datasets.exporters.webdataset import decoders
    ds = wds.WebDataset("OUT/train/shard-{000000..000009}.tar", shardshuffle=False)
    ds = ds.decode(*decoders())   # rgb.png (H, W, 3) uint8, depth.png (H, W) uint16,
                                  # mask.png / confidence.png (H, W) uint8, json a dict
    depth_m = sample["depth.png"] * sample["json"]["depth_scale"]

webdataset's own image decoders ("pil", "rgb8", ...) convert every PNG to 8 bits, which
would destroy the 16-bit depth: use `decoders()` (or your own handler for "depth.png").

PNG files are passed through after a sha256 check against the session journal and a PNG
structure check (no decode), which is what makes this exporter fast; members are written
with a fixed mtime so the same input gives the same bytes.
"""

from __future__ import annotations

import contextlib
import io
import json
import tarfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from datasets.exporters import register_exporter
from datasets.exporters.base import ExportOptions, ObjectTable, Sample, discard, publish, tmp_name

MTIME = 1_700_000_000  # fixed member time: deterministic shards
COPY_BUFSIZE = 4 << 20  # a member in one write (tarfile copies 16 kB at a time by default)


def _png(data: bytes) -> np.ndarray:
    arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if arr is None:
        raise ValueError("not a readable PNG")
    return cv2.cvtColor(arr, cv2.COLOR_BGR2RGB) if arr.ndim == 3 else arr


def decoders() -> list[Any]:
    """Handlers for `WebDataset(...).decode(*decoders())` that keep every PNG's bit depth."""
    import webdataset as wds

    return [wds.handle_extension("rgb.png depth.png mask.png confidence.png", _png)]


@register_exporter("webdataset")
class WebDatasetWriter:
    shard_per_round = False

    def __init__(self, out: Path, objects: ObjectTable, options: ExportOptions):
        self.out = Path(out)
        self.objects = objects
        self._tar: tarfile.TarFile | None = None
        self._tmp: Path | None = None
        self._final: Path | None = None
        self._n = 0

    def prepare(self, s: Sample) -> tuple[str, list[tuple[str, bytes]]]:
        mask = s.mask()  # decoded to check it (cheap); the bytes are passed through
        del mask
        members = [
            ("rgb.png", s.color_png()),
            ("depth.png", s.depth_png()),
            ("mask.png", s.mask_png()),
        ]
        conf = s.confidence_png()
        if conf is not None:
            members.append(("confidence.png", conf))
        members.append(("json", json.dumps(s.meta(), separators=(",", ":")).encode()))
        return s.key, members

    def fits(self, prepared: Any) -> bool:
        return True

    def open_shard(self, split: str, index: int) -> None:
        d = self.out / split
        d.mkdir(parents=True, exist_ok=True)
        self._final = d / f"shard-{index:06d}.tar"
        self._tmp = tmp_name(self._final)
        self._tar = tarfile.open(  # noqa: SIM115 - closed in close_shard
            self._tmp, "w", format=tarfile.USTAR_FORMAT, copybufsize=COPY_BUFSIZE
        )
        self._n = 0

    def write(self, prepared: tuple[str, list[tuple[str, bytes]]]) -> None:
        key, members = prepared
        for ext, data in members:
            info = tarfile.TarInfo(f"{key}.{ext}")
            info.size = len(data)
            info.mtime = MTIME
            info.mode = 0o644
            self._tar.addfile(info, io.BytesIO(data))
        self._n += 1

    def close_shard(self) -> dict[str, Any]:
        self._tar.close()
        self._tar = None
        publish(self._tmp, self._final)
        self._tmp = None
        return {
            "path": str(self._final.relative_to(self.out)),
            "frames": self._n,
            "bytes": self._final.stat().st_size,
        }

    def abort_shard(self) -> None:
        if self._tar is not None:
            with contextlib.suppress(Exception):  # the shard is being thrown away
                self._tar.close()
            self._tar = None
        discard(self._tmp)
        self._tmp = None

    def finish(self, index: dict[str, Any]) -> None:
        for split, info in index["splits"].items():
            n = len(info["shards"])
            if n:
                info["url"] = f"{split}/shard-{{000000..{n - 1:06d}}}.tar"
