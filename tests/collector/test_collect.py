"""Collection sessions on the simulator: complete runs, resume after SIGKILL, bad input."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from collector.runner import collect_sim_session
from datasets.atomic import sha256_file
from datasets.session import BACKGROUND, Session, capture_dir
from robolabel import app
from tests.waiting import wait_until

runner = CliRunner()


def two_objects() -> list[str]:
    from robot_io.sim.objects import CATALOG

    return list(CATALOG)[:2]


def journal_keys(path: Path) -> list[tuple[str, int]]:
    """(pass, view) of every capture line, in journal order (event lines left out)."""
    rows = [json.loads(line) for line in (path / "journal.jsonl").read_text().splitlines() if line]
    return [(r["pass"], r["view"]) for r in rows if "event" not in r]


def fault_log(path: Path) -> list[dict]:
    p = path / "gt" / "faults.jsonl"
    return [json.loads(line) for line in p.read_text().splitlines()] if p.is_file() else []


def assert_archive_intact(path: Path) -> None:
    """Every journaled file exists with the journaled sha256; no temp files are left."""
    s = Session.open(path)
    for cap in s.captures():
        for key, rel in cap.files.items():
            assert sha256_file(path / rel) == cap.sha256[key], rel
    assert not list(path.rglob(".*.tmp-*"))


def test_sim_session_two_objects_fifteen_views(tmp_path):
    objects = two_objects()
    out = collect_sim_session(tmp_path / "s", objects=objects, rounds=1, grid="full", seed=3)
    s = Session.open(out)
    assert len(s.view_ids) == 15
    assert len(s.captures(BACKGROUND)) == 15
    assert s.round_passes() == ["round-000", "round-001"]
    assert len(s.object_captures()) == 30
    # three views of the empty workcell again at the end: no drift in a still simulator
    assert s.background_passes() == [BACKGROUND, "background-002"]
    assert [c.view for c in s.captures("background-002")] == [0, 7, 14]
    (drift,) = s.events_of("drift")
    assert drift["pass"] == "background-002" and not drift["beyond"]
    assert drift["drift_m"] < 0.002 and drift["marked_rounds"] == []
    for cap in s.captures():  # every frame's checks are in its line; none failed here
        assert cap.extra["recaptured"] == [] and cap.extra["checks"]["valid_depth"] > 0.9
    assert [s.round_info(p)["objects"][0]["name"] for p in s.round_passes()] == objects
    # the placed object is visible from most viewpoints, per the ground truth
    visible = [int(np.count_nonzero(s.read_gt_mask(c))) for c in s.object_captures()]
    assert sum(v > 50 for v in visible) >= 24, visible
    # poses in the journal compose the arm's reported pose with the hand-eye calibration
    for cap in s.captures():
        np.testing.assert_allclose(
            cap.T_world_camera, cap.T_world_tool @ s.T_tool_camera, atol=1e-12
        )
    assert_archive_intact(out)


def _collect_cmd(out: Path, objects: list[str], *extra: str) -> list[str]:
    return [
        sys.executable,
        "-c",
        "import robolabel; robolabel.main()",
        "collect",
        "--out",
        str(out),
        "--objects",
        ",".join(objects),
        "--grid",
        "five",
        "--rounds",
        "2",
        "--auto-place",
        "--seed",
        "7",
        *extra,
    ]


def test_killed_session_resumes_to_the_same_captures(tmp_path):
    """Killed at a state: capture 9 holds (`--inject pause@9`) after its files were written,
    before its journal line; the kill drops it whole and resume takes it again."""
    objects = two_objects()
    reference = tmp_path / "reference"
    subprocess.run(_collect_cmd(reference, objects), check=True, capture_output=True, timeout=300)
    expected = journal_keys(reference)
    assert len(expected) == 5 * (1 + 2 * 2) + 3  # and the closing drift check's three views

    killed = tmp_path / "killed"
    proc = subprocess.Popen(
        _collect_cmd(killed, objects, "--inject", "pause@9"),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        wait_until(lambda: [r for r in fault_log(killed) if r["kind"] == "pause"],
                   "capture 9 to hold", timeout_s=240)  # fmt: skip
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    partial = journal_keys(killed)
    assert len(partial) == 8  # capture 9's files exist, its line does not
    assert (killed / capture_dir(*expected[8]) / "color.png").is_file()

    result = runner.invoke(app, ["collect", "--resume", str(killed)])
    assert result.exit_code == 0, result.output
    resumed = journal_keys(killed)
    assert resumed[: len(partial)] == partial  # nothing rewritten
    assert sorted(resumed) == sorted(expected)  # nothing lost
    assert len(resumed) == len(set(resumed))  # nothing repeated
    assert_archive_intact(killed)
    # the resumed round keeps the placement recorded before the kill
    for p in Session.open(killed).round_passes():
        ref = Session.open(reference).round_info(p)["objects"]
        assert Session.open(killed).round_info(p)["objects"][0]["name"] == ref[0]["name"]


def test_unknown_object_lists_the_known_ones(tmp_path):
    result = runner.invoke(
        app, ["collect", "--out", str(tmp_path / "s"), "--objects", "unicorn", "--auto-place"]
    )
    assert result.exit_code == 1
    assert "unicorn" in result.output
    assert two_objects()[0] in result.output
    assert "Traceback" not in result.output
    assert not (tmp_path / "s").exists()


def test_viewpoint_outside_workspace_is_refused_before_motion(tmp_path):
    config = tmp_path / "small-box.toml"
    config.write_text(
        "[robot.sim.workspace]\nmin_xyz = [-0.6, -0.1, -0.2]\nmax_xyz = [0.6, 0.8, 0.35]\n"
    )
    result = runner.invoke(
        app,
        [
            "collect",
            "--out",
            str(tmp_path / "s"),
            "--objects",
            two_objects()[0],
            "--auto-place",
            "--config",
            str(config),
        ],
    )
    assert result.exit_code == 1, result.output
    assert "viewpoint" in result.output and "workspace box" in result.output
    assert not (tmp_path / "s").exists()  # refused before any motion or file


def test_resume_of_a_folder_that_is_not_a_session(tmp_path):
    result = runner.invoke(app, ["collect", "--resume", str(tmp_path)])
    assert result.exit_code == 1
    assert "not a session" in result.output


def test_resume_names_a_corrupt_journal_line(tmp_path):
    out = collect_sim_session(tmp_path / "s", objects=two_objects()[:1], grid="center")
    journal = out / "journal.jsonl"
    lines = journal.read_text().splitlines()
    lines[1] = "{not json"
    journal.write_text("\n".join(lines) + "\n")
    result = runner.invoke(app, ["collect", "--resume", str(out)])
    assert result.exit_code == 1
    assert "journal.jsonl line 2" in result.output


def test_config_sections_follow_the_command_lines_devices(tmp_path):
    from collector.config import load_config_file

    config = tmp_path / "c.toml"
    config.write_text("[robot.ur]\ndata_timeout_s = 10.0\n[robot.sim]\nrealtime = true\n")
    assert load_config_file(config).robot_options == {"realtime": True}  # [collect]'s sim
    cfg = load_config_file(config, robot="ur")  # `--robot ur` picks [robot.ur]
    assert cfg.robot == "ur" and cfg.robot_options == {"data_timeout_s": 10.0}
