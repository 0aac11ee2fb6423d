"""The simulated controller in a child process, steered over its dashboard port.

ur_rtde 1.6.5's Python constructors keep the GIL while they wait for the controller's
handshake, so the real client and the simulator must live in different processes:
`URControllerProcess` starts `python -m robot_io.sim.ur_controller` and talks to it through
`sim ...` dashboard commands; `serve_forever` is what that child (and
`robolabel sim controller`) runs.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from typing import Any

import numpy as np

from robot_io.errors import RobotIOError
from robot_io.poses import from_xyz_rotvec
from robot_io.sim.ur_controller.codec import DASHBOARD_PORT
from robot_io.sim.ur_controller.servers import URControllerSim


def serve_forever(
    host: str = "127.0.0.1", frequency: float = 500.0, time_scale: float = 1.0
) -> None:
    """Run a simulated UR controller until Ctrl-C or SIGTERM (`robolabel sim controller`)."""
    sim = URControllerSim(host=host, frequency=frequency, time_scale=time_scale)
    with contextlib.suppress(ValueError):  # not in the main thread: Ctrl-C only
        signal.signal(signal.SIGTERM, lambda *_: sim.request_stop())
    sim.serve_forever()


class URControllerProcess:
    """The simulator in a child process, steered over its dashboard port.

    ur_rtde's constructors hold the GIL while they wait for the controller, so the client
    cannot share a process with `URControllerSim`. This starts
    `python -m robot_io.sim.ur_controller`, waits until the dashboard answers, and offers
    the fault hooks and the inspection of `URControllerSim` through `sim ...` dashboard
    commands. `stop()` terminates the process (the "controller went away" fault).
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        frequency: float = 500.0,
        time_scale: float = 1.0,
        start_timeout_s: float = 20.0,
    ):
        self.host = host
        self.frequency = frequency
        self.time_scale = time_scale
        self.start_timeout_s = start_timeout_s
        self._proc: subprocess.Popen | None = None
        self._dash: socket.socket | None = None
        self._dash_buf = b""
        self._log: Any = None

    def start(self) -> URControllerProcess:
        if self._proc is not None and self._proc.poll() is None:
            return self
        cmd = [
            sys.executable,
            "-m",
            "robot_io.sim.ur_controller",
            "--host",
            self.host,
            "--frequency",
            str(self.frequency),
            "--time-scale",
            str(self.time_scale),
        ]
        env = dict(os.environ)
        root = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", ".."))
        env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
        self._log = tempfile.TemporaryFile()  # noqa: SIM115 - the child's stderr, kept open
        self._proc = subprocess.Popen(
            cmd, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=self._log
        )
        deadline = time.monotonic() + self.start_timeout_s
        while True:
            if self._proc.poll() is not None:
                self._proc = None
                lines = self.stderr_text().strip().splitlines() or ["(no output)"]
                raise RobotIOError(
                    f"simulated UR controller process exited during start-up: {lines[-1]}"
                )
            try:
                self._connect_dashboard()
                answer = self.command("sim state")
                # the ports may belong to another controller while this child fails to bind
                if answer.startswith("{") and json.loads(answer).get("pid") == self._proc.pid:
                    return self
                self._close_dashboard()
            except (OSError, ValueError):
                self._close_dashboard()
            if time.monotonic() > deadline:
                self.stop()
                raise RobotIOError(
                    f"simulated UR controller did not answer on {self.host}:{DASHBOARD_PORT} "
                    f"within {self.start_timeout_s} s"
                )
            time.sleep(0.05)

    def _connect_dashboard(self) -> None:
        self._close_dashboard()
        s = socket.create_connection((self.host, DASHBOARD_PORT), timeout=2.0)
        self._dash, self._dash_buf = s, b""
        self._readline()  # welcome

    def _close_dashboard(self) -> None:
        if self._dash is not None:
            with contextlib.suppress(OSError):
                self._dash.close()
            self._dash = None

    def _readline(self) -> str:
        assert self._dash is not None
        while b"\n" not in self._dash_buf:
            data = self._dash.recv(65536)
            if not data:
                raise ConnectionError("dashboard closed the connection")
            self._dash_buf += data
        line, self._dash_buf = self._dash_buf.split(b"\n", 1)
        return line.decode()

    def command(self, line: str) -> str:
        """Send one dashboard command line and return the answer line."""
        if self._dash is None:
            self._connect_dashboard()
        assert self._dash is not None
        self._dash.sendall(line.encode() + b"\n")
        return self._readline()

    def protective_stop(self) -> None:
        self.command("sim protective stop")

    def clear_protective_stop(self) -> None:
        self.command("sim clear protective stop")

    def trigger_at(self, fraction: float, action: str) -> None:
        """Arm a protective stop or a shutdown at `fraction` of the next motion's path."""
        answer = self.command(f"sim {action} at {fraction}")
        if not answer.startswith("Armed"):
            raise RobotIOError(f"the simulated controller refused the trigger: {answer}")

    def state(self) -> dict[str, Any]:
        return json.loads(self.command("sim state"))

    def commands(self) -> list[dict[str, Any]]:
        """Every control-script command the simulated controller processed, in order."""
        return json.loads(self.command("sim commands"))

    def clear_commands(self) -> None:
        self.command("sim clear commands")

    def joints(self) -> np.ndarray:
        return np.array(self.state()["q"])

    def tool_pose(self) -> np.ndarray:
        return from_xyz_rotvec(self.state()["tcp_pose"])

    def set_joints(self, q: np.ndarray | list[float]) -> None:
        self.command("sim set joints " + json.dumps([float(x) for x in q]))

    @property
    def is_running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def stop(self, timeout_s: float = 10.0) -> None:
        """Terminate the process (SIGTERM, then SIGKILL) and wait for it."""
        self._close_dashboard()
        if self._proc is None:
            return
        if self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(timeout=timeout_s)
        self._proc = None

    def stderr_text(self) -> str:
        """What the child process wrote to stderr so far (tracebacks, if any)."""
        if self._log is None:
            return ""
        self._log.seek(0)
        return self._log.read().decode(errors="replace")

    def __enter__(self) -> URControllerProcess:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def main(argv: list[str] | None = None) -> None:
    import argparse

    p = argparse.ArgumentParser(description="simulated UR controller (RTDE, dashboard, script)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--frequency", type=float, default=500.0)
    p.add_argument("--time-scale", type=float, default=1.0)
    args = p.parse_args(argv)
    serve_forever(host=args.host, frequency=args.frequency, time_scale=args.time_scale)
