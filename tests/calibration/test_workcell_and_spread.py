"""The workcell pose from a session's background pass (`robolabel calibrate workcell`), and the
background spread check: quiet with the true mount, a 5 mm hand-eye error caught by
`robolabel label`, which names the hand-eye file to redo."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from benchmarks.calibration import sim_camera_options, truth
from calibration.errors import CalibrationError
from calibration.workcell import model_points, read_workcell_pose_file
from collector.config import CollectConfig
from collector.runner import collect
from datasets.session import Session
from datasets.workcell_pose import calibrate_session_workcell, session_spread
from robolabel import app
from robot_io.poses import make_pose, rotation_angle
from robot_io.types import WorkcellSpec

runner = CliRunner()


def hand_eye_file(path, T) -> str:
    path.write_text(json.dumps({"schema": "robolabel.hand_eye/1", "T_tool_camera": T.tolist()}))
    return str(path)


def sim_session(out, workcell: str, grid: str, mount_error_m=(0.0, 0.0, 0.0)):
    """A session of the simulated rig (truth: benchmarks.calibration.truth) collected with a
    hand-eye file that is the true mount moved by mount_error_m (tool frame)."""
    t = truth(workcell)
    he = hand_eye_file(
        out.parent / f"{out.name}-hand_eye.json", t["mount"] @ make_pose(t=mount_error_m)
    )
    cfg = CollectConfig(workcell=workcell, grid=grid, objects=["crayola_box"], auto_place=True,
                        seed=1, camera_options=sim_camera_options(t, workcell, 1, None),
                        hand_eye=he)  # fmt: skip
    return collect(cfg, out).path


@pytest.fixture(scope="module")
def tote_session(tmp_path_factory):
    return sim_session(tmp_path_factory.mktemp("wc") / "tote", "tote", "ten")


@pytest.fixture(scope="module")
def shelf_sessions(tmp_path_factory):
    root = tmp_path_factory.mktemp("spread")
    return {
        "truth": sim_session(root / "truth", "shelf_bin", "five"),
        "5mm": sim_session(root / "off", "shelf_bin", "five", (0.005, 0.0, 0.0)),
    }


def test_calibrate_workcell_finds_the_true_pose(tote_session, tmp_path):
    s = tmp_path / "s"
    shutil.copytree(tote_session, s)
    before = Session.open(s).meta["workcell"]["T_world_workcell"]
    out = tmp_path / "workcell.json"
    result = runner.invoke(app, ["calibrate", "workcell", str(s), "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "fitness" in result.output and "residual" in result.output
    assert "background spread" in result.output and "session version 2" in result.output
    session = Session.open(s)
    T = np.array(session.meta["workcell"]["T_world_workcell"])
    true_T = truth("tote")["T_world_workcell"]
    assert np.linalg.norm(T[:3, 3] - true_T[:3, 3]) < 2e-3
    assert math.degrees(rotation_angle(T, true_T)) < 0.2
    # a new session version; the old pose stays in the journal
    assert session.version == 2 and session.meta["calibration"]["workcell_pose"]["version"] == 2
    (event,) = session.events_of("workcell_pose")  # (a drift check journals its own)
    assert event["event"] == "workcell_pose" and event["old"] == before
    assert len(session.captures()) == len(Session.open(tote_session).captures())
    T_file, record = read_workcell_pose_file(out)
    np.testing.assert_allclose(T_file, T)
    assert record["kind"] == "tote" and record["fitness"] > 0.9
    # the labeler's cached background model follows the new pose (its cache key has it)
    from labeler.background import session_cache_key
    from labeler.config import LabelerConfig

    assert session_cache_key(session, LabelerConfig()) != session_cache_key(
        Session.open(tote_session), LabelerConfig()
    )


def test_box_model_and_dry_run(tote_session):
    result = calibrate_session_workcell(tote_session, "box", dry_run=True)
    true_T = truth("tote")["T_world_workcell"]
    assert np.linalg.norm(result.fit.T_world_workcell[:3, 3] - true_T[:3, 3]) < 3e-3
    assert Session.open(tote_session).version == 1  # nothing written
    spec = WorkcellSpec.default("tote")
    with pytest.raises(CalibrationError, match="expected a box model as box:W,D,H"):
        model_points("box:0.6,0.4", spec)
    with pytest.raises(CalibrationError, match="expected sim, box, box:W,D,H or a .ply"):
        model_points("nope.ply", spec)


def test_a_wrong_model_is_refused_and_nothing_written(tote_session, tmp_path):
    s = tmp_path / "s"
    shutil.copytree(tote_session, s)
    result = runner.invoke(app, ["calibrate", "workcell", str(s), "--model", "box:0.2,0.15,0.1"])
    assert result.exit_code == 1
    assert "workcell registration failed" in result.output and "Traceback" not in result.output
    assert Session.open(s).version == 1 and not Session.open(s).events_of("workcell_pose")


def test_spread_is_quiet_with_the_true_mount(shelf_sessions):
    spread = session_spread(Session.open(shelf_sessions["truth"]))
    assert spread.mount_offset_norm_mm < 1.5 and spread.max_mm < 1.0
    assert spread.warnings() == []


def test_a_5mm_hand_eye_error_is_caught_by_label(shelf_sessions, tmp_path):
    s = tmp_path / "s"
    shutil.copytree(shelf_sessions["5mm"], s)
    spread = session_spread(Session.open(s))
    assert 3.5 < spread.mount_offset_norm_mm < 6.5
    result = runner.invoke(app, ["label", str(s), "--run", "r1"])
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())
    assert "warning: hand-eye" in text and "redo the hand-eye calibration" in text
    assert "off-hand_eye.json" in text  # the file this session was collected with
    quiet = runner.invoke(app, ["label", str(shelf_sessions["truth"]), "--run", "r1"])
    assert quiet.exit_code == 0 and "warning" not in quiet.output
