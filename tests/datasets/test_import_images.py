"""The `images` importer: both folder layouts, YAML intrinsics, poses, background pairs,
bad input."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from datasets.errors import SessionError
from datasets.importers import detect_format, import_archive
from datasets.session import BACKGROUND, Session
from robolabel import app

W, H = 40, 30


def write_pair(
    folder: Path, name: str, rng, flat: bool, depth_mm=None
) -> tuple[np.ndarray, np.ndarray]:
    color = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    depth = depth_mm if depth_mm is not None else rng.integers(0, 3000, (H, W)).astype(np.uint16)
    if flat:
        folder.mkdir(parents=True, exist_ok=True)
        cp, dp = folder / f"{name}.color.png", folder / f"{name}.depth.png"
    else:
        (folder / "color").mkdir(parents=True, exist_ok=True)
        (folder / "depth").mkdir(exist_ok=True)
        cp, dp = folder / "color" / f"{name}.png", folder / "depth" / f"{name}.png"
    cv2.imwrite(str(cp), cv2.cvtColor(color, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(dp), depth)
    return color, depth


def test_flat_layout_yaml_camera_and_background(tmp_path):
    rng = np.random.default_rng(0)
    src = tmp_path / "rig"
    src.mkdir()
    (src / "camera.yaml").write_text(
        f"width: {W}\nheight: {H}\nfx: 30.5\nfy: 31\ncx: 19.5\ncy: 14.5\ndepth_scale: 0.0005\n"
        "objects: [mug]\nworkcell: {kind: tote, id: tote_1}\n"
    )
    frames = {n: write_pair(src, n, rng, flat=True) for n in ("v10", "v02")}
    backgrounds = {n: write_pair(src / "background", n, rng, flat=False) for n in ("v10", "v02")}
    s = Session.open(import_archive("images", src, tmp_path / "s"))
    assert s.intrinsics.K.tolist() == [[30.5, 0, 19.5], [0, 31, 14.5], [0, 0, 1]]
    assert s.meta["workcell"]["kind"] == "tote" and s.meta["workcell"]["id"] == "tote_1"
    assert s.meta["objects"] == ["mug"]
    assert s.meta["source"]["frames"] == {"0": "v02", "1": "v10"}  # sorted names = views
    assert s.meta["source"]["poses_known"] is False
    for view, name in enumerate(("v02", "v10")):
        obj, bg = s.read_frame(s.get("round-000", view)), s.read_frame(s.background(view))
        np.testing.assert_array_equal(obj.color, frames[name][0])
        np.testing.assert_allclose(obj.depth, frames[name][1] * 0.0005, atol=0.00005)
        np.testing.assert_array_equal(bg.color, backgrounds[name][0])
        np.testing.assert_array_equal(obj.T_world_camera, np.eye(4))
    assert len(s.captures(BACKGROUND)) == 2


def test_subfolder_layout_with_poses(tmp_path):
    rng = np.random.default_rng(1)
    src = tmp_path / "rig"
    src.mkdir()
    (src / "intrinsics.json").write_text(
        json.dumps({"width": W, "height": H, "K": [[30, 0, 20], [0, 30, 15], [0, 0, 1]]})
    )
    write_pair(src, "a", rng, flat=False, depth_mm=np.full((H, W), 7000, np.uint16))
    T = np.eye(4)
    T[:3, 3] = [0.5, -0.1, 0.9]
    (src / "poses.json").write_text(json.dumps({"a": T.tolist()}))
    assert detect_format(src) == "images"
    with pytest.raises(SessionError, match="depth unit"):  # 7 m: not a view into a workcell
        import_archive("images", src, tmp_path / "s")
    s = Session.open(import_archive("images", src, tmp_path / "s", depth_range=(0.1, 10)))
    f = s.read_frame(s.get("round-000", 0))
    np.testing.assert_allclose(f.T_world_camera, T)
    # 7 m does not fit the session's 16-bit 0.1 mm units (6.5535 m): it becomes "no return".
    assert (f.depth == 0).all()
    assert s.meta["source"]["poses_known"] is True


def test_bad_input(tmp_path):
    rng = np.random.default_rng(2)
    src = tmp_path / "rig"
    write_pair(src, "a", rng, flat=True)
    with pytest.raises(SessionError, match="not in the images format"):
        import_archive("images", src, tmp_path / "s")  # no camera file: not recognised
    (src / "camera.json").write_text(json.dumps({"width": W, "height": H, "fx": 1}))
    with pytest.raises(
        SessionError,
        match=r"camera.json: expected width, height and either K or fx, fy, cx, cy; 'fy' is missing",
    ):
        import_archive("images", src, tmp_path / "s")
    (src / "camera.json").write_text(
        json.dumps({"width": W, "height": H, "fx": 1, "fy": 1, "cx": 1, "cy": 1})
    )
    (src / "b.color.png").write_bytes((src / "a.color.png").read_bytes()[:100])
    (src / "b.depth.png").write_bytes((src / "a.depth.png").read_bytes())
    with pytest.raises(SessionError, match=r"b\.color\.png: not a readable PNG"):
        import_archive("images", src, tmp_path / "s")
    (src / "b.color.png").unlink()
    (src / "b.depth.png").unlink()
    (src / "a.depth.png").unlink()
    with pytest.raises(SessionError, match=r"a\.depth\.png: depth file is missing"):
        import_archive("images", src, tmp_path / "s")
    assert not (tmp_path / "s").exists()
    r = CliRunner().invoke(app, ["import", "images", str(src), "--out", str(tmp_path / "s")])
    assert (
        r.exit_code == 1
        and r.output.count("\n") == 1
        and "a.depth.png: depth file is missing" in r.output
    )


def test_cli_objects_option(tmp_path):
    rng = np.random.default_rng(3)
    src = tmp_path / "rig"
    write_pair(src, "a", rng, flat=True)
    (src / "camera.json").write_text(
        json.dumps({"width": W, "height": H, "fx": 1, "fy": 1, "cx": 1, "cy": 1})
    )
    r = CliRunner().invoke(
        app,
        [
            "import",
            "images",
            str(src),
            "--out",
            str(tmp_path / "s"),
            "--object",
            "mug",
            "--object",
            "cup",
        ],
    )
    assert r.exit_code == 0, r.output
    assert "objects: mug, cup" in r.output
    assert [o["name"] for o in Session.open(tmp_path / "s").round_info("round-000")["objects"]] == [
        "mug",
        "cup",
    ]


def test_a_wrong_depth_unit_is_refused_naming_the_file_and_the_unit(tmp_path):
    """Depth in mm read as cm puts a tote 0.6 m away at 6 m: the import refuses it, naming
    the depth file and the scale that fits, and writes nothing; --depth-range accepts a
    scene that does lie farther."""
    rng = np.random.default_rng(3)
    src = tmp_path / "rig"
    src.mkdir()
    (src / "camera.json").write_text(json.dumps(
        {"width": W, "height": H, "K": [[30, 0, 19.5], [0, 30, 14.5], [0, 0, 1]]}
    ))  # fmt: skip
    write_pair(src, "v0", rng, flat=True, depth_mm=np.full((H, W), 600, np.uint16))
    out = tmp_path / "s"
    with pytest.raises(
        SessionError, match=r"v0\.depth\.png: median depth 6 m .*--depth-scale 0\.001"
    ):
        import_archive("images", src, out, depth_scale=0.01)
    assert not out.exists()
    r = CliRunner().invoke(
        app, ["import", "images", str(src), "--out", str(out), "--depth-scale", "0.01"]
    )
    assert r.exit_code != 0 and "depth unit" in r.output and not out.exists()
    r = CliRunner().invoke(app, [
        "import", "images", str(src), "--out", str(out), "--depth-scale", "0.01",
        "--depth-range", "0.1", "10",
    ])  # fmt: skip
    assert r.exit_code == 0, r.output
    depth = Session.open(out).read_depth(Session.open(out).get("round-000", 0))
    np.testing.assert_allclose(depth, 6.0, atol=1e-3)
    assert import_archive("images", src, tmp_path / "s2")  # the camera file's 0.001: 0.6 m


def test_jpeg_color_images_import_beside_png_depth(tmp_path):
    """Many rigs and datasets keep their colour as JPEG: both layouts take NAME.jpg /
    NAME.color.jpg (or .jpeg) beside the depth PNG, and rgb/ for color/; the session holds the decoded pixels;
    a damaged JPEG is named, nothing written; a frame with two colour images is refused."""
    rng = np.random.default_rng(5)
    src = tmp_path / "rig"
    src.mkdir()
    (src / "camera.json").write_text(
        json.dumps({"width": W, "height": H, "fx": 30, "fy": 30, "cx": 20, "cy": 15})
    )
    smooth = cv2.GaussianBlur(rng.integers(0, 256, (H, W, 3), dtype=np.uint8), (0, 0), 2)
    depth = np.full((H, W), 700, np.uint16)
    (src / "rgb").mkdir()  # as BOP and TUM RGB-D name it
    (src / "depth").mkdir()
    cv2.imwrite(str(src / "rgb" / "a.jpg"), cv2.cvtColor(smooth, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(src / "depth" / "a.png"), depth)
    bg = src / "background"
    bg.mkdir()
    cv2.imwrite(str(bg / "a.color.jpeg"), cv2.cvtColor(smooth, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(bg / "a.depth.png"), depth)
    s = Session.open(import_archive("images", src, tmp_path / "s"))
    f, b = s.read_frame(s.get("round-000", 0)), s.read_frame(s.background(0))
    assert f.color.shape == (H, W, 3) and f.color.dtype == np.uint8
    assert np.abs(f.color.astype(int) - smooth).mean() < 4  # JPEG's loss, nothing more
    np.testing.assert_array_equal(f.color, b.color)
    np.testing.assert_allclose(f.depth, 0.7, atol=1e-4)
    (src / "rgb" / "a.jpg").write_bytes(b"\xff\xd8\xff\xe0 not a jpeg")
    with pytest.raises(SessionError, match=r"a\.jpg: not a readable JPEG"):
        import_archive("images", src, tmp_path / "s2")
    assert not (tmp_path / "s2").exists()
    (src / "color").mkdir()
    cv2.imwrite(str(src / "color" / "a.png"), cv2.cvtColor(smooth, cv2.COLOR_RGB2BGR))
    with pytest.raises(SessionError, match="two color images"):
        import_archive("images", src, tmp_path / "s3")


@pytest.mark.parametrize(
    ("name", "text"),
    [
        (  # ROS camera_calibration / camera_info_manager
            "camera_info.yaml",
            "image_width: 40\nimage_height: 30\ncamera_name: rgb\ncamera_matrix:\n  rows: 3\n"
            "  cols: 3\n  data: [30.5, 0, 19.5, 0, 31, 14.5, 0, 0, 1]\n"
            "distortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n"
            "  data: [0.1, -0.2, 0.001, 0.002, 0.05]\n",
        ),
        (  # a sensor_msgs/CameraInfo message (ROS 2 spells its keys in lower case)
            "camera_info.json",
            json.dumps({"width": 40, "height": 30, "k": [30.5, 0, 19.5, 0, 31, 14.5, 0, 0, 1],
                        "d": [0.1, -0.2, 0.001, 0.002, 0.05], "distortion_model": "plumb_bob"}),
        ),
        (  # pyrealsense2's rs2_intrinsics, as a script dumps it
            "intrinsics.json",
            json.dumps({"width": 40, "height": 30, "fx": 30.5, "fy": 31, "ppx": 19.5,
                        "ppy": 14.5, "model": "brown_conrady",
                        "coeffs": [0.1, -0.2, 0.001, 0.002, 0.05]}),
        ),
    ],
)  # fmt: skip
def test_camera_files_of_ros_and_librealsense(tmp_path, name, text):
    src = tmp_path / "rig"
    write_pair(src, "a", np.random.default_rng(6), flat=True,
               depth_mm=np.full((H, W), 700, np.uint16))  # fmt: skip
    (src / name).write_text(text)
    s = Session.open(import_archive("images", src, tmp_path / "s"))
    assert s.intrinsics.K.tolist() == [[30.5, 0, 19.5], [0, 31, 14.5], [0, 0, 1]]
    np.testing.assert_allclose(s.intrinsics.dist, [0.1, -0.2, 0.001, 0.002, 0.05])


def test_a_distortion_model_other_than_opencvs_is_refused(tmp_path):
    src = tmp_path / "rig"
    write_pair(src, "a", np.random.default_rng(7), flat=True,
               depth_mm=np.full((H, W), 700, np.uint16))  # fmt: skip
    (src / "intrinsics.json").write_text(json.dumps({
        "width": W, "height": H, "fx": 30, "fy": 30, "ppx": 20, "ppy": 15,
        "model": "inverse_brown_conrady", "coeffs": [0.1, 0, 0, 0, 0]}))  # fmt: skip
    with pytest.raises(SessionError, match="inverse_brown_conrady.*not OpenCV's"):
        import_archive("images", src, tmp_path / "s")
    (src / "intrinsics.json").write_text(json.dumps({
        "width": W, "height": H, "fx": 30, "fy": 30, "ppx": 20, "ppy": 15,
        "model": "inverse_brown_conrady", "coeffs": [0, 0, 0, 0, 0]}))  # fmt: skip
    s = Session.open(import_archive("images", src, tmp_path / "s"))  # zeros: no distortion
    assert not s.intrinsics.distorted


def test_a_depth_image_of_its_own_size_is_refused_as_not_registered(tmp_path):
    """A depth image straight from the depth camera (another size than the colour image):
    one line that names the file and says what the labeler needs (depth registered to the
    colour image), nothing written."""
    rng = np.random.default_rng(4)
    src = tmp_path / "rig"
    write_pair(src, "a", rng, flat=True)
    cv2.imwrite(
        str(src / "a.depth.png"), rng.integers(500, 900, (H // 2, W // 2)).astype(np.uint16)
    )
    (src / "camera.json").write_text(
        json.dumps({"width": W, "height": H, "fx": 30, "fy": 30, "cx": 20, "cy": 15})
    )
    with pytest.raises(
        SessionError,
        match=r"a\.depth\.png: expected 40x30 .* got 20x15: the depth must be registered to the color image",
    ):
        import_archive("images", src, tmp_path / "s")
    assert not (tmp_path / "s").exists()
