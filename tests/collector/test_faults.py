"""Faults mid-session: a camera that drops out, a protective stop, a full disk, Ctrl-C. Each
leaves a consistent journal; the session goes on in place or resumes to completion."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from datasets.atomic import sha256_file
from datasets.session import Session
from robolabel import app
from robot_io.errors import ConnectionLostError, RobotIOError
from robot_io.reconnect import reconnect
from robot_io.sim.faults import FaultSpec
from tests.waiting import wait_until

runner = CliRunner()
N_CAPTURES = 5 * 2 + 3  # grid five: background and one round, then the drift check's 3 views


def keys(path: Path) -> list[tuple[str, int]]:
    rows = [json.loads(x) for x in (path / "journal.jsonl").read_text().splitlines()]
    return [(r["pass"], r["view"]) for r in rows if "event" not in r]


def fault_log(path: Path) -> list[dict]:
    p = path / "gt" / "faults.jsonl"
    return [json.loads(x) for x in p.read_text().splitlines()] if p.is_file() else []


def assert_intact(path: Path) -> None:
    """Every journaled file is whole (sha256), no temporary file is left, every line parses."""
    s = Session.open(path)
    for cap in s.captures():
        for key, rel in cap.files.items():
            assert sha256_file(path / rel) == cap.sha256[key], rel
    assert not list(path.rglob(".*.tmp-*"))
    assert (path / "journal.jsonl").read_bytes().endswith(b"\n")


def args(out: Path, *extra: str) -> list[str]:
    return ["collect", "--objects", "crayola_box", "--grid", "five", "--out", str(out), *extra]


def test_camera_disconnect_is_reconnected_and_the_session_goes_on(tmp_path):
    out = tmp_path / "s"
    result = runner.invoke(app, args(out, "--auto-place", "--inject", "disconnect@3,drop@5"))
    assert result.exit_code == 0, result.output
    s = Session.open(out)
    assert len(s.captures()) == N_CAPTURES
    faults = {e["fault"]: e for e in s.events_of("fault")}
    # the first connect after the dropout fails as well; the second one works
    assert faults["camera_reconnected"]["attempts"] == 2
    assert faults["camera_reconnected"]["at"] == "background view-07"
    assert faults["frame_timeout"]["action"] == "read again"
    assert_intact(out)


def test_reconnect_gives_up_with_every_reason():
    class Gone:
        def __repr__(self):
            return "Gone()"

        def connect(self):
            raise ConnectionLostError("no device")

        def disconnect(self):
            pass

    waits: list[float] = []
    with pytest.raises(ConnectionLostError, match=r"Gone\(\) did not come back after 3.*no device"):
        reconnect(Gone(), attempts=3, backoff_s=0.5, sleep=waits.append)
    assert waits == [0.5, 1.0]  # doubled after each failure, none after the last


def test_protective_stop_is_cleared_by_the_operator_and_the_grid_continues(tmp_path):
    out = tmp_path / "s"
    result = runner.invoke(app, args(out, "--auto-place", "--inject", "estop@4"))
    assert result.exit_code == 0, result.output
    s = Session.open(out)
    (stop,) = s.events_of("fault")
    assert stop["fault"] == "protective_stop" and stop["action"] == "retry"
    assert "protective stop" in stop["detail"] and len(s.captures()) == N_CAPTURES


def test_protective_stop_prompt_can_stop_the_session(tmp_path):
    out = tmp_path / "s"
    result = runner.invoke(app, args(out, "--inject", "estop@2"), input="\nt\n")
    assert result.exit_code == 1
    text = " ".join(result.output.split())
    assert "the arm stopped itself" in text and "clear it on the pendant first" in text
    assert "[r]etry, s[t]op?" in text and "stopped by the operator" in text
    assert "--resume" in text and "Traceback" not in result.output
    assert keys(out) == [("background", 0)]


def test_disk_full_mid_capture_stops_cleanly_and_resumes_once_there_is_space(tmp_path):
    out = tmp_path / "s"
    result = runner.invoke(app, args(out, "--auto-place", "--inject", "enospc@6"))
    assert result.exit_code == 1
    lines = [line for line in result.output.splitlines() if "error:" in line]
    assert len(lines) == 1 and "disk full writing" in result.output
    text = " ".join(result.output.split())
    assert "round-000 view-00" in text and "--resume" in text and "nothing partial" in text
    assert len(keys(out)) == 5 and not list(out.rglob(".*.tmp-*"))  # no torn file
    assert [r["kind"] for r in fault_log(out)] == ["enospc"]
    again = runner.invoke(app, ["collect", "--resume", str(out)])  # the space is back
    assert again.exit_code == 0, again.output
    assert len(keys(out)) == len(set(keys(out))) == N_CAPTURES
    assert_intact(out)


def test_ctrl_c_finishes_the_capture_then_stops_and_resume_completes(tmp_path):
    """SIGINT while capture 4 is mid-way (held by `pause@4` after its files): the capture
    is journaled whole, the run stops with one line, resume takes the rest."""
    out = tmp_path / "s"
    cmd = [sys.executable, "-c", "import robolabel; robolabel.main()",
           *args(out, "--auto-place", "--inject", "pause@4")]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_until(lambda: any(r["kind"] == "pause" for r in fault_log(out)),
                   "capture 4 to hold", timeout_s=240)  # fmt: skip
        proc.send_signal(signal.SIGINT)
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, stderr
    assert "stopped by Ctrl-C after background view-10 (4 captures journaled" in " ".join(
        stderr.split()
    )
    assert "Traceback" not in stderr
    assert len(keys(out)) == 4
    again = runner.invoke(app, ["collect", "--resume", str(out)])
    assert again.exit_code == 0, again.output
    assert len(keys(out)) == len(set(keys(out))) == N_CAPTURES
    assert_intact(out)


def test_resume_refuses_a_camera_that_cannot_take_the_recorded_settings(tmp_path):
    out2 = tmp_path / "s2"
    first = runner.invoke(app, args(out2, "--auto-place", "--inject", "enospc@3"))
    assert first.exit_code == 1
    meta = json.loads((out2 / "session.json").read_text())
    assert meta["camera"]["settings"] == {}  # the simulated camera has none to record
    meta["camera"]["settings"] = {"exposure": 156.0, "gain": 64.0}  # as a RealSense would
    (out2 / "session.json").write_text(json.dumps(meta))
    again = runner.invoke(app, ["collect", "--resume", str(out2)])
    assert again.exit_code == 1
    text = " ".join(again.output.split())
    assert "cannot resume with the camera settings recorded in session.json" in text
    assert "['exposure', 'gain']" in text and len(keys(out2)) == 2  # nothing was taken


@pytest.mark.parametrize(
    "spec, message",
    [
        ("drop=2", "rate 2.0 outside 0..1"),
        ("fog=0.1", "'fog' has no rate"),
        ("explode@3", "unknown fault 'explode'"),
        ("stall@0", "captures count from 1"),
        ("drop=0.6,stall=0.6", "add up to 1.20 > 1"),
    ],
)
def test_bad_inject_specs_are_refused_with_the_item(spec, message):
    with pytest.raises(RobotIOError, match=message):
        FaultSpec.parse(spec)


def test_inject_round_trip():
    text = "drop=0.05,stall=0.02,blur=0.02,disconnect@40,enospc@60,estop@80,shift@2=0.01"
    spec = FaultSpec.parse(text)
    assert spec.at == {"disconnect": {40}, "enospc": {60}, "estop": {80}}
    assert spec.shift_at(1) == 0.0 and spec.shift_at(2) == 0.01
    assert FaultSpec.parse(spec.to_text()) == spec


def test_kill_mid_capture_leaves_an_orphan_that_resume_rewrites(tmp_path):
    out = tmp_path / "s"
    cmd = [sys.executable, "-c", "import robolabel; robolabel.main()",
           *args(out, "--auto-place", "--inject", "kill@7")]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == -signal.SIGKILL
    assert len(keys(out)) == 6 and (out / "rounds/round-000/view-04/color.png").is_file()
    again = runner.invoke(app, ["collect", "--resume", str(out)])
    assert again.exit_code == 0, again.output
    assert len(keys(out)) == len(set(keys(out))) == N_CAPTURES
    assert_intact(out)  # the orphan was rewritten and journaled with its new sha256
    assert os.path.getsize(out / "gt" / "faults.jsonl") > 0
