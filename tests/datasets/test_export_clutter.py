"""Exports of a labeled clutter session carry one instance per object of the scene: COCO
one annotation per visible instance (loads with pycocotools), BOP scene_gt/scene_gt_info per
instance (mask_visib, and mask/ from the simulator's full silhouettes with --labels gt),
HDF5 and WebDataset the instance map with its id -> name table."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from collector.runner import collect_sim_session
from datasets.exporters import ExportOptions, export
from datasets.labels import open_run
from datasets.session import Session
from labeler.run import label_session
from robot_io.poses import invert
from tests.datasets.export_readers import read_hdf5, read_webdataset

OBJECTS = ["cracker_box", "kraft_box", "tea_box", "soda_can", "book"]


@pytest.fixture(scope="module")
def clutter(tmp_path_factory):
    root = tmp_path_factory.mktemp("clutter-export")
    path = collect_sim_session(root / "s", workcell="tote", objects=OBJECTS, grid="two",
                               seed=7, clutter=True)  # fmt: skip
    label_session(path, run="r1", overlays=False)
    run = open_run(Session.open(path), "r1")
    accepted = {lf.capture.key: lf for lf in run.frames() if lf.accepted}
    assert len(accepted) >= 5
    return {"root": root, "path": path, "accepted": accepted}


def by_key(clutter):
    return {f"s__{p}__view-{v:02d}": lf for (p, v), lf in clutter["accepted"].items()}


def test_coco_one_annotation_per_visible_instance(clutter):
    from pycocotools.coco import COCO

    out = clutter["root"] / "coco"
    result = export([clutter["path"]], "coco", out, ExportOptions(run="r1"))
    labeled = by_key(clutter)
    seen = 0
    for shard in result.index["splits"]["train"]["shards"]:
        coco = COCO(str(out / shard["annotations"]))
        for img in coco.dataset["images"]:
            lf = labeled[img["key"]]
            mask = lf.mask()
            anns = coco.loadAnns(coco.getAnnIds(imgIds=[img["id"]]))
            visible = [o for o in lf.objects if o["pixels"] > 0]
            assert len(anns) == len(visible)
            for ann, o in zip(sorted(anns, key=lambda a: a["mask_value"]), visible, strict=True):
                assert ann["iscrowd"] == 0 and ann["mask_value"] == o["value"]
                assert coco.cats[ann["category_id"]]["name"] == o["name"]
                m = coco.annToMask(ann) > 0
                assert np.array_equal(m, mask == o["value"])
                assert ann["area"] == o["pixels"] == int(m.sum())
                ys, xs = np.nonzero(m)
                assert ann["bbox"] == [
                    xs.min(),
                    ys.min(),
                    xs.max() - xs.min() + 1,
                    ys.max() - ys.min() + 1,
                ]
            seen += len(anns)
    assert seen > len(labeled)  # frames hold several instances


def test_bop_per_instance_with_visible_and_full_masks(clutter):
    out = clutter["root"] / "bop"
    result = export([clutter["path"]], "bop", out, ExportOptions(run="r1", labels="gt"))
    objects = result.index["objects"]
    session = Session.open(clutter["path"])
    checked = 0
    for shard in result.index["splits"]["train"]["shards"]:
        scene = out / shard["path"]
        gts = {int(k): v for k, v in json.loads((scene / "scene_gt.json").read_text()).items()}
        infos = {
            int(k): v for k, v in json.loads((scene / "scene_gt_info.json").read_text()).items()
        }
        source = {
            int(k): v for k, v in json.loads((scene / "scene_source.json").read_text()).items()
        }
        cams = {int(k): v for k, v in json.loads((scene / "scene_camera.json").read_text()).items()}
        for im_id, gt in gts.items():
            src = source[im_id]
            placed = session.round_info(src["pass"])["objects"]
            assert [objects[str(g["obj_id"])] for g in gt] == [o["name"] for o in placed]
            cap = session.get(src["pass"], src["view"])
            full = session.read_gt_full(cap)
            R = np.array(cams[im_id]["cam_R_w2c"]).reshape(3, 3)
            t = np.array(cams[im_id]["cam_t_w2c"]) / 1000.0  # mm
            for gt_id, (g, info) in enumerate(zip(gt, infos[im_id], strict=True)):
                vis = cv2.imread(str(scene / "mask_visib" / f"{im_id:06d}_{gt_id:06d}.png"), 0) > 0
                amodal = cv2.imread(str(scene / "mask" / f"{im_id:06d}_{gt_id:06d}.png"), 0) > 0
                assert np.array_equal(amodal, full[gt_id + 1])
                assert not (vis & ~amodal).any()
                assert info["px_count_visib"] == int(vis.sum())
                assert info["px_count_all"] == int(amodal.sum())
                if info["px_count_all"]:
                    assert info["visib_fract"] == pytest.approx(vis.sum() / amodal.sum(), abs=1e-6)
                # the pose in mm, from the round's record
                T_wo = np.asarray(placed[gt_id]["T_world_object"])
                T_cw = np.eye(4)
                T_cw[:3, :3], T_cw[:3, 3] = R, t
                T = T_cw @ T_wo
                assert np.allclose(np.array(g["cam_t_m2c"]) / 1000.0, T[:3, 3], atol=1e-6)
                assert np.allclose(T_cw, invert(cap.T_world_camera), atol=1e-6)
                checked += 1
    assert checked > 8


def test_bop_auto_labels_use_the_placed_pixels(clutter):
    out = clutter["root"] / "bop-auto"
    result = export([clutter["path"]], "bop", out, ExportOptions(run="r1"))
    labeled = {(lf.pass_name, lf.view): lf for lf in clutter["accepted"].values()}
    for shard in result.index["splits"]["train"]["shards"]:
        scene = out / shard["path"]
        assert not (scene / "mask").exists()  # no amodal truth in the labeler's masks
        infos = json.loads((scene / "scene_gt_info.json").read_text())
        source = json.loads((scene / "scene_source.json").read_text())
        for im, rows in infos.items():
            lf = labeled[(source[im]["pass"], source[im]["view"])]
            for row, o in zip(rows, lf.objects, strict=True):
                assert row["px_count_visib"] == o["pixels"]
                assert row["px_count_all"] == max(o["pixels"], o["placed_pixels"])


@pytest.mark.parametrize("fmt,reader", [("hdf5", read_hdf5), ("webdataset", read_webdataset)])
def test_instance_map_and_names(clutter, fmt, reader):
    out = clutter["root"] / fmt
    export([clutter["path"]], fmt, out, ExportOptions(run="r1"))
    frames = reader(out)
    labeled = by_key(clutter)
    assert set(frames) == set(labeled)
    for key, f in frames.items():
        lf = labeled[key]
        assert np.array_equal(f["mask"], lf.mask())
        assert f["names"] == [o["name"] for o in lf.objects]  # value k -> names[k - 1]
