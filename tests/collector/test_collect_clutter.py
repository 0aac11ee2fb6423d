"""`collect --clutter --auto-place`: objects added one per round, each round recording the
pass it was added to, the simulator's full silhouettes beside the visible masks."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from collector.runner import collect_sim_session
from datasets.session import Session
from robolabel import app
from tests.collector.test_collect import fault_log
from tests.waiting import wait_until

runner = CliRunner()
OBJECTS = ["cracker_box", "kraft_box", "tea_box"]


@pytest.fixture(scope="module")
def clutter_session(tmp_path_factory):
    out = tmp_path_factory.mktemp("clutter") / "s"
    return collect_sim_session(
        out, workcell="tote", objects=OBJECTS, grid="two", seed=4, clutter=True,
        operator_mistakes="remove@2",
    )  # fmt: skip


def test_rounds_accumulate_objects_and_record_their_background(clutter_session):
    s = Session.open(clutter_session)
    assert s.round_passes() == ["round-000", "round-001", "round-002"]
    for i, name in enumerate(OBJECTS):
        info = s.round_info(f"round-{i:03d}")
        assert [o["name"] for o in info["objects"]] == OBJECTS[: i + 1]
        assert [o["mask_value"] for o in info["objects"]] == list(range(1, i + 2))
        want = "background" if i == 0 else f"round-{i - 1:03d}"
        assert info["clutter"] == {"new": name, "background": want}
    assert s.meta["collect"]["clutter"] is True
    assert "simulated operator mistake: remove" in s.round_info("round-002")["note"]


def test_captures_carry_full_silhouettes(clutter_session):
    s = Session.open(clutter_session)
    for c in s.captures("round-001"):
        full = s.read_gt_full(c)
        assert sorted(full) == [1, 2]
        vis = s.read_gt_mask(c)
        for k, m in full.items():
            assert not ((vis == k) & ~m).any()


def test_clutter_refuses_rounds_and_drift_every(tmp_path):
    r = runner.invoke(app, ["collect", "--objects", "dice", "--clutter", "--auto-place",
                            "--rounds", "2", "--out", str(tmp_path / "a")])  # fmt: skip
    assert r.exit_code != 0 and "expected --rounds 1" in r.output
    r = runner.invoke(app, ["collect", "--objects", "dice", "--clutter", "--auto-place",
                            "--drift-every", "1", "--out", str(tmp_path / "b")])  # fmt: skip
    assert r.exit_code != 0 and "drop --drift-every" in r.output
    r = runner.invoke(app, ["collect", "--objects", "dice", "--auto-place",
                            "--operator-mistakes", "remove@1", "--out", str(tmp_path / "c")])  # fmt: skip
    assert r.exit_code != 0 and "needs --clutter" in r.output
    assert not (tmp_path / "a").exists() and not (tmp_path / "c").exists()


def _clutter_cmd(out, *extra):
    return [sys.executable, "-c", "import robolabel; robolabel.main()", "collect", "--out",
            str(out), "--objects", ",".join(OBJECTS), "--workcell", "tote", "--grid", "two",
            "--clutter", "--auto-place", "--seed", "9", *extra]  # fmt: skip


@pytest.mark.slow  # ~20 s: two collections, one of them killed and resumed
def test_killed_clutter_session_resumes_to_the_same_scene(tmp_path):
    """Killed while capture 6 (round-001's last view) holds before its journal line: the
    resumed run finishes round-001 on its recorded scene and adds round-002's object to it
    exactly where an uninterrupted run puts it."""
    reference = tmp_path / "reference"
    subprocess.run(_clutter_cmd(reference), check=True, capture_output=True, timeout=300)
    killed = tmp_path / "killed"
    proc = subprocess.Popen(_clutter_cmd(killed, "--inject", "pause@6"),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    try:
        wait_until(lambda: [r for r in fault_log(killed) if r["kind"] == "pause"],
                   "capture 6 to hold", timeout_s=240)  # fmt: skip
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert not (killed / "rounds" / "round-002").exists()
    result = runner.invoke(app, ["collect", "--resume", str(killed)])
    assert result.exit_code == 0, result.output
    a, b = Session.open(reference), Session.open(killed)
    assert a.round_passes() == b.round_passes() == ["round-000", "round-001", "round-002"]
    for p in a.round_passes():
        ra, rb = a.round_info(p), b.round_info(p)
        assert ra["clutter"] == rb["clutter"]
        for oa, ob in zip(ra["objects"], rb["objects"], strict=True):
            assert oa["name"] == ob["name"]
            assert oa["T_workcell_object"] == ob["T_workcell_object"]
    for c in b.captures("round-002"):  # the gt of the resumed round matches the scene
        assert sorted(b.read_gt_full(c)) == [1, 2, 3]


def test_prompt_operator_asks_to_add_without_moving():
    from collector.operator import PromptOperator

    asked = []
    op = PromptOperator(lambda m: asked.append(m) or "")
    scene = [{"name": "book", "mask_value": 1}]
    records = op.prepare_clutter_round("round-001", "dice", scene, None)
    assert [(r["name"], r["mask_value"]) for r in records] == [("book", 1), ("dice", 2)]
    assert "add dice" in asked[-1] and "without moving" in asked[-1] and "book" in asked[-1]
    assert op.prepare_clutter_round("round-001", "dice", scene, records) is records
