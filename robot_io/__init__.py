"""The hardware boundary: data types, Arm and Camera interfaces, backends and the simulator.

Imports no other robolabel package. Vendor SDKs are imported lazily inside their backend.
"""

from robot_io.errors import RobotIOError
from robot_io.types import Intrinsics, RGBDFrame, WorkcellSpec

__all__ = ["Intrinsics", "RGBDFrame", "RobotIOError", "WorkcellSpec"]
