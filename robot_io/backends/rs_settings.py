"""A RealSense camera's image settings: read them for session.json, set them again on resume.

    settings = read_settings(color_sensor, depth_sensor)
    # {"color": {"enable_auto_exposure": 0.0, "exposure": 156.0, "gain": 64.0, ...},
    #  "depth": {"visual_preset": 1.0, "laser_power": 150.0, "emitter_enabled": 1.0}}
    apply_settings(color_sensor, depth_sensor, settings)  # RobotIOError naming what failed

Values are `rs.option` values as floats, under the option's name. Only options the sensor
supports are read. apply_settings sets them in an order where one does not undo another
(auto exposure / white balance off before the values they would change; the depth preset
before the laser power it includes), reads each back, and raises RobotIOError listing every
option the device lacks, cannot write (a recording's options are read-only), refuses, or
holds at another value than recorded (beyond half its step).
"""

from __future__ import annotations

from typing import Any

from robot_io.errors import RobotIOError

# (sensor, option name) in the order they are set.
COLOR_OPTIONS = (
    "enable_auto_exposure",
    "enable_auto_white_balance",
    "exposure",
    "gain",
    "white_balance",
)
DEPTH_OPTIONS = ("visual_preset", "emitter_enabled", "laser_power")


def _rs() -> Any:
    import pyrealsense2 as rs

    return rs


def read_settings(color_sensor: Any, depth_sensor: Any) -> dict[str, dict[str, float]]:
    """{"color": {...}, "depth": {...}}: every supported option's current value."""
    rs = _rs()
    out: dict[str, dict[str, float]] = {}
    for part, sensor, names in (
        ("color", color_sensor, COLOR_OPTIONS),
        ("depth", depth_sensor, DEPTH_OPTIONS),
    ):
        if sensor is None:
            continue
        values = {}
        for name in names:
            option = getattr(rs.option, name)
            if sensor.supports(option):
                values[name] = float(sensor.get_option(option))
        if values:
            out[part] = values
    return out


def apply_settings(color_sensor: Any, depth_sensor: Any, settings: dict[str, Any]) -> None:
    """Set recorded `settings` (read_settings' shape) again; RobotIOError naming each
    option that could not be set or did not hold."""
    rs = _rs()
    problems: list[str] = []
    unknown = sorted(set(settings) - {"color", "depth"})
    if unknown:
        problems.append(f"unknown settings group(s) {unknown}")
    for part, sensor, names in (
        ("color", color_sensor, COLOR_OPTIONS),
        ("depth", depth_sensor, DEPTH_OPTIONS),
    ):
        wanted = dict(settings.get(part) or {})
        extra = sorted(set(wanted) - set(names))
        problems += [f"{part} {name}: not a setting robolabel records" for name in extra]
        if wanted and sensor is None:
            problems.append(f"{part}: the device has no {part} sensor")
            continue
        for name in names:
            if name not in wanted:
                continue
            value = float(wanted[name])
            option = getattr(rs.option, name)
            what = f"{part} {name}={value:g}"
            if not sensor.supports(option):
                problems.append(f"{what}: this device has no such option")
                continue
            if sensor.is_option_read_only(option):
                problems.append(f"{what}: the option is read-only here (a recording?)")
                continue
            r = sensor.get_option_range(option)
            if not r.min <= value <= r.max:
                problems.append(f"{what}: outside the device's range {r.min:g}..{r.max:g}")
                continue
            try:
                sensor.set_option(option, value)
            except RuntimeError as e:
                problems.append(f"{what}: the device refused it ({e})")
                continue
            got = float(sensor.get_option(option))
            if abs(got - value) > max(float(r.step), 1e-9) / 2:
                problems.append(f"{what}: the device holds {got:g} instead")
    if problems:
        raise RobotIOError("cannot set the recorded camera settings: " + "; ".join(problems))
