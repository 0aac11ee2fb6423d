"""Capture checks: each way a frame can be bad is caught, re-captured, and journaled with its
reason; the operator decides when a view keeps failing."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from collector.checks import CheckConfig, FrameClock, check_frame, sharpness
from datasets.session import Session
from robolabel import app
from robot_io.sim.camera import SimCamera, SimCameraConfig
from robot_io.sim.faults import motion_blur

runner = CliRunner()


@pytest.fixture(scope="module")
def good_frame():
    cam = SimCamera(SimCameraConfig())
    with cam:
        from robot_io.sim.bench import bench_viewpoints

        cam.set_pose(bench_viewpoints(cam, 15)[7])
        return cam.read()


def _check(frame, **kw):
    args = dict(
        captured_at=frame.timestamp,
        not_before=frame.timestamp - 0.1,
        previous_timestamp=frame.timestamp - 0.5,
        reference_sharpness=sharpness(frame.color),
        tool_speed=0.0,
    )
    return check_frame(frame, CheckConfig(), **{**args, **kw})


def test_a_good_frame_passes_with_every_figure(good_frame):
    r = _check(good_frame)
    assert r.ok, r.failures
    assert set(r.figures) >= {
        "valid_depth", "dark", "saturated", "sharpness", "sharpness_ratio",
        "age_after_settle_s", "tool_speed", "timestamp",
    }  # fmt: skip
    assert r.figures["valid_depth"] > 0.9 and r.figures["sharpness_ratio"] == 1.0


@pytest.mark.parametrize(
    "bad, kw, reason",
    [
        (lambda f: replace(f, color=np.zeros_like(f.color)), {}, "under-exposed: 100%"),
        (lambda f: replace(f, color=np.full_like(f.color, 255)), {}, "over-exposed: 100%"),
        (lambda f: replace(f, depth=np.zeros_like(f.depth)), {}, "valid depth 0%"),
        (lambda f: replace(f, color=motion_blur(f.color)), {}, "blurred: sharpness 0."),
        (lambda f: f, {"previous_timestamp": "same"}, "stale frame"),
        # after a reconnect there is no previous frame to be newer than, but a frame
        # delivered before is still known (the soak benchmark found this one)
        (
            lambda f: f,
            {"previous_timestamp": None, "seen_timestamps": "seen"},
            "was delivered before",
        ),  # fmt: skip
        (lambda f: f, {"not_before": "later"}, "before the end of the motion + settle"),
        (lambda f: replace(f, depth_timestamp=f.timestamp + 0.05), {}, "50.0 ms apart"),
        (lambda f: f, {"tool_speed": 0.02}, "arm still moving at 20.0 mm/s"),
    ],
)
def test_each_bad_frame_fails_with_its_reason(good_frame, bad, kw, reason):
    f = bad(good_frame)
    kw = {
        k: {"same": f.timestamp, "later": f.timestamp + 0.2, "seen": {f.timestamp}}.get(v, v)
        if isinstance(v, str)
        else v
        for k, v in kw.items()
    }
    r = _check(f, reference_sharpness=sharpness(good_frame.color), **kw)
    assert not r.ok and reason in r.reason, r.failures


def test_frame_clock_maps_device_stamps_to_the_host_clock():
    clock = FrameClock()
    # a device clock 1000 s behind the host; latencies 30, 5 and 12 ms
    for ts, latency in [(1.0, 0.030), (1.1, 0.005), (1.2, 0.012)]:
        clock.observe(ts, ts + 1000.0 + latency)
    assert clock.host_time(1.3) == pytest.approx(1001.305)  # the shortest latency kept
    clock.reset()
    assert clock.host_time(5.0) == 5.0


def journal(path: Path) -> list[dict]:
    return [json.loads(line) for line in (path / "journal.jsonl").read_text().splitlines()]


def fault_log(path: Path) -> list[dict]:
    return [json.loads(line) for line in (path / "gt" / "faults.jsonl").read_text().splitlines()]


def collect(out: Path, *extra: str, input: str | None = None):
    args = ["collect", "--objects", "crayola_box", "--grid", "five", "--out", str(out), *extra]
    return runner.invoke(app, args, input=input)


def test_bad_frames_are_recaptured_with_their_reason_in_the_journal(tmp_path):
    """A camera that stopped streaming (same timestamp twice), an all-black color frame, a
    depth frame without one valid pixel, a smeared frame: each re-captured, each reason in
    the journal line, and none of them is the frame that was kept."""
    out = tmp_path / "s"
    result = collect(out, "--auto-place", "--inject", "stall@2,black@4,nodepth@6,blur@8")
    assert result.exit_code == 0, result.output
    lines = {r["capture"]: r for r in journal(out) if "event" not in r}
    expect = {2: "stale frame", 4: "under-exposed", 6: "valid depth 0%", 8: "blurred"}
    injected = {r["capture"]: r for r in fault_log(out)}
    assert set(injected) == set(expect)
    s = Session.open(out)
    for k, reason in expect.items():
        (again,) = lines[k]["recaptured"]
        assert reason in again["reason"] and again["checks"]
        assert lines[k]["timestamp"] != injected[k]["timestamp"]  # a fresh frame was kept
        frame = s.read_frame(s.get(lines[k]["pass"], lines[k]["view"]))
        assert frame.color.max() > 0 and (frame.depth > 0).mean() > 0.9
    assert all(not lines[k]["recaptured"] for k in lines if k not in expect)


def test_operator_chooses_retry_then_stop_when_a_view_keeps_failing(tmp_path):
    config = tmp_path / "c.toml"
    config.write_text("[collect.checks]\nrecaptures = 1\n")
    out = tmp_path / "s"
    # no depth in any frame: every capture fails; the person retries once, then stops
    result = collect(out, "--config", str(config), "--inject", "nodepth=1.0",
                     input="\nr\nt\n")  # fmt: skip
    assert result.exit_code == 1
    out_text = " ".join(result.output.split())
    assert "background view-00 failed its capture checks 2 times" in out_text
    assert "[s]kip view, [r]etry, s[t]op?" in out_text
    assert "failed its capture checks 4 times" in out_text  # the retry re-captured twice more
    assert "stopped by the operator" in out_text and "--resume" in out_text
    assert "Traceback" not in result.output
    assert Session.open(out).captures() == []


def test_skipped_views_are_journaled_and_count_as_done(tmp_path):
    config = tmp_path / "c.toml"
    config.write_text('[collect.checks]\nrecaptures = 0\non_failure = "skip"\n')
    out = tmp_path / "s"
    result = collect(out, "--auto-place", "--config", str(config), "--inject", "nodepth@3")
    assert result.exit_code == 0, result.output
    s = Session.open(out)
    (skip,) = s.events_of("skip")
    assert (skip["pass"], skip["view"]) == ("background", 7)
    assert "valid depth 0%" in skip["reason"] and s.skipped("background", 7)
    assert not s.has("background", 7) and len(s.captures()) == 5 * 2 + 3 - 1
    again = runner.invoke(app, ["collect", "--resume", str(out)])
    assert again.exit_code == 0, again.output
    assert len(Session.open(out).captures()) == len(s.captures())  # nothing left to take


def test_blur_is_judged_where_the_frame_looks_like_its_background():
    """A textured box adds detail of its own: smeared, the frame still has more than the
    empty view's background, so the whole-frame ratio would pass it (bench soak found one);
    over the unchanged pixels it fails, and the sharp frame passes."""
    from robot_io.sim.bench import bench_viewpoints

    cam = SimCamera(SimCameraConfig())
    with cam:
        cam.set_pose(bench_viewpoints(cam, 15)[7])
        background = cam.read()
        cam.world.begin_pass("round", index=0)
        cam.world.place(["cracker_box"], rng=np.random.default_rng(1))
        frame = cam.read()
    blurred = replace(frame, color=motion_blur(frame.color))
    assert sharpness(blurred.color) > sharpness(background.color)  # the whole-frame trap
    sharp = _check(frame, reference_sharpness=background.color)
    assert sharp.ok and sharp.figures["sharpness_compared"] > 0.5, sharp.figures
    bad = _check(blurred, reference_sharpness=background.color)
    assert not bad.ok and "blurred" in bad.reason, bad.figures


def test_a_background_view_with_less_detail_than_the_others_is_kept_a_blurred_one_is_not(
    tmp_path,
):
    """The background pass compares each frame with the other views' median sharpness.
    Things outside the workcell that add detail to the high views (the "outside changes"
    condition) leave a low view at 0.43 of it: a second read of the same view, as sharp,
    says the camera is still, and the view is kept. A smeared frame there is no sharper
    than its second read allows: re-captured."""
    from collector.runner import collect_sim_session
    from robot_io.sim.conditions import SENSOR_CONDITIONS

    out = collect_sim_session(
        tmp_path / "oc", objects=["cracker_box", "dice"], grid="five", seed=0,
        camera_options=SENSOR_CONDITIONS["outside changes"]["camera"],
    )  # fmt: skip
    lines = journal(out)
    assert not [r for r in lines if r.get("event") == "skip"]
    s = Session.open(out)
    assert [c.view for c in s.captures("background")] == [0, 4, 7, 10, 14]
    kept = [r for r in lines if "sharpness_second_read" in r.get("checks", {})]
    assert kept and all(r["checks"]["sharpness_ratio"] < 0.6 for r in kept)
    assert all(r["checks"]["sharpness_second_read"] >= 0.85 for r in kept)

    out = tmp_path / "blur"
    result = collect(out, "--auto-place", "--inject", "blur@4")  # background view-10
    assert result.exit_code == 0, result.output
    line = next(r for r in journal(out) if r.get("capture") == 4 and "event" not in r)
    assert line["pass"] == "background"
    (again,) = line["recaptured"]
    assert "blurred" in again["reason"] and again["checks"]["sharpness_second_read"] < 0.85
