"""Geometry from robot pose to camera pose: intrinsics, hand-eye, workcells, viewpoint grids."""

from calibration.errors import CalibrationError

__all__ = ["CalibrationError"]
