"""`collect --clutter --auto-place`: objects added one per round, each round recording the
pass it was added to, the simulator's full silhouettes beside the visible masks."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from collector.runner import collect_sim_session
from datasets.session import Session
from robolabel import app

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
