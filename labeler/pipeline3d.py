"""pipeline3d: frame points to the workcell frame, ICP to the background model when the
background moved, distance to the model from the precomputed field, back to a mask.

The frame's points go to workcell coordinates with T_workcell_camera = inv(T_world_workcell)
@ T_world_camera. If their median distance to the model (over the points that are near it)
is above the noise, the background moved: point-to-plane ICP (legacy Open3D, Tukey loss,
coarse-to-fine correspondence distances) seeded with the arm's pose aligns them. The
alignment is checked: enough overlap (fitness), a small residual (RMSE), a plausible motion,
and the normal matrix's conditioning: along a direction the surfaces in view do not pin
down (sliding along two parallel walls, across a floor seen alone), the correction is taken
out and the arm's pose kept there. A point farther
from the model than max(fg_distance_m, noise_k * sigma) and inside the keep box is
foreground; the points are pixels, so the mask comes directly from them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import cv2
import numpy as np

from labeler.background import BackgroundModel
from labeler.config import Pipeline3DConfig
from robot_io.poses import rotation_angle
from robot_io.types import Intrinsics, RGBDFrame


@dataclass
class Result3D:
    """mask: (H, W) bool foreground (densified over depth holes, cleaned).
    evidence: (H, W) float32, > 0 foreground, < 0 background, 0 = no depth (undecided);
    in units of the threshold: (distance - thr) / thr, -1 outside the keep box.
    valid: (H, W) bool pixels with depth. distance: (H, W) float32 m (0 without depth).
    T_correction: (4, 4) ICP correction in the workcell frame (identity if not run/refused).
    """

    mask: np.ndarray
    evidence: np.ndarray
    valid: np.ndarray
    distance: np.ndarray
    T_correction: np.ndarray
    stats: dict[str, Any] = field(default_factory=dict)
    failure: str | None = None
    timing_ms: dict[str, float] = field(default_factory=dict)
    absent: bool = False  # no 3D pipeline ran (no background model): evidence is all 0
    outside: np.ndarray | None = None  # (H, W) bool: valid-depth points outside the keep box

    @classmethod
    def without_model(cls, depth: np.ndarray) -> Result3D:
        """The 3D result of a view labeled without a background model: no evidence, only
        which pixels have depth (so the fusion still knows where 2D alone must decide)."""
        z = np.zeros(depth.shape, np.float32)
        return cls(
            np.zeros(depth.shape, bool), z, depth > 0, z, np.eye(4), {"ran": False}, absent=True
        )

    def silence(self, where: np.ndarray) -> None:
        """No foreground evidence at these (H, W) pixels (the model did not see them)."""
        self.mask &= ~where
        np.minimum(self.evidence, 0.0, out=self.evidence, where=where)
        self.stats["silenced_px"] = int(where.sum())


@lru_cache(maxsize=8)
def _rays(K: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """(H*W,) float32 x/z and y/z of every pixel center, row-major."""
    xy = K.normalized().astype(np.float32)  # lens distortion removed (Intrinsics.normalized)
    return np.ascontiguousarray(xy[..., 0].ravel()), np.ascontiguousarray(xy[..., 1].ravel())


def camera_points(depth: np.ndarray, K: Intrinsics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 1, 3) float32 camera-frame points of the valid-depth pixels, their (N,) flat pixel
    indices and (N,) depths (m)."""
    flat = depth.ravel()
    idx = np.flatnonzero(flat > 0)
    z = flat[idx]
    rx, ry = _rays(K)
    cam = np.empty((len(idx), 1, 3), np.float32)
    cam[:, 0, 0] = rx[idx] * z
    cam[:, 0, 1] = ry[idx] * z
    cam[:, 0, 2] = z
    return cam, idx, z


def transform_points(pts: np.ndarray, T: np.ndarray) -> np.ndarray:
    """(N, 3) float32 points moved by a (4, 4) pose (cv2.transform: much faster than a
    NumPy (N, 3) @ (3, 3) product)."""
    if len(pts) == 0:
        return np.zeros((0, 3), np.float32)
    out = cv2.transform(
        np.ascontiguousarray(pts, np.float32).reshape(-1, 1, 3), T[:3].astype(np.float32)
    )
    return out.reshape(-1, 3)


def frame_points(
    depth: np.ndarray, K: Intrinsics, T_model_camera: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 3) float32 model-frame points of the valid-depth pixels, their (N,) flat pixel
    indices and (N,) depths (m)."""
    cam, idx, z = camera_points(depth, K)
    return transform_points(cam, T_model_camera), idx, z


def inside_box(pts: np.ndarray, box: np.ndarray) -> np.ndarray:
    """(N,) bool: (N, 3) or (N, 1, 3) points strictly inside the (2, 3) box."""
    q = np.ascontiguousarray(pts, np.float32).reshape(-1, 1, 3)
    lo = tuple(float(v) for v in np.nextafter(box[0].astype(np.float32), np.float32(np.inf)))
    hi = tuple(float(v) for v in np.nextafter(box[1].astype(np.float32), np.float32(-np.inf)))
    return cv2.inRange(q, lo, hi).reshape(-1) > 0


def background_residual(dist: np.ndarray, near: float) -> tuple[float, float]:
    """(mean distance of the points within `near` of the model, fraction of such points).
    The mean, not the median: field distances are quantised to voxel steps, and a workcell
    that slid along its big surfaces only raises the tail."""
    m = dist < near
    if not m.any():
        return float("inf"), 0.0
    return float(dist[m].mean()), int(np.count_nonzero(m)) / m.size


@dataclass
class NormalMatrix:
    """The scaled point-to-plane normal matrix (6x6, trace 2) of a set of correspondences.

    Each correspondence contributes J = [((p - c) x n) / L, n] with c the centroid and L the
    RMS radius of the points: rotation and translation in comparable units. A direction
    the correspondences do not constrain (sliding along parallel walls) gives an eigenvalue
    near 0; a well-constrained alignment has every eigenvalue a fair share of the trace.
    eigs ascending, vectors[:, i] the direction of eigs[i] in (L * rotation, translation).
    """

    eigs: np.ndarray
    vectors: np.ndarray
    centroid: np.ndarray
    radius: float

    @classmethod
    def of(cls, src: np.ndarray, normals: np.ndarray) -> NormalMatrix:
        if len(src) < 6:
            return cls(np.zeros(6), np.eye(6), np.zeros(3), 1.0)
        c = src.mean(axis=0)
        q = src - c
        L = float(np.sqrt((q**2).sum(axis=1).mean())) or 1.0
        J = np.hstack([np.cross(q, normals) / L, normals])
        eigs, vectors = np.linalg.eigh(J.T @ J / len(src))
        return cls(eigs, vectors, c, L)

    def twist(self, T: np.ndarray) -> np.ndarray:
        """T as a 6-vector about the centroid: (L * rotation vector, translation of c)."""
        rotvec = cv2.Rodrigues(np.ascontiguousarray(T[:3, :3]))[0].ravel()
        c = self.centroid
        return np.concatenate([self.radius * rotvec, T[:3, :3] @ c + T[:3, 3] - c])

    def pose(self, x: np.ndarray) -> np.ndarray:
        """The inverse of twist: the rigid motion of a 6-vector about the centroid."""
        R = cv2.Rodrigues(np.ascontiguousarray(x[:3] / self.radius))[0]
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = self.centroid + x[3:] - R @ self.centroid
        return T

    def constrained(self, T: np.ndarray, min_eig: float) -> tuple[np.ndarray, int]:
        """T with its motion along the directions weaker than min_eig taken out (there the
        arm's pose is kept: the surfaces in view cannot say how far to slide), and how many
        of the six directions are kept."""
        keep = self.vectors[:, self.eigs >= min_eig]
        return self.pose(keep @ (keep.T @ self.twist(T))), int(keep.shape[1])


def run_icp(
    pts: np.ndarray, model: BackgroundModel, cfg: Pipeline3DConfig
) -> tuple[np.ndarray, dict[str, Any], str | None]:
    """Align (N, 3) model-frame frame points to the model. Returns (T_correction, stats,
    failure reason or None). T_correction is the identity when the alignment is refused."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    target = model.icp_target(cfg.icp_voxel_m)
    lo, hi = model.field.origin, model.field.upper
    near = pts[np.all((pts > lo) & (pts < hi), axis=1)]
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(near.astype(np.float64)))
    source = source.voxel_down_sample(cfg.icp_voxel_m)
    stats: dict[str, Any] = {"icp_ran": True, "icp_points": len(source.points)}
    if len(source.points) < 50:
        return (
            np.eye(4),
            stats,
            f"ICP did not converge: only {len(source.points)} frame points near the model",
        )
    T = np.eye(4)
    result = None
    for max_corr in cfg.icp_max_corr_m:
        est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=max_corr))
        result = reg.registration_icp(
            source,
            target,
            max_corr,
            T,
            est,
            reg.ICPConvergenceCriteria(
                relative_fitness=cfg.icp_relative_change,
                relative_rmse=cfg.icp_relative_change,
                max_iteration=cfg.icp_iterations,
            ),
        )
        T = np.asarray(result.transformation)
    assert result is not None
    corr = np.asarray(result.correspondence_set)
    src = np.asarray(source.points)
    src_t = src @ T[:3, :3].T + T[:3, 3]
    H = NormalMatrix.of(
        src_t[corr[:, 0]] if len(corr) else src_t[:0],
        np.asarray(target.normals)[corr[:, 1]] if len(corr) else src_t[:0],
    )
    eig = H.eigs
    motion = float(np.linalg.norm(T[:3, 3]))
    angle = float(np.degrees(rotation_angle(np.eye(4), T)))
    stats.update(
        icp_fitness=round(float(result.fitness), 4),
        icp_rmse=round(float(result.inlier_rmse), 5),
        icp_translation_m=[round(float(v), 5) for v in T[:3, 3]],
        icp_rotation_deg=round(angle, 3),
        icp_min_eig=round(float(eig[0]), 4),
    )
    if result.fitness < cfg.icp_min_fitness or result.inlier_rmse > cfg.icp_max_rmse_m:
        return (
            np.eye(4),
            stats,
            f"ICP did not converge: fitness {result.fitness:.2f} (need >= {cfg.icp_min_fitness}), "
            f"rmse {result.inlier_rmse * 1000:.1f} mm (need <= {cfg.icp_max_rmse_m * 1000:.1f} mm)",
        )
    if motion > cfg.icp_max_motion_m:
        return (
            np.eye(4),
            stats,
            f"ICP did not converge: it moved the frame {motion * 1000:.0f} mm (expected at most "
            f"{cfg.icp_max_motion_m * 1000:.0f} mm)",
        )
    stats["icp_degenerate"] = bool(eig[0] < cfg.icp_degenerate_eig)
    if not stats["icp_degenerate"]:
        return T, stats, None
    # a view of mostly one plane (a floor) or of two parallel walls pins some directions
    # down and not others: keep ICP's correction along the first, the arm's pose along the
    # rest (ICP would slide there by whatever the objects and the noise pull it)
    T, kept = H.constrained(T, cfg.icp_degenerate_eig)
    stats["icp_constrained_dof"] = kept
    if kept == 0:
        return (
            np.eye(4),
            stats,
            f"ICP alignment refused as degenerate: largest normal-matrix eigenvalue "
            f"{eig[-1]:.3f} < {cfg.icp_degenerate_eig} (the surfaces in view pin no "
            "direction of the motion down)",
        )
    angle = float(np.degrees(rotation_angle(np.eye(4), T)))
    stats.update(
        icp_translation_m=[round(float(v), 5) for v in T[:3, 3]], icp_rotation_deg=round(angle, 3)
    )
    return T, stats, None


def densify_window(valid_fraction: float, cfg: Pipeline3DConfig) -> int:
    """The window (odd, px) of the 3D vote over depth holes: 3 px for dense depth (< 5 %
    holes), else densify_px, grown until it holds densify_min_valid valid pixels on
    average (a sensor whose depth has a regular grid of holes, 70 % of the pixels, needs a
    wider window than one with holes along edges only)."""
    if valid_fraction > 0.95:
        return min(cfg.densify_px, 3)
    k = cfg.densify_px
    while k < 15 and k * k * max(valid_fraction, 1e-3) < cfg.densify_min_valid:
        k += 2
    return k


def densify(sparse: np.ndarray, valid: np.ndarray, k: int, vote: float = 0.5) -> np.ndarray:
    """(H, W) bool: at least `vote` of the valid pixels in a k x k window are foreground
    (fills the holes of sparse depth; a median-like smoothing of dense depth)."""
    if k <= 1:
        return sparse.copy()
    f = sparse.astype(np.float32)
    v = valid.astype(np.float32)
    num = cv2.boxFilter(f, -1, (k, k), normalize=False)
    den = cv2.boxFilter(v, -1, (k, k), normalize=False)
    return (num > np.float32(vote) * den) & (den > 0)


def clean_mask(mask: np.ndarray, open_px: int, close_px: int, min_area: int) -> np.ndarray:
    """Opening, closing, then drop components below min_area pixels."""
    m = mask.astype(np.uint8)
    if open_px > 0:
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, _disk(open_px))
    if close_px > 0:
        m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, _disk(close_px))
    if min_area > 1:
        n, lab, st, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
        if n > 1:
            keep = np.zeros(n, bool)
            keep[1:] = st[1:, cv2.CC_STAT_AREA] >= min_area
            return keep[lab]
    return m.astype(bool)


@lru_cache(maxsize=16)
def _disk(r: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def depth_sigma(z: np.ndarray, a: float, b: float) -> np.ndarray:
    """RealSense-like depth noise (m): a + b z^2."""
    return a + b * z * z


@dataclass
class Aligned3D:
    """The frame's points against the model, before the foreground decision: idx (N,) flat
    pixel indices, z (N,) depths, q (N, 1, 3) padded-voxel coordinates, dist (N,) m."""

    shape: tuple[int, int]
    idx: np.ndarray
    z: np.ndarray
    q: np.ndarray
    dist: np.ndarray
    T_correction: np.ndarray
    stats: dict[str, Any]
    failure: str | None
    timing_ms: dict[str, float]


def settled_on_model(before: float, after: float, trigger: float, cfg: Pipeline3DConfig) -> bool:
    """Whether an aligned frame lies on the model: its residual (m) within what a still
    background gives (the trigger), or within icp_settled_factor of it and less than half
    the residual before the alignment (the aligned points fall between the field's voxel
    steps elsewhere than the background frames' did). Farther off, ICP slid or fit the
    objects: that is not the background's motion."""
    return after <= trigger or (after <= cfg.icp_settled_factor * trigger and after < 0.5 * before)


def align3d(
    frame: RGBDFrame,
    model: BackgroundModel,
    cfg: Pipeline3DConfig,
    force_icp: bool = False,
    icp_frame: RGBDFrame | None = None,
) -> Aligned3D:
    """Frame points to the model frame (ICP when the background moved, or forced), their
    distances. icp_frame: a denser view of the same frame to take the ICP points from (the
    alignment itself is voxel-filtered, but a sparse subsample thins thin structures)."""
    t0 = time.perf_counter()
    timing: dict[str, float] = {}
    K = frame.intrinsics
    if frame.T_world_camera is None:
        raise ValueError("pipeline3d needs the frame's T_world_camera")
    T_model_camera = model.T_workcell_world @ frame.T_world_camera
    S = model.field.T_voxel_model
    cam, idx, z = camera_points(frame.depth, K)
    q = cv2.transform(cam, (S @ T_model_camera)[:3].astype(np.float32))
    t1 = time.perf_counter()
    timing["points"] = (t1 - t0) * 1000
    dist = model.field.lookup_voxels(q)
    t2 = time.perf_counter()
    timing["distance"] = (t2 - t1) * 1000
    near = min(2.5 * cfg.fg_distance_m, 0.9 * model.field.clamp)
    res0, frac0 = background_residual(dist, near)
    stats: dict[str, Any] = {
        "points": int(len(idx)),
        "residual_m": round(res0, 5),
        "near_fraction": round(frac0, 4),
        "icp_ran": False,
    }
    failure = None
    T_corr = np.eye(4)
    trigger = model.icp_trigger(cfg)
    stats["icp_trigger_m"] = round(trigger, 5)
    run = cfg.icp == "always" or (cfg.icp == "auto" and (force_icp or res0 > trigger))
    stats["icp_forced"] = bool(force_icp and run and res0 <= trigger)
    if run and len(idx):
        if icp_frame is not None:
            cam_i, _, _ = camera_points(icp_frame.depth, icp_frame.intrinsics)
            pts = transform_points(cam_i, T_model_camera)
        else:
            pts = transform_points(cam, T_model_camera)
        T_corr, icp_stats, failure = run_icp(pts, model, cfg)
        stats.update(icp_stats)
        if failure is None:
            q1 = cv2.transform(cam, (S @ T_corr @ T_model_camera)[:3].astype(np.float32))
            dist1 = model.field.lookup_voxels(q1)
            res1, frac1 = background_residual(dist1, near)
            stats.update(residual_after_m=round(res1, 5), near_fraction_after=round(frac1, 4))
            if settled_on_model(res0, res1, trigger, cfg):
                q, dist = q1, dist1
            else:
                # an alignment that leaves the frame farther from the model than a still
                # background is not the background's motion (ICP slid or fit the objects)
                failure = (
                    f"ICP did not converge: the aligned frame is still {res1 * 1000:.1f} mm off "
                    f"the model (a still background: <= {trigger * 1000:.1f} mm)"
                )
                T_corr = np.eye(4)
        timing["icp"] = (time.perf_counter() - t2) * 1000
    return Aligned3D((K.height, K.width), idx, z, q, dist, T_corr, stats, failure, timing)


def align_view(
    depth: np.ndarray,
    K: Intrinsics,
    T_model_camera: np.ndarray,
    model: BackgroundModel,
    T_correction: np.ndarray,
    stats: dict[str, Any] | None = None,
) -> Aligned3D:
    """Aligned3D of a view (a subsampled frame or a crop, with its own intrinsics) under a
    known ICP correction: points and distances only."""
    t0 = time.perf_counter()
    S = model.field.T_voxel_model
    cam, idx, z = camera_points(depth, K)
    q = cv2.transform(cam, (S @ T_correction @ T_model_camera)[:3].astype(np.float32))
    dist = model.field.lookup_voxels(q)
    timing = {"points_distance": (time.perf_counter() - t0) * 1000}
    H, W = depth.shape
    return Aligned3D((H, W), idx, z, q, dist, T_correction, dict(stats or {}), None, timing)


def decide3d(
    a: Aligned3D,
    model: BackgroundModel,
    cfg: Pipeline3DConfig,
    noise: tuple[float, float] = (0.0008, 0.002),
    image_px: int | None = None,
    make_mask: bool = True,
    misfit_m: float = 0.0,
    noise_map: np.ndarray | None = None,
) -> Result3D:
    """Foreground points: inside the keep box and farther from the model than
    max(fg_distance_m, noise_k * sigma(z)) + misfit_m (how much farther this frame's
    background points sit from the model than the background pass's did: a pre-scanned
    model's own error, a pose error); then the mask (densified, cleaned). image_px: the full
    frame's pixel count in this view's pixels (component sizes are fractions of it; default:
    this view's size). noise_map: (H, W) b per pixel instead of noise[1] (None: noise[1])."""
    t3 = time.perf_counter()
    H, W = a.shape
    S = model.field.T_voxel_model
    b = noise[1] if noise_map is None else noise_map.ravel()[a.idx]
    thr = np.maximum(
        np.float32(cfg.fg_distance_m),
        np.float32(cfg.noise_k) * depth_sigma(a.z, noise[0], b).astype(np.float32),
    )
    if misfit_m > 0:
        thr += np.float32(misfit_m)
    kb = model.keep_box
    inside = inside_box(a.q, np.array([S[:3, :3] @ kb[0] + S[:3, 3], S[:3, :3] @ kb[1] + S[:3, 3]]))
    ev = np.where(inside, (a.dist - thr) / thr, np.float32(-1.0))
    evidence = np.zeros(H * W, np.float32)
    evidence[a.idx] = np.clip(ev, -1.0, 4.0)
    evidence = evidence.reshape(H, W)
    dist_img = np.zeros(H * W, np.float32)
    dist_img[a.idx] = np.where(inside, a.dist, 0.0)
    dist_img = dist_img.reshape(H, W)
    valid = np.zeros(H * W, bool)
    valid[a.idx] = True
    valid = valid.reshape(H, W)
    outside = np.zeros(H * W, bool)
    outside[a.idx] = ~inside
    outside = outside.reshape(H, W)
    sparse = evidence > 0
    k = densify_window(int(np.count_nonzero(valid)) / valid.size if valid.size else np.nan, cfg)
    mask = densify(sparse, valid, k, cfg.densify_vote)
    if make_mask:
        area = H * W if image_px is None else image_px
        mask = clean_mask(mask, cfg.open_px, cfg.close_px, int(cfg.min_component_frac * area))
    timing = dict(a.timing_ms)
    timing["mask"] = (time.perf_counter() - t3) * 1000
    stats = {**a.stats, "pixels": int(np.count_nonzero(mask))}
    return Result3D(
        mask, evidence, valid, dist_img, a.T_correction, stats, a.failure, timing, outside=outside
    )


def pipeline3d(
    frame: RGBDFrame,
    model: BackgroundModel,
    cfg: Pipeline3DConfig,
    noise: tuple[float, float] = (0.0008, 0.002),
) -> Result3D:
    """The 3D foreground of one frame against the background model."""
    return decide3d(align3d(frame, model, cfg), model, cfg, noise)


def T_correction_world(model: BackgroundModel, T_corr: np.ndarray) -> np.ndarray:
    """The ICP correction expressed in the world frame (for reports)."""
    return model.T_world_workcell @ T_corr @ model.T_workcell_world


# gaps of up to BRIDGE_PX pixels between two valid depths that agree (within BRIDGE_REL of
# the range, and BRIDGE_M) are surface: a sensor whose depth is re-projected into the colour
# camera leaves such lines of holes in a regular grid; an occluding edge's holes lie between
# depths that do not agree and stay holes
BRIDGE_PX = 2
BRIDGE_REL = 0.01
BRIDGE_M = 0.005


def bridge_gaps(depth: np.ndarray, max_gap: int = BRIDGE_PX) -> np.ndarray:
    """(H, W) depth with the short gaps of each row and column between agreeing valid depths
    filled by linear interpolation; everything else unchanged."""
    out = depth.copy()
    for axis in (1, 0):
        d = out if axis == 1 else out.T
        filled = d.copy()
        W = d.shape[1]
        for g in range(1, max_gap + 1):
            if g + 2 > W:
                break
            a = d[:, : W - g - 1]  # valid depth left of the gap
            b = d[:, g + 1 :]  # valid depth right of it
            gap = np.ones_like(a, bool)
            for k in range(1, g + 1):
                gap &= d[:, k : W - g - 1 + k] == 0
            ok = gap & (a > 0) & (b > 0)
            ok &= np.abs(a - b) <= np.maximum(BRIDGE_M, BRIDGE_REL * np.minimum(a, b))
            if not ok.any():
                continue
            rows, cols = np.nonzero(ok)
            for k in range(1, g + 1):
                t = k / (g + 1)
                filled[rows, cols + k] = (1 - t) * a[rows, cols] + t * b[rows, cols]
        out = filled if axis == 1 else filled.T.copy()
    return out.astype(np.float32)


def gap_fraction(depth: np.ndarray) -> float:
    """The share of pixels that are 1 px row gaps between two valid depths: ~0 for a sensor
    whose holes are edges and dark or shiny spots, ~0.1-0.2 for one whose depth was
    re-projected into the colour camera (a regular grid of hole lines)."""
    v = depth > 0
    gap = ~v[:, 1:-1] & v[:, :-2] & v[:, 2:]
    return int(np.count_nonzero(gap)) / gap.size if gap.size else float("nan")


GAPPY = 0.02  # above this gap_fraction the depth's grid of hole lines is bridged


def bridged(frame: RGBDFrame | None) -> RGBDFrame | None:
    """The frame with the gaps of its depth bridged (bridge_gaps) when its depth has a grid
    of hole lines (gap_fraction > GAPPY); else the frame itself."""
    if frame is None or gap_fraction(frame.depth) <= GAPPY:
        return frame
    import dataclasses

    return dataclasses.replace(frame, depth=bridge_gaps(frame.depth))
