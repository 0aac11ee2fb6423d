"""The hand-eye solve: synthetic pose pairs with and without noise, every method, the
held-out choice, the hand-eye file, and the bad inputs of the issue."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from calibration.errors import CalibrationError
from calibration.hand_eye import HAND_EYE_METHODS, calibrate_hand_eye, solve_hand_eye
from calibration.hand_eye_file import read_hand_eye_file, write_hand_eye_file
from calibration.procedures import hand_eye_from_run
from robolabel import app
from robot_io.poses import invert, make_pose, rotation_angle
from tests.calibration.conftest import copy_run

runner = CliRunner()
TRUTH = make_pose(Rotation.from_euler("xyz", [2.0, -1.0, 91.0], degrees=True).as_matrix(),
                  [0.032, -0.041, 0.068])  # fmt: skip


def pairs(n=15, seed=0, noise_t=0.0, noise_deg=0.0, axes="xyz"):
    """Tool poses around a fixed board and the board's pose in the camera (T_camera_board),
    with Gaussian noise on the latter; rotations only about `axes` of the tool."""
    rng = np.random.default_rng(seed)
    T_world_board = make_pose(Rotation.from_euler("x", math.pi).as_matrix(), [0.0, 0.6, -0.2])
    tools, boards = [], []
    for _ in range(n):
        angles = np.zeros(3)
        for a in axes:
            angles["xyz".index(a)] = rng.uniform(-0.5, 0.5)
        R = Rotation.from_euler("x", math.pi) * Rotation.from_euler("xyz", angles)
        T_wt = make_pose(R.as_matrix(), [0.0, 0.6, 0.3] + rng.normal(0, 0.05, 3))
        T_cb = invert(T_wt @ TRUTH) @ T_world_board
        dR = Rotation.from_rotvec(rng.normal(0, math.radians(noise_deg), 3)).as_matrix()
        tools.append(T_wt)
        boards.append(make_pose(dR @ T_cb[:3, :3], T_cb[:3, 3] + rng.normal(0, noise_t, 3)))
    return tools, boards


def test_every_method_recovers_the_mount_without_noise():
    tools, boards = pairs()
    result = solve_hand_eye(tools, boards)
    assert set(result.methods) == set(HAND_EYE_METHODS)
    for m, v in result.methods.items():
        assert np.linalg.norm(v["T_tool_camera"][:3, 3] - TRUTH[:3, 3]) < 1e-6, m
        assert v["held_out_mm"] < 1e-3, m
    assert max(s["t_mm"] for s in result.stations) < 1e-3


def test_noisy_pairs_choose_by_held_out_consistency():
    tools, boards = pairs(n=20, seed=1, noise_t=5e-4, noise_deg=0.1)
    result = solve_hand_eye(tools, boards)
    held = {m: v["held_out_mm"] for m, v in result.methods.items()}
    assert result.method == min(held, key=held.get)
    est = result.T_tool_camera
    assert np.linalg.norm(est[:3, 3] - TRUTH[:3, 3]) < 3e-3
    assert rotation_angle(est, TRUTH) < math.radians(0.3)
    # the methods are really different solvers (method= passed by keyword, not positionally)
    ts = [v["T_tool_camera"][:3, 3] for v in result.methods.values()]
    assert max(np.linalg.norm(t - ts[0]) for t in ts) > 1e-6
    assert len(result.stations) == 20 and all(s["t_mm"] < 5 for s in result.stations)


def test_rotations_about_one_axis_are_refused():
    tools, boards = pairs(axes="z")
    with pytest.raises(CalibrationError, match="all station rotations are about one axis"):
        calibrate_hand_eye(tools, boards)


def test_hand_eye_file_round_trip_and_not_rigid(tmp_path):
    tools, boards = pairs()
    result = solve_hand_eye(tools, boards)
    path = tmp_path / "he.json"
    write_hand_eye_file(path, result, {"note": "test"})
    T, record = read_hand_eye_file(path)
    np.testing.assert_allclose(T, result.T_tool_camera)
    assert record["method"] == result.method and record["note"] == "test"
    d = json.loads(path.read_text())
    d["T_tool_camera"][0][0] = 1.3  # a scaled rotation
    path.write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match=f"T_tool_camera in {path} to be a rigid transform"):
        read_hand_eye_file(path)


def test_hand_eye_from_stations_matches_the_truth(station_run, rig):
    result = hand_eye_from_run(station_run, rig["intrinsics"])
    t = np.linalg.norm(result.T_tool_camera[:3, 3] - rig["mount"][:3, 3]) * 1000
    r = math.degrees(rotation_angle(result.T_tool_camera, rig["mount"]))
    assert t < 1.0 and r < 0.1
    assert all("reprojection_px" in s and s["corners"] >= 6 for s in result.stations)


def test_fewer_than_three_usable_stations(station_run, rig, tmp_path):
    run = copy_run(station_run, tmp_path / "run")
    keep = set(sorted(run.captures)[:2])
    run.captures = {k: v for k, v in run.captures.items() if k in keep}
    with pytest.raises(CalibrationError, match="fewer than 3 usable stations: 2 captured"):
        hand_eye_from_run(run, rig["intrinsics"])


def test_hand_eye_from_folder_command(station_run, tmp_path):
    out = tmp_path / "he.json"
    result = runner.invoke(app, ["calibrate", "hand-eye", "--from", str(station_run.path),
                                 "--out", str(out)])  # fmt: skip
    assert result.exit_code == 0, result.output
    assert "(chosen)" in result.output
    T, record = read_hand_eye_file(out)
    assert record["stations_dir"] == str(station_run.path) and len(record["stations"]) >= 12
    again = runner.invoke(app, ["calibrate", "hand-eye", "--from", str(station_run.path),
                                "--out", str(out)])  # fmt: skip
    assert again.exit_code == 1 and "already exists" in again.output
