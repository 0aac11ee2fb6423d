"""BOP (scene-wise) format: OUT/<split>/<scene_id:06d>/ as bop_toolkit reads it.

A BOP scene is one round (one placement; a round longer than --shard-size is cut into
several scenes). Finished scenes keep a temporary name until together they hold
--shard-size frames (or the export ends), then are made durable with one filesystem sync
and renamed (base.PendingShards). Per scene:

    rgb/{im_id:06d}.png                 8-bit RGB (the session's PNG, passed through)
    depth/{im_id:06d}.png               16-bit; depth in mm = value * depth_scale
    mask_visib/{im_id:06d}_{gt_id:06d}.png  0/255 visible mask of annotation gt_id
    mask/{im_id:06d}_{gt_id:06d}.png        0/255 full silhouette (only where the simulator
                                            knows it: --labels gt of a clutter session)
    scene_camera.json   {im_id: {cam_K (row-major 3x3), depth_scale (mm per unit: 0.1 for
                        the session's 0.1 mm), cam_R_w2c (row-major 3x3), cam_t_w2c (mm),
                        dist (robolabel's: k1 k2 p1 p2 k3, OpenCV)}}
    scene_gt.json       {im_id: [{obj_id}, ...]}: gt_id = position in the list = mask value - 1
                        (the frame's objects ordered by mask value)
    scene_gt_info.json  {im_id: [{bbox_obj, bbox_visib, px_count_all, px_count_valid,
                        px_count_visib, visib_fract}, ...]} (px_count_valid: the visible
                        pixels with depth, from label.json's valid_depth when it vouches
                        for the mask, else counted on the depth image)
    scene_gt_coco.json  COCO file of the scene with compressed RLE masks (pycocotools),
                        image file names relative to the scene folder ("rgb/000000.png")
    scene_source.json   (robolabel's) {im_id: {key, session, pass, view, quality}}
    OUT/camera.json     {cx, cy, fx, fy, width, height, depth_scale, dist} of the first frame

Lens distortion: BOP's camera model is a pinhole; the images are exported as captured (not
undistorted, which would resample the masks too) and `dist` records the coefficients, so a
reader that needs a pinhole image calls cv2.undistort(img, cam_K, dist) (and the same with
INTER_NEAREST on masks). A camera without distortion has dist all zero.

What robolabel cannot know, and writes instead: object poses are unknown (the labeler
segments, it does not fit models), so scene_gt entries carry only obj_id, unless the round
record gives the object's pose (`"T_world_object"`, 4x4 m, e.g. simulator rounds), in which
case cam_R_m2c / cam_t_m2c (mm) = inverse(T_world_camera) @ T_world_object are written in
that object's own frame. bop_toolkit's loaders treat both keys as optional. Without models
there is no amodal silhouette: bbox_obj = bbox_visib, px_count_all = px_count_visib and
visib_fract = 1 (0 when the object is not visible, with bboxes [-1, -1, -1, -1]); there is no
mask/ folder. Clutter sessions (one instance per object of the scene): with --labels gt the
simulator's full silhouettes give mask/{im_id:06d}_{gt_id:06d}.png, px_count_all, bbox_obj
and visib_fract; with the labeler's masks px_count_all is the instance's pixels in the round
it was added (label.json placed_pixels), so visib_fract = 1 - its occlusion there. Object ids are the export-wide ids of OUT/index.json ("objects").
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from datasets.atomic import atomic_write_json
from datasets.exporters import register_exporter
from datasets.exporters.base import (
    ExportOptions,
    ObjectTable,
    PendingShards,
    Sample,
    discard,
    tmp_name,
)
from datasets.exporters.coco import categories, coco_info, instances
from datasets.png import encode_png
from robot_io.poses import invert

MM = 1000.0


def bop_json(obj: dict[int, Any]) -> str:
    """bop_toolkit's save_json layout: one sorted key per line."""
    lines = [f'  "{k}": {json.dumps(obj[k], sort_keys=True)}' for k in sorted(obj)]
    return "{\n" + ",\n".join(lines) + "\n}"


def png_of(mask: np.ndarray) -> bytes:
    """A (H, W) bool mask as BOP's 0/255 8-bit PNG."""
    return encode_png(mask.astype(np.uint8) * 255)


def amodal(
    obj: dict[str, Any], visible: int, bbox: list[int], full: np.ndarray | None
) -> tuple[int, list[int]]:
    """(px_count_all, bbox_obj) of one annotation: from the simulator's full silhouette
    when known (gt labels of a clutter session); else the clutter labeler's placed_pixels
    (its visible pixels in the round it was added, bbox unknown: the visible one); else
    the visible mask itself."""
    if full is not None and full.any():
        ys, xs = np.nonzero(full)
        box = [
            int(xs.min()),
            int(ys.min()),
            int(xs.max() - xs.min() + 1),
            int(ys.max() - ys.min() + 1),
        ]
        return int(full.sum()), box
    return max(visible, int(obj.get("placed_pixels", 0))), bbox


@register_exporter("bop")
class BOPWriter:
    shard_per_round = True

    def __init__(self, out: Path, objects: ObjectTable, options: ExportOptions):
        self.out = Path(out)
        self.objects = objects
        self._tmp: Path | None = None
        self._final: Path | None = None
        self._scene_id = 0
        self._camera: dict[str, Any] | None = None
        self._pending = PendingShards(options.shard_size)
        self._reset()

    def _reset(self) -> None:
        self._cam: dict[int, Any] = {}
        self._gt: dict[int, Any] = {}
        self._info: dict[int, Any] = {}
        self._source: dict[int, Any] = {}
        self._images: list[dict[str, Any]] = []
        self._annotations: list[dict[str, Any]] = []
        self._first: dict[str, Any] | None = None

    def prepare(self, s: Sample) -> dict[str, Any]:
        rgb, depth_png = s.color_png(), s.depth_png()
        mask = s.mask()
        poses = {}
        for k, rec in enumerate(s.round_objects(), start=1):
            if isinstance(rec, dict) and "T_world_object" in rec:
                poses[int(rec.get("mask_value", k))] = np.asarray(rec["T_world_object"], np.float64)
        gts, infos, masks, full_masks = [], [], [], {}
        insts = instances(mask, s.objects)
        full = s.full_masks()
        T_camera_world = invert(s.T_world_camera)
        valid = s.valid_depth_pixels()  # per mask value: pixels with a depth return
        for o, inst in zip(s.objects, insts, strict=True):
            gt: dict[str, Any] = {"obj_id": o["id"]}
            if o["value"] in poses:
                T = T_camera_world @ poses[o["value"]]
                gt["cam_R_m2c"] = T[:3, :3].ravel().tolist()
                gt["cam_t_m2c"] = (T[:3, 3] * MM).tolist()
            n = inst["area"]
            bbox = inst["bbox"]  # pycocotools' [x, y, w, h] of the visible mask
            n_all, bbox_obj = amodal(o, n, bbox, full.get(o["value"]))
            gts.append(gt)
            infos.append(
                {
                    "bbox_obj": bbox_obj,
                    "bbox_visib": bbox,
                    "px_count_all": n_all,
                    "px_count_valid": int(valid[o["value"]]),
                    "px_count_visib": n,
                    "visib_fract": round(n / n_all, 6) if n_all else 0.0,
                }
            )
            if o["value"] in full:
                full_masks[len(gts) - 1] = png_of(full[o["value"]])
            masks.append(encode_png(cv2.compare(mask, o["value"], cv2.CMP_EQ)))  # 0/255
        return {
            "rgb": rgb,
            "depth": depth_png,
            "camera": {
                "cam_K": s.K.ravel().tolist(),
                "dist": s.dist,
                "depth_scale": s.depth_scale * MM,
                "cam_R_w2c": T_camera_world[:3, :3].ravel().tolist(),
                "cam_t_w2c": (T_camera_world[:3, 3] * MM).tolist(),
            },
            "gt": gts,
            "info": infos,
            "masks": masks,
            "full_masks": full_masks,
            "instances": insts,
            "source": {
                "key": s.key,
                "session": s.unit.session_name,
                "pass": s.pass_name,
                "view": s.view,
                "quality": s.meta()["quality"],
            },
            "size": (s.width, s.height),
            "K": s.K,
            "dist": s.dist,
            "depth_scale_mm": s.depth_scale * MM,
        }

    def fits(self, prepared: Any) -> bool:
        return True

    def open_shard(self, split: str, index: int) -> None:
        d = self.out / split
        d.mkdir(parents=True, exist_ok=True)
        existing = [p.name for p in d.iterdir() if p.is_dir()] + [
            p.name for p in self._pending.finals if p.parent == d
        ]
        self._scene_id = max((int(n) for n in existing if n.isdigit()), default=-1) + 1
        self._final = d / f"{self._scene_id:06d}"
        self._tmp = tmp_name(self._final)
        for sub in ("rgb", "depth", "mask_visib"):
            (self._tmp / sub).mkdir(parents=True)
        self._reset()

    def write(self, p: dict[str, Any]) -> None:
        im_id = len(self._cam)
        (self._tmp / "rgb" / f"{im_id:06d}.png").write_bytes(p["rgb"])
        (self._tmp / "depth" / f"{im_id:06d}.png").write_bytes(p["depth"])
        for gt_id, data in enumerate(p["masks"]):
            (self._tmp / "mask_visib" / f"{im_id:06d}_{gt_id:06d}.png").write_bytes(data)
        if p["full_masks"]:
            (self._tmp / "mask").mkdir(exist_ok=True)
        for gt_id, data in p["full_masks"].items():
            (self._tmp / "mask" / f"{im_id:06d}_{gt_id:06d}.png").write_bytes(data)
        self._cam[im_id] = p["camera"]
        self._gt[im_id] = p["gt"]
        self._info[im_id] = p["info"]
        self._source[im_id] = p["source"]
        w, h = p["size"]
        self._images.append(
            {
                "id": im_id,
                "file_name": f"rgb/{im_id:06d}.png",
                "width": w,
                "height": h,
                "license": 0,
            }
        )
        for gt, inst in zip(p["gt"], p["instances"], strict=True):
            if inst["area"]:
                self._annotations.append(
                    {
                        "id": len(self._annotations) + 1,
                        "image_id": im_id,
                        "category_id": gt["obj_id"],
                        "iscrowd": 0,
                        "area": inst["area"],
                        "bbox": inst["bbox"],
                        "segmentation": inst["rle"],
                        "width": w,
                        "height": h,
                        "ignore": False,
                    }
                )
        if self._camera is None:
            K = p["K"]
            self._camera = {
                "cx": float(K[0, 2]),
                "cy": float(K[1, 2]),
                "depth_scale": p["depth_scale_mm"],
                "dist": list(p["dist"]),
                "fx": float(K[0, 0]),
                "fy": float(K[1, 1]),
                "height": h,
                "width": w,
            }

    def close_shard(self) -> dict[str, Any]:
        t = self._tmp
        (t / "scene_camera.json").write_text(bop_json(self._cam))
        (t / "scene_gt.json").write_text(bop_json(self._gt))
        (t / "scene_gt_info.json").write_text(bop_json(self._info))
        (t / "scene_source.json").write_text(bop_json(self._source))
        coco = {
            "info": coco_info(f"robolabel BOP scene {self._scene_id:06d}"),
            "licenses": [],
            "categories": categories(self.objects),
            "images": self._images,
            "annotations": self._annotations,
        }
        (t / "scene_gt_coco.json").write_text(json.dumps(coco))
        first = next(iter(self._source.values()))
        self._pending.add(t, self._final, len(self._cam))
        rec = {
            "path": str(self._final.relative_to(self.out)),
            "scene_id": self._scene_id,
            "frames": len(self._cam),
            "session": first["session"],
            "pass": first["pass"],
        }
        self._tmp = None
        self._reset()
        return rec

    def abort_shard(self) -> None:
        discard(self._tmp)
        self._tmp = None
        self._pending.discard()

    def finish(self, index: dict[str, Any]) -> None:
        self._pending.publish()
        if self._camera is not None:
            atomic_write_json(self.out / "camera.json", self._camera)
        index["bop"] = {
            "poses": "scene_gt.json has obj_id only, unless rounds record T_world_object",
            "units": {"translation": "mm", "depth": "mm = value * depth_scale"},
        }
