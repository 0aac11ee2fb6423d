"""The workcell's pose in the world: register a workcell model to the background cloud.

    points, normals = model_points("sim", spec)          # or "box", "box:0.6,0.4,0.2", a .ply
    fit = register_workcell(cloud_world, points, normals, T_prior=spec.T_world_workcell)
    fit.T_world_workcell, fit.fitness, fit.rmse_mm

The model is in the workcell frame (robot_io.types.WorkcellSpec: origin at the center of the
interior floor, x across, y away from the robot, z up): the simulator's faces, the interior
box of a given size, or a pre-scanned point cloud. Registration: global (FPFH features +
RANSAC, Open3D) and, from the prior pose (where the session thought the workcell was),
point-to-plane ICP coarse to fine; the candidate with the best fitness wins, and between
candidates as good as each other (a tote looks the same turned by 180 degrees) the one
nearest the prior.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from calibration.errors import CalibrationError
from calibration.files import read_json, rigid_pose, write_json
from robot_io.poses import invert, rotation_angle
from robot_io.types import WorkcellSpec

SCHEMA = "robolabel.workcell_pose/1"
SPACING_M = 0.004  # model sampling
CROP_M = 0.08  # model points farther than this outside the cloud's box (prior pose) are left out
# ICP stages, coarse to fine: (correspondence distance, cloud points, iterations). The cloud
# is randomly thinned, not voxel-averaged: voxel means pull a noisy plane toward the voxel
# centers, the same way over a whole flat floor (a bias of tenths of a mm and degree).
ICP_STAGES = ((0.03, 8000, 20), (0.015, 15000, 20), (0.008, 30000, 20), (0.004, 60000, 30))
FEATURE_VOXEL_M = 0.015
MIN_FITNESS = 0.3  # below this share of cloud points on the model, the registration failed
SAME_FITNESS = 0.02  # candidates closer than this in fitness are equally good


def _sample_rect(c, a, b, n, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) grid points of the rectangle c +- a +- b and its normal n repeated."""
    la, lb = 2 * np.linalg.norm(a), 2 * np.linalg.norm(b)
    ua = np.linspace(-1, 1, max(int(la / spacing), 2))
    ub = np.linspace(-1, 1, max(int(lb / spacing), 2))
    A, B = np.meshgrid(ua, ub)
    pts = c + A.reshape(-1, 1) * a + B.reshape(-1, 1) * b
    return pts, np.repeat(np.asarray(n, float)[None], len(pts), axis=0)


def box_faces(kind: str, size: tuple[float, float, float]) -> list[tuple]:
    """(center, half-axis a, half-axis b, inward normal) of the interior faces of a box
    workcell: floor and four walls, plus the ceiling for a shelf bin (its front is open)."""
    W, D, H = size
    X, Y, Z = np.eye(3)
    faces = [
        ((0, 0, 0), W / 2 * X, D / 2 * Y, Z),
        ((-W / 2, 0, H / 2), D / 2 * Y, H / 2 * Z, X),
        ((W / 2, 0, H / 2), D / 2 * Y, H / 2 * Z, -X),
        ((0, D / 2, H / 2), W / 2 * X, H / 2 * Z, -Y),
    ]
    if kind == "shelf_bin":
        faces.append(((0, 0, H), W / 2 * X, D / 2 * Y, -Z))
    else:
        faces.append(((0, -D / 2, H / 2), W / 2 * X, H / 2 * Z, Y))
    return [(np.asarray(c, float), a, b, n) for c, a, b, n in faces]


def model_points(
    model: str, spec: WorkcellSpec, spacing: float = SPACING_M
) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) points and (N, 3) unit normals of a workcell model in the workcell frame.

    model: "sim" (the simulator's faces for spec's kind and size), "box" (the interior box of
    spec.size), "box:W,D,H" (an interior box of that size, m), or a point cloud file
    (.ply/.pcd, workcell frame; normals estimated when it has none)."""
    if model == "sim":
        from robot_io.sim.workcells import build_workcell

        parts = []
        for f in build_workcell(spec).faces:
            n = np.zeros(3)
            n[f.axis] = f.side
            parts.append(_sample_rect(f.c, f.a, f.b, n, spacing))
    elif model == "box" or model.startswith("box:"):
        size = spec.size
        if model.startswith("box:"):
            try:
                size = tuple(float(v) for v in model[4:].split(","))
            except ValueError:
                size = ()
            if len(size) != 3 or min(size) <= 0:
                raise CalibrationError(
                    f"expected a box model as box:W,D,H (interior size in m), got {model!r}"
                )
        parts = [_sample_rect(c, a, b, n, spacing) for c, a, b, n in box_faces(spec.kind, size)]
    else:
        import open3d as o3d

        path = Path(model)
        if not path.is_file():
            raise CalibrationError(
                f"workcell model {model!r}: expected sim, box, box:W,D,H or a .ply/.pcd file"
            )
        pc = o3d.io.read_point_cloud(str(path))
        if not pc.has_points():
            raise CalibrationError(f"{path}: expected a point cloud, read no points")
        pc = pc.voxel_down_sample(spacing)
        if not pc.has_normals():
            pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * spacing, max_nn=30))
        return np.asarray(pc.points), np.asarray(pc.normals)
    pts = np.concatenate([p for p, _ in parts])
    nrm = np.concatenate([n for _, n in parts])
    return pts, nrm


@dataclass
class WorkcellFit:
    """T_world_workcell (4, 4); fitness: share of cloud points within the last ICP distance
    of the model; rmse_mm of those; candidates: every candidate's record; how: which won."""

    T_world_workcell: np.ndarray
    fitness: float
    rmse_mm: float
    how: str
    correction_mm: float
    correction_deg: float
    candidates: list[dict[str, Any]] = field(default_factory=list)

    def describe(self) -> str:
        return (
            f"workcell registered ({self.how}): fitness {self.fitness:.3f}, residual "
            f"{self.rmse_mm:.2f} mm RMS; moved {self.correction_mm:.1f} mm / "
            f"{self.correction_deg:.2f} deg from the session's pose"
        )


def _icp(sources: dict, target, init: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Point-to-plane ICP of the cloud (point count -> thinned cloud) onto the model, coarse
    to fine (ICP_STAGES): (T, fitness, rmse m) of the last stage."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    T = init
    result = None
    for dist, points, iterations in ICP_STAGES:
        est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=dist))
        result = reg.registration_icp(
            sources[points], target, dist, T, est,
            reg.ICPConvergenceCriteria(1e-7, 1e-7, max_iteration=iterations),
        )  # fmt: skip
        T = result.transformation
    return np.asarray(T), float(result.fitness), float(result.inlier_rmse)


def _global(source, target, voxel: float) -> np.ndarray | None:
    """FPFH + RANSAC: (4, 4) source-to-target transform, or None when it finds nothing."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    s = source.voxel_down_sample(voxel)
    t = target.voxel_down_sample(voxel)
    for pc in (s, t):
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel, max_nn=30))
    param = o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100)
    fs, ft = (reg.compute_fpfh_feature(pc, param) for pc in (s, t))
    dist = 1.5 * voxel
    result = reg.registration_ransac_based_on_feature_matching(
        s, t, fs, ft, False, dist, reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
         reg.CorrespondenceCheckerBasedOnDistance(dist)],
        reg.RANSACConvergenceCriteria(50000, 0.999),
    )  # fmt: skip
    if result.fitness <= 0:
        return None
    return np.asarray(result.transformation)


def register_workcell(
    cloud_world: np.ndarray,
    model_pts: np.ndarray,
    model_normals: np.ndarray,
    T_prior: np.ndarray,
    use_global: bool = True,
    seed: int = 0,
) -> WorkcellFit:
    """(4, 4) T_world_workcell that puts the model (workcell frame) on the (N, 3) background
    cloud (world frame); T_prior: the pose the session had (a starting point and, between
    equally good candidates, the tie-break)."""
    import open3d as o3d

    if len(cloud_world) < 1000:
        raise CalibrationError(
            f"expected a background cloud of at least 1000 points, got {len(cloud_world)}"
        )
    o3d.utility.random.seed(seed)
    rng = np.random.default_rng(seed)
    cloud = np.asarray(cloud_world, float)
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud))
    T_prior = np.asarray(T_prior, np.float64)
    # the model near what the cameras saw (under the prior pose): a table or a shelf's
    # face far outside the views only slows every step down
    seen = (
        cloud[:: max(1, len(cloud) // 50000)] @ invert(T_prior)[:3, :3].T + invert(T_prior)[:3, 3]
    )
    lo, hi = seen.min(axis=0) - CROP_M, seen.max(axis=0) + CROP_M
    near = np.all((model_pts >= lo) & (model_pts <= hi), axis=1)
    if near.sum() < 1000:
        near[:] = True
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(model_pts, float)[near]))
    target.normals = o3d.utility.Vector3dVector(np.asarray(model_normals, float)[near])
    starts = [("icp from the session's pose", invert(T_prior))]
    if use_global:
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            G = _global(source, target, FEATURE_VOXEL_M)
        if G is not None:
            starts.append(("global registration + icp", G))
    candidates = []
    sources = {
        n: o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
            cloud[rng.choice(len(cloud), min(n, len(cloud)), replace=False)]))
        for _, n, _ in ICP_STAGES
    }  # fmt: skip
    for how, init in starts:
        T_wc_world, fitness, rmse = _icp(sources, target, init)
        T = invert(T_wc_world)
        candidates.append({
            "how": how, "T_world_workcell": T, "fitness": fitness, "rmse_mm": rmse * 1000,
            "from_prior_mm": float(np.linalg.norm(T[:3, 3] - T_prior[:3, 3])) * 1000,
            "from_prior_deg": float(np.rad2deg(rotation_angle(T, T_prior))),
        })  # fmt: skip
    best_fitness = max(c["fitness"] for c in candidates)
    good = [c for c in candidates if c["fitness"] >= best_fitness - SAME_FITNESS]
    chosen = min(good, key=lambda c: c["from_prior_mm"] + 10 * c["from_prior_deg"])
    if chosen["fitness"] < MIN_FITNESS:
        raise CalibrationError(
            f"workcell registration failed: at best {chosen['fitness']:.0%} of the background "
            f"points lie on the model (need {MIN_FITNESS:.0%}); check the model (--model) and "
            "the workcell kind and size in session.json"
        )
    return WorkcellFit(
        chosen["T_world_workcell"], chosen["fitness"], chosen["rmse_mm"], chosen["how"],
        chosen["from_prior_mm"], chosen["from_prior_deg"],
        [{k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in c.items()}
         for c in candidates],
    )  # fmt: skip


def workcell_pose_record(
    fit: WorkcellFit, spec: WorkcellSpec, extra: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The workcell pose file (`collect --workcell-pose`)."""
    return {
        "schema": SCHEMA,
        "kind": spec.kind,
        "id": spec.id,
        "size": list(spec.size),
        "T_world_workcell": fit.T_world_workcell.tolist(),
        "fitness": fit.fitness,
        "rmse_mm": fit.rmse_mm,
        "how": fit.how,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        **(extra or {}),
    }


def write_workcell_pose_file(path: Path, record: dict[str, Any]) -> None:
    write_json(Path(path), record)


def read_workcell_pose_file(path: Path) -> tuple[np.ndarray, dict[str, Any]]:
    """(4, 4) T_world_workcell of a workcell pose file, and the whole record."""
    path = Path(path)
    d = read_json(path, SCHEMA, "workcell pose file (robolabel calibrate workcell --out)")
    if "T_world_workcell" not in d:
        raise CalibrationError(f"{path}: workcell pose file has no T_world_workcell")
    return rigid_pose(d["T_world_workcell"], f"T_world_workcell in {path}"), d
