"""Calibration stations: the plan around the board, checks before motion, the settle wait,
and the journaled capture (resume after a failure, torn journal line)."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.calibration import start_pose
from calibration.board import BoardSpec
from calibration.errors import CalibrationError
from calibration.hand_eye import default_T_tool_camera, rotation_axis_spread
from calibration.procedures import run_stations
from calibration.stations import (
    MIN_STATIONS,
    StationRun,
    check_stations,
    make_stations,
    wait_settled,
)
from robot_io.devices import WorkspaceBox
from robot_io.errors import RobotIOError
from robot_io.poses import make_pose
from tests.calibration.conftest import sim_devices


def test_plan_is_reachable_and_rotates_about_every_axis(station_run):
    stations = station_run.stations
    assert len(stations) >= MIN_STATIONS
    spread, _ = rotation_axis_spread([s.T_world_tool for s in stations])
    assert spread > 0.3
    # the reported poses are where the plan sent the arm (the sim reports its commanded pose)
    for c in station_run.journaled():
        target = next(s for s in stations if s.id == c.id).T_world_tool
        np.testing.assert_allclose(c.T_world_tool, target, atol=1e-6)


def test_unreachable_stations_are_refused_before_any_motion(rig, board):
    arm, cam = sim_devices(rig, board)
    arm.config.workspace = arm.workspace = WorkspaceBox((-0.1, 0.4, 0.0), (0.1, 0.6, 0.2))
    T_wb = rig["T_world_workcell"] @ cam.board.T_workcell_board
    stations = make_stations(T_wb, board, cam.intrinsics, default_T_tool_camera())
    with arm:
        q0 = arm.joints()
        with pytest.raises(
            CalibrationError, match=r"only \d+ of 20 calibration stations are reachable"
        ):
            check_stations(stations, arm)
        np.testing.assert_array_equal(arm.joints(), q0)  # nothing moved


def test_stations_about_one_axis_are_refused(rig, board):
    arm, cam = sim_devices(rig, board)
    base = start_pose("tote", board)
    same_axis = [
        make_pose(base[:3, :3] @ np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0],
                                           [0, 0, 1]]), base[:3, 3])
        for a in np.linspace(-0.5, 0.5, 14)
    ]  # fmt: skip
    from calibration.stations import Station

    stations = [Station(i, T @ default_T_tool_camera(), T) for i, T in enumerate(same_axis)]
    with arm, pytest.raises(CalibrationError, match="rotate about one axis only"):
        check_stations(stations, arm)


class FailingCamera:
    """Wraps a camera and fails on the k-th read (a cable pulled mid-run)."""

    def __init__(self, camera, fail_at: int):
        self.camera, self.fail_at, self.reads = camera, fail_at, 0

    def __getattr__(self, name):
        return getattr(self.camera, name)

    def read(self):
        self.reads += 1
        if self.reads == self.fail_at:
            raise RobotIOError("USB link lost")
        return self.camera.read()


def test_interrupted_run_resumes_at_the_first_missing_station(rig, board, tmp_path):
    folder = tmp_path / "run"
    arm, cam = sim_devices(rig, board)
    with arm, cam:
        cam.follow(arm, default_T_tool_camera())
        failing = FailingCamera(cam, fail_at=6)  # read 1 locates the board, reads 2-5 capture
        with pytest.raises(
            RobotIOError,
            match=f"station \\d+: USB link lost. Stations so far are saved in {folder}",
        ):
            run_stations(arm, failing, board, folder, default_T_tool_camera(), cam.intrinsics,
                         start_pose=start_pose("tote", board), settle=lambda a: a.tool_pose())  # fmt: skip
        partial = StationRun.open(folder)
        assert len(partial.journaled()) == 4
        done = {c.id: c.sha256["color"] for c in partial.journaled()}
        # a torn last line (killed mid-append) is cut off on resume
        with open(folder / "journal.jsonl", "ab") as f:
            f.write(b'{"station": 99, "fi')
        run = run_stations(arm, cam, board, folder, default_T_tool_camera(), cam.intrinsics,
                           settle=lambda a: a.tool_pose())  # fmt: skip
    lines = (folder / "journal.jsonl").read_text().splitlines()
    ids = [int(line.split('"station":')[1].split(",")[0]) for line in lines]
    assert len(ids) == len(set(ids)) == len(run.stations)  # nothing lost, nothing twice
    for sid, sha in done.items():
        assert run.captures[sid].sha256["color"] == sha  # finished stations were kept


def test_resume_with_another_board_is_refused(station_run, tmp_path):
    other = BoardSpec(7, 5, 0.035, 0.026)
    with pytest.raises(CalibrationError, match="was planned with the board 9 x 6 squares"):
        run_stations(None, None, other, station_run.path, default_T_tool_camera(), None)


class DriftingArm:
    """Reports a pose that creeps for `moving` polls, then stays put."""

    def __init__(self, moving: int):
        self.polls, self.moving = 0, moving

    def tool_pose(self):
        self.polls += 1
        return make_pose(t=[0.001 * min(self.polls, self.moving), 0, 0])


def test_wait_settled_waits_for_a_still_arm():
    arm = DriftingArm(moving=5)
    T = wait_settled(arm, window_s=0.05, poll_s=0.005)
    assert arm.polls > 5 and T[0, 3] == pytest.approx(0.005)
    with pytest.raises(RobotIOError, match="kept moving"):
        wait_settled(DriftingArm(moving=10**9), window_s=0.05, timeout_s=0.3, poll_s=0.005)
