"""Intrinsics with lens distortion: rays and projection are inverse, scaling and cropping
keep the distortion, and the simulator's distorted camera puts points where the labeler's
back-projection expects them."""

import numpy as np
import pytest

from robot_io.errors import RobotIOError
from robot_io.types import Intrinsics

DIST = (-0.12, 0.04, 0.0008, -0.0005, -0.01)


def test_project_inverts_rays_with_distortion():
    K = Intrinsics(64, 48, 60.0, 61.0, 31.7, 23.2, DIST)
    rays = K.rays()
    uv = K.project(rays.reshape(-1, 3) * 0.7)  # any depth along the ray
    u, v = np.meshgrid(np.arange(64), np.arange(48))
    assert np.abs(uv[:, 0] - u.ravel()).max() < 1e-6
    assert np.abs(uv[:, 1] - v.ravel()).max() < 1e-6
    # the distortion really bends the rays (barrel: corners pulled in)
    assert np.abs(rays[..., :2] - K.pinhole.rays()[..., :2]).max() > 1e-3


def test_scaled_and_cropped_keep_distortion():
    K = Intrinsics(64, 48, 60.0, 60.0, 32.0, 24.0, DIST)
    half = K.scaled(2)
    assert half.dist == K.dist and (half.width, half.height) == (32, 24)
    # pixel (u, v) of the half image is pixel (2u, 2v) of the full one
    assert np.allclose(half.rays()[5, 7], K.rays()[10, 14])
    crop = K.cropped(10, 8, 40, 30)
    assert np.allclose(crop.rays()[3, 4], K.rays()[11, 14])


def test_dict_round_trip_and_bad_coefficients():
    K = Intrinsics.from_K(np.eye(3) * 50 + np.diag([0, 0, -49]), 10, 8, DIST[:4])
    assert K.dist == DIST[:4] + (0.0,)
    assert Intrinsics.from_dict(K.to_dict()) == K
    assert (
        Intrinsics.from_dict({"width": 4, "height": 3, "fx": 1, "fy": 1, "cx": 1, "cy": 1}).dist
        == (0.0,) * 5
    )
    with pytest.raises(RobotIOError, match="k1 k2 p1 p2"):
        Intrinsics.from_K(np.eye(3), 4, 3, [0.1, 0.2, 0.0])
    with pytest.raises(RobotIOError, match="k1 k2 p1 p2"):
        Intrinsics.from_K(np.eye(3), 4, 3, [0.1, 0.2, 0.0, 0.0, 0.0, 0.3])


def test_sim_camera_with_distortion_back_projects_onto_the_workcell():
    """A distorted simulated frame, back-projected with its own distortion, lands on the
    workcell's faces; back-projected as a pinhole it does not."""
    from robot_io.sim.camera import SimCamera
    from robot_io.types import WorkcellSpec

    spec = WorkcellSpec.tote()
    T = np.eye(4)
    T[:3, 3] = spec.T_world_workcell[:3, 3] + [0.0, 0.0, 0.75]
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking straight down
    cam = SimCamera(workcell="tote", noise=False, dist=(-0.25, 0.08, 0.0, 0.0, 0.0))
    cam.set_pose(T)
    with cam:
        frame = cam.read()
    z = frame.depth
    valid = z > 0
    w, d, h = spec.size
    T_wc_cam = np.linalg.inv(spec.T_world_workcell) @ T
    errors = {}
    for name, K in (("distorted", frame.intrinsics), ("pinhole", frame.intrinsics.pinhole)):
        xy = K.normalized()[valid]
        p = np.column_stack([xy * z[valid][:, None], z[valid]]) @ T_wc_cam[:3, :3].T
        p += T_wc_cam[:3, 3]
        p = p[p[:, 2] < h - 0.02]  # below the rim: floor and walls only
        # distance of each point to the nearest face plane of the interior box
        planes = np.abs(np.column_stack([p[:, 0] - w / 2, p[:, 0] + w / 2, p[:, 1] - d / 2,
                                         p[:, 1] + d / 2, p[:, 2]]))  # fmt: skip
        errors[name] = float(np.percentile(planes.min(axis=1), 95))
    assert errors["distorted"] < 0.001, errors
    assert errors["pinhole"] > 0.005, errors
