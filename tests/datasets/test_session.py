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
        # the depth alone (colour not decoded): the same array
        depth = again.read_depth(cap)
        assert depth.dtype == np.float32 and np.array_equal(depth, back.depth)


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
    with pytest.raises(SessionError, match="depth.png: file is missing"):
        s.read_depth(cap)


# ---- background re-captures, events, a full disk -------------------------------------------


def test_background_passes_events_and_background_for(tmp_path):
    rng = np.random.default_rng(1)
    s = Session.create(tmp_path / "s", small_meta())
    for p in (BACKGROUND, round_pass(0), "background-001", round_pass(1), round_pass(2)):
        for view in (0, 1):
            if p != "background-001" or view == 0:  # the re-capture took view 0 only
                s.write_capture(p, view, random_frame(rng), None)
    s.append_event("skip", **{"pass": round_pass(2)}, view=1, reason="valid depth 0%")
    s = Session.open(s.path)  # replayed from the journal
    assert s.background_passes() == [BACKGROUND, "background-001"]
    assert s.round_passes() == ["round-000", "round-001", "round-002"]
    assert len(s.object_captures()) == 6 and s.get("background-001", 0).is_background
    assert (s.path / "background-001" / "view-00" / "color.png").is_file()
    assert s.skipped(round_pass(2), 1) and not s.skipped(round_pass(2), 0)
    # no drift: the last background pass before the round (view 1 was not re-captured)
    assert s.background_for("round-000", 0).pass_name == BACKGROUND
    assert s.background_for("round-001", 0).pass_name == "background-001"
    assert s.background_for("round-001", 1).pass_name == BACKGROUND
    # a drift check marked round-000: the first background pass after it is used
    s.append_event("drift", **{"pass": "background-001"}, marked_rounds=["round-000"])
    s = Session.open(s.path)
    assert s.drift_marked_rounds() == {"round-000": "background-001"}
    assert s.background_for("round-000", 0).pass_name == "background-001"
    assert s.background_for("round-000", 1).pass_name == BACKGROUND  # none after it has view 1
    assert [e["event"] for e in s.events] == ["skip", "drift"]


def test_a_full_disk_keeps_no_partial_file_and_no_partial_journal_line(tmp_path):
    from datasets.atomic import DiskFullError, simulate_disk_full

    rng = np.random.default_rng(2)
    s = Session.create(tmp_path / "s", small_meta())
    s.write_capture(BACKGROUND, 0, random_frame(rng), None)
    journal = (s.path / "journal.jsonl").read_bytes()
    with simulate_disk_full(after_bytes=1500), pytest.raises(DiskFullError, match="disk full"):
        s.write_capture(BACKGROUND, 1, random_frame(rng), None)  # fails inside depth.png
    assert not list(s.path.rglob(".*.tmp-*")) and not s.has(BACKGROUND, 1)
    assert (s.path / "journal.jsonl").read_bytes() == journal
    with simulate_disk_full(after_bytes=7), pytest.raises(DiskFullError):
        s.append_event("fault", fault="x")  # 7 bytes of the line fit, then the disk is full
    assert (s.path / "journal.jsonl").read_bytes() == journal  # cut back, no torn line
    s.write_capture(BACKGROUND, 1, random_frame(rng), None)  # space again
    assert len(Session.open(s.path).captures()) == 2


def test_atomic_write_on_a_real_enospc(tmp_path):
    """/dev/full answers every write with ENOSPC: the kernel's own disk-full error."""
    import os

    from datasets.atomic import DiskFullError, atomic_write_bytes

    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full on this system")
    target = tmp_path / "x.png"
    tmp = target.with_name(f".{target.name}.tmp-{os.getpid()}")
    os.symlink("/dev/full", tmp)  # the writer's temporary file is the full device
    with pytest.raises(DiskFullError, match=r"disk full writing .*x\.png \(5 bytes"):
        atomic_write_bytes(target, b"hello")
    assert not target.exists() and not os.path.lexists(tmp)


def test_has_clutter_rounds_follows_the_rounds_written(tmp_path):
    """The answer is kept between calls, and a round written (or rewritten) since is read."""
    from benchmarks.export import write_synthetic_session

    s = Session.open(write_synthetic_session(tmp_path / "s", rounds=2, views=1))
    assert not s.has_clutter_rounds()
    s.write_round("round-001", [{"name": "box"}, {"name": "bottle"}],
                  clutter={"new": "bottle", "background": "round-000"})  # fmt: skip
    assert s.has_clutter_rounds()
    assert Session.open(s.path).has_clutter_rounds()
