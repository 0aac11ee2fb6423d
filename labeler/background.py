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
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from datasets.atomic import atomic_write_bytes, sha256_file
from datasets.errors import SessionError
from datasets.session import BACKGROUND, Session
from labeler.config import LABELER_VERSION, LabelerConfig, canonical_json
from labeler.distance_field import DistanceField
from labeler.errors import LabelError
from labeler.projector_shadows import measure_projector_offset
from robot_io.poses import invert

FACES = ("xmin", "ymin", "zmin", "xmax", "ymax", "zmax")
MIN_VOXEL_POINTS = 3  # a fused-model voxel needs this many frame points (drops flying pixels)
CACHE_DIR = "cache"
CACHE_FORMAT = 6  # 2: fused models carry their voxels' mean colours; 3: the projector offset
# (4: a view's model carries the session's; 5: the field built from the float32 points; 6: no
# projector offset beyond projector_shadows.MAX_OFFSET_M)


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
    # (N, 3) uint8 RGB colours: a fused model's voxel means, a pre-scanned model's own; and
    # (N,) bool "colour is real" (False for a scan's filled-in faces; None: all real)
    colors: np.ndarray | None = field(default=None, repr=False, compare=False)
    known: np.ndarray | None = field(default=None, repr=False, compare=False)
    _icp_target: Any = field(default=None, repr=False, compare=False)
    _icp_voxel: float = field(default=0.0, repr=False, compare=False)

    @property
    def interior_from_background(self) -> bool:
        """The interior box was derived from the background frames (no workcell pose): the
        workcell's image is then the background's own surface (labeler.roi.surface_roi),
        not the box's projection."""
        return self.source.get("interior_from") == "background"

    @property
    def of_one_view(self) -> bool:
        """Built from one view's background frame alone, in its camera frame (a session
        without camera poses): it sees exactly what that frame saw."""
        return self.source.get("frame") == "camera"

    def residual_floor(self, cfg: Any) -> float:
        """The residual of a still background against this model: the largest of the
        background frames' (measured when the model was fused), else what a fused model of
        this voxel size shows (icp_trigger_m / icp_trigger_factor)."""
        measured = self.source.get("background_residual_m")
        if measured:
            return float(max(measured))
        return float(cfg.icp_trigger_m) / float(cfg.icp_trigger_factor)

    def icp_trigger(self, cfg: Any) -> float:
        """The background residual above which a frame's background evidently moved:
        icp_trigger_factor x the largest residual of the background frames against their own
        model (measured when the model was fused), else the configured icp_trigger_m."""
        measured = self.source.get("background_residual_m")
        if measured is None:
            return float(cfg.icp_trigger_m)
        return float(cfg.icp_trigger_factor) * float(max(measured))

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
        """The model as .npz bytes (np.load reads them), deflated at zlib's level 1, not at
        numpy's 6 (savez_compressed): a camera-frame field of 12M voxels in 0.06 s against
        0.15, for 1.4 MB against 1.15 (one per view of a session without poses)."""
        arrays = {
            "points": self.points.astype(np.float32),
            "T_world_workcell": self.T_world_workcell,
            "interior": self.interior,
            "keep_box": self.keep_box,
            "source": np.array(json.dumps(self.source)),
            "sha256": np.array(self.sha256),
            **({} if self.colors is None else {"colors": self.colors}),
            **({} if self.known is None else {"known": self.known}),
            **self.field.to_arrays(),
        }
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
            for name, array in arrays.items():
                with zf.open(f"{name}.npy", "w", force_zip64=True) as f:
                    np.lib.format.write_array(f, np.asanyarray(array), allow_pickle=False)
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
                colors=d.get("colors"),
                known=d.get("known"),
            )
        except (ValueError, KeyError, OSError) as e:
            raise LabelError(f"{name}: not a readable background model cache ({e})") from None


# ---- the interior ----------------------------------------------------------------------------


def interior_box(session_meta: dict[str, Any], config: LabelerConfig) -> np.ndarray | None:
    """(2, 3) interior box in workcell coordinates: config.interior, else session.json's
    workcell size (robolabel workcell frame: origin at the center of the interior floor)
    when the session knows the workcell's pose; None when neither says (the interior is then
    derived from the data: `surface_interior`, `model_interior`)."""
    if config.interior is not None:
        box = np.asarray(config.interior, np.float64)
        if box.shape != (2, 3) or np.any(box[1] <= box[0]):
            raise LabelError(
                f"config interior must be [[xmin, ymin, zmin], [xmax, ymax, zmax]] with min < "
                f"max, got {config.interior!r}"
            )
        return box
    wc = session_meta.get("workcell", {})
    if wc.get("T_world_workcell") is None or wc.get("size") is None:
        return None
    try:
        w, d, h = (float(s) for s in wc["size"])
    except (TypeError, ValueError):
        raise LabelError(
            f"session.json workcell size must be [w, d, h] in m, got {wc['size']!r}"
        ) from None
    return np.array([[-w / 2, -d / 2, 0.0], [w / 2, d / 2, h]])


def surface_interior(surface_points: list[np.ndarray], config: LabelerConfig) -> np.ndarray:
    """(2, 3): the box around the background surface the cameras look at ((N, 3) points per
    view, model frame; see labeler.roi.surface_roi), robust to stray points (0.5 and 99.5
    percentiles), grown by pipeline3d.surface_box_margin_m."""
    pts = np.concatenate([p for p in surface_points if len(p)] or [np.zeros((0, 3))])
    if len(pts) < 100:
        raise LabelError(
            "the background frames show no surface to bound the workcell by (fewer than 100 "
            "points with depth under the image center); give the workcell pose or a model"
        )
    lo, hi = np.percentile(pts, [0.5, 99.5], axis=0)
    m = config.pipeline3d.surface_box_margin_m
    return np.array([lo - m, hi + m])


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
    colors: np.ndarray | None = None,
) -> BackgroundModel:
    c3 = config.pipeline3d
    # the model is its float32 points, as the cache stores them and the sha256 hashes them:
    # a model built now labels exactly as the same model loaded from the cache
    points = np.asarray(points, np.float32).astype(np.float64)
    kb = keep_box(interior, config)
    lo = interior[0] - c3.field_margin_m
    hi = interior[1] + c3.field_margin_m
    voxel = field_voxel(lo, hi, c3.field_voxel_m)
    if voxel != c3.field_voxel_m:
        source["field_voxel_m"] = voxel
    field_ = DistanceField.build(points, lo, hi, voxel, c3.field_clamp_m)
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(points, np.float32).tobytes())
    h.update(np.ascontiguousarray(T_world_workcell, np.float64).tobytes())
    h.update(kb.tobytes())
    h.update(canonical_json([voxel, c3.field_clamp_m, c3.field_margin_m]).encode())
    if colors is not None:
        h.update(np.ascontiguousarray(colors, np.uint8).tobytes())
    return BackgroundModel(
        points,
        np.asarray(T_world_workcell, np.float64),
        interior,
        kb,
        field_,
        source,
        h.hexdigest(),
        colors=colors,
    )


MAX_FIELD_VOXELS = 14_000_000  # ~14 MB of uint8 steps; DistanceField refuses 16M


def field_voxel(lo: np.ndarray, hi: np.ndarray, voxel: float) -> float:
    """The configured field voxel, raised (in 0.1 mm steps) until the box [lo, hi] fits in
    MAX_FIELD_VOXELS (a camera-frame box around a whole tote seen from 0.8 m is ~0.1 m^3)."""
    n = float(np.prod(np.ceil((hi - lo) / voxel) + 2))
    if n <= MAX_FIELD_VOXELS:
        return voxel
    v = voxel * (n / MAX_FIELD_VOXELS) ** (1 / 3)
    while np.prod(np.ceil((hi - lo) / v) + 2) > MAX_FIELD_VOXELS:
        v *= 1.01
    return float(np.ceil(v * 1e4) / 1e4)


# ---- from a pre-scanned model -----------------------------------------------------------


def load_model_file(
    path: Path,
    T_world_workcell: np.ndarray,
    interior: np.ndarray | None,
    config: LabelerConfig,
    cameras: list[np.ndarray] | None = None,
    frame_points: np.ndarray | None = None,
    frame_colors: np.ndarray | None = None,
) -> BackgroundModel:
    """A pre-scanned point cloud (.ply/.pcd/.xyz, in workcell coordinates), with its colours.
    Without an interior (config.interior) the model gives it: its extent, and the faces it
    lacks (labeler.prescanned) are filled in unless the cameras (T_workcell_camera poses)
    look in through them, where the frames ((N, 3) points, workcell coordinates, and their
    (N, 3) uint8 colours) see them and in the colour they show them."""
    import open3d as o3d

    from labeler.prescanned import complete_faces, face_colors, model_faces, place_missing_faces

    path = Path(path)
    if not path.is_file():
        raise LabelError(f"{path}: background model file is missing")
    pc = o3d.io.read_point_cloud(str(path))
    pts = np.asarray(pc.points, np.float64)
    if len(pts) == 0:
        raise LabelError(f"{path}: expected a point cloud with points, read none")
    colors = None
    if pc.has_colors():
        colors = np.clip(np.asarray(pc.colors) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    known = np.ones(len(pts), bool)
    source: dict[str, Any] = {"kind": "file", "path": str(path), "file_sha256": sha256_file(path)}
    if interior is None:
        poses = np.asarray(cameras or [], np.float64).reshape(-1, 4, 4)
        faces = model_faces(pts, poses[:, :3, 3])
        if frame_points is not None:
            faces = place_missing_faces(faces, frame_points, poses[:, :3, 2])
        interior = faces.interior
        seen = None
        if frame_points is not None and frame_colors is not None:
            seen = face_colors(faces, frame_points, frame_colors)
        extra, extra_rgb, extra_known = complete_faces(
            pts, faces, config.pipeline3d.model_voxel_m, seen
        )
        pts = np.concatenate([pts, extra])
        known = np.concatenate([known, extra_known])
        if colors is not None:
            colors = np.concatenate([colors, extra_rgb])
        source["interior_from"] = "model"
        source["faces"] = faces.to_dict()
    else:
        source["interior_from"] = "config" if config.interior is not None else "workcell"
    model = _finish(pts, T_world_workcell, interior, config, source)
    model.colors, model.known = colors, known
    return model


# ---- fused from the background pass ------------------------------------------------------


def fuse_points(
    clouds: list[np.ndarray],
    voxel: float,
    min_points: int = MIN_VOXEL_POINTS,
    colors: list[np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """(N, 3) means of the voxels of the concatenated clouds that hold >= min_points, and
    with `colors` ((n_i, 3) uint8 RGB per cloud) the (N, 3) uint8 mean colour of each."""
    pts = np.concatenate(clouds) if clouds else np.zeros((0, 3))
    if len(pts) == 0:
        return pts, None if colors is None else np.zeros((0, 3), np.uint8)
    lo = pts.min(axis=0)
    ijk = np.floor((pts - lo) / voxel).astype(np.int64)
    dims = ijk.max(axis=0) + 1
    keys = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    uniq, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    keep = counts >= min_points
    means = _voxel_sums(inverse, pts, len(uniq))[keep] / counts[keep, None]
    if colors is None:
        return means, None
    rgb = _voxel_sums(inverse, np.concatenate(colors).astype(np.float64), len(uniq))
    return means, np.clip(rgb[keep] / counts[keep, None] + 0.5, 0, 255).astype(np.uint8)


def _voxel_sums(inverse: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """(n, 3) sums of the (N, 3) `values` by voxel index `inverse`: np.bincount per column
    adds in the points' order as np.add.at did (the same float sums), 3x faster on 300k."""
    return np.stack([np.bincount(inverse, values[:, k], n) for k in range(3)], axis=1)


def frame_cloud(
    depth: np.ndarray, K: Any, T_model_camera: np.ndarray, stride: int = 1,
    where: np.ndarray | None = None,
) -> np.ndarray:  # fmt: skip
    """(N, 3) float64 model-frame points of every `stride`-th valid-depth pixel (and only
    where `where`, an (H, W) bool, is set); lens distortion removed. `cloud_colors` gives
    the same pixels' colours, in the same order."""
    d = depth[::stride, ::stride]
    ok = d > 0
    if where is not None:
        ok &= where[::stride, ::stride]
    v, u = np.nonzero(ok)
    z = d[v, u].astype(np.float64)
    xy = K.normalized()[v * stride, u * stride]
    pc = np.column_stack([xy[:, 0] * z, xy[:, 1] * z, z])
    return pc @ T_model_camera[:3, :3].T + T_model_camera[:3, 3]


def cloud_colors(
    color: np.ndarray, depth: np.ndarray, stride: int = 1, where: np.ndarray | None = None
) -> np.ndarray:
    """(N, 3) uint8 RGB of the pixels `frame_cloud` makes points of (same arguments)."""
    ok = depth[::stride, ::stride] > 0
    if where is not None:
        ok &= where[::stride, ::stride]
    return color[::stride, ::stride][ok]


HOLE_FILL_PX = 6  # at 640 px wide: depth holes this close to valid depth are surface


def fill_small_holes(depth: np.ndarray, max_px: int = HOLE_FILL_PX) -> np.ndarray:
    """(H, W) depth with its small holes (every pixel within max_px, scaled to the image
    width, of a valid one) filled from the surrounding depth (cv2.inpaint, Telea): the
    sensor's holes along edges and on dark or shiny spots of the empty workcell are surface,
    not free space. Large regions without return stay empty. The inpainting runs on 16-bit
    depth (steps of 0.1 mm, coarser beyond 6.5 m): OpenCV's Telea on float32 fills the holes
    of the ARC 2017 tote, 0.29 to 0.76 m away, with -1.2 to 2.6 m."""
    hole = depth <= 0
    top = float(depth.max())
    if not hole.any() or top <= 0:
        return depth
    r = max(int(round(max_px * depth.shape[1] / 640)), 1)
    dist = cv2.distanceTransform(hole.astype(np.uint8), cv2.DIST_L2, 3)
    small = hole & (dist <= r)
    step = max(top / 65000.0, 1e-4)
    units = np.rint(np.maximum(depth, 0) / step).astype(np.uint16)
    filled = cv2.inpaint(units, hole.astype(np.uint8), r, cv2.INPAINT_TELEA)
    return np.where(small, filled.astype(np.float32) * np.float32(step), depth).astype(np.float32)


def smooth_surface(depth: np.ndarray) -> np.ndarray:
    """(H, W) depth of one background frame with its noise smoothed along the surfaces and
    not across depth edges (a 5 x 5 bilateral filter whose range term is 5 mm: the sensor's
    noise is a few mm, a depth edge is centimetres), so a single-view model is as smooth as
    a fused one. Holes (0) stay holes: they differ from any surface by far more than 5 mm."""
    smoothed = cv2.bilateralFilter(depth.astype(np.float32), 5, 0.005, 2.0)
    return np.where(depth > 0, smoothed, 0.0).astype(np.float32)


def _model_inputs(session: Session, views: list[int] | None) -> list[Any]:
    captures = session.captures(BACKGROUND)
    if views is not None:
        captures = [c for c in captures if c.view in views]
    return captures


def session_cache_key(session: Session, config: LabelerConfig, view: int | None = None) -> str:
    c3 = config.pipeline3d
    inputs = [
        (c.view, c.sha256.get("color", ""), c.sha256.get("depth", ""), c.T_world_camera.tolist())
        for c in _model_inputs(session, None if view is None else [view])
    ]
    blob = canonical_json(
        {
            "version": LABELER_VERSION,
            "format": CACHE_FORMAT,
            "inputs": inputs,
            "workcell": session.meta.get("workcell", {}),
            "model_voxel_m": c3.model_voxel_m,
            "field": [c3.field_voxel_m, c3.field_clamp_m, c3.field_margin_m],
            "interior": config.interior,
            "margins": [c3.interior_margin_m, config.open_faces_margin_m],
            "surface_box_margin_m": c3.surface_box_margin_m,
        }
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def build_from_session(
    session: Session, config: LabelerConfig, stride: int = 1, view: int | None = None
) -> BackgroundModel:
    """Fuse the background frames of a session (points of every `stride`-th pixel): all of
    them in the workcell frame (or the world frame when the workcell's pose is unknown), or,
    with `view`, that view's frame alone (a session without camera poses: each view is its
    own world, its camera frame)."""
    captures = _model_inputs(session, None if view is None else [view])
    if not captures:
        where = "" if view is None else f" of view-{view:02d}"
        raise LabelError(
            f"{session.path}: no background frames{where} to fuse a background model from; "
            "give a pre-scanned model (--model FILE, or config model_file)"
        )
    T_world_workcell = session.workcell_pose
    interior = interior_box(session.meta, config) if T_world_workcell is not None else None
    if T_world_workcell is None:
        T_world_workcell = np.eye(4)
    T_wc_world = invert(T_world_workcell)
    clouds, rgbs, surfaces, depths = [], [], [], []
    for c in captures:
        try:
            frame = session.read_frame(c)
        except SessionError as e:
            raise LabelError(f"background model: {e}") from None
        depths.append((frame.depth, frame.intrinsics, c.T_world_camera))
        T = T_wc_world @ c.T_world_camera
        # one view alone: its depth holes are holes in the model (no other view fills them),
        # which would make the same surface seen in the object frame look like an object, and
        # its noise is the model's (no other view averages it): fill and smooth the surface
        depth = frame.depth if view is None else smooth_surface(fill_small_holes(frame.depth))
        clouds.append(frame_cloud(depth, frame.intrinsics, T, stride))
        rgbs.append(cloud_colors(frame.color, depth, stride))
        if interior is None:
            from labeler.roi import surface_roi

            roi = surface_roi(frame.depth)
            if roi is not None:
                surfaces.append(frame_cloud(frame.depth, frame.intrinsics, T, 2, roi))
    # a voxel of a fused model needs MIN_VOXEL_POINTS frame points (drops flying pixels seen
    # by one view only); one view's model keeps every voxel it saw
    pts, colors = fuse_points(
        clouds, config.pipeline3d.model_voxel_m, MIN_VOXEL_POINTS if view is None else 1, rgbs
    )
    source: dict[str, Any] = {
        "kind": "fused",
        "frames": len(captures),
        "model_voxel_m": config.pipeline3d.model_voxel_m,
        "frame": "workcell" if session.workcell_pose is not None else "world",
    }
    if view is not None:
        source.update(view=view, frame="camera")
    if interior is None:
        interior = surface_interior(surfaces, config)
        source["interior_from"] = "background"
    else:
        source["interior_from"] = "config" if config.interior is not None else "workcell"
    model = _finish(pts, T_world_workcell, interior, config, source, colors)
    model.source["background_residual_m"] = background_residuals(depths, model, config)
    if view is None:  # every background frame of the session went into the model
        offset, evidence = measure_projector_offset([d for d, _, _ in depths], depths[0][1].fx)
        model.source["projector"] = {"offset_m": offset, **evidence}
    else:  # one view's frame: the projector is the session's one sensor's, seen in all views
        model.source["projector"] = session_projector(session)
    return model


def session_projector(session: Session, use_cache: bool = True) -> dict[str, Any]:
    """The depth sensor's projector measured on every frame of the session's background pass
    (labeler.projector_shadows): {"offset_m": m or None, "runs", "share"}; cached in
    <session>/cache/projector-<key>.json. One view alone may show too few depth edges, or
    only the holes along a wall it sees edge-on, all on one side."""
    captures = session.captures(BACKGROUND)
    key = hashlib.sha256(
        canonical_json([[c.view, c.sha256.get("depth", "")] for c in captures]).encode()
    ).hexdigest()[:16]
    path = session.path / CACHE_DIR / f"projector-{key}.json"
    if use_cache and path.is_file():
        return dict(json.loads(path.read_text()))
    depths = []
    for c in captures:
        try:
            depths.append(session.read_frame(c).depth)
        except SessionError as e:
            raise LabelError(f"background frames: {e}") from None
    offset, evidence = measure_projector_offset(depths, session.intrinsics.fx)
    record = {"offset_m": offset, **evidence}
    if use_cache:
        atomic_write_bytes(path, json.dumps(record).encode())
    return record


def background_residuals(
    depths: list[tuple[np.ndarray, Any, np.ndarray]], model: BackgroundModel, config: LabelerConfig
) -> list[float]:
    """Each background frame's residual against the model fused from them ((depth, K,
    T_world_camera) per frame; the statistic that decides ICP, on the same subsampled
    points): what "not moved" looks like with this sensor's noise, this model's voxels and
    this arm's repeatability."""
    from labeler.pipeline3d import background_residual, camera_points

    S = model.field.T_voxel_model
    near = min(2.5 * config.pipeline3d.fg_distance_m, 0.9 * model.field.clamp)
    out = []
    for depth, K_full, T_world_camera in depths:
        step = config.fuse.coarse_step(depth.shape[1])
        K = K_full.scaled(step)
        cam, _, _ = camera_points(np.ascontiguousarray(depth[::step, ::step]), K)
        T = S @ model.T_workcell_world @ T_world_camera
        q = cv2.transform(cam, T[:3].astype(np.float32))
        res, _ = background_residual(model.field.lookup_voxels(q), near)
        out.append(round(float(res), 6) if np.isfinite(res) else 0.0)
    return out


def _capture_cloud(
    session: Session, capture: Any, T_model_camera: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) model-frame points of every 4th valid pixel of a capture and their (N, 3)
    uint8 colours (none if unreadable)."""
    try:
        frame = session.read_frame(capture)
    except SessionError:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    return (
        frame_cloud(frame.depth, frame.intrinsics, T_model_camera, 4),
        cloud_colors(frame.color, frame.depth, 4),
    )


def workcell_pose(session: Session) -> np.ndarray:
    """(4, 4) T_world_workcell; the identity (the model lives in the world frame) when the
    session does not know it."""
    try:
        T = session.workcell_pose
    except SessionError as e:
        raise LabelError(str(e)) from None
    return np.eye(4) if T is None else T


def load_background_model(
    session: Session, config: LabelerConfig, use_cache: bool = True, view: int | None = None
) -> BackgroundModel:
    """The session's background model: config.model_file when set, else fused from the
    background pass (cached in <session>/cache/background-<key>.npz). `view`: the model of
    that view alone, in its camera frame (sessions without camera poses)."""
    if config.model_file:
        T_world_workcell = workcell_pose(session)
        T_wc_world = invert(T_world_workcell)
        captures = session.captures()
        cameras = [T_wc_world @ c.T_world_camera for c in captures]
        interior = interior_box(session.meta, config)
        points = colors = None
        if interior is None:  # the model's missing faces are placed where the frames see them
            clouds = [_capture_cloud(session, c, T_wc_world @ c.T_world_camera) for c in captures]
            points = np.concatenate([p for p, _ in clouds])
            colors = np.concatenate([c for _, c in clouds])
        return load_model_file(
            Path(config.model_file), T_world_workcell, interior, config, cameras, points, colors
        )
    key = session_cache_key(session, config, view)
    name = f"background-{key}.npz" if view is None else f"background-{key}-view-{view:02d}.npz"
    path = session.path / CACHE_DIR / name
    if use_cache and path.is_file():
        return BackgroundModel.from_bytes(path.read_bytes(), str(path))
    model = build_from_session(session, config, view=view)
    model.source["cache"] = str(path.relative_to(session.path))
    if use_cache:
        atomic_write_bytes(path, model.to_bytes())
    return model
