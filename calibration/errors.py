"""The one error family of calibration."""


class CalibrationError(Exception):
    """A grid, hand-eye or workcell calibration is unusable (unreachable, outside the box...)."""
