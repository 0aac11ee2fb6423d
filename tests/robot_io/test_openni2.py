"""OpenNI2Camera against the real OpenNI2 runtime (Debian's libopenni2): .oni files written
here by robot_io.backends.oni_writer and played by OpenNI2's own file driver, the Dummy
device, and a recording made by OpenNI2's recorder to compare the record layout with."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from robot_io.backends.oni_writer import (
    OniStreamData,
    read_oni_records,
    write_oni,
    write_rgbd_oni,
)
from robot_io.devices import make_camera
from robot_io.errors import RobotIOError

pytest.importorskip("primesense", reason="the primesense OpenNI2 bindings are not installed")

from robot_io.backends.openni2 import (  # noqa: E402
    OpenNI2Camera,
    device_uris,
    intrinsics_from_fov,
    load_openni2,
)


@pytest.fixture(scope="module")
def openni2():
    try:
        return load_openni2()
    except RobotIOError as e:
        pytest.skip(f"the OpenNI2 runtime cannot be loaded here: {e}")


def _read_until_end(cam: OpenNI2Camera, limit: int = 100) -> list:
    frames = []
    for _ in range(limit):
        try:
            frames.append(cam.read())
        except RobotIOError as e:
            assert "end of recording" in str(e), e
            return frames
    raise AssertionError(f"no end of recording after {limit} frames")


@pytest.fixture
def recording(tmp_path):
    n, h, w = 6, 120, 160
    rng = np.random.default_rng(11)
    depth = rng.integers(300, 9000, (n, h, w), dtype=np.uint16)
    depth[:, :5, :] = 0  # no return
    color = rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8)
    ts = [5_000, 38_400, 71_700, 105_100, 138_400, 171_800]  # us, not quite regular
    hfov, vfov = math.radians(62.0), math.radians(48.5)
    path = write_rgbd_oni(
        tmp_path / "rgbd.oni", depth, color, fps=30, hfov=hfov, vfov=vfov, timestamps_us=ts
    )
    return path, depth, color, ts, (hfov, vfov)


def test_written_oni_plays_back_exactly(openni2, recording):
    path, depth, color, ts, (hfov, vfov) = recording
    cam = make_camera("openni2", {"file": str(path)})
    assert isinstance(cam, OpenNI2Camera)
    with cam:
        intr = cam.intrinsics
        # OpenNI2's player keeps the field of view as float32
        assert intr == intrinsics_from_fov(
            160, 120, float(np.float32(hfov)), float(np.float32(vfov))
        )
        assert intr.fx == pytest.approx(80 / math.tan(hfov / 2), abs=1e-3)
        assert (intr.cx, intr.cy) == (80.0, 60.0)
        assert cam.depth_unit_m == 0.001
        assert cam.info()["registration"] == "recorded"
        frames = _read_until_end(cam)
        with pytest.raises(RobotIOError, match=f"end of recording {path}"):
            cam.read()
    assert len(frames) == len(depth)
    for k, f in enumerate(frames):
        np.testing.assert_array_equal(f.color, color[k])
        np.testing.assert_array_equal(f.depth, depth[k].astype(np.float32) * np.float32(0.001))
        assert f.depth.dtype == np.float32 and np.all(f.depth[:5] == 0)
        assert f.timestamp == ts[k] / 1e6
        assert f.intrinsics == intr


def test_intrinsics_follow_openni2s_own_coordinate_converter(openni2, recording):
    path, depth, *_ = recording
    with make_camera("openni2", {"file": str(path)}) as cam:
        k = cam.intrinsics
        for u, v, z_mm in [(0, 0, 1000.0), (159, 119, 2500.0), (17, 93, 731.0), (80, 60, 1500.0)]:
            x, y, z = openni2.convert_depth_to_world(cam._depth, u, v, z_mm)
            assert x == pytest.approx((u - k.cx) / k.fx * z_mm, abs=1e-2)
            assert -y == pytest.approx((v - k.cy) / k.fy * z_mm, abs=1e-2)  # OpenNI2: y up
            assert z == pytest.approx(z_mm)


def test_100um_depth_and_a_mirrored_recording(openni2, tmp_path):
    h, w = 48, 64
    rng = np.random.default_rng(5)
    depth = rng.integers(0, 60000, (3, h, w), dtype=np.uint16)
    color = rng.integers(0, 256, (3, h, w, 3), dtype=np.uint8)
    path = write_oni(
        tmp_path / "mirrored.oni",
        [
            OniStreamData("depth", depth, pixel_format=101, mirror=True),
            OniStreamData("color", color, mirror=True),
        ],
    )
    with make_camera("openni2", {"file": str(path)}) as cam:
        assert cam.depth_unit_m == 0.0001
        frames = _read_until_end(cam)
    assert len(frames) == 3
    for k, f in enumerate(frames):  # stored mirrored, delivered un-mirrored
        np.testing.assert_array_equal(f.color, color[k][:, ::-1])
        np.testing.assert_array_equal(
            f.depth, depth[k][:, ::-1].astype(np.float32) * np.float32(0.0001)
        )


def test_playback_leaves_the_cpu_idle_after_the_last_frame(openni2, recording):
    """OpenNI2 2.2's player spins a core once it hits the end of a file played without
    repeat; the camera keeps repeat on and stops at the frame count instead."""
    path, depth, *_ = recording
    with make_camera("openni2", {"file": str(path)}) as cam:
        assert len(_read_until_end(cam)) == len(depth)
        t_cpu, t_wall = time.process_time(), time.monotonic()
        time.sleep(0.6)
        busy = (time.process_time() - t_cpu) / (time.monotonic() - t_wall)
    assert busy < 0.3, f"the process used {busy:.0%} of a core while idle after playback"


def test_dummy_device_streams(openni2):
    cam = make_camera(
        "openni2", {"uri": "Dummy", "width": 320, "height": 240, "fx": 290.0, "fy": 291.0}
    )
    with cam:
        assert cam.intrinsics.K.tolist() == [
            [290.0, 0.0, 160.0],
            [0.0, 291.0, 120.0],
            [0.0, 0.0, 1.0],
        ]
        info = cam.info()
        assert info["uri"] == "Dummy" and info["registration"] == "none"
        frames = [cam.read() for _ in range(5)]
    ts = np.array([f.timestamp for f in frames])
    assert np.all(np.diff(ts) > 0), ts
    # the Dummy driver stamps frame k at k / 30 fps in ms steps: whole frame periods apart
    periods = np.diff(ts) / 0.033
    np.testing.assert_allclose(periods, np.round(periods), atol=1e-6)
    # its depth and color streams run a frame apart; read() pairs equal timestamps
    assert all(f.depth_timestamp == f.timestamp for f in frames)
    for f in frames:
        assert f.color.shape == (240, 320, 3) and f.depth.shape == (240, 320)
        assert f.depth.min() >= 0.0 and f.depth.max() <= 65.535
        assert f.depth.max() > 0  # Dummy draws a depth pattern
    assert not cam.is_connected


def test_depth_and_color_are_paired_by_timestamp(openni2, tmp_path):
    """A recording whose color stream lost frame 2 and whose depth stream lost frame 4:
    every pair read has equal stamps, the frames without a partner are dropped."""
    n, h, w = 6, 24, 32
    rng = np.random.default_rng(3)
    depth = rng.integers(300, 3000, (n, h, w), dtype=np.uint16)
    color = rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8)
    ts = [(k + 1) * 33_333 for k in range(n)]
    keep_d = [k for k in range(n) if k != 4]
    keep_c = [k for k in range(n) if k != 2]
    path = write_oni(
        tmp_path / "gaps.oni",
        [
            OniStreamData("depth", depth[keep_d], timestamps_us=[ts[k] for k in keep_d]),
            OniStreamData("color", color[keep_c], timestamps_us=[ts[k] for k in keep_c]),
        ],
    )
    with make_camera("openni2", {"file": str(path)}) as cam:
        frames = _read_until_end(cam)
        dropped = dict(cam.unpaired_dropped)
    paired = [0, 1, 3, 5]  # frames present in both streams
    assert [round(f.timestamp * 1e6) for f in frames] == [ts[k] for k in paired]
    assert all(f.depth_timestamp == f.timestamp for f in frames)
    for f, k in zip(frames, paired, strict=True):
        np.testing.assert_array_equal(f.color, color[k])
        np.testing.assert_array_equal(f.depth, depth[k].astype(np.float32) * np.float32(0.001))
    assert dropped == {"depth": 1, "color": 1}


def test_a_device_without_camera_settings_records_none_and_refuses_some(openni2, recording):
    with make_camera("openni2", {"file": str(recording[0])}) as cam:
        assert not cam.live and cam.read_settings() == {}
        cam.apply_settings({})
        with pytest.raises(RobotIOError, match="has no camera settings to set"):
            cam.apply_settings({"color": {"exposure": 10.0}})


def test_dummy_without_field_of_view_asks_for_intrinsics(openni2):
    cam = make_camera("openni2", {"uri": "Dummy", "width": 320, "height": 240})
    with pytest.raises(RobotIOError, match="no field of view.*fx and fy"):
        cam.connect()
    assert not cam.is_connected


def test_unsupported_mode_lists_what_the_device_offers(openni2):
    cam = make_camera("openni2", {"uri": "Dummy", "fx": 300.0, "fy": 300.0})  # 640x480 by default
    with pytest.raises(RobotIOError, match=r"640x480 @ 30 fps.*320x240@30"):
        cam.connect()
    assert not cam.is_connected


def test_missing_file_and_missing_device_are_clear_errors(openni2, tmp_path):
    cam = make_camera("openni2", {"file": str(tmp_path / "none.oni")})
    with pytest.raises(RobotIOError, match="none.oni"):
        cam.connect()
    if device_uris(openni2):
        pytest.skip("an OpenNI2 device is attached: the no-device message cannot be checked")
    with pytest.raises(RobotIOError, match="no OpenNI2 device found"):
        make_camera("openni2", {}).connect()


def _props_by_node(records) -> dict[str, list[tuple[str, object]]]:
    names = {r.node: r.info["name"] for r in records if r.name == "NODE_ADDED"}
    out: dict[str, list] = {n: [] for n in names.values()}
    for r in records:
        if r.name.endswith("_PROPERTY"):
            out[names[r.node]].append((r.info["name"], r.info["value"]))
    return out


def _check_seek_tables(records) -> None:
    by_pos = {r.pos: r for r in records}
    for added in (r for r in records if r.name == "NODE_ADDED"):
        table = by_pos[added.info["seek_table"]]
        assert table.name == "SEEK_TABLE" and table.node == added.node
        entries = table.info["entries"]
        assert len(entries) == added.info["frames"] + 1 and entries[0] == (0, 0, 0)
        for ts, _, pos in entries[1:]:
            data = by_pos[pos]
            assert (
                data.name == "NEW_DATA" and data.node == added.node and data.info["timestamp"] == ts
            )


def test_layout_matches_openni2s_own_recorder(openni2, tmp_path):
    """Record the Dummy device with OpenNI2's Recorder and compare: same header version,
    same per-stream properties in the same order and with the same values (ours adds the
    field of view, cropping and mirroring the Dummy lacks), seek tables alike."""
    theirs = tmp_path / "recorder.oni"
    dev = openni2.Device(b"Dummy")
    depth_s, color_s = dev.create_depth_stream(), dev.create_color_stream()
    rec = openni2.Recorder(str(theirs).encode())
    rec.attach(depth_s)
    rec.attach(color_s)
    depth_s.start()
    color_s.start()
    rec.start()
    for _ in range(3):
        for s in (depth_s, color_s):
            assert openni2.wait_for_any_stream([s], 2.0) is s
            s.read_frame().close()
    rec.stop()
    # the streams stop before the recorder is destroyed: destroying it while the Dummy's
    # frames still arrive deadlocked oniRecorderDestroy now and then (1 run in ~20 under load)
    depth_s.stop()
    color_s.stop()
    time.sleep(0.2)  # not a wait for a state: the Dummy driver needs it between stop and close
    rec.close()
    depth_s.close()
    color_s.close()
    dev.close()

    ours = write_oni(
        tmp_path / "ours.oni",
        [
            OniStreamData("depth", np.zeros((3, 240, 320), np.uint16), max_depth=65535),
            OniStreamData("color", np.zeros((3, 240, 320, 3), np.uint8)),
        ],
    )
    h_theirs, r_theirs = read_oni_records(theirs)
    h_ours, r_ours = read_oni_records(ours)
    assert h_theirs["version"] == h_ours["version"] == (1, 0, 1, 0)
    assert h_theirs["max_node_id"] == h_ours["max_node_id"] == 2
    extra = {"xnFOV", "Cropping", "xnCropping", "Mirror", "xnMirror"}
    p_theirs, p_ours = _props_by_node(r_theirs), _props_by_node(r_ours)
    assert set(p_theirs) == set(p_ours) == {"Depth", "Image"}
    for node in ("Depth", "Image"):
        assert [p for p in p_ours[node] if p[0] not in extra] == p_theirs[node], node
        assert [p[0] for p in p_ours[node] if p[0] in extra] == [
            "xnFOV",
            "Cropping",
            "xnCropping",
            "Mirror",
            "xnMirror",
        ]

    # Same records besides properties and frames (the recorder keeps recording the Dummy's
    # 30 fps streams while we read, so its frame count varies), in the same sections.
    def kinds(records):
        return [
            r.name for r in records if not r.name.endswith("_PROPERTY") and r.name != "NEW_DATA"
        ]

    assert sorted(kinds(r_theirs)) == sorted(kinds(r_ours))
    for records in (r_theirs, r_ours):
        names = [r.name for r in records]
        first, last = names.index("NEW_DATA"), len(names) - 1 - names[::-1].index("NEW_DATA")
        assert sorted(set(names[:first])) == sorted(
            {
                "NODE_ADDED",
                "INT_PROPERTY",
                "GENERAL_PROPERTY",
                "NODE_STATE_READY",
                "NODE_DATA_BEGIN",
            }
        )
        assert set(names[first : last + 1]) == {"NEW_DATA"}
        assert sorted(names[last + 1 :]) == [
            "END",
            "NODE_REMOVED",
            "NODE_REMOVED",
            "SEEK_TABLE",
            "SEEK_TABLE",
        ]
        assert names[-1] == "END"
        assert {r.node for r in records if r.name == "NEW_DATA"} == {1, 2}
    _check_seek_tables(r_theirs)
    _check_seek_tables(r_ours)
    codecs = {r.info["name"]: r.info["codec"] for r in r_theirs if r.name == "NODE_ADDED"}
    assert codecs == {
        "Depth": b"16zT",
        "Image": b"NONE",
    }  # the recorder compresses depth; we do not
