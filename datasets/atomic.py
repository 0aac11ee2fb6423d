"""Crash-safe file writes.

Every file is written to a temporary name in the same folder, fsync'd and renamed, so a
crash leaves whole files or none. `DurableGroup` does the same for many files at once (the
labels of a relabel batch): one filesystem sync per step instead of two fsyncs per file,
and completion marks (label.json) renamed into place only once the files they vouch for
are durable. A full disk (ENOSPC, or a quota: EDQUOT) removes the
temporary file and raises DiskFullError naming the file: nothing partial is kept, and the
writer can go on once there is space. `simulate_disk_full` makes the same happen on
purpose (the simulator's fault injection and tests).
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from datasets.errors import SessionError


class DiskFullError(SessionError):
    """No space left for a file; nothing partial was kept."""


_DISK_FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT)
_disk_room: list[int] = []  # bytes the simulated disk still takes, while simulate_disk_full


@contextlib.contextmanager
def simulate_disk_full(after_bytes: int = 0) -> Iterator[None]:
    """Within the block, the writes of this module fail with ENOSPC once `after_bytes`
    more bytes were written (the bytes that fit are written first, as on a real disk)."""
    _disk_room.append(int(after_bytes))
    try:
        yield
    finally:
        _disk_room.pop()


def _write(f: Any, data: bytes) -> None:
    """Write all of `data` to an unbuffered file (a raw write may take only part of it)."""
    view = memoryview(data)
    while view:
        n = len(view)
        if _disk_room:
            if _disk_room[-1] == 0:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            n = min(n, _disk_room[-1])
        written = f.write(view[:n])
        if _disk_room:
            _disk_room[-1] -= written
        view = view[written:]


def _disk_full(path: Path, nbytes: int, e: OSError) -> DiskFullError:
    return DiskFullError(
        f"disk full writing {path} ({nbytes} bytes: {e.strerror or e}); nothing partial was kept"
    )


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_name(path)
    try:
        with open(tmp, "wb", buffering=0) as f:  # unbuffered: close() has nothing left to fail
            _write(f, data)
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if e.errno in _DISK_FULL_ERRNOS:
            raise _disk_full(path, len(data), e) from None
        raise
    _fsync_dir(path.parent)


def append_durable(path: Path, data: bytes) -> None:
    """Append `data` (e.g. one journal line) and fsync it; on a full disk the file is cut
    back to its old length, so it never ends in a partial line, and DiskFullError raised."""
    path = Path(path)
    with open(path, "ab", buffering=0) as f:
        start = f.seek(0, os.SEEK_END)
        try:
            _write(f, data)
            os.fsync(f.fileno())
        except OSError as e:
            if e.errno not in _DISK_FULL_ERRNOS:
                raise
            with contextlib.suppress(OSError):
                f.truncate(start)
            raise _disk_full(path, len(data), e) from None


def _temp_name(path: Path) -> Path:
    """Where a file is written before its rename (labeler.batch sweeps these: .NAME.tmp-PID)."""
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def json_bytes(obj: Any) -> bytes:
    return (json.dumps(obj, indent=2, sort_keys=False) + "\n").encode()


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(path, json_bytes(obj))


_SYNCFS: list[Any] = []


def _syncfs() -> Any:
    """libc syncfs(2) (Linux), or None where there is none (looked up once)."""
    if not _SYNCFS:
        try:
            import ctypes

            fn = ctypes.CDLL(None, use_errno=True).syncfs
            fn.argtypes = [ctypes.c_int]
        except (OSError, AttributeError):
            fn = None
        _SYNCFS.append(fn)
    return _SYNCFS[0]


def make_durable(root: Path, paths: list[Path]) -> None:
    """Make what was written to `paths` (files, or folders whose entries changed) survive a
    power loss: one syncfs(2) of the filesystem holding `root` where Linux has it (all
    paths are on that filesystem), else an fsync of each path."""
    syncfs = _syncfs()
    if syncfs is not None:
        fd = os.open(root, os.O_RDONLY)
        try:
            if syncfs(fd) == 0:
                return
        finally:
            os.close(fd)
    for p in dict.fromkeys(paths):
        fd = os.open(p, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def write_ahead(root: Path, pause_s: float = 0.05) -> Iterator[None]:
    """While the block runs, a background thread keeps writing what is dirty on the
    filesystem holding `root` to disk (syncfs(2) after syncfs, `pause_s` apart), so the
    disk works while the block computes and a make_durable at the end waits for the last
    writes only, not for all of them. It makes nothing durable by itself: the block's own
    make_durable calls still do (the thread only shortens them). Without syncfs (not
    Linux) it does nothing."""
    syncfs = _syncfs()
    if syncfs is None:
        yield
        return
    fd = os.open(root, os.O_RDONLY)
    stop = threading.Event()

    def flush() -> None:
        while not stop.wait(pause_s):
            syncfs(fd)  # ctypes lets go of the GIL for the call

    thread = threading.Thread(target=flush, name="write-ahead", daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()
        os.close(fd)


class DurableGroup:
    """Many atomic writes made durable together, with completion marks that may only appear
    once the files they vouch for would survive a power loss.

        group = DurableGroup(run_dir)
        group.stage(folder / "mask.png", png)                # temp name, no fsync yet
        group.stage(folder / "label.json", js, mark=True)    # renamed after the files
        group.commit()

    commit(): (1) sync: every staged temp file's data is on disk; (2) rename the files into
    place; (3) sync: the renames are on disk; (4) rename the marks; (5) sync. A power loss
    at any point leaves each mark either absent or with all files staged before it whole.
    A sync is one syncfs(2) of the filesystem holding `root` where Linux has it (three per
    commit however many files), else an fsync of each file and folder touched. A crash
    before commit leaves only temp names (.NAME.tmp-PID, swept by the relabel). A full disk
    while staging removes every staged temp file and raises DiskFullError naming the file.
    """

    def __init__(self, root: Path):
        self.root = Path(root)
        self._files: list[tuple[Path, Path]] = []  # (temp, final)
        self._marks: list[tuple[Path, Path]] = []
        self._removed: list[Path] = []  # folders of files removed since the last commit

    def __len__(self) -> int:
        return len(self._files) + len(self._marks)

    def stage(self, path: Path, data: bytes, mark: bool = False) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = _temp_name(path)
        try:
            with open(tmp, "wb", buffering=0) as f:
                _write(f, data)
        except OSError as e:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            if e.errno in _DISK_FULL_ERRNOS:
                self.discard()
                raise _disk_full(path, len(data), e) from None
            raise
        (self._marks if mark else self._files).append((tmp, path))

    def remove(self, path: Path) -> None:
        """Remove `path` now; the removal is durable before anything staged is renamed."""
        try:
            os.unlink(path)
        except FileNotFoundError:
            return
        self._removed.append(Path(path).parent)

    def discard(self) -> None:
        """Remove the staged temp files (what an interrupted commit renamed already stays:
        whole files whose marks are not in place)."""
        for tmp, _ in self._files + self._marks:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
        self._files, self._marks = [], []

    def commit(self) -> None:
        files, marks = self._files, self._marks
        if not files and not marks:
            return
        try:
            make_durable(self.root, [tmp for tmp, _ in files + marks] + self._removed)
            self._removed = []
            for tmp, final in files:
                os.replace(tmp, final)
            if marks:
                make_durable(self.root, [final.parent for _, final in files])
                for tmp, final in marks:
                    os.replace(tmp, final)
            make_durable(self.root, [final.parent for _, final in (marks or files)])
        except BaseException:
            self.discard()
            raise
        self._files, self._marks = [], []


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: Path) -> str:
    return sha256_bytes(Path(path).read_bytes())
