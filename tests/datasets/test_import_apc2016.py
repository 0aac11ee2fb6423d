"""APC 2016 importer: the real sample scene, the training-data layout, bad input."""

from __future__ import annotations

import io
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from datasets.errors import SessionError
from datasets.importers import get_importer, import_archive, importer_names
from datasets.importers.apc2016 import (
    decode_apc_depth,
    encode_apc_depth,
    parse_cam_info,
    parse_cam_info_text,
)
from datasets.session import BACKGROUND, Session

DATA = Path(__file__).resolve().parents[1] / "data" / "apc2016"
SCENE = DATA / "scene-0000"

# Copied by hand from scene-0000/cam.info.txt.
K_COLOR = [[615.195190, 0.0, 298.442688], [0.0, 615.195251, 247.519196], [0.0, 0.0, 1.0]]
POSE_0 = [
    [4.35946526e-01, 3.73733732e-05, 8.99972569e-01, 1.17166368e00],
    [-8.99972541e-01, -2.35527389e-04, 4.35946522e-01, -1.63230649e-01],
    [2.28260982e-04, -9.99999972e-01, -6.90423375e-05, 1.15679915e00],
    [0, 0, 0, 1],
]
POSE_14_T = [1.18650572e00, 1.31465255e-01, 1.27962559e00]
BIN_TO_WORLD_T = [1.47328990e00, -6.44825452e-03, 1.03730530e00]
OBJECTS = [
    "creativity_chenille_stems",
    "i_am_a_bunny_book",
    "kleenex_tissue_box",
    "laugh_out_loud_joke_book",
]


def copy_scene(dst: Path, frames=(0, 1, 2)) -> Path:
    dst.mkdir(parents=True)
    shutil.copy(SCENE / "cam.info.txt", dst)
    for f in frames:
        for kind in ("color", "depth"):
            shutil.copy(SCENE / f"frame-{f:06d}.{kind}.png", dst)
    return dst


@pytest.fixture(scope="module")
def sample_session(tmp_path_factory) -> Session:
    out = tmp_path_factory.mktemp("apc") / "scene-0000"
    return Session.open(import_archive("apc2016", SCENE, out))


def test_registry_lists_and_detects():
    assert {"apc2016", "images"} <= set(importer_names())
    assert get_importer("apc2016").detect(SCENE)
    assert get_importer("apc2016").detect(DATA)  # a folder of scenes
    assert not get_importer("apc2016").detect(SCENE / "segm")


def test_real_sample_imports_15_frames(sample_session):
    s = sample_session
    captures = s.object_captures()
    assert len(captures) == 15
    assert s.round_passes() == ["round-000"]
    assert s.captures(BACKGROUND) == []  # multi-object scene: no background pair
    assert s.view_ids == list(range(15))
    np.testing.assert_allclose(s.intrinsics.K, K_COLOR, atol=1e-6)
    assert (s.intrinsics.width, s.intrinsics.height) == (640, 480)
    assert s.depth_scale == pytest.approx(0.0001)
    assert s.meta["objects"] == OBJECTS
    assert [o["name"] for o in s.round_info("round-000")["objects"]] == OBJECTS
    wc = s.meta["workcell"]
    assert (wc["kind"], wc["id"]) == ("shelf_bin", "bin_B")
    np.testing.assert_allclose(np.array(wc["T_world_workcell"])[:3, 3], BIN_TO_WORLD_T, atol=1e-8)
    np.testing.assert_allclose(s.get("round-000", 0).T_world_camera, POSE_0, atol=1e-9)
    np.testing.assert_allclose(s.get("round-000", 14).T_world_camera[:3, 3], POSE_14_T, atol=1e-9)
    assert s.get("round-000", 0).T_world_tool is None
    assert np.array(s.meta["camera"]["depth_sensor_K"])[0, 0] == pytest.approx(477.584259)
    assert np.array(s.meta["camera"]["T_color_depth"])[0, 3] == pytest.approx(0.0257000010)


def test_real_sample_pixels_and_hand_checked_depth(sample_session):
    raw = cv2.imread(str(SCENE / "frame-000000.depth.png"), cv2.IMREAD_UNCHANGED)
    # Hand check: raw 59768 = 7471 << 3, so d = ((59768 << 13) | (59768 >> 3)) & 0xFFFF = 7471,
    # i.e. 0.7471 m.
    assert raw[240, 318] == 59768
    frame = sample_session.read_frame(sample_session.get("round-000", 0))
    assert frame.depth[240, 318] == pytest.approx(0.7471, abs=1e-6)
    assert frame.depth[240, 319] == 0.0  # a hole of the forward-projected depth
    valid = (frame.depth > 0).mean()
    assert 0.2 < valid < 0.4  # the README: about 70% of the pixels are 0
    assert 0.3 < np.median(frame.depth[frame.depth > 0]) < 1.2
    color = cv2.cvtColor(cv2.imread(str(SCENE / "frame-000000.color.png")), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(frame.color, color)
    # The session stores depth in 0.1 mm units: the APC units come through exactly.
    units = cv2.imread(
        str(sample_session.path / "rounds/round-000/view-00/depth.png"), cv2.IMREAD_UNCHANGED
    )
    r = raw.astype(np.uint32)
    np.testing.assert_array_equal(units, ((r << 13) | (r >> 3)) & 0xFFFF)


def test_depth_codec_round_trip():
    depth = np.array([[0.0, 0.0001, 0.7471], [1.5, 3.2767, 6.5535]], np.float32)
    raw = encode_apc_depth(depth)
    np.testing.assert_allclose(decode_apc_depth(raw), depth, atol=1e-7)
    with pytest.raises(SessionError, match="uint16"):
        decode_apc_depth(depth)


def test_cam_info_from_a_stream():
    info = parse_cam_info(io.StringIO((SCENE / "cam.info.txt").read_text()), "mem")
    assert info.environment == "shelf" and info.bin_id == "B"
    assert sorted(info.T_world_camera) == list(range(15))
    assert info.workcell_kind == "shelf_bin"


def test_cam_info_errors_name_line():
    text = (SCENE / "cam.info.txt").read_text().splitlines()
    # Drop one column of the color intrinsics (line 6; the error names the section title, line 5).
    text[5] = " ".join(text[5].split()[:2])
    with pytest.raises(SessionError, match=r"cam.info.txt line 5: 'Color camera intrinsic matrix'"):
        parse_cam_info_text("\n".join(text), "x/cam.info.txt")
    with pytest.raises(SessionError, match="Bin-to-world"):
        parse_cam_info_text("# Objects: []\n# Color camera intrinsic matrix\n1 0 0\n0 1 0\n0 0 1\n")
    with pytest.raises(SessionError, match="JSON list"):
        parse_cam_info_text("# Objects: [crayola\n")


def test_training_layout_pairs_empty_bin_frames(tmp_path):
    scene = copy_scene(tmp_path / "scene-0001")
    empty = copy_scene(scene / "empty")
    # Make the empty-bin frames distinguishable: darken them.
    for f in (0, 1, 2):
        p = empty / f"frame-{f:06d}.color.png"
        cv2.imwrite(str(p), cv2.imread(str(p)) // 2)
    s = Session.open(import_archive("apc2016", scene, tmp_path / "s"))
    assert [c.view for c in s.captures(BACKGROUND)] == [0, 1, 2]
    assert [c.view for c in s.object_captures()] == [0, 1, 2]
    for view in (0, 1, 2):
        bg, obj = s.read_frame(s.background(view)), s.read_frame(s.get("round-000", view))
        assert bg.color.mean() < 0.6 * obj.color.mean()
        np.testing.assert_array_equal(bg.depth, obj.depth)
        np.testing.assert_allclose(
            s.background(view).T_world_camera, s.get("round-000", view).T_world_camera
        )
    # Journal order: background pass first, like a collected session.
    assert s.captures()[0].pass_name == BACKGROUND


def test_training_layout_sibling_folder_and_explicit_background(tmp_path):
    scene = copy_scene(tmp_path / "data" / "scene-0002")
    copy_scene(tmp_path / "data" / "scene-0002-empty")
    s = Session.open(import_archive("apc2016", scene, tmp_path / "s1"))
    assert len(s.captures(BACKGROUND)) == 3
    # A folder holding the scene and its empty sibling imports one session, not two.
    out = import_archive("apc2016", tmp_path / "data", tmp_path / "many")
    assert sorted(p.name for p in out.iterdir()) == ["scene-0002"]
    bg = copy_scene(tmp_path / "elsewhere", frames=(0, 1, 2))
    s3 = Session.open(
        get_importer("apc2016").run(scene, tmp_path / "s3", background=bg, find_empty=False)
    )
    assert len(s3.captures(BACKGROUND)) == 3


def test_background_of_other_viewpoints_is_refused(tmp_path):
    scene = copy_scene(tmp_path / "scene-0003")
    empty = copy_scene(scene / "empty")
    info = (empty / "cam.info.txt").read_text()
    # Move frame-000001's camera by 10 cm in x: not the same viewpoint.
    info = info.replace("1.14566766e+00", "1.24566766e+00")
    (empty / "cam.info.txt").write_text(info)
    with pytest.raises(SessionError, match=r"frame-000001 is not the viewpoint.*100 mm"):
        import_archive("apc2016", scene, tmp_path / "s")
    assert not (tmp_path / "s").exists()
    (empty / "frame-000002.color.png").unlink()
    with pytest.raises(SessionError, match="missing frame-000002"):
        import_archive("apc2016", scene, tmp_path / "s")


def test_truncated_png_names_the_file_and_leaves_nothing(tmp_path):
    scene = copy_scene(tmp_path / "scene-0004")
    p = scene / "frame-000001.color.png"
    p.write_bytes(p.read_bytes()[:5000])
    with pytest.raises(SessionError, match=r"frame-000001\.color\.png: not a readable PNG"):
        import_archive("apc2016", scene, tmp_path / "out")
    assert list(tmp_path.iterdir()) == [scene]  # no session, no temporary folder


def test_missing_depth_names_the_file(tmp_path):
    scene = copy_scene(tmp_path / "scene-0005")
    (scene / "frame-000002.depth.png").unlink()
    with pytest.raises(SessionError, match=r"frame-000002\.depth\.png: depth file is missing"):
        import_archive("apc2016", scene, tmp_path / "out")


def test_unknown_format_and_wrong_folder(tmp_path):
    with pytest.raises(
        SessionError, match=r"unknown import format 'bag'; known formats: apc2016, images"
    ):
        import_archive("bag", SCENE, tmp_path / "out")
    with pytest.raises(SessionError, match="not in the apc2016 format"):
        import_archive("apc2016", tmp_path, tmp_path / "out")
    out = tmp_path / "taken"
    out.mkdir()
    (out / "x").write_text("x")
    with pytest.raises(SessionError, match="not empty"):
        import_archive("apc2016", copy_scene(tmp_path / "scene-0006"), out)
