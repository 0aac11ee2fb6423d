"""`collect --hand-eye / --intrinsics / --workcell-pose`: the files are used, recorded with
their sha256, checked, and a real arm without a hand-eye file is refused."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from datasets.session import Session
from robolabel import app
from robot_io.poses import make_pose

runner = CliRunner()
BASE = ["collect", "--objects", "crayola_box", "--auto-place", "--grid", "center"]


def write(path, record) -> str:
    path.write_text(json.dumps(record))
    return str(path)


def files(tmp_path, mount=None, K=None, T_wc=None):
    mount = make_pose(t=[0.001, -0.002, 0.061]) if mount is None else mount
    K = [[600.0, 0, 321.0], [0, 601.0, 238.0], [0, 0, 1]] if K is None else K
    T_wc = make_pose(t=[0.005, 1.003, 0.298]) if T_wc is None else T_wc
    return {
        "hand_eye": write(tmp_path / "he.json", {"schema": "robolabel.hand_eye/1",
                                                 "T_tool_camera": mount.tolist(), "method": "park"}),
        "camera": write(tmp_path / "cam.json", {"schema": "robolabel.camera/1", "width": 640,
                                                "height": 480, "K": K,
                                                "dist": [0.01, -0.02, 0.0, 0.0, 0.0]}),
        "workcell": write(tmp_path / "wc.json", {"schema": "robolabel.workcell_pose/1",
                                                 "kind": "shelf_bin",
                                                 "T_world_workcell": T_wc.tolist()}),
    }  # fmt: skip


def sha(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def read(path) -> dict:
    return json.loads(Path(path).read_text())


def test_collect_uses_and_records_the_calibration_files(tmp_path):
    f = files(tmp_path)
    out = tmp_path / "s"
    result = runner.invoke(app, [*BASE, "--out", str(out), "--hand-eye", f["hand_eye"],
                                 "--intrinsics", f["camera"], "--workcell-pose", f["workcell"]])  # fmt: skip
    assert result.exit_code == 0, result.output
    s = Session.open(out)
    cal = s.meta["calibration"]
    assert cal["hand_eye"] == {
        "file": f["hand_eye"],
        "sha256": sha(f["hand_eye"]),
        "method": "park",
    }
    assert cal["intrinsics"]["sha256"] == sha(f["camera"])
    assert cal["workcell_pose"]["sha256"] == sha(f["workcell"])
    np.testing.assert_allclose(s.T_tool_camera, read(f["hand_eye"])["T_tool_camera"])
    assert s.intrinsics.fx == 600.0 and s.intrinsics.dist[:2] == (0.01, -0.02)
    T_wc = np.array(s.meta["workcell"]["T_world_workcell"])
    np.testing.assert_allclose(T_wc[:3, 3], [0.005, 1.003, 0.298])
    # the grid is planned around that workcell pose, and captures use that mount
    cap = s.captures()[0]
    np.testing.assert_allclose(cap.T_world_camera, cap.T_world_tool @ s.T_tool_camera, atol=1e-9)


def test_simulator_defaults_are_recorded_as_such(tmp_path):
    result = runner.invoke(app, [*BASE, "--out", str(tmp_path / "s")])
    assert result.exit_code == 0, result.output
    cal = Session.open(tmp_path / "s").meta["calibration"]
    assert cal["hand_eye"]["file"] is None and "simulator" in cal["hand_eye"]["source"]
    assert cal["intrinsics"]["file"] is None and cal["workcell_pose"]["file"] is None


def test_a_real_arm_without_a_hand_eye_file_is_refused(tmp_path):
    out = tmp_path / "s"
    result = runner.invoke(app, [*BASE, "--robot", "ur", "--robot-host", "192.0.2.1",
                                 "--out", str(out)])  # fmt: skip
    assert result.exit_code == 1
    line = result.output.strip()
    assert "needs the camera's mount" in line and "robolabel calibrate hand-eye" in line
    assert "--hand-eye hand_eye.json" in " ".join(line.split())
    assert "Traceback" not in result.output
    assert not out.exists()


def test_bad_calibration_files_are_one_line_errors(tmp_path):
    f = files(tmp_path)
    out = tmp_path / "s"
    bad = read(f["hand_eye"])
    bad["T_tool_camera"][0][1] = 0.5  # not a rotation any more
    write(tmp_path / "bad.json", bad)
    result = runner.invoke(
        app, [*BASE, "--out", str(out), "--hand-eye", str(tmp_path / "bad.json")]
    )
    assert result.exit_code == 1 and "to be a rigid transform" in result.output
    assert "bad.json" in result.output and not out.exists()
    small = files(tmp_path, K=[[300.0, 0, 160.0], [0, 300.0, 120.0], [0, 0, 1]])
    cam = read(small["camera"])
    cam.update(width=320, height=240)
    write(tmp_path / "cam320.json", cam)
    result = runner.invoke(
        app, [*BASE, "--out", str(out), "--intrinsics", str(tmp_path / "cam320.json")]
    )
    assert result.exit_code == 1
    assert "for 640x480 images (what the camera streams), got 320x240" in result.output
    assert not out.exists()
    result = runner.invoke(app, [*BASE, "--out", str(out), "--workcell", "tote",
                                 "--workcell-pose", f["workcell"]])  # fmt: skip
    assert (
        result.exit_code == 1
        and "expected the pose of a tote workcell, got a shelf_bin" in result.output
    )
