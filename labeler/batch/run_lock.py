"""A relabel's hold on a run folder: an exclusive lock, and the sweep of temp files."""

from __future__ import annotations

import contextlib
import os
import socket
from pathlib import Path

from labeler.errors import LabelError

LOCK_FILE = ".relabel.lock"


def sweep_partial(run_dir: Path) -> int:
    """Remove the temp files (datasets.atomic: .NAME.tmp-PID) a killed writer left in a
    labels run folder; return how many. Only inside run_dir."""
    n = 0
    if run_dir.is_dir():
        for p in run_dir.rglob(".*.tmp-*"):
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
                n += 1
    return n


class RunLock:
    """An exclusive flock on <session>/labels/<run>/.relabel.lock for the whole relabel."""

    def __init__(self, run_dir: Path):
        import fcntl

        self.created = not run_dir.exists()
        run_dir.mkdir(parents=True, exist_ok=True)
        self.path = run_dir / LOCK_FILE
        self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self.fd)
            raise LabelError(
                f"{run_dir}: another relabel is writing this run (it holds {LOCK_FILE}); wait "
                "for it or choose another --run"
            ) from None
        os.write(self.fd, f"{socket.gethostname()} {os.getpid()}\n".encode())

    def release(self) -> None:
        """Unlock; a run folder this relabel created and left empty (it failed before the
        first label) is removed again."""
        with contextlib.suppress(OSError):
            self.path.unlink()
        os.close(self.fd)
        if self.created:
            with contextlib.suppress(OSError):
                self.path.parent.rmdir()  # only when empty
