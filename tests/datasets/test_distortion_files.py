"""Lens distortion through the files: every export format records the session's dist (the
frames are exported as captured), and `import images --camera FILE` takes a camera file
written by `robolabel calibrate intrinsics`."""

from __future__ import annotations

import json

import cv2
import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from benchmarks.export import write_synthetic_session
from datasets.exporters import export
from datasets.exporters.base import ExportOptions
from datasets.session import Session
from robolabel import app

runner = CliRunner()
DIST = [0.07, -0.11, 0.0012, -0.0007, 0.03]


@pytest.fixture(scope="module")
def distorted(tmp_path_factory):
    path = write_synthetic_session(tmp_path_factory.mktemp("dist") / "s", rounds=1, views=2)
    meta = json.loads((path / "session.json").read_text())
    meta["camera"]["dist"] = DIST
    (path / "session.json").write_text(json.dumps(meta))
    assert Session.open(path).intrinsics.dist == tuple(DIST)
    return path


def test_exports_record_the_distortion(distorted, tmp_path):
    export([distorted], "coco", tmp_path / "coco", ExportOptions())
    coco = json.loads(next((tmp_path / "coco").rglob("annotations.json")).read_text())
    assert all(img["dist"] == DIST for img in coco["images"])
    export([distorted], "bop", tmp_path / "bop", ExportOptions())
    assert json.loads((tmp_path / "bop" / "camera.json").read_text())["dist"] == DIST
    cams = json.loads(next((tmp_path / "bop").rglob("scene_camera.json")).read_text())
    assert all(c["dist"] == DIST for c in cams.values())
    export([distorted], "hdf5", tmp_path / "h5", ExportOptions())
    with h5py.File(next((tmp_path / "h5").rglob("*.h5")), "r") as f:
        np.testing.assert_allclose(f["dist"][:], np.tile(DIST, (f.attrs["frames"], 1)))
    export([distorted], "webdataset", tmp_path / "wds", ExportOptions())
    import tarfile

    with tarfile.open(next((tmp_path / "wds").rglob("*.tar"))) as tar:
        meta = next(m for m in tar.getmembers() if m.name.endswith(".json"))
        assert json.loads(tar.extractfile(meta).read())["dist"] == DIST


def test_import_images_takes_a_calibration_camera_file(tmp_path):
    src = tmp_path / "rig"
    (src / "color").mkdir(parents=True)
    (src / "depth").mkdir()
    rng = np.random.default_rng(0)
    cv2.imwrite(str(src / "color" / "a.png"), rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
    cv2.imwrite(str(src / "depth" / "a.png"), np.full((48, 64), 800, np.uint16))
    camera = tmp_path / "camera.json"  # as `robolabel calibrate intrinsics` writes it
    camera.write_text(json.dumps({
        "schema": "robolabel.camera/1", "width": 64, "height": 48, "fx": 50.0, "fy": 51.0,
        "cx": 31.5, "cy": 23.5, "K": [[50.0, 0, 31.5], [0, 51.0, 23.5], [0, 0, 1]],
        "dist": DIST, "rms_px": 0.1,
    }))  # fmt: skip
    result = runner.invoke(app, ["import", "images", str(src), "--out", str(tmp_path / "s")])
    assert result.exit_code == 1 and "not in the images format" in result.output  # no camera file
    result = runner.invoke(app, ["import", "images", str(src), "--camera", str(camera),
                                 "--out", str(tmp_path / "s")])  # fmt: skip
    assert result.exit_code == 0, result.output
    s = Session.open(tmp_path / "s")
    assert s.intrinsics.dist == tuple(DIST) and s.intrinsics.fy == 51.0
    assert s.meta["source"]["camera_file"] == str(camera.resolve())
