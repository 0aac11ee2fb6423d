"""The hand-eye station run through the real ur_rtde client against the shipped UR
controller simulator (its own process), the simulated camera following the arm's reported
pose, then the solve: `robolabel calibrate hand-eye --robot ur`."""

from __future__ import annotations

import math

import numpy as np
import pytest
from typer.testing import CliRunner

from benchmarks.calibration import start_pose
from calibration.hand_eye_file import read_hand_eye_file
from calibration.stations import StationRun
from robolabel import app
from robot_io.poses import rotation_angle, to_xyz_rotvec

pytest.importorskip("rtde_control", reason="ur_rtde is installed by `make setup` (extra 'ur')")
from robot_io.sim.ur_controller import URControllerProcess  # noqa: E402

runner = CliRunner()
# a loopback address of our own: the controller's ports (29999, 30003, 30004) are fixed, and
# other test runs on this machine may hold them on 127.0.0.1
HOST = "127.0.0.31"


@pytest.mark.timeout(400)
def test_hand_eye_stations_through_ur_rtde(tmp_path, board):
    board_file = tmp_path / "board.json"
    board.save(board_file)
    start = ",".join(f"{v:.6f}" for v in to_xyz_rotvec(start_pose("tote", board)))
    out = tmp_path / "he.json"
    with URControllerProcess(host=HOST, time_scale=0.05).start() as controller:
        result = runner.invoke(app, [
            "calibrate", "hand-eye", "--robot", "ur", "--robot-host", HOST,
            "--camera", "sim", "--workcell", "tote", "--board", str(board_file),
            "--start-pose", start, "--settle-s", "0.05", "--out", str(out),
        ])  # fmt: skip
        commands = controller.commands()
    assert result.exit_code == 0, result.output
    run = StationRun.open(tmp_path / "he-stations")
    assert len(run.journaled()) >= 12
    assert sum(c.get("name") == "moveL" for c in commands) >= len(run.journaled())
    for c in run.journaled():  # the controller reports where the plan sent it
        target = next(s for s in run.stations if s.id == c.id).T_world_tool
        assert np.linalg.norm(c.T_world_tool[:3, 3] - target[:3, 3]) < 2e-3
    # the simulated camera sits at the default mount: the solve must find it
    from calibration.hand_eye import default_T_tool_camera

    T, record = read_hand_eye_file(out)
    assert np.linalg.norm(T[:3, 3] - default_T_tool_camera()[:3, 3]) < 1e-3
    assert math.degrees(rotation_angle(T, default_T_tool_camera())) < 0.1
    assert record["max_residual_mm"] < 2.0
