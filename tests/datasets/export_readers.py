"""Test helpers: read an export back, per format, with each format's own tools (h5py,
webdataset, plain BOP file reads, pycocotools), into one shape:
{key: {"rgb", "depth_m", "mask", "K", "T_world_camera", "names", "split", "quality"}}."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import h5py
import numpy as np


def _png(path: Path) -> np.ndarray:
    arr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert arr is not None, path
    return cv2.cvtColor(arr, cv2.COLOR_BGR2RGB) if arr.ndim == 3 else arr


def read_hdf5(out: Path) -> dict[str, dict]:
    """Plain h5py + cv2, as documented in datasets/torch_dataset.py, for either layout."""
    index = json.loads((out / "index.json").read_text())
    frames = {}
    for split, info in index["splits"].items():
        for shard in info["shards"]:
            with h5py.File(out / shard["path"], "r") as f:
                png = f.attrs.get("layout", "array") == "png"
                assert f.attrs["layout"] == shard["layout"] == index["hdf5"]["layout"]
                assert f.attrs["depth_scale"] == shard["depth_scale"]

                def image(name, i, f=f, png=png, path=shard["path"]):
                    if not png:
                        return f[name][i]
                    img = cv2.imdecode(f[name][i], cv2.IMREAD_UNCHANGED)
                    assert img is not None, (path, name, i)
                    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if img.ndim == 3 else img

                names = f["object_names"].asstr()[:]
                for i in range(f.attrs["frames"]):
                    frames[f["key"].asstr()[i]] = {
                        "rgb": image("rgb", i),
                        "depth_m": image("depth", i) * f.attrs["depth_scale"],
                        "mask": image("mask", i),
                        "confidence": image("confidence", i),
                        "K": f["K"][i],
                        "T_world_camera": f["T_world_camera"][i],
                        "names": [str(names[k]) for k in f["object_ids"][i]],
                        "split": split,
                        "quality": float(f["quality"][i]),
                        "layout": "png" if png else "array",
                    }
    return frames


def read_webdataset(out: Path) -> dict[str, dict]:
    import webdataset as wds

    from datasets.exporters.webdataset import decoders

    index = json.loads((out / "index.json").read_text())
    frames = {}
    for split, info in index["splits"].items():
        if not info["shards"]:
            continue
        ds = wds.WebDataset(str(out / info["url"]), shardshuffle=False).decode(*decoders())
        for s in ds:
            meta = s["json"]
            assert s["__key__"] == meta["key"]
            frames[meta["key"]] = {
                "rgb": s["rgb.png"],
                "depth_m": s["depth.png"] * meta["depth_scale"],
                "mask": s["mask.png"],
                "confidence": s.get("confidence.png"),
                "K": np.array(meta["K"]),
                "T_world_camera": np.array(meta["T_world_camera"]),
                "names": [o["name"] for o in meta["objects"]],
                "split": split,
                "quality": meta["quality"],
            }
    return frames


def read_bop(out: Path) -> dict[str, dict]:
    index = json.loads((out / "index.json").read_text())
    objects = index["objects"]
    frames = {}
    for split, info in index["splits"].items():
        for shard in info["shards"]:
            scene = out / shard["path"]
            cams = json.loads((scene / "scene_camera.json").read_text())
            gts = json.loads((scene / "scene_gt.json").read_text())
            source = json.loads((scene / "scene_source.json").read_text())
            for im, cam in cams.items():
                im_id = int(im)
                rgb = _png(scene / "rgb" / f"{im_id:06d}.png")
                mask = np.zeros(rgb.shape[:2], np.uint8)
                for gt_id, _ in enumerate(gts[im]):
                    m = _png(scene / "mask_visib" / f"{im_id:06d}_{gt_id:06d}.png")
                    assert set(np.unique(m)) <= {0, 255}
                    mask[m > 0] = gt_id + 1
                R = np.array(cam["cam_R_w2c"]).reshape(3, 3)
                t = np.array(cam["cam_t_w2c"]) / 1000.0
                T_cw = np.eye(4)
                T_cw[:3, :3], T_cw[:3, 3] = R, t
                frames[source[im]["key"]] = {
                    "rgb": rgb,
                    "depth_m": _png(scene / "depth" / f"{im_id:06d}.png")
                    * cam["depth_scale"]
                    / 1000.0,
                    "mask": mask,
                    "K": np.array(cam["cam_K"]).reshape(3, 3),
                    "T_world_camera": np.linalg.inv(T_cw),
                    "names": [objects[str(g["obj_id"])] for g in gts[im]],
                    "split": split,
                    "quality": source[im]["quality"],
                }
    return frames


def read_coco(out: Path) -> dict[str, dict]:
    from pycocotools.coco import COCO

    index = json.loads((out / "index.json").read_text())
    frames = {}
    for split, info in index["splits"].items():
        for shard in info["shards"]:
            coco = COCO(str(out / shard["annotations"]))
            folder = out / shard["path"]
            for img in coco.dataset["images"]:
                mask = np.zeros((img["height"], img["width"]), np.uint8)
                names = {}
                for ann in coco.loadAnns(coco.getAnnIds(imgIds=[img["id"]])):
                    mask[coco.annToMask(ann) > 0] = ann["mask_value"]
                    names[ann["mask_value"]] = coco.cats[ann["category_id"]]["name"]
                frames[img["key"]] = {
                    "rgb": _png(folder / img["file_name"]),
                    "depth_m": _png(folder / img["depth_file"]) * img["depth_scale"],
                    "mask": mask,
                    "K": np.array(img["K"]),
                    "T_world_camera": np.array(img["T_world_camera"]),
                    "names_by_value": names,
                    "split": split,
                    "quality": img["quality"],
                }
    return frames


READERS = {"hdf5": read_hdf5, "webdataset": read_webdataset, "bop": read_bop, "coco": read_coco}
