"""A protocol-level UR controller simulator that the real `ur_rtde` client can drive.

It listens where a UR e-Series controller does, on 127.0.0.1 by default (RTDE 30004,
dashboard 29999, script 30003). Behind the ports is a simulated UR5e
(`robot_io.sim.kinematics.UR5eKinematics` unless another kinematics object with
`fk(q) -> (4, 4)` and `ik_nearest(T, q_ref) -> (6,)` is given) running an emulation of
ur_rtde's control script. One job per module:

    codec.py     the RTDE wire format: message framing, field types, recipes
    motion.py    motions in time: joint samples along a path, run under the trapezoid
                 (`robot_io.motion_profile`)
    script.py    the robot and ur_rtde's control script on it (registers, commands, faults)
    servers.py   URControllerSim: the RTDE, dashboard and script servers in this process
    process.py   URControllerProcess: the same in a child process; serve_forever, main

Observed limits of ur_rtde 1.6.5 that shape this package: the client always uses ports
30004/29999/30003 (other ports only serve raw-protocol tests), and its Python
constructors keep the GIL while they wait for the handshake, so the real client and this
simulator must live in different processes: use `URControllerProcess` (or
`robolabel sim controller`) for that; `URControllerSim` is the in-process server itself.
"""

from robot_io.sim.ur_controller.codec import DASHBOARD_PORT, RTDE_PORT, SCRIPT_PORT
from robot_io.sim.ur_controller.process import URControllerProcess, main, serve_forever
from robot_io.sim.ur_controller.script import CONTROLLER_VERSION, ControlScript
from robot_io.sim.ur_controller.servers import URControllerSim

__all__ = [
    "CONTROLLER_VERSION",
    "DASHBOARD_PORT",
    "RTDE_PORT",
    "SCRIPT_PORT",
    "ControlScript",
    "URControllerProcess",
    "URControllerSim",
    "main",
    "serve_forever",
]
