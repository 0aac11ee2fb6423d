"""COCO instance segmentation: OUT/<split>/shard-NNNNNN/ holding

    images/KEY.png        8-bit RGB (the session's PNG, passed through)
    depth/KEY.png         16-bit, units of images[i]["depth_scale"] meters (an extra field)
    annotations.json      COCO: info, licenses, categories (export-wide object ids), images
                          (file_name relative to this folder + robolabel extras: depth_file,
                          depth_scale, K, dist, T_world_camera, session, pass, view,
                          quality; dist = k1 k2 p1 p2 k3: images are as captured, not
                          undistorted),
                          annotations with compressed RLE masks (pycocotools), area, bbox,
                          iscrowd 0; an object with no pixels in a frame gets no annotation

    from pycocotools.coco import COCO
    coco = COCO("OUT/train/shard-000000/annotations.json"); coco.annToMask(coco.anns[1])

A shard is one COCO file (give a large --shard-size for a single file per split); image and
annotation ids are unique within a shard, category ids across the whole export.
"""

from __future__ import annotations

import datetime
import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from pycocotools import mask as mask_utils

from datasets.exporters import register_exporter
from datasets.exporters.base import ExportOptions, ObjectTable, Sample, discard, publish, tmp_name


def instances(mask: np.ndarray, objects: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per object (in `objects` order): its binary mask's compressed RLE (counts as str),
    area and [x, y, w, h] bbox; area 0 and bbox [-1, -1, -1, -1] when it has no pixels.

    COCO runs go down the columns. The label map is read in that order once, cut into runs
    of one value (numpy), and each object's runs with the gaps between them are its RLE
    counts, which pycocotools compresses (frPyObjects): the same strings as its encode of
    each binary mask, without building and scanning a full-size mask per object."""
    if not objects:
        return []
    h, w = mask.shape
    flat = cv2.transpose(mask).ravel()  # column-major; numpy's .T copy takes 10x longer
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    starts = np.concatenate(([0], change))
    ends = np.concatenate((change, [flat.size]))
    values = flat[starts]
    out = []
    for o in objects:
        mine = values == o["value"]
        s, e = starts[mine], ends[mine]
        counts = np.empty(2 * s.size + 1, np.int64)  # zeros, ones, zeros, ..., zeros
        counts[0] = s[0] if s.size else flat.size
        counts[2:-1:2] = s[1:] - e[:-1]
        counts[1::2] = e - s
        if s.size:
            counts[-1] = flat.size - e[-1]
            if counts[-1] == 0:  # ends on the last pixel: no trailing zeros, as encode
                counts = counts[:-1]
        rle = mask_utils.frPyObjects({"size": [h, w], "counts": counts.tolist()}, h, w)
        area = int(mask_utils.area(rle))
        bbox = [int(round(v)) for v in mask_utils.toBbox(rle)] if area else [-1, -1, -1, -1]
        rle["counts"] = rle["counts"].decode("ascii")
        out.append({"object": o, "rle": rle, "area": area, "bbox": bbox})
    return out


def coco_info(description: str) -> dict[str, Any]:
    return {
        "description": description,
        "url": "",
        "version": "1.0",
        "year": datetime.date.today().year,
        "contributor": "robolabel",
        "date_created": datetime.datetime.now(datetime.UTC).isoformat(" "),
    }


def categories(objects: ObjectTable) -> list[dict[str, Any]]:
    return [
        {"id": i, "name": n, "supercategory": "object"}
        for n, i in sorted(objects.ids.items(), key=lambda kv: kv[1])
    ]


@register_exporter("coco")
class COCOWriter:
    shard_per_round = False

    def __init__(self, out: Path, objects: ObjectTable, options: ExportOptions):
        self.out = Path(out)
        self.objects = objects
        self._tmp: Path | None = None
        self._final: Path | None = None
        self._images: list[dict[str, Any]] = []
        self._annotations: list[dict[str, Any]] = []

    def prepare(self, s: Sample) -> dict[str, Any]:
        return {
            "key": s.key,
            "rgb": s.color_png(),
            "depth": s.depth_png(),
            "instances": instances(s.mask(), s.objects),
            "meta": s.meta(),
        }

    def fits(self, prepared: Any) -> bool:
        return True

    def open_shard(self, split: str, index: int) -> None:
        d = self.out / split
        d.mkdir(parents=True, exist_ok=True)
        self._final = d / f"shard-{index:06d}"
        self._tmp = tmp_name(self._final)
        (self._tmp / "images").mkdir(parents=True)
        (self._tmp / "depth").mkdir()
        self._images, self._annotations = [], []
        self._split = split

    def write(self, p: dict[str, Any]) -> None:
        image_id = len(self._images) + 1
        meta = p["meta"]
        (self._tmp / "images" / f"{p['key']}.png").write_bytes(p["rgb"])
        (self._tmp / "depth" / f"{p['key']}.png").write_bytes(p["depth"])
        self._images.append(
            {
                "id": image_id,
                "file_name": f"images/{p['key']}.png",
                "width": meta["width"],
                "height": meta["height"],
                "license": 0,
                "depth_file": f"depth/{p['key']}.png",
                "depth_scale": meta["depth_scale"],
                "K": meta["K"],
                "dist": meta["dist"],
                "T_world_camera": meta["T_world_camera"],
                "session": meta["session"],
                "pass": meta["pass"],
                "view": meta["view"],
                "quality": meta["quality"],
                "key": p["key"],
            }
        )
        for inst in p["instances"]:
            if not inst["area"]:
                continue
            self._annotations.append(
                {
                    "id": len(self._annotations) + 1,
                    "image_id": image_id,
                    "category_id": inst["object"]["id"],
                    "segmentation": inst["rle"],
                    "area": inst["area"],
                    "bbox": inst["bbox"],
                    "iscrowd": 0,
                    "mask_value": inst["object"]["value"],
                }
            )

    def close_shard(self) -> dict[str, Any]:
        doc = {
            "info": coco_info(f"robolabel export, split {self._split}"),
            "licenses": [],
            "categories": categories(self.objects),
            "images": self._images,
            "annotations": self._annotations,
        }
        (self._tmp / "annotations.json").write_text(json.dumps(doc, separators=(",", ":")))
        publish(self._tmp, self._final)
        rec = {
            "path": str(self._final.relative_to(self.out)),
            "annotations": str((self._final / "annotations.json").relative_to(self.out)),
            "frames": len(self._images),
            "instances": len(self._annotations),
        }
        self._tmp = None
        self._images, self._annotations = [], []
        return rec

    def abort_shard(self) -> None:
        discard(self._tmp)
        self._tmp = None

    def finish(self, index: dict[str, Any]) -> None:
        pass
