"""Crash-safe writes and reads of calibration files (board, camera, hand-eye, workcell pose).

The same temp-name, fsync, rename as datasets/atomic.py; calibration sits below datasets
and may not import it, and these few lines are all it needs. Every calibration file is a
JSON object with a "schema" key naming its kind ("robolabel.board/1", ...).
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from calibration.errors import CalibrationError


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_json(path: Path, obj: dict[str, Any]) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2) + "\n").encode())


def sha256_file(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def read_json(path: Path, schema: str, what: str) -> dict[str, Any]:
    """The JSON object in `path`, checked to carry `schema` ("robolabel.board/1"...)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise CalibrationError(f"{path}: {what} not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CalibrationError(
            f"{path}: expected a JSON {what}, got unreadable text ({e})"
        ) from None
    if not isinstance(data, dict):
        raise CalibrationError(
            f"{path}: expected a JSON object ({what}), got {type(data).__name__}"
        )
    if data.get("schema") != schema:
        raise CalibrationError(
            f"{path}: expected a {what} (schema {schema!r}), got schema {data.get('schema')!r}"
        )
    return data


def rigid_pose(value: Any, what: str, tol: float = 1e-5) -> np.ndarray:
    """(4, 4) float64 from a nested list, checked to be a rigid transform: orthonormal
    rotation with determinant +1, last row 0 0 0 1, finite."""
    try:
        T = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CalibrationError(
            f"expected {what} as a 4x4 matrix of numbers, got {value!r}"
        ) from None
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise CalibrationError(f"expected {what} as a finite 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    ortho = float(np.abs(R @ R.T - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if ortho > tol or abs(det - 1.0) > tol or not np.allclose(T[3], [0, 0, 0, 1], atol=tol):
        raise CalibrationError(
            f"expected {what} to be a rigid transform (orthonormal rotation, det +1, last row "
            f"0 0 0 1), got |R R^T - I| = {ortho:.2g}, det = {det:.6f}, last row {T[3].tolist()}"
        )
    return T
