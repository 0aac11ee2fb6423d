"""A whole session through the real ur_rtde client against the shipped UR controller
simulator (its own process: ur_rtde's constructors hold the GIL while they wait)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from calibration.grids import ViewpointGrid
from datasets.session import Session
from robolabel import app
from tests.waiting import wait_until

pytest.importorskip("rtde_control", reason="ur_rtde is installed by `make setup` (extra 'ur')")
from robot_io.sim.ur_controller import URControllerProcess  # noqa: E402

runner = CliRunner()
OBJECT = "crayola_box"


def hand_eye_file(folder: Path) -> Path:
    """A hand-eye file holding the simulated camera's mount (collect refuses a UR without one)."""
    from calibration.hand_eye import default_T_tool_camera

    path = folder / "hand_eye.json"
    path.write_text(json.dumps({"schema": "robolabel.hand_eye/1",
                                "T_tool_camera": default_T_tool_camera().tolist()}))  # fmt: skip
    return path


def collect_args(out: Path, command_timeout_s: float = 60.0) -> list[str]:
    """The collect command, with URArm's timeouts made patient (its defaults are for a real
    controller; a simulator on a loaded 2-core machine may answer seconds late)."""
    config = out.parent / f"{out.name}-patient.toml"
    config.write_text(
        f"[robot.ur]\ncommand_timeout_s = {command_timeout_s}\ndata_timeout_s = 10.0\n"
    )
    return [
        "collect", "--robot", "ur", "--robot-host", "127.0.0.1", "--camera", "sim",
        "--objects", OBJECT, "--rounds", "2", "--grid", "five", "--auto-place", "--out", str(out),
        "--config", str(config), "--hand-eye", str(hand_eye_file(out.parent)),
    ]  # fmt: skip


def journal_keys(path: Path) -> list[tuple[str, int]]:
    rows = [json.loads(line) for line in (path / "journal.jsonl").read_text().splitlines() if line]
    return [(r["pass"], r["view"]) for r in rows if "event" not in r]


@pytest.mark.timeout(400)
def test_collect_through_ur_rtde_end_to_end(tmp_path):
    with URControllerProcess(time_scale=0.05).start() as controller:
        result = runner.invoke(app, collect_args(tmp_path / "s"))
        assert result.exit_code == 0, result.output
        commands = controller.commands()
    s = Session.open(tmp_path / "s")
    assert len(s.captures()) == 5 * 3 + 3  # and the closing drift check's three views
    grid = ViewpointGrid.from_dict(s.meta["grid"])
    targets = {vp.id: vp.T_world_camera for vp in grid.viewpoints}
    for cap in s.captures():  # the arm reported where it was sent, the camera rendered from there
        np.testing.assert_allclose(cap.T_world_camera, targets[cap.view], atol=1e-6)
        # each frame was taken after URArm's settle time, the arm reported at rest
        assert cap.extra["settle_s"] == 0.25 and cap.extra["checks"]["tool_speed"] <= 0.005
    assert sum(c.get("name") == "moveL" for c in commands) >= 18


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_controller_stopped_mid_session_then_resume(tmp_path):
    out = tmp_path / "s"
    controller = URControllerProcess(time_scale=0.3).start()
    # a controller that went away is noticed within command_timeout_s: patient, not 60 s
    cmd = [sys.executable, "-c", "import robolabel; robolabel.main()",
           *collect_args(out, command_timeout_s=20.0)]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_until(lambda: (out / "journal.jsonl").exists() and len(journal_keys(out)) >= 4,
                   "4 captures journaled", timeout_s=240, poll_s=0.05)  # fmt: skip
        controller.stop()  # the controller goes away at a state: after capture 4
        _, stderr = proc.communicate(timeout=240)
    finally:
        controller.stop()
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, stderr
    assert "127.0.0.1" in stderr and "--resume" in stderr and "Traceback" not in stderr
    partial = journal_keys(out)
    assert 4 <= len(partial) < 18

    with URControllerProcess(time_scale=0.05).start():
        result = runner.invoke(app, ["collect", "--resume", str(out)])
    assert result.exit_code == 0, result.output
    keys = journal_keys(out)
    assert keys[: len(partial)] == partial
    assert len(keys) == len(set(keys)) == 18
