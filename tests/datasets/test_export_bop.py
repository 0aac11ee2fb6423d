"""The BOP export against the BOP format's own expectations (docs/bop_datasets_format.md of
bop_toolkit): folder and file names, keys, units in mm, and loading the way
bop_toolkit_lib.inout does (int keys, row-major matrices reshaped)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from benchmarks.export import write_synthetic_session
from datasets.exporters import ExportOptions, export
from datasets.session import Session
from robot_io.poses import invert, make_pose

GT_INFO_KEYS = {
    "bbox_obj",
    "bbox_visib",
    "px_count_all",
    "px_count_valid",
    "px_count_visib",
    "visib_fract",
}


def load_json_int_keys(path: Path) -> dict:
    """bop_toolkit_lib.inout.load_json(path, keys_to_int=True)."""
    return {int(k): v for k, v in json.loads(path.read_text()).items()}


@pytest.fixture(scope="module")
def bop(tmp_path_factory):
    root = tmp_path_factory.mktemp("bop")
    s = write_synthetic_session(root / "sess", rounds=2, views=3)
    # Give round-001 simulator-style object poses (T_world_object per record).
    session = Session.open(s)
    info = session.round_info("round-001")
    poses = [make_pose(t=[0.05 * k, 0.1, 0.02]) for k in range(1, 3)]
    for rec, T in zip(info["objects"], poses, strict=True):
        rec["T_world_object"] = T.tolist()
    session.write_round("round-001", info["objects"])
    out = root / "out"
    result = export([s], "bop", out, ExportOptions())
    return {"out": out, "session": session, "poses": poses, "index": result.index}


def test_layout_and_file_names(bop):
    out = bop["out"]
    assert (out / "camera.json").is_file()
    scenes = sorted(p.name for p in (out / "train").iterdir())
    assert scenes == ["000000", "000001"]  # one scene per round
    for scene in scenes:
        d = out / "train" / scene
        names = {p.name for p in d.iterdir()}
        assert {"rgb", "depth", "mask_visib", "scene_camera.json", "scene_gt.json", "scene_gt_info.json",
                "scene_gt_coco.json"} <= names  # fmt: skip
        assert sorted(p.name for p in (d / "rgb").iterdir()) == [
            "000000.png",
            "000001.png",
            "000002.png",
        ]
        assert sorted(p.name for p in (d / "depth").iterdir()) == [
            "000000.png",
            "000001.png",
            "000002.png",
        ]
        masks = sorted(p.name for p in (d / "mask_visib").iterdir())
        assert all(re.fullmatch(r"\d{6}_\d{6}\.png", m) for m in masks)
        assert len(masks) == 3 * 2  # every annotation of every image, visible or not


def test_keys_and_units(bop):
    out, session = bop["out"], bop["session"]
    camera = json.loads((out / "camera.json").read_text())
    assert set(camera) == {"cx", "cy", "fx", "fy", "width", "height", "depth_scale", "dist"}
    assert camera["dist"] == list(session.intrinsics.dist)
    assert camera["depth_scale"] == pytest.approx(0.1)  # mm per unit: the session's 0.1 mm
    for scene_id, round_name in ((0, "round-000"), (1, "round-001")):
        d = out / "train" / f"{scene_id:06d}"
        cams = load_json_int_keys(d / "scene_camera.json")
        gts = load_json_int_keys(d / "scene_gt.json")
        infos = load_json_int_keys(d / "scene_gt_info.json")
        assert sorted(cams) == sorted(gts) == sorted(infos) == [0, 1, 2]
        for im_id, cam in cams.items():
            assert set(cam) == {"cam_K", "depth_scale", "cam_R_w2c", "cam_t_w2c", "dist"}
            assert cam["dist"] == list(session.intrinsics.dist)
            capture = session.get(round_name, im_id)
            K = np.array(cam["cam_K"]).reshape(3, 3)
            np.testing.assert_allclose(K, session.intrinsics.K)
            T_cw = invert(capture.T_world_camera)
            np.testing.assert_allclose(
                np.array(cam["cam_R_w2c"]).reshape(3, 3), T_cw[:3, :3], atol=1e-12
            )
            np.testing.assert_allclose(
                np.array(cam["cam_t_w2c"]).reshape(3, 1)[:, 0], T_cw[:3, 3] * 1000, atol=1e-9
            )
            # Depth: mm = value * depth_scale, same as the session's meters * 1000.
            raw = cv2.imread(str(d / "depth" / f"{im_id:06d}.png"), cv2.IMREAD_UNCHANGED)
            assert raw.dtype == np.uint16
            depth_mm = raw * cam["depth_scale"]
            np.testing.assert_allclose(
                depth_mm, session.read_frame(capture).depth * 1000.0, atol=0.05
            )
            assert [g["obj_id"] for g in gts[im_id]] == [2, 1]  # box, bottle by export-wide id
            for gt_id, (gt, info) in enumerate(zip(gts[im_id], infos[im_id], strict=True)):
                assert set(info) == GT_INFO_KEYS
                m = cv2.imread(
                    str(d / "mask_visib" / f"{im_id:06d}_{gt_id:06d}.png"), cv2.IMREAD_UNCHANGED
                )
                assert m.dtype == np.uint8 and set(np.unique(m)) <= {0, 255}
                n = int((m > 0).sum())
                assert info["px_count_visib"] == n == info["px_count_all"]
                assert info["px_count_valid"] == int(((m > 0) & (raw > 0)).sum())
                ys, xs = np.nonzero(m)
                assert info["bbox_visib"] == [
                    xs.min(),
                    ys.min(),
                    xs.max() - xs.min() + 1,
                    ys.max() - ys.min() + 1,
                ]
                if round_name == "round-000":
                    assert set(gt) == {"obj_id"}  # pose unknown: not written
                else:
                    T = T_cw @ bop["poses"][gt_id]
                    np.testing.assert_allclose(
                        np.array(gt["cam_R_m2c"]).reshape(3, 3), T[:3, :3], atol=1e-12
                    )
                    np.testing.assert_allclose(
                        np.array(gt["cam_t_m2c"]), T[:3, 3] * 1000.0, atol=1e-9
                    )


def test_scene_gt_coco_loads_with_pycocotools(bop):
    from pycocotools.coco import COCO

    d = bop["out"] / "train" / "000000"
    coco = COCO(str(d / "scene_gt_coco.json"))
    assert sorted(coco.imgs) == [0, 1, 2]
    assert {c["name"] for c in coco.cats.values()} == {"box", "bottle"}
    for ann in coco.anns.values():
        m = coco.annToMask(ann)
        assert isinstance(ann["segmentation"]["counts"], str)  # compressed RLE
        gt_id = [
            g["obj_id"] for g in load_json_int_keys(d / "scene_gt.json")[ann["image_id"]]
        ].index(ann["category_id"])
        visib = cv2.imread(
            str(d / "mask_visib" / f"{ann['image_id']:06d}_{gt_id:06d}.png"), cv2.IMREAD_UNCHANGED
        )
        np.testing.assert_array_equal(m, (visib > 0).astype(np.uint8))
        assert (d / coco.imgs[ann["image_id"]]["file_name"]).is_file()


def test_px_count_valid_never_trusts_a_count_made_for_another_mask(tmp_path):
    """label.json's valid_depth spares the depth decode only for the mask.png it was counted
    on: a mask rewritten after labeling (record stale) or a label without a record is
    counted on the depth image, and all three give the depth image's counts."""
    from datasets.labels import VALID_DEPTH
    from datasets.png import encode_png

    s = write_synthetic_session(tmp_path / "sess", rounds=1, views=3)
    folder = s / "labels" / "run-a" / "round-000"
    stale = folder / "view-01"
    mask = cv2.imread(str(stale / "mask.png"), cv2.IMREAD_UNCHANGED)
    (stale / "mask.png").write_bytes(encode_png(np.roll(mask, 9, axis=1)))  # record now stale
    bare = folder / "view-02" / "label.json"
    doc = json.loads(bare.read_text())
    del doc[VALID_DEPTH]
    bare.write_text(json.dumps(doc))
    export([s], "bop", tmp_path / "out", ExportOptions())
    d = tmp_path / "out" / "train" / "000000"
    infos = load_json_int_keys(d / "scene_gt_info.json")
    for im_id in (0, 1, 2):
        raw = cv2.imread(str(d / "depth" / f"{im_id:06d}.png"), cv2.IMREAD_UNCHANGED)
        for gt_id, info in enumerate(infos[im_id]):
            m = cv2.imread(str(d / "mask_visib" / f"{im_id:06d}_{gt_id:06d}.png"), 0) > 0
            assert info["px_count_valid"] == int((m & (raw > 0)).sum()), (im_id, gt_id)
