"""The background model of a session: the empty workcell as points in workcell coordinates,
its distance field, the interior box where objects can be, and an ICP target.

Built once per session from all background frames (every frame's points to the workcell
frame with its T_world_camera, voxel-filtered: a voxel is kept when enough points fall in
it, its point is their mean) and cached under <session>/cache/, or loaded from a pre-scanned
point cloud (the APC bin models, `.ply`, in bin = workcell coordinates).
"""

from __future__ import annotations

import hashlib
import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from datasets.atomic import atomic_write_bytes, sha256_file
from datasets.errors import SessionError
from datasets.session import BACKGROUND, Session
from labeler.config import LABELER_VERSION, LabelerConfig, canonical_json
from labeler.distance_field import DistanceField
from labeler.errors import LabelError
from robot_io.poses import invert

FACES = ("xmin", "ymin", "zmin", "xmax", "ymax", "zmax")
MIN_VOXEL_POINTS = 3  # a fused-model voxel needs this many frame points (drops flying pixels)
CACHE_DIR = "cache"


@dataclass
class BackgroundModel:
    """The empty workcell.

    points: (N, 3) float64 model points in the workcell frame. T_world_workcell: (4, 4).
    interior: (2, 3) min/max corners of the workcell interior (workcell frame).
    keep_box: (2, 3) where foreground points may be: the interior grown by a margin, and
    shrunk on faces the model lacks (points there are background). field: distance to
    `points`. source: how it was made; sha256: digest of the points and boxes.
    """

    points: np.ndarray
    T_world_workcell: np.ndarray
    interior: np.ndarray
    keep_box: np.ndarray
    field: DistanceField
    source: dict[str, Any]
    sha256: str
    _icp_target: Any = field(default=None, repr=False, compare=False)
    _icp_voxel: float = field(default=0.0, repr=False, compare=False)

    @property
    def T_workcell_world(self) -> np.ndarray:
        return invert(self.T_world_workcell)

    def describe(self) -> dict[str, Any]:
        """The run.json "background_model" record."""
        return {
            **self.source,
            "sha256": self.sha256,
            "points": int(len(self.points)),
            "interior": self.interior.tolist(),
            "keep_box": self.keep_box.tolist(),
            "field_shape": list(self.field.shape),
            "field_voxel_m": self.field.voxel,
        }

    def icp_target(self, voxel: float) -> Any:
        """Open3D point cloud with normals: the model near the field box, voxel-filtered."""
        if self._icp_target is None or self._icp_voxel != voxel:
            import open3d as o3d

            lo, hi = self.field.origin, self.field.upper
            pts = self.points[np.all((self.points >= lo) & (self.points <= hi), axis=1)]
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
            pc = pc.voxel_down_sample(voxel)
            pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel, max_nn=30))
            self._icp_target = pc
            self._icp_voxel = voxel
        return self._icp_target

    # ---- serialisation -------------------------------------------------------------------

    def to_bytes(self) -> bytes:
        buf = io.BytesIO()
        np.savez_compressed(
            buf,
            points=self.points.astype(np.float32),
            T_world_workcell=self.T_world_workcell,
            interior=self.interior,
            keep_box=self.keep_box,
            source=np.array(json.dumps(self.source)),
            sha256=np.array(self.sha256),
            **self.field.to_arrays(),
        )
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes, name: str = "<bytes>") -> BackgroundModel:
        try:
            d = dict(np.load(io.BytesIO(data), allow_pickle=False))
            return cls(
                points=d["points"].astype(np.float64),
                T_world_workcell=d["T_world_workcell"],
                interior=d["interior"],
                keep_box=d["keep_box"],
                field=DistanceField.from_arrays(d),
                source=json.loads(str(d["source"])),
                sha256=str(d["sha256"]),
            )
        except (ValueError, KeyError, OSError) as e:
            raise LabelError(f"{name}: not a readable background model cache ({e})") from None


# ---- boxes ----------------------------------------------------------------------------------


def interior_box(session_meta: dict[str, Any], config: LabelerConfig) -> np.ndarray:
    """(2, 3) interior box in workcell coordinates: config.interior, else session.json's
    workcell size (robolabel workcell frame: origin at the center of the interior floor)."""
    if config.interior is not None:
        box = np.asarray(config.interior, np.float64)
        if box.shape != (2, 3) or np.any(box[1] <= box[0]):
            raise LabelError(
                f"config interior must be [[xmin, ymin, zmin], [xmax, ymax, zmax]] with min < "
                f"max, got {config.interior!r}"
            )
        return box
    wc = session_meta.get("workcell", {})
    try:
        w, d, h = (float(s) for s in wc["size"])
    except (KeyError, TypeError, ValueError):
        raise LabelError(
            "session.json workcell has no size [w, d, h]; give `interior` in the labeler config"
        ) from None
    return np.array([[-w / 2, -d / 2, 0.0], [w / 2, d / 2, h]])


def keep_box(interior: np.ndarray, config: LabelerConfig) -> np.ndarray:
    """Interior grown by interior_margin_m, shrunk by open_faces_margin_m on faces the model
    lacks (e.g. {"zmin": 0.01}: points within 1 cm of a missing floor are background)."""
    m = config.pipeline3d.interior_margin_m
    box = np.array([interior[0] - m, interior[1] + m])
    for face, margin in config.open_faces_margin_m.items():
        if face not in FACES:
            raise LabelError(f"open_faces_margin_m: expected faces among {FACES}, got {face!r}")
        axis = "xyz".index(face[0])
        if face.endswith("min"):
            box[0, axis] = interior[0, axis] + margin
        else:
            box[1, axis] = interior[1, axis] - margin
    return box


def _finish(
    points: np.ndarray,
    T_world_workcell: np.ndarray,
    interior: np.ndarray,
    config: LabelerConfig,
    source: dict[str, Any],
) -> BackgroundModel:
    c3 = config.pipeline3d
    kb = keep_box(interior, config)
    lo = interior[0] - c3.field_margin_m
    hi = interior[1] + c3.field_margin_m
    field_ = DistanceField.build(points, lo, hi, c3.field_voxel_m, c3.field_clamp_m)
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(points, np.float32).tobytes())
    h.update(np.ascontiguousarray(T_world_workcell, np.float64).tobytes())
    h.update(kb.tobytes())
    h.update(canonical_json([c3.field_voxel_m, c3.field_clamp_m, c3.field_margin_m]).encode())
    return BackgroundModel(
        points,
        np.asarray(T_world_workcell, np.float64),
        interior,
        kb,
        field_,
        source,
        h.hexdigest(),
    )


# ---- from a pre-scanned model -----------------------------------------------------------


def load_model_file(
    path: Path, T_world_workcell: np.ndarray, interior: np.ndarray, config: LabelerConfig
) -> BackgroundModel:
    """A pre-scanned point cloud (.ply/.pcd/.xyz, in workcell coordinates)."""
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise LabelError(f"{path}: background model file is missing")
    pc = o3d.io.read_point_cloud(str(path))
    pts = np.asarray(pc.points, np.float64)
    if len(pts) == 0:
        raise LabelError(f"{path}: expected a point cloud with points, read none")
    source = {"kind": "file", "path": str(path), "file_sha256": sha256_file(path)}
    return _finish(pts, T_world_workcell, interior, config, source)


# ---- fused from the background pass ------------------------------------------------------


def fuse_points(
    clouds: list[np.ndarray], voxel: float, min_points: int = MIN_VOXEL_POINTS
) -> np.ndarray:
    """(N, 3) means of the voxels of the concatenated clouds that hold >= min_points."""
    pts = np.concatenate(clouds) if clouds else np.zeros((0, 3))
    if len(pts) == 0:
        return pts
    lo = pts.min(axis=0)
    ijk = np.floor((pts - lo) / voxel).astype(np.int64)
    dims = ijk.max(axis=0) + 1
    keys = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    uniq, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    sums = np.zeros((len(uniq), 3))
    np.add.at(sums, inverse, pts)
    keep = counts >= min_points
    return sums[keep] / counts[keep, None]


def session_cache_key(session: Session, config: LabelerConfig) -> str:
    c3 = config.pipeline3d
    inputs = [
        (c.view, c.sha256.get("color", ""), c.sha256.get("depth", ""), c.T_world_camera.tolist())
        for c in session.captures(BACKGROUND)
    ]
    blob = canonical_json(
        {
            "version": LABELER_VERSION,
            "inputs": inputs,
            "workcell": session.meta.get("workcell", {}),
            "model_voxel_m": c3.model_voxel_m,
            "field": [c3.field_voxel_m, c3.field_clamp_m, c3.field_margin_m],
            "interior": config.interior,
            "margins": [c3.interior_margin_m, config.open_faces_margin_m],
        }
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def build_from_session(session: Session, config: LabelerConfig, stride: int = 1) -> BackgroundModel:
    """Fuse all background frames of a session (points of every `stride`-th pixel)."""
    captures = session.captures(BACKGROUND)
    if not captures:
        raise LabelError(
            f"{session.path}: no background frames to fuse a background model from; give a "
            "pre-scanned model (config model_file, or --model)"
        )
    T_world_workcell = workcell_pose(session)
    T_wc_world = invert(T_world_workcell)
    clouds = []
    for c in captures:
        try:
            frame = session.read_frame(c)
        except SessionError as e:
            raise LabelError(f"background model: {e}") from None
        d = frame.depth[::stride, ::stride]
        v, u = np.nonzero(d > 0)
        z = d[v, u].astype(np.float64)
        xy = frame.intrinsics.normalized()[v * stride, u * stride]  # distortion removed
        pc = np.column_stack([xy[:, 0] * z, xy[:, 1] * z, z])
        T = T_wc_world @ c.T_world_camera
        clouds.append(pc @ T[:3, :3].T + T[:3, 3])
    pts = fuse_points(clouds, config.pipeline3d.model_voxel_m)
    source = {
        "kind": "fused",
        "frames": len(captures),
        "model_voxel_m": config.pipeline3d.model_voxel_m,
    }
    return _finish(pts, T_world_workcell, interior_box(session.meta, config), config, source)


def workcell_pose(session: Session) -> np.ndarray:
    T = np.asarray(session.meta.get("workcell", {}).get("T_world_workcell", np.eye(4)), np.float64)
    if T.shape != (4, 4):
        raise LabelError(f"{session.path}/session.json: workcell T_world_workcell is not 4x4")
    return T


def load_background_model(
    session: Session, config: LabelerConfig, use_cache: bool = True
) -> BackgroundModel:
    """The session's background model: config.model_file when set, else fused from the
    background pass (cached in <session>/cache/background-<key>.npz)."""
    T_world_workcell = workcell_pose(session)
    if config.model_file:
        return load_model_file(
            Path(config.model_file), T_world_workcell, interior_box(session.meta, config), config
        )
    key = session_cache_key(session, config)
    path = session.path / CACHE_DIR / f"background-{key}.npz"
    if use_cache and path.is_file():
        return BackgroundModel.from_bytes(path.read_bytes(), str(path))
    model = build_from_session(session, config)
    model.source["cache"] = str(path.relative_to(session.path))
    if use_cache:
        atomic_write_bytes(path, model.to_bytes())
    return model
