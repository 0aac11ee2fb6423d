"""The one error family of robot_io; subclasses name what a caller can act on."""


class RobotIOError(Exception):
    """Anything that went wrong talking to an arm or a camera."""


class UnreachableTargetError(RobotIOError):
    """A target pose has no inverse-kinematics solution inside the joint limits."""


class OutsideWorkspaceError(RobotIOError):
    """A target pose lies outside the configured workspace box; nothing was sent."""


class ConnectionLostError(RobotIOError):
    """The device stopped answering; the collector may pause and resume."""


class FrameTimeoutError(ConnectionLostError):
    """A camera delivered no frame in time; a retry, else a reconnect, may bring it back."""


class ProtectiveStopError(RobotIOError):
    """The arm stopped itself (protective or emergency stop); resume once cleared."""


class UnknownBackendError(RobotIOError):
    """A config names a backend type that is not registered."""
