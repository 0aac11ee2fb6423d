"""`export --labels gt`: the labels run's frames with the simulator's exact masks."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from benchmarks.export import write_synthetic_session
from datasets.errors import SessionError
from datasets.exporters import ExportOptions, export
from datasets.labels import open_run
from datasets.png import write_png
from datasets.session import Session
from robolabel import app
from tests.datasets.export_readers import READERS

VARIANTS = {
    "hdf5": ("hdf5", {}),
    "hdf5-array": ("hdf5", {"layout": "array"}),
    "webdataset": ("webdataset", {}),
    "coco": ("coco", {}),
}


@pytest.fixture(scope="module")
def sim_like(tmp_path_factory) -> Path:
    """3 rounds x 3 views with gt masks; the labels run's masks are the gt shifted by two
    pixels (an imperfect labeler) and one frame is rejected."""
    path = tmp_path_factory.mktemp("gt") / "sess"
    write_synthetic_session(path, rounds=3, views=3, gt=True, rejected={("round-001", 1)})
    for lf in open_run(Session.open(path)).frames():
        write_png(lf.mask_path, np.roll(lf.mask(), 2, axis=1))
    return path


def _gt_masks(path: Path) -> dict[str, np.ndarray]:
    s = Session.open(path)
    return {
        f"{path.name}__{lf.pass_name}__view-{lf.view:02d}": s.read_gt_mask(lf.capture)
        for lf in open_run(s).frames(accepted=True)
    }


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_gt_export_has_the_same_frames_with_exact_masks(sim_like, tmp_path, variant):
    fmt, fo = VARIANTS[variant]
    auto = READERS[fmt](
        export([sim_like], fmt, tmp_path / "auto", ExportOptions(format_options=fo)).out
    )
    result = export([sim_like], fmt, tmp_path / "gt", ExportOptions(format_options=fo, labels="gt"))
    gt = READERS[fmt](result.out)
    want = _gt_masks(sim_like)
    assert sorted(gt) == sorted(auto) == sorted(want)  # the labels run's accepted frames
    assert len(want) == 8
    for key, mask in want.items():
        if fmt == "coco":  # COCO keeps instances, not the mask; check the names only
            continue
        np.testing.assert_array_equal(gt[key]["mask"], mask, err_msg=key)
        assert not np.array_equal(auto[key]["mask"], mask)  # the shifted labels
        np.testing.assert_array_equal(gt[key]["rgb"], auto[key]["rgb"])
    assert result.index["options"]["labels"] == "gt"
    if fmt == "hdf5":
        import h5py

        shard = result.out / result.index["splits"]["train"]["shards"][0]["path"]
        with h5py.File(shard) as f:
            conf = f["confidence"][0]
            if f.attrs["layout"] == "png":
                conf = read_png_bytes(conf)
            assert (conf == 255).all()  # exact masks: full confidence


def read_png_bytes(data: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.imdecode(np.asarray(data, np.uint8), cv2.IMREAD_UNCHANGED)


def test_gt_export_refuses_a_session_without_gt(tmp_path):
    plain = write_synthetic_session(tmp_path / "real", rounds=1, views=2)
    with pytest.raises(SessionError, match=r"real: no ground-truth masks \(gt/\).*--labels auto"):
        export([plain], "hdf5", tmp_path / "out", ExportOptions(labels="gt"))
    assert not (tmp_path / "out").exists()
    with pytest.raises(SessionError, match="--labels must be one of auto, gt, got 'exact'"):
        ExportOptions(labels="exact")


def test_gt_export_names_a_missing_gt_file(sim_like, tmp_path):
    import shutil

    copy = tmp_path / "sess"
    shutil.copytree(sim_like, copy)
    missing = copy / "gt" / "round-002" / "view-00" / "mask.png"
    missing.unlink()
    with pytest.raises(SessionError, match=f"{missing}: file is missing"):
        export([copy], "hdf5", tmp_path / "out", ExportOptions(labels="gt"))
    assert not list((tmp_path / "out").rglob("*.h5"))


def test_cli_export_labels_gt(sim_like, tmp_path):
    out = tmp_path / "shards"
    r = CliRunner().invoke(
        app, ["export", str(sim_like), "--format", "hdf5", "--out", str(out), "--labels", "gt"]
    )
    assert r.exit_code == 0, r.output
    assert "train: 8 frames" in r.output
    r = CliRunner().invoke(
        app, ["export", str(sim_like), "--format", "hdf5", "--out", str(tmp_path / "x"),
              "--labels", "exact"],
    )  # fmt: skip
    assert r.exit_code == 1 and "--labels must be one of auto, gt" in r.output
