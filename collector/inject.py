"""`collect --inject SPEC`: the simulator's faults, carried out across a whole session.

The device faults live in robot_io/sim/faults.py (FaultyCamera, FaultyArm); this module
wires them to a session and adds the faults that are not a device's:

    enospc@K   the disk fills up while capture K's files are written (DiskFullError: the
               run stops with one line; `--resume` continues once there is space)
    kill@K     SIGKILL to this process after capture K's files, before its journal line
    pause@K    capture K waits there (up to 10 min) for a Ctrl-C or a kill: a test stops
               the run at a known state instead of after a guessed delay
    shift@R=M  the workcell slides M m from object round R on (and in every background
               re-capture taken after round R began)

Every injected fault is first appended to gt/faults.jsonl (kind, capture, pass, view, read
number; fsync'd), the simulator's ground truth of what went wrong, which the soak
benchmark compares with the journal. A positional fault fires once per session: one found
in gt/faults.jsonl is not fired again by a resumed run.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import time
from collections.abc import Iterator
from typing import Any

import numpy as np

from datasets.atomic import append_durable, simulate_disk_full
from datasets.session import Session, background_position, is_background_pass, round_index
from robot_io.devices import Arm, Camera
from robot_io.errors import RobotIOError
from robot_io.sim.faults import FaultSpec, FaultyArm, FaultyCamera, workcell_slide

FAULTS_LOG = "gt/faults.jsonl"
PAUSE_LIMIT_S = 600.0


def wrap_devices(spec_text: str, arm: Arm, camera: Camera, seed: int) -> tuple[Arm, Camera]:
    """The simulated arm and camera wrapped to inject `spec_text` (only the simulator)."""
    spec = FaultSpec.parse(spec_text)
    if getattr(camera, "world", None) is None:
        raise RobotIOError(
            f"--inject works on the simulator only; {type(camera).__name__} is a real camera"
        )
    return FaultyArm(arm), FaultyCamera(camera, spec, seed)


class Injector:
    """Positional faults per capture, the workcell slide per pass, the log of everything."""

    def __init__(self, session: Session, arm: FaultyArm, camera: FaultyCamera, seed: int):
        self.session = session
        self.arm = arm
        self.camera = camera
        self.spec = camera.spec
        self.seed = seed
        self.world = camera.world
        self.log_path = session.path / FAULTS_LOG
        self.fired: set[tuple[str, int]] = {
            (r["kind"], r["capture"]) for r in read_fault_log(session.path) if "capture" in r
        }
        self.where: dict[str, Any] = {}
        self._base_displacement = np.eye(4)
        self._pass = ""
        self._pending: set[str] = set()
        camera.on_fault = self.record
        arm.on_fault = self.record

    def record(self, kind: str, detail: dict[str, Any]) -> None:
        """Append one injected fault to gt/faults.jsonl before it takes effect."""
        row = {"kind": kind, **self.where, **detail, "time": time.time()}
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        append_durable(self.log_path, (json.dumps(row) + "\n").encode())
        if "capture" in row:
            self.fired.add((kind, int(row["capture"])))

    def _positional(self, capture: int) -> set[str]:
        return {
            kind
            for kind, at in self.spec.at.items()
            if capture in at and (kind, capture) not in self.fired
        }

    def pass_started(self, pass_name: str) -> None:
        """The operator prepared a pass (the world's displacement is the pass's own)."""
        self._pass = pass_name
        self._base_displacement = np.array(self.world.displacement, dtype=np.float64)

    def begin_capture(self, capture: int, pass_name: str, view: int) -> None:
        """Capture number `capture` of (pass, view) begins: arm its faults, slide the world."""
        self.where = {"capture": capture, "pass": pass_name, "view": view}
        positional = self._positional(capture)
        self.camera.capture_started(capture, positional)
        self.arm.capture_started(capture, positional)
        self._pending = positional & {"enospc", "kill", "pause"}
        meters = self._slide(pass_name)
        T = workcell_slide(self.world.workcell.T_world_workcell, meters) if meters else np.eye(4)
        self.world.displacement = T @ self._base_displacement

    def _slide(self, pass_name: str) -> float:
        """Meters the workcell has slid when this pass is captured."""
        if is_background_pass(pass_name):  # taken after `done` rounds: slid if round done-1 was
            done = background_position(pass_name)
            return self.spec.shift_at(done - 1) if done else 0.0
        return self.spec.shift_at(round_index(pass_name))

    @contextlib.contextmanager
    def writing(self) -> Iterator[None]:
        """Around the capture's file writes: enospc@K fills the disk part way through."""
        if "enospc" not in self._pending:
            yield
            return
        self._pending.discard("enospc")
        room = int(
            np.random.default_rng([self.seed, 0xD15C, self.where["capture"]]).integers(1, 600_000)
        )
        self.record("enospc", {"after_bytes": room})
        with simulate_disk_full(room):
            yield

    def before_journal(self, interrupted: Any = None) -> None:
        """After the capture's files, before its journal line: kill@K and pause@K."""
        if "kill" in self._pending:
            self._pending.discard("kill")
            self.record("kill", {})
            os.kill(os.getpid(), signal.SIGKILL)
        if "pause" in self._pending:
            self._pending.discard("pause")
            self.record("pause", {})
            deadline = time.monotonic() + PAUSE_LIMIT_S
            while time.monotonic() < deadline and not (interrupted and interrupted()):
                time.sleep(0.02)


def read_fault_log(session_path: os.PathLike) -> list[dict[str, Any]]:
    """gt/faults.jsonl as rows (a torn last line, from a kill mid-append, is left out)."""
    path = os.path.join(session_path, FAULTS_LOG)
    if not os.path.isfile(path):
        return []
    rows = []
    with open(path, "rb") as f:
        for line in f.read().split(b"\n"):
            with contextlib.suppress(ValueError):
                if line.strip():
                    rows.append(json.loads(line))
    return rows
