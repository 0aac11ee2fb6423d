"""RealSenseCamera against real librealsense playback: recordings written here through
`rs.software_device` + `rs.recorder`, and a real D435 recording (tests/data/realsense)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from robot_io.devices import make_camera
from robot_io.errors import RobotIOError
from robot_io.types import Intrinsics

rs = pytest.importorskip("pyrealsense2", reason="pyrealsense2 (the RealSense SDK) is not installed")

from robot_io.backends.realsense import RealSenseCamera, lock_color_settings  # noqa: E402
from robot_io.backends.rs_recording import frame_timestamps_ms, write_rs_recording  # noqa: E402

D435_BAG = Path(__file__).parents[1] / "data" / "realsense" / "single_depth_color_640x480.bag"
FPS = 30


def _read_all(cam: RealSenseCamera, limit: int = 50) -> list:
    frames = []
    for _ in range(limit):
        try:
            frames.append(cam.read())
        except RobotIOError as e:
            assert "end of recording" in str(e)
            return frames
    raise AssertionError(f"no end of recording after {limit} frames")


@pytest.fixture(scope="module")
def registered_recording(tmp_path_factory):
    """5 frames 80x60, depth already in color geometry, depth scale 0.5 mm, holes included."""
    n, h, w = 5, 60, 80
    rng = np.random.default_rng(7)
    depth = rng.integers(200, 6000, (n, h, w), dtype=np.uint16)
    depth[:, 10:20, 30:45] = 0  # no return
    color = rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8)
    K = Intrinsics(w, h, 70.5, 71.25, 39.75, 29.5)  # float32-exact values
    path = tmp_path_factory.mktemp("rs") / "registered.db3"
    write_rs_recording(path, depth, color, K, K, depth_scale=0.0005, fps=FPS, serial="5551234")
    return path, depth, color, K


def test_generated_recording_plays_back_exactly(registered_recording):
    path, depth, color, K = registered_recording
    cam = make_camera("realsense", {"file": str(path)})
    assert isinstance(cam, RealSenseCamera)
    with cam:
        assert cam.intrinsics == K
        assert cam.depth_scale == pytest.approx(0.0005, rel=1e-6)
        assert cam.info()["serial"] == "5551234"
        assert cam.info()["model"] == "Synthetic RealSense"
        assert cam.settings["locked"] is False  # a recording's options are read-only
        frames = _read_all(cam)
        with pytest.raises(RobotIOError, match=f"end of recording {path}"):
            cam.read()  # still the end, not a hang
    assert len(frames) == len(depth)
    scale = np.float32(cam._depth_scale)
    for k, f in enumerate(frames):
        assert f.color.dtype == np.uint8 and f.color.shape == (60, 80, 3)
        np.testing.assert_array_equal(f.color, color[k])
        np.testing.assert_array_equal(f.depth, depth[k].astype(np.float32) * scale)
        assert np.all(f.depth[10:20, 30:45] == 0)
        assert f.timestamp == pytest.approx(frame_timestamps_ms(5, FPS)[k] / 1000.0, abs=1e-9)
        assert f.depth_timestamp == f.timestamp  # the syncer paired equal stamps
        assert f.device == {"model": "Synthetic RealSense", "serial": "5551234"}
        assert f.intrinsics == K


@pytest.mark.parametrize("offset_ms, partner", [(20.0, lambda k, n: max(k - 1, 0)),
                                               (-20.0, lambda k, n: min(k + 1, n - 1))])  # fmt: skip
def test_each_color_frame_takes_the_depth_frame_nearest_in_time(tmp_path, offset_ms, partner):
    """Depth stamped 20 ms after (before) color at 30 fps: the depth frame 13.3 ms before
    (after) each color frame is nearer than its own; the first (last) color frame has only
    its own on that side. Every color frame comes out once, in order."""
    n, h, w = 6, 12, 16
    K = Intrinsics(w, h, 20.0, 20.0, 7.5, 5.5)
    depth = np.stack([np.full((h, w), 1000 + 100 * k, np.uint16) for k in range(n)])
    color = np.stack([np.full((h, w, 3), 10 * k, np.uint8) for k in range(n)])
    path = write_rs_recording(tmp_path / "offset.db3", depth, color, K, K, fps=FPS,
                              depth_offset_ms=offset_ms)  # fmt: skip
    with make_camera("realsense", {"file": str(path)}) as cam:
        frames = _read_all(cam)
    assert len(frames) == n
    stamps = frame_timestamps_ms(n, FPS)
    for k, f in enumerate(frames):
        j = partner(k, n)
        assert int(f.color[0, 0, 0]) == 10 * k
        assert f.depth[0, 0] == pytest.approx((1000 + 100 * j) * 0.001, abs=1e-6)
        assert f.depth_timestamp == pytest.approx((stamps[j] + offset_ms) / 1000.0, abs=1e-9)


def test_depth_is_aligned_to_color_with_both_intrinsics_and_the_baseline(tmp_path):
    """A depth camera with twice the field of view, 5 cm to the left of the color camera,
    sees a far plane (1.0 m) left of depth column 40 and a near one (0.8 m) right of it.
    In color pixels the edge moves to column ~51 (computed below), not 40."""
    h, w = 60, 64
    Kd = Intrinsics(w, h, 30.0, 30.0, 31.5, 29.5)
    Kc = Intrinsics(w, h, 60.0, 60.0, 31.5, 29.5)
    scale = 0.0005
    z16 = np.full((h, w), int(1.0 / scale), np.uint16)
    z16[:, 40:] = int(0.8 / scale)
    color = np.zeros((h, w, 3), np.uint8)
    color[:, :, 1] = np.arange(w, dtype=np.uint8)[None, :]
    T_color_depth = np.eye(4)
    T_color_depth[0, 3] = 0.05  # p_color = p_depth + (5 cm, 0, 0)
    path = write_rs_recording(
        tmp_path / "baseline.db3",
        np.stack([z16] * 3),
        np.stack([color] * 3),
        Kd,
        Kc,
        depth_scale=scale,
        fps=FPS,
        T_color_depth=T_color_depth,
    )

    def u_color(u_depth_edge: float, z: float) -> float:
        x = (u_depth_edge - Kd.cx) / Kd.fx * z + 0.05
        return Kc.fx * x / z + Kc.cx

    far_right_edge = u_color(39.5, 1.0)  # right edge of the far plane's last column
    near_left_edge = u_color(39.5, 0.8)
    assert 50.0 < far_right_edge < near_left_edge < 52.0

    with make_camera("realsense", {"file": str(path)}) as cam:
        assert cam.intrinsics == Kc  # the color camera's, not the depth camera's
        frames = _read_all(cam)
    assert len(frames) == 3
    for f in frames:
        np.testing.assert_array_equal(f.color, color)  # color is never resampled
        rows = slice(8, h - 8)  # clear of the top/bottom borders
        far = f.depth[rows, 1 : int(far_right_edge) - 1]
        near = f.depth[rows, int(near_left_edge) + 2 : w - 1]
        assert far.size and near.size
        np.testing.assert_allclose(far, 1.0, atol=1e-6)
        np.testing.assert_allclose(near, 0.8, atol=1e-6)
        # Unaligned depth would put the edge at column 40: columns 41..49 must read far.
        assert np.all(np.isclose(f.depth[rows, 41:50], 1.0, atol=1e-6))


# Intrinsics of the D435 sample's color stream as pyrealsense2 2.59 reads them from the
# file (rs-enumerate-devices style: "640x480 p[319.939 239.183] f[613.204 613.419]
# Brown Conrady [0 0 0 0 0]"), read once and hard-coded here; depth scale 0.001 m.
D435_COLOR = Intrinsics(
    640, 480, 613.2036743164062, 613.4193115234375, 319.9388427734375, 239.18299865722656
)


def test_real_d435_recording_plays_back_with_its_intrinsics():
    assert D435_BAG.is_file(), f"missing test data {D435_BAG}"
    with make_camera("realsense", {"file": str(D435_BAG)}) as cam:
        k = cam.intrinsics
        for name in ("fx", "fy", "cx", "cy"):
            assert getattr(k, name) == pytest.approx(getattr(D435_COLOR, name), abs=1e-6), name
        assert (k.width, k.height) == (640, 480)
        assert cam.depth_scale == pytest.approx(0.001, rel=1e-6)
        assert cam.info()["model"] == "Intel RealSense D435"
        assert cam.info()["serial"] == "728612070259"
        assert cam._reader.aligned  # depth (fx 390.4) and color (fx 613.2) differ: rs.align runs
        frames = _read_all(cam)
    assert len(frames) == 1
    f = frames[0]
    assert f.timestamp == pytest.approx(360.713523, abs=1e-6)  # the color frame's, in seconds
    # the recording holds one color frame and two depth frames (360.815 s and 360.982 s, in
    # file order before and after it); the nearer one is 102 ms from the color frame: the
    # pair is not one moment, and the collector's pairing check says so
    assert f.depth_timestamp == pytest.approx(360.815089, abs=1e-6)
    from collector.checks import CheckConfig, check_frame

    r = check_frame(f, CheckConfig(), captured_at=None, not_before=0.0, previous_timestamp=None,
                    reference_sharpness=None, tool_speed=None)  # fmt: skip
    assert r.failures == ["color and depth 101.6 ms apart > 20 ms (not one moment)"]
    valid = f.depth > 0
    assert 0.9 < valid.mean() < 1.0  # aligned depth covers the color image, with a few holes
    assert 1.3 < float(np.median(f.depth[valid])) < 1.8  # a scene ~1.5 m away
    assert float(f.depth.max()) < 10.0
    assert 60 < float(f.color.mean()) < 200 and f.color.std() > 10  # a real image, not blank


def test_missing_recording_is_a_clear_error(tmp_path):
    cam = make_camera("realsense", {"file": str(tmp_path / "nope.db3")})
    with pytest.raises(RobotIOError, match="nope.db3"):
        cam.connect()
    assert not cam.is_connected


def test_recorder_refuses_bag_names(tmp_path):
    K = Intrinsics(8, 6, 5.0, 5.0, 4.0, 3.0)
    with pytest.raises(RobotIOError, match=r"\.db3"):
        write_rs_recording(
            tmp_path / "x.bag",
            np.zeros((1, 6, 8), np.uint16),
            np.zeros((1, 6, 8, 3), np.uint8),
            K,
            K,
        )


def _software_color_sensor(exposure_meta: int | None, wb_meta: int | None):
    """A librealsense software color sensor with auto exposure / white balance on, and one
    frame it produced (carrying the given metadata)."""
    dev = rs.software_device()
    sensor = dev.add_sensor("RGB Camera")
    v = rs.video_stream()
    v.type, v.index, v.uid, v.width, v.height, v.fps, v.bpp, v.fmt = (
        rs.stream.color,
        0,
        1,
        8,
        6,
        30,
        3,
        rs.format.rgb8,
    )
    k = rs.intrinsics()
    k.width, k.height, k.fx, k.fy, k.ppx, k.ppy = 8, 6, 5.0, 5.0, 4.0, 3.0
    v.intrinsics = k
    profile = sensor.add_video_stream(v)
    # rs.option_range(min, max, default, step) in pyrealsense2 2.59's positional order
    # (it prints as "min-max/default [step]"); ranges of a D435 RGB camera.
    sensor.add_option(rs.option.enable_auto_exposure, rs.option_range(0, 1, 1, 1), True)
    sensor.add_option(rs.option.exposure, rs.option_range(1, 10000, 156, 1), True)
    sensor.add_option(rs.option.enable_auto_white_balance, rs.option_range(0, 1, 1, 1), True)
    sensor.add_option(rs.option.white_balance, rs.option_range(2800, 6500, 4600, 10), True)
    sensor.set_option(rs.option.enable_auto_exposure, 1)
    sensor.set_option(rs.option.enable_auto_white_balance, 1)
    if exposure_meta is not None:
        sensor.set_metadata(rs.frame_metadata_value.actual_exposure, exposure_meta)
    if wb_meta is not None:
        sensor.set_metadata(rs.frame_metadata_value.white_balance, wb_meta)
    queue = rs.frame_queue(4, keep_frames=True)
    sensor.open(profile)
    sensor.start(queue)
    pixels = np.zeros((6, 8, 3), np.uint8)
    f = rs.software_video_frame()
    f.pixels, f.stride, f.bpp, f.timestamp, f.frame_number = pixels, 24, 3, 33.3, 1
    f.domain = rs.timestamp_domain.hardware_clock
    f.profile = profile.as_video_stream_profile()
    sensor.on_video_frame(f)
    frame = queue.wait_for_frame(2000)
    return dev, sensor, frame, pixels


@pytest.mark.parametrize(
    "meta, wanted, expect",
    [
        ((333, 5100), (0.0, 0.0), (333.0, 5100.0)),  # hold what auto-exposure converged to
        ((333, 5100), (200.0, 3900.0), (200.0, 3900.0)),  # the config's values win
        ((None, None), (0.0, 0.0), (156.0, 4600.0)),  # no metadata: the sensor's current values
    ],
)
def test_lock_color_settings_switches_auto_off_and_holds_values(meta, wanted, expect):
    dev, sensor, frame, _pixels = _software_color_sensor(*meta)
    try:
        settings = lock_color_settings(sensor, frame, *wanted)
        assert sensor.get_option(rs.option.enable_auto_exposure) == 0
        assert sensor.get_option(rs.option.enable_auto_white_balance) == 0
        assert sensor.get_option(rs.option.exposure) == expect[0]
        assert sensor.get_option(rs.option.white_balance) == expect[1]
        assert settings == {"locked": True, "exposure": expect[0], "white_balance": expect[1]}
    finally:
        sensor.stop()
        sensor.close()


def test_live_camera_absent_is_a_clear_error():
    cam = make_camera("realsense", {"serial": "000000000000"})
    with pytest.raises(RobotIOError, match="000000000000"):
        cam.connect()
    assert not cam.is_connected


def _software_sensors(writable: bool = True, gain: bool = True):
    """A software device with a color sensor (exposure, gain, white balance and their auto
    switches) and a depth sensor (preset, emitter, laser power), ranges of a D435."""
    dev = rs.software_device()
    color, depth = dev.add_sensor("RGB Camera"), dev.add_sensor("Stereo Module")
    opts = [
        (color, rs.option.enable_auto_exposure, (0, 1, 1, 1)),
        (color, rs.option.enable_auto_white_balance, (0, 1, 1, 1)),
        (color, rs.option.exposure, (1, 10000, 156, 1)),
        (color, rs.option.white_balance, (2800, 6500, 4600, 10)),
        (depth, rs.option.visual_preset, (0, 5, 0, 1)),
        (depth, rs.option.emitter_enabled, (0, 1, 1, 1)),
        (depth, rs.option.laser_power, (0, 360, 150, 30)),
    ]
    if gain:
        opts.append((color, rs.option.gain, (0, 128, 64, 1)))
    for sensor, option, r in opts:
        sensor.add_option(option, rs.option_range(*r), writable)
    return dev, color, depth


def test_settings_read_from_one_camera_are_set_on_another():
    from robot_io.backends.rs_settings import apply_settings, read_settings

    _, c1, d1 = _software_sensors()
    c1.set_option(rs.option.enable_auto_exposure, 0)
    c1.set_option(rs.option.exposure, 333)
    c1.set_option(rs.option.gain, 16)
    d1.set_option(rs.option.laser_power, 240)
    recorded = read_settings(c1, d1)
    assert recorded["color"] == {
        "enable_auto_exposure": 0.0, "enable_auto_white_balance": 1.0, "exposure": 333.0,
        "gain": 16.0, "white_balance": 4600.0,
    }  # fmt: skip
    assert recorded["depth"] == {"visual_preset": 0.0, "emitter_enabled": 1.0, "laser_power": 240.0}
    _, c2, d2 = _software_sensors()
    apply_settings(c2, d2, recorded)
    assert read_settings(c2, d2) == recorded


def test_settings_a_camera_cannot_take_are_named():
    from robot_io.backends.rs_settings import apply_settings

    recorded = {"color": {"exposure": 333.0, "gain": 16.0}, "depth": {"laser_power": 400.0}}
    _, c, d = _software_sensors(gain=False)
    with pytest.raises(RobotIOError) as e:
        apply_settings(c, d, recorded)
    msg = str(e.value)
    assert "color gain=16: this device has no such option" in msg
    assert "depth laser_power=400: outside the device's range 0..360" in msg
    assert c.get_option(rs.option.exposure) == 333.0  # what could be set was set
    _, c, d = _software_sensors(writable=False)
    with pytest.raises(RobotIOError, match="color exposure=333: the option is read-only"):
        apply_settings(c, d, recorded)


def test_a_recording_records_no_settings_and_refuses_live_ones():
    with make_camera("realsense", {"file": str(D435_BAG)}) as cam:
        assert not cam.live and cam.read_settings() == {}
        cam.apply_settings({})  # nothing recorded: nothing to set
        with pytest.raises(RobotIOError, match="a recording's options cannot be set"):
            cam.apply_settings({"color": {"exposure": 156.0}})


def test_color_distortion_is_kept(tmp_path):
    """The color stream's Brown-Conrady coefficients reach Intrinsics.dist (float32-exact)."""
    from robot_io.backends.realsense import stream_distortion

    n, h, w = 2, 60, 80
    dist = (0.125, -0.25, 0.001953125, -0.0009765625, 0.0625)
    K = Intrinsics(w, h, 70.5, 71.25, 39.75, 29.5, dist)
    rng = np.random.default_rng(3)
    depth = rng.integers(200, 6000, (n, h, w), dtype=np.uint16)
    color = rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8)
    path = write_rs_recording(tmp_path / "distorted.db3", depth, color, K, K)
    with make_camera("realsense", {"file": str(path)}) as cam:
        assert cam.intrinsics.dist == dist
        assert cam.read().intrinsics.dist == dist
    fisheye = rs.intrinsics()
    fisheye.model = rs.distortion.kannala_brandt4
    with pytest.raises(RobotIOError, match="kannala_brandt4 distortion; robolabel models Brown"):
        stream_distortion(rs, fisheye, "camera 123")
    inverse = rs.intrinsics()
    inverse.model, inverse.coeffs = rs.distortion.inverse_brown_conrady, list(dist)
    assert stream_distortion(rs, inverse, "camera 123") == dist


def test_real_d435_recording_reports_no_distortion():
    with make_camera("realsense", {"file": str(D435_BAG)}) as cam:
        assert cam.intrinsics.dist == (0.0, 0.0, 0.0, 0.0, 0.0)  # what this D435 reports
