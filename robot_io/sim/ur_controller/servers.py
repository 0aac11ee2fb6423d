"""The simulated controller's three TCP servers, in this process, around a `ControlScript`.

- 30004 RTDE: protocol version 2 handshake (V, v, O, I, S, P) and `U` data packages
  streamed at the rate the client asks for (capped at `frequency`), from a thread per
  connection that never waits on the arm;
- 29999 dashboard: a welcome line, then one answer line per command line
  (`PolyscopeVersion`, `get serial number`, `robotmode`, `safetystatus`,
  `unlock protective stop`, `stop`, `play`, ...), plus `sim ...` commands that only this
  simulator knows (fault injection and inspection for tests in another process);
- 30003 script: whatever is uploaded is read and discarded; a complete script counts as
  ur_rtde's control script being started.
"""

from __future__ import annotations

import contextlib
import json
import select
import socket
import struct
import threading
from typing import Any

import numpy as np

from robot_io.errors import RobotIOError
from robot_io.sim.ur_controller import codec
from robot_io.sim.ur_controller.codec import (
    DASHBOARD_PORT,
    RTDE_PORT,
    SCRIPT_PORT,
    OutputRecipe,
    RTDESession,
    pack_message,
)
from robot_io.sim.ur_controller.script import (
    CONTROLLER_VERSION,
    ROBOT_MODE_IDLE,
    ROBOT_MODE_NAMES,
    ROBOT_MODE_RUNNING,
    RUNTIME_PLAYING,
    SERIAL_NUMBER,
    ControlScript,
)


class URControllerSim:
    """The simulated controller in this process: three servers and a control-script loop.

    sim = URControllerSim(); sim.start() ... sim.stop() (or `with URControllerSim() as sim:`).
    Ports other than 30004/29999/30003 are accepted for raw-protocol tests only: ur_rtde
    1.6.5 cannot be told to use them. `time_scale` multiplies every motion's duration
    (1.0 real time, 0.0 instantaneous). Fault hooks: `protective_stop()`,
    `clear_protective_stop()`, `trigger_at(fraction, action)`, and `stop()` mid-session
    (every socket closes at once).
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        frequency: float = 500.0,
        kinematics: Any = None,
        *,
        rtde_port: int = RTDE_PORT,
        dashboard_port: int = DASHBOARD_PORT,
        script_port: int = SCRIPT_PORT,
        time_scale: float = 1.0,
        q_home: np.ndarray | list[float] | None = None,
        version: tuple[int, int, int, int] = CONTROLLER_VERSION,
    ):
        if frequency <= 0:
            raise RobotIOError(f"expected a positive RTDE frequency in Hz, got {frequency}")
        self.host = host
        self.frequency = float(frequency)
        self.robot = ControlScript(self.frequency, kinematics, time_scale, q_home)
        self.robot.on_shutdown = self.stop
        self.ports = {"rtde": rtde_port, "dashboard": dashboard_port, "script": script_port}
        self.version = tuple(int(x) for x in version)
        self._lock = threading.Lock()  # guards threads and connections
        self._stopping = threading.Event()
        self._threads: list[threading.Thread] = []
        self._listeners: list[socket.socket] = []
        self._conns: set[socket.socket] = set()
        self._running = False
        self.unknown_outputs: set[str] = set()

    # The robot's inspection and fault hooks, for tests in this process.
    @property
    def commands(self) -> list[dict[str, Any]]:
        return self.robot.commands

    @property
    def errors(self) -> list[str]:
        return self.robot.errors

    @property
    def kinematics(self) -> Any:
        return self.robot.kinematics

    def joints(self) -> np.ndarray:
        return self.robot.joints()

    def tool_pose(self) -> np.ndarray:
        return self.robot.tool_pose()

    def set_joints(self, q: np.ndarray | list[float]) -> None:
        self.robot.set_joints(q)

    def protective_stop(self) -> None:
        self.robot.protective_stop()

    def clear_protective_stop(self) -> None:
        self.robot.clear_protective_stop()

    def trigger_at(self, fraction: float, action: str) -> None:
        self.robot.trigger_at(fraction, action)

    @property
    def is_protective_stopped(self) -> bool:
        return self.robot.is_protective_stopped

    @property
    def runtime_state(self) -> int:
        return self.robot.runtime_state

    def state(self) -> dict[str, Any]:
        return self.robot.state()

    # ----------------------------------------------------------------- lifecycle

    def start(self) -> URControllerSim:
        """Bind the three ports and start the threads; RobotIOError if a port is taken."""
        if self._running:
            return self
        self._stopping.clear()
        try:
            for name, handler in (
                ("dashboard", self._serve_dashboard),
                ("script", self._serve_script),
                ("rtde", self._serve_rtde),
            ):
                srv = self._listen(name)
                self._spawn(f"ur-sim-{name}-accept", self._accept_loop, srv, handler)
        except BaseException:
            self.stop()
            raise
        self._running = True
        self._spawn("ur-sim-controller", self._controller_loop)
        return self

    def _listen(self, name: str) -> socket.socket:
        port = self.ports[name]
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            srv.bind((self.host, port))
        except OSError as e:
            srv.close()
            raise RobotIOError(
                f"simulated UR controller cannot listen on {self.host}:{port} ({name}): {e}; "
                "is another controller (simulated or real) already running there?"
            ) from e
        srv.listen(8)
        srv.settimeout(0.1)
        self.ports[name] = srv.getsockname()[1]  # port 0 = any free port (raw-protocol tests)
        self._listeners.append(srv)
        return srv

    def _spawn(self, name: str, target, *args) -> None:
        th = threading.Thread(target=target, args=args, name=name, daemon=True)
        th.start()
        with self._lock:
            self._threads = [t for t in self._threads if t.is_alive()] + [th]

    def stop(self) -> None:
        """Close every listening and connected socket and join the threads."""
        self._stopping.set()
        for s in self._listeners:
            with contextlib.suppress(OSError):
                s.close()
        with self._lock:
            conns = list(self._conns)
        for c in conns:
            with contextlib.suppress(OSError):
                c.shutdown(socket.SHUT_RDWR)
            with contextlib.suppress(OSError):
                c.close()
        current = threading.current_thread()
        with self._lock:
            threads = list(self._threads)
        for th in threads:
            if th is not current:
                th.join(timeout=5.0)
        self._threads = [th for th in self._threads if th.is_alive()]
        self._listeners.clear()
        self._running = False

    @property
    def is_running(self) -> bool:
        return self._running and not self._stopping.is_set()

    def serve_forever(self) -> None:
        """start(), then block until stop() or Ctrl-C/SIGTERM, then stop()."""
        self.start()
        try:
            while not self._stopping.wait(0.2):
                pass
        except KeyboardInterrupt:
            pass
        finally:
            self.stop()

    def request_stop(self) -> None:
        """Ask serve_forever to return (safe from a signal handler)."""
        self._stopping.set()

    def __enter__(self) -> URControllerSim:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _controller_loop(self) -> None:
        period = 1.0 / self.frequency
        now = self.robot.now
        next_t = now()
        while not self._stopping.is_set():
            job = self.robot.step()
            if job is not None:
                self.robot.run_pending_plan(job)  # IK along the path, streams keep flowing
            next_t += period
            delay = next_t - now()
            if delay < -10 * period:
                next_t = now()
            elif delay > 0:
                self._stopping.wait(delay)

    # ---------------------------------------------------------------- connections

    def _accept_loop(self, srv: socket.socket, handler) -> None:
        while not self._stopping.is_set():
            try:
                conn, _ = srv.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.settimeout(5.0)
            with self._lock:
                if self._stopping.is_set():
                    conn.close()
                    return
                self._conns.add(conn)
            self._spawn(f"{threading.current_thread().name}-conn", self._run_conn, conn, handler)

    def _run_conn(self, conn: socket.socket, handler) -> None:
        try:
            handler(conn)
        except OSError:
            pass
        finally:
            with self._lock:
                self._conns.discard(conn)
            with contextlib.suppress(OSError):
                conn.close()

    # dashboard ---------------------------------------------------------------

    def _serve_dashboard(self, conn: socket.socket) -> None:
        conn.sendall(b"Connected: Universal Robots Dashboard Server\n")
        buf = b""
        while not self._stopping.is_set():
            r, _, _ = select.select([conn], [], [], 0.1)
            if not r:
                continue
            data = conn.recv(4096)
            if not data:
                return
            buf += data
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                reply = self.dashboard_command(line.decode("utf-8", "replace").strip())
                conn.sendall(reply.encode() + b"\n")
                if reply == "Disconnected":
                    return

    def dashboard_command(self, line: str) -> str:
        """The answer line of the dashboard server to one command line."""
        cmd = line.strip()
        low = cmd.lower()
        major, minor, bugfix, build = self.version
        robot = self.robot
        running = robot.runtime_state == RUNTIME_PLAYING
        answers = {
            "polyscopeversion": f"URSoftware {major}.{minor}.{bugfix}.{build} (robolabel simulator)",
            "version": f"{major}.{minor}.{bugfix}.{build}",
            "get serial number": SERIAL_NUMBER,
            "get robot model": "UR5",
            "is in remote control": "true",
            "close safety popup": "closing safety popup",
            "close popup": "closing popup",
            "running": f"Program running: {'true' if running else 'false'}",
            "programstate": "PLAYING rtde_control" if running else "STOPPED <unnamed>",
            "get loaded program": "No program loaded",
            "pause": "Pausing program",
        }
        if low in answers:
            return answers[low]
        if low == "robotmode":
            return f"Robotmode: {ROBOT_MODE_NAMES.get(robot.robot_mode, 'RUNNING')}"
        if low in ("safetystatus", "safetymode"):
            state = "PROTECTIVE_STOP" if robot.is_protective_stopped else "NORMAL"
            return f"{'Safetystatus' if low == 'safetystatus' else 'Safetymode'}: {state}"
        if low == "unlock protective stop":
            robot.clear_protective_stop()
            return "Protective stop releasing"
        if low == "stop":
            robot.stop_program("dashboard stop")
            return "Stopped"
        if low == "play":
            return "Starting program" if robot.play() else "Failed to execute: play"
        if low == "power on":
            robot.set_robot_mode(ROBOT_MODE_IDLE)
            return "Powering on"
        if low == "power off":
            robot.power_off()
            return "Powering off"
        if low == "brake release":
            robot.set_robot_mode(ROBOT_MODE_RUNNING)
            return "Brake releasing"
        if low == "quit":
            return "Disconnected"
        if low.startswith("sim "):
            return self._sim_command(low[4:].strip())
        return f"could not understand: '{cmd}'"

    def _sim_command(self, cmd: str) -> str:
        """Simulator-only dashboard commands (not on a real controller)."""
        robot = self.robot
        if cmd == "protective stop":
            robot.protective_stop()
            return "Protective stop triggered"
        if cmd == "clear protective stop":
            robot.clear_protective_stop()
            return "Protective stop cleared"
        for action in ("protective stop", "shutdown"):
            if cmd.startswith(f"{action} at "):  # e.g. "sim protective stop at 0.3"
                try:
                    robot.trigger_at(float(cmd.rsplit(" ", 1)[1]), action)
                except (ValueError, RobotIOError) as e:
                    return f"could not understand: 'sim {cmd}' ({e})"
                return f"Armed: {action} at {cmd.rsplit(' ', 1)[1]} of the next motion"
        if cmd == "state":
            return json.dumps(robot.state())
        if cmd == "commands":
            with robot.lock:
                return json.dumps(robot.commands)
        if cmd == "clear commands":
            with robot.lock:
                robot.commands.clear()
                robot.errors.clear()
            return "Commands cleared"
        if cmd.startswith("set joints "):
            robot.set_joints(json.loads(cmd[len("set joints ") :]))
            return "Joints set"
        if cmd == "shutdown":
            threading.Thread(target=self.stop, daemon=True).start()
            return "Shutting down"
        return f"could not understand: 'sim {cmd}'"

    # script --------------------------------------------------------------------

    def _serve_script(self, conn: socket.socket) -> None:
        buf = bytearray()
        last_data = 0.0
        now = self.robot.now
        while not self._stopping.is_set():
            r, _, _ = select.select([conn], [], [], 0.02)
            if r:
                data = conn.recv(65536)
                if not data:
                    break
                buf += data
                last_data = now()
                if not self._script_complete(buf):
                    continue
            elif not buf or now() - last_data < 0.05:
                continue
            self.robot.receive_script(bytes(buf).decode("utf-8", "replace"))
            buf.clear()
        if buf:
            self.robot.receive_script(bytes(buf).decode("utf-8", "replace"))

    @staticmethod
    def _script_complete(buf: bytearray) -> bool:
        text = bytes(buf).rstrip()
        return text.startswith(b"def ") and (text.endswith(b"\nend") or text == b"end")

    # RTDE ----------------------------------------------------------------------

    def _serve_rtde(self, conn: socket.socket) -> None:
        sess = RTDESession()
        buf = bytearray()
        next_tick = 0.0
        now = self.robot.now
        while not self._stopping.is_set():
            streaming = sess.started and sess.outputs is not None
            timeout = max(0.0, next_tick - now()) if streaming else 0.1
            r, _, _ = select.select([conn], [], [], timeout)
            if r:
                data = conn.recv(65536)
                if not data:
                    return
                buf += data
                try:
                    for mtype, payload in codec.split_messages(buf):
                        was_started = sess.started
                        self._rtde_message(conn, sess, mtype, payload)
                        if sess.started and not was_started:
                            next_tick = now()
                except ValueError:
                    return  # garbage: drop the connection as the controller would
            if sess.started and sess.outputs is not None:
                t = now()
                if t >= next_tick:
                    recipe = sess.outputs
                    conn.sendall(recipe.pack(self.robot.output_values(recipe.names)))
                    period = 1.0 / recipe.frequency
                    next_tick += period
                    if next_tick < t - 5 * period:  # fell behind: skip, never burst
                        next_tick = t + period

    def _rtde_message(self, conn: socket.socket, sess: RTDESession, mtype: int, payload: bytes):
        if mtype == codec.REQUEST_PROTOCOL_VERSION:
            conn.sendall(pack_message(mtype, b"\x01"))
        elif mtype == codec.GET_URCONTROL_VERSION:
            conn.sendall(pack_message(mtype, struct.pack(">IIII", *self.version)))
        elif mtype == codec.CONTROL_PACKAGE_SETUP_OUTPUTS:
            recipe = OutputRecipe.from_setup(payload, self.frequency)
            self.unknown_outputs.update(
                n for n in recipe.names if not ControlScript.known_output(n)
            )
            sess.outputs = recipe
            conn.sendall(pack_message(mtype, b"\x01" + ",".join(recipe.types).encode()))
        elif mtype == codec.CONTROL_PACKAGE_SETUP_INPUTS:
            recipe_id, types = sess.add_inputs(payload)
            conn.sendall(pack_message(mtype, bytes([recipe_id]) + ",".join(types).encode()))
        elif mtype == codec.CONTROL_PACKAGE_START:
            sess.started = True
            conn.sendall(pack_message(mtype, b"\x01"))
        elif mtype == codec.CONTROL_PACKAGE_PAUSE:
            sess.started = False
            conn.sendall(pack_message(mtype, b"\x01"))
        elif mtype == codec.DATA_PACKAGE and payload:
            self.robot.apply_inputs(sess.decode_inputs(payload))
