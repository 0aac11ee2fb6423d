"""Crash-safe file writes and checked image reads.

Every file is written to a temporary name in the same folder, fsync'd and renamed, so a
crash leaves whole files or none. A full disk (ENOSPC, or a quota: EDQUOT) removes the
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
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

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
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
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


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=False) + "\n").encode())


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: Path) -> str:
    return sha256_bytes(Path(path).read_bytes())


def encode_png(image: np.ndarray, compression: int = 1) -> bytes:
    """Lossless PNG bytes of uint8 (H, W), (H, W, 3) RGB, or uint16 (H, W) images.

    Color uses zlib's RLE strategy: on camera images it is both smaller (~15%) and a third
    faster to decode than the default, and decoding is what labeling an archive waits on.
    """
    params = [cv2.IMWRITE_PNG_COMPRESSION, compression]
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
        params += [cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]
    ok, buf = cv2.imencode(".png", image, params)
    if not ok:
        raise SessionError(f"could not encode a {image.dtype} {image.shape} image as PNG")
    return buf.tobytes()


def write_png(path: Path, image: np.ndarray) -> str:
    """Write a PNG atomically; return its sha256."""
    data = encode_png(image)
    atomic_write_bytes(path, data)
    return sha256_bytes(data)


def decode_png(data: bytes, source: Path | str, expect: str) -> np.ndarray:
    """Decode PNG bytes; `expect` is "color" (uint8 RGB), "depth" (uint16) or "mask" (uint8)."""
    arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if arr is None:
        raise SessionError(f"{source}: not a readable PNG (truncated or corrupt)")
    if expect == "color":
        if arr.ndim != 3 or arr.dtype != np.uint8:
            raise SessionError(f"{source}: expected an 8-bit RGB PNG, got {arr.dtype} {arr.shape}")
        return cv2.cvtColor(arr[..., :3], cv2.COLOR_BGR2RGB)
    if expect == "depth":
        if arr.ndim != 2 or arr.dtype != np.uint16:
            raise SessionError(
                f"{source}: expected a 16-bit single-channel depth PNG, got {arr.dtype} {arr.shape}"
            )
        return arr
    if arr.ndim != 2 or arr.dtype != np.uint8:
        raise SessionError(
            f"{source}: expected an 8-bit single-channel PNG, got {arr.dtype} {arr.shape}"
        )
    return arr


def read_png(path: Path, expect: str) -> np.ndarray:
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise SessionError(f"{path}: file is missing") from None
    return decode_png(data, path, expect)


def depth_to_png16(depth_m: np.ndarray, depth_scale: float) -> np.ndarray:
    """float32 meters -> uint16 units of depth_scale; out-of-range values become 0 (no return)."""
    units = np.round(depth_m.astype(np.float64) / depth_scale)
    units[(units < 0) | (units > 65535) | ~np.isfinite(units)] = 0
    return units.astype(np.uint16)


def png16_to_depth(units: np.ndarray, depth_scale: float) -> np.ndarray:
    return (units.astype(np.float32) * np.float32(depth_scale)).astype(np.float32)
