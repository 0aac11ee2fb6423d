"""Session archive: write/read round trip, journal replay, and bad archives."""

from __future__ import annotations

import json

import numpy as np
import pytest

from datasets.errors import SessionError
from datasets.session import BACKGROUND, Session, round_pass
from robot_io.poses import make_pose
from robot_io.types import Intrinsics, RGBDFrame


def small_meta(width=32, height=24):
    K = Intrinsics(width, height, 30.0, 30.0, width / 2, height / 2)
    return {
        "workcell": {
            "kind": "shelf_bin",
            "id": "bin_B",
            "size": [0.27, 0.43, 0.22],
            "T_world_workcell": np.eye(4).tolist(),
        },
        "camera": {
            "model": "test",
            "serial": "0",
            "width": width,
            "height": height,
            "K": K.K.tolist(),
        },
        "T_tool_camera": np.eye(4).tolist(),
        "grid": {"name": "test", "viewpoints": [{"id": 0}, {"id": 1}]},
        "objects": ["box"],
    }


def random_frame(rng, width=32, height=24, pose_z=0.0):
    K = Intrinsics(width, height, 30.0, 30.0, width / 2, height / 2)
    depth = rng.uniform(0.2, 1.2, (height, width)).astype(np.float32)
    depth[0, :5] = 0.0
    return RGBDFrame(
        color=rng.integers(0, 256, (height, width, 3), dtype=np.uint8),
        depth=depth,
        intrinsics=K,
        T_world_camera=make_pose(t=[0.1, 0.2, pose_z]),
        timestamp=12.5,
        ground_truth={"mask": (depth > 0.7).astype(np.uint8)},
    )


def test_write_read_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    s = Session.create(tmp_path / "s", small_meta())
    frames = {}
    for pass_name in (BACKGROUND, round_pass(0)):
        for view in (0, 1):
            f = random_frame(rng, pose_z=view)
            frames[(pass_name, view)] = f
            s.write_capture(pass_name, view, f, T_world_tool=make_pose(t=[0, 0, view]))
    s.write_round(round_pass(0), [{"name": "box"}])

    again = Session.open(tmp_path / "s")
    assert [c.key for c in again.captures()] == list(frames)
    assert again.round_passes() == ["round-000"]
    assert again.round_info("round-000")["objects"] == [{"name": "box"}]
    for key, f in frames.items():
        cap = again.get(*key)
        back = again.read_frame(cap)
        np.testing.assert_array_equal(back.color, f.color)
        # depth survives to the depth scale (0.1 mm), and holes stay holes
        assert np.max(np.abs(back.depth - f.depth)) <= again.depth_scale / 2 + 1e-7
        assert np.all((back.depth == 0) == (f.depth == 0))
        np.testing.assert_allclose(back.T_world_camera, f.T_world_camera)
        assert back.intrinsics == f.intrinsics
        np.testing.assert_array_equal(again.read_gt_mask(cap), f.ground_truth["mask"])


def test_capture_twice_is_refused(tmp_path):
    rng = np.random.default_rng(1)
    s = Session.create(tmp_path / "s", small_meta())
    s.write_capture(BACKGROUND, 0, random_frame(rng), None)
    with pytest.raises(SessionError, match="already captured"):
        s.write_capture(BACKGROUND, 0, random_frame(rng), None)


def test_create_refuses_non_empty_folder(tmp_path):
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "keep.txt").write_text("mine")
    with pytest.raises(SessionError, match="not empty"):
        Session.create(tmp_path / "s", small_meta())
    assert (tmp_path / "s" / "keep.txt").read_text() == "mine"


def test_not_a_session(tmp_path):
    with pytest.raises(SessionError, match="not a session"):
        Session.open(tmp_path)


def test_corrupt_journal_line_is_named(tmp_path):
    rng = np.random.default_rng(2)
    s = Session.create(tmp_path / "s", small_meta())
    s.write_capture(BACKGROUND, 0, random_frame(rng), None)
    s.write_capture(BACKGROUND, 1, random_frame(rng), None)
    lines = (tmp_path / "s" / "journal.jsonl").read_text().splitlines()
    lines[0] = lines[0][:40] + "#garbage"
    (tmp_path / "s" / "journal.jsonl").write_text("\n".join(lines) + "\n")
    with pytest.raises(SessionError, match=r"journal.jsonl line 1"):
        Session.open(tmp_path / "s")


def test_torn_last_line_is_dropped_on_repair(tmp_path):
    rng = np.random.default_rng(3)
    s = Session.create(tmp_path / "s", small_meta())
    s.write_capture(BACKGROUND, 0, random_frame(rng), None)
    journal = tmp_path / "s" / "journal.jsonl"
    with open(journal, "ab") as f:  # a crash in the middle of appending the second line
        f.write(b'{"pass":"background","view":1,"fi')
    assert [c.key for c in Session.open(tmp_path / "s").captures()] == [(BACKGROUND, 0)]
    assert journal.read_bytes().endswith(b'"fi')  # read-only open leaves the file alone
    repaired = Session.open(tmp_path / "s", repair=True)
    repaired.write_capture(BACKGROUND, 1, random_frame(rng), None)
    lines = journal.read_text().splitlines()
    assert [json.loads(line)["view"] for line in lines] == [0, 1]


def test_changed_file_is_detected(tmp_path):
    rng = np.random.default_rng(4)
    s = Session.create(tmp_path / "s", small_meta())
    cap = s.write_capture(BACKGROUND, 0, random_frame(rng), None)
    (tmp_path / "s" / cap.files["color"]).write_bytes(b"\x89PNG truncated")
    with pytest.raises(SessionError, match="color.png: sha256 differs"):
        Session.open(tmp_path / "s").read_frame(cap)
    with pytest.raises(SessionError, match="color.png: not a readable PNG"):
        Session.open(tmp_path / "s").read_frame(cap, verify=False)


def test_missing_file_is_named(tmp_path):
    rng = np.random.default_rng(5)
    s = Session.create(tmp_path / "s", small_meta())
    cap = s.write_capture(BACKGROUND, 0, random_frame(rng), None)
    (tmp_path / "s" / cap.files["depth"]).unlink()
    with pytest.raises(SessionError, match="depth.png: file is missing"):
        s.read_frame(cap)
