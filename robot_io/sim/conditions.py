"""Named real-sensor conditions: the simulator options that make a frame as hard as a real one.

Each entry is {"camera": SimCamera options, "arm": SimArm options} at the magnitude the
option's own module documents and argues for; `bench accuracy` (benchmarks/accuracy.py)
labels a session per condition and `bench sim` times each.
"""

from __future__ import annotations

from typing import Any

# The color lens distortion (k1 k2 p1 p2 k3) that librealsense reports for a D455's color
# stream (librealsense issue 9551); D415/D435/SR300 color streams report zeros, although
# their images are not rectified either (issue 7550: OpenCV calibrates nonzero ones). At
# 640x480, f = 615 px it moves pixels by up to 6 px at the corners, 4 px at the side edges.
LENS_DIST = (
    -0.0565362684428692,
    0.068201869726181,
    0.000365975196473,
    0.000692575704306,
    -0.0218431670218706,
)

SENSOR_CONDITIONS: dict[str, dict[str, dict[str, Any]]] = {
    # robot_io.sim.projector: 40 mm baseline along +x (D400 layout)
    "projector shadows": {"camera": {"projector_offset_m": 0.04}},
    # robot_io.sim.sensor: 0.8 mm correlated + 0.6 mm planar bias at 0.5 m (x z^2)
    "stereo noise and bias": {
        "camera": {"depth_correlated_sigma_m": 0.0008, "depth_bias_m": 0.0006}
    },
    # robot_io.sim.exposure: exposure 0.8-1.25x and white balance +-6 % per pass
    "exposure drift": {"camera": {"exposure_drift": 1.0}},
    # robot_io.sim.shadows: a person's or the arm's soft shadow per round
    "local shadow": {"camera": {"local_shadow": 1.0}},
    # robot_io.sim.outside: things beside the workcell appear, move, disappear
    "outside changes": {"camera": {"outside_changes": True}},
    # robot_io.sim.world: the whole workcell slid by 1-3 cm and turned by 1-3 deg per round
    "workcell displaced": {
        "camera": {"background_shift_m": (0.01, 0.03), "background_shift_deg": (1.0, 3.0)}
    },
    # robot_io.types.Intrinsics: the D455 color lens above, recorded in session.json
    "lens distortion": {"camera": {"dist": LENS_DIST}},
    # robot_io.sim.arm / robot_io.sim.motion: 1 mm residual oscillation at 8 Hz, 20 ms exposure
    "arm settling": {"arm": {"settle_m": 0.001}},
    # robot_io.sim.projector.second_imager_band: a D435's 50 mm baseline, so no depth in the
    # left f * b / z px of every frame (61 px at 0.5 m), the background pass's too
    "stereo band": {"camera": {"stereo_band_m": 0.05}},
    # robot_io.sim.camera.range_drift: the object rounds' depth 0.5-1.5 % farther or nearer
    # than the background pass's (6 mm at 0.6 m for 1 %: a sensor warming up)
    "range drift": {"camera": {"range_drift": (0.005, 0.015)}},
}
