"""The simulated RGB-D camera: geometry, ground truth, sensor model, pass conditions."""

from __future__ import annotations

import json

import numpy as np
import open3d as o3d
import pytest

from robot_io.errors import RobotIOError
from robot_io.poses import make_pose, rotation_angle
from robot_io.sim.bench import bench_sim_frames, bench_viewpoints
from robot_io.sim.camera import SimCamera, SimCameraConfig
from robot_io.sim.conditions import SENSOR_CONDITIONS
from robot_io.sim.objects import CATALOG, DEPTH_SPECULAR, MATERIAL_IDS, MATERIALS
from robot_io.sim.world import SimWorld
from robot_io.types import RGBDFrame, WorkcellSpec


def _camera(workcell: str = "shelf_bin", **options) -> SimCamera:
    cam = SimCamera(SimCameraConfig(workcell=workcell, **options))
    cam.connect()
    return cam


def _center_view(cam: SimCamera) -> np.ndarray:
    return bench_viewpoints(cam, 15)[7]


def _world_points(frame: RGBDFrame, T_world_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pts, idx = frame.points_camera()
    return pts @ T_world_camera[:3, :3].T + T_world_camera[:3, 3], idx


def _scene(meshes) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    for _, m in meshes:
        scene.add_triangles(
            o3d.core.Tensor(m.vertices.astype(np.float32)),
            o3d.core.Tensor(m.triangles.astype(np.uint32)),
        )
    return scene


def _distance(scene, pts: np.ndarray) -> np.ndarray:
    return scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()


@pytest.mark.parametrize(
    "workcell, objects",
    [
        ("shelf_bin", ["crayola_box", "soda_can"]),
        ("tote", ["cloth", "water_bottle", "index_cards", "black_foam_block"]),
    ],
)
def test_exact_depth_lies_on_the_mesh(workcell, objects):
    cam = _camera(workcell, noise=False)
    cam.world.place(objects, rng=np.random.default_rng(3))
    T = _center_view(cam)
    cam.set_pose(T)
    frame = cam.read()
    assert frame.T_world_camera is None  # like a real camera: the collector fills it
    pts, _ = _world_points(frame, T)
    assert len(pts) > 0.9 * frame.depth.size  # the whole view is workcell or object
    d = _distance(_scene(cam.world.meshes()), pts)
    assert d.max() < 1e-4, f"exact depth is {d.max() * 1000:.3f} mm off the mesh"
    np.testing.assert_array_equal(frame.depth, frame.ground_truth["depth"])


@pytest.mark.parametrize(
    "workcell, objects",
    [
        ("shelf_bin", ["water_bottle", "dice", "soda_can"]),
        ("tote", ["cloth", "water_bottle", "black_foam_block", "chips_tube"]),
    ],
)
def test_analytic_workcell_matches_casting_every_triangle(workcell, objects):
    """The fast path (workcell faces intersected analytically, objects ray cast over their
    image rectangle) renders what one RaycastingScene of every triangle renders."""
    cam = _camera(workcell, noise=False, lighting_change=0.4, background_shift_m=0.02)
    cam.world.begin_pass("round", index=1)
    records = cam.world.place(objects, rng=np.random.default_rng(8))
    ref = SimWorld(cam.world.workcell, seed=cam.config.seed, analytic_workcell=False)
    ref.restore(records)
    for T in bench_viewpoints(cam, 18)[::4]:
        a = cam.world.render_full(T, cam.intrinsics)
        b = ref.render_full(T, cam.intrinsics)
        assert (a.depth > 0).mean() > 0.9
        np.testing.assert_allclose(a.depth, b.depth, atol=2e-5)
        assert (a.instance != b.instance).mean() < 1e-4  # at most a few silhouette pixels
        np.testing.assert_array_equal(a.material == b.material, True)
        diff = np.abs(a.color.astype(int) - b.color.astype(int)).max(axis=-1)
        assert (diff > 12).mean() < 0.002  # texel rounding at a few pixels, nothing more
        np.testing.assert_array_equal(a.behind_idx, b.behind_idx)
        np.testing.assert_allclose(a.behind_depth, b.behind_depth, atol=1e-4)


def test_noisy_depth_lies_on_the_mesh_within_the_noise_bound():
    cam = _camera("shelf_bin")
    cam.world.place(["kraft_box", "envelope"], rng=np.random.default_rng(5))
    T = _center_view(cam)
    cam.set_pose(T)
    frame = cam.read()
    exact = frame.ground_truth["depth"]
    valid = frame.depth > 0
    assert 0.6 < valid.mean() < 0.995  # holes exist, most pixels still measure
    # no specular materials here, so every returned depth is the surface plus noise
    mat = cam.world.render_full(T, cam.intrinsics).material
    assert not np.isin(
        mat, [MATERIAL_IDS[m] for m, v in MATERIALS.items() if v.depth == DEPTH_SPECULAR]
    ).any()
    sigma = cam.sensor.params.depth_sigma(exact[valid])
    err = frame.depth[valid] - exact[valid]
    assert np.abs(err).max() < 6 * sigma.max()
    assert np.all(np.abs(err) < 6 * sigma + 1e-6)
    ratio = np.std(err / sigma)
    assert 0.9 < ratio < 1.1, f"depth noise is {ratio:.2f} x the model's sigma"
    pts, idx = _world_points(frame, T)
    d = _distance(_scene(cam.world.meshes()), pts)
    bound = 6 * cam.sensor.params.depth_sigma(frame.depth.ravel()[idx]) * 1.6  # ray vs normal
    assert np.all(d < bound + 1e-5)
    assert frame.depth[valid].min() >= 0.2 and frame.depth.max() <= 1.2


def test_depth_noise_grows_with_range_and_scales():
    p = SimCameraConfig().sensor_params()
    assert p.depth_sigma(0.5) == pytest.approx(0.001)
    assert p.depth_sigma(1.0) == pytest.approx(0.004)
    doubled = SimCameraConfig(depth_noise_scale=2.0).sensor_params()
    assert doubled.depth_sigma(0.7) == pytest.approx(2 * p.depth_sigma(0.7))
    cam = _camera("shelf_bin", depth_noise_scale=2.0, seed=1)
    cam.set_pose(_center_view(cam))
    f = cam.read()
    valid = f.depth > 0
    err = (f.depth - f.ground_truth["depth"])[valid]
    assert 0.9 < np.std(err / doubled.depth_sigma(f.ground_truth["depth"][valid])) < 1.1


def test_ground_truth_mask_agrees_with_the_geometry():
    cam = _camera("shelf_bin", noise=False)
    names = ["tea_box", "dice", "water_bottle"]
    cam.world.place(names, rng=np.random.default_rng(11))
    T = _center_view(cam)
    cam.set_pose(T)
    frame = cam.read()
    mask, depth = frame.ground_truth["mask"], frame.ground_truth["depth"]
    assert mask.dtype == np.uint8 and mask.shape == depth.shape
    assert set(np.unique(mask)) <= set(range(len(names) + 1))
    rays = np.concatenate(
        [
            np.broadcast_to(T[:3, 3], (depth.size, 3)),
            cam.intrinsics.rays().reshape(-1, 3) @ T[:3, :3].T,
        ],
        axis=1,
    ).astype(np.float32)
    meshes = dict(cam.world.meshes())
    visible = [k for k in range(len(names) + 1) if (mask == k).sum() > 50]
    assert len(visible) >= 3, f"only instances {visible} are visible"
    for k in range(len(names) + 1):
        alone = _scene([(k, meshes[k])])
        t = alone.cast_rays(o3d.core.Tensor(rays), nthreads=1)["t_hit"].numpy().reshape(depth.shape)
        on_k = mask == k
        # every pixel labelled k hits instance k first, at the rendered depth
        hit = on_k & (depth > 0)
        assert np.all(np.isfinite(t[hit]))
        if hit.any():
            assert np.abs(t[hit] - depth[hit]).max() < 1e-4
        # and no pixel labelled otherwise sees instance k in front of its surface
        other = ~on_k & (depth > 0) & np.isfinite(t)
        assert np.all(t[other] >= depth[other] - 1e-4)


def test_objects_are_placed_fully_inside_without_overlap():
    for kind in ("shelf_bin", "tote"):
        world = SimWorld(WorkcellSpec.default(kind))
        (lo, hi) = world.model.interior
        rng = np.random.default_rng(0)
        names = sorted(CATALOG)
        for trial in range(25):
            chosen = list(rng.choice(names, size=3 if kind == "shelf_bin" else 5, replace=False))
            if kind == "shelf_bin" and {"cracker_box", "book", "envelope"} & set(chosen):
                chosen = chosen[:2]
            records = world.place(chosen, rng=np.random.default_rng(trial))
            assert [r["name"] for r in records] == chosen
            assert [r["mask_value"] for r in records] == list(range(1, len(chosen) + 1))
            json.dumps(records)  # JSON-able
            Twc_inv = np.linalg.inv(world.T_world_workcell)
            boxes = []
            for (_, mesh), r in zip(world.meshes()[1:], records, strict=True):
                v = mesh.vertices @ Twc_inv[:3, :3].T + Twc_inv[:3, 3]
                assert np.all(v >= lo - 1e-9) and np.all(v <= hi + 1e-9), r["name"]
                assert v[:, 2].min() == pytest.approx(0.0, abs=1e-9), "rests on the floor"
                boxes.append((np.asarray(r["T_workcell_object"]), CATALOG[r["name"]].size))
            # no two bounding boxes share volume: sample each box, test against the others
            g = np.stack(np.meshgrid(*[np.linspace(-0.45, 0.45, 7)] * 3), -1).reshape(-1, 3)
            for i, (Ti, si) in enumerate(boxes):
                pts = (g * si) @ Ti[:3, :3].T + Ti[:3, 3]
                for j, (Tj, sj) in enumerate(boxes):
                    if i != j:
                        q = (pts - Tj[:3, 3]) @ Tj[:3, :3]
                        inside = np.all(np.abs(q) < np.asarray(sj) / 2, axis=1)
                        assert not inside.any(), f"{chosen[i]} overlaps {chosen[j]}"


def test_placement_is_near_the_middle_and_refuses_what_cannot_fit():
    world = SimWorld(WorkcellSpec.shelf_bin())
    xs = []
    for s in range(30):
        r = world.place(["dice"], rng=np.random.default_rng(s))[0]
        xs.append(np.asarray(r["T_workcell_object"])[:3, 3])
    xs = np.array(xs)
    w, d, _ = world.workcell.size
    assert np.all(np.abs(xs[:, 0]) <= 0.3 * w + 1e-9)
    assert np.all(xs[:, 1] <= 0.15 * d + 1e-9)
    with pytest.raises(RobotIOError, match="could not place"):
        world.place(["cracker_box", "book", "envelope", "chips_tube"], rng=np.random.default_rng(0))


@pytest.mark.parametrize("workcell", ["shelf_bin", "tote"])
def test_every_catalog_object_is_visible_from_the_center_view(workcell):
    cam = _camera(workcell, noise=False)
    T = _center_view(cam)
    cam.set_pose(T)
    for name, spec in CATALOG.items():
        cam.world.place([name], rng=np.random.default_rng(1))
        frame = cam.read()
        n = int((frame.ground_truth["mask"] == 1).sum())
        need = 80 if "small" in spec.categories else 1000
        assert n > need, f"{name} shows {n} px in the {workcell}"


def test_no_depth_materials_return_no_depth_of_their_own():
    cam = _camera("tote", seed=2)
    cam.set_pose(_center_view(cam))
    cam.world.place(["black_foam_block", "water_bottle"], rng=np.random.default_rng(4))
    frame = cam.read()
    mask, exact = frame.ground_truth["mask"], frame.ground_truth["depth"]
    black, bottle = mask == 1, mask == 2
    assert black.sum() > 1000 and bottle.sum() > 1000
    assert np.all(frame.depth[black] == 0)
    # black looks black
    assert frame.color[black].mean() < 30
    # the bottle: nothing, or what lies behind it (never its own surface)
    d, z = frame.depth[bottle], exact[bottle]
    own = (d > 0) & (np.abs(d - z) < 0.005)
    assert own.mean() < 0.05
    assert 0.2 < (d == 0).mean() < 0.8
    # and its color is mostly what is behind, tinted, not a flat white
    assert frame.color[bottle].std() > 8


def test_specular_highlights_break_depth():
    cam = _camera("tote", seed=0)
    cam.set_pose(_center_view(cam))
    holes, wrong = 0, 0
    for s in range(6):
        cam.world.place(["soda_can"], rng=np.random.default_rng(s))
        r = cam.world.render_full(cam.current_pose(), cam.intrinsics)
        strong = r.highlight_idx[r.highlight > cam.sensor.params.specular_threshold]
        if not len(strong):
            continue
        depth = cam.sensor.depth(r).ravel()[strong]
        exact = r.depth.ravel()[strong]
        holes += int((depth == 0).sum())
        wrong += int(((depth > 0) & (np.abs(depth - exact) > 0.02)).sum())
    assert holes > 50 and wrong > 10


def test_lighting_change_changes_the_background_color():
    cam = _camera("shelf_bin", noise=False, lighting_change=0.5, seed=3)
    T = _center_view(cam)
    cam.set_pose(T)
    cam.world.begin_pass("background")
    bg = cam.read().color.astype(float)
    cam.world.begin_pass("round")
    rnd = cam.read().color.astype(float)
    assert abs(rnd.mean() - bg.mean()) > 8
    cam.world.begin_pass("background")
    np.testing.assert_array_equal(cam.read().color, bg.astype(np.uint8))
    # without the condition a round looks exactly like the background
    same = _camera("shelf_bin", noise=False, seed=3)
    same.set_pose(T)
    same.world.begin_pass("round")
    np.testing.assert_array_equal(same.read().color, bg.astype(np.uint8))


def test_background_shift_moves_the_workcell_and_its_objects():
    cam = _camera("shelf_bin", noise=False, background_shift_m=0.02, background_shift_deg=1.0)
    T = _center_view(cam)
    cam.set_pose(T)
    nominal = cam.world.workcell.T_world_workcell
    cam.world.begin_pass("background")
    bg = cam.read()
    cam.world.begin_pass("round")
    rec = cam.world.place(["tea_box"], rng=np.random.default_rng(0))[0]
    moved = cam.world.T_world_workcell
    assert np.linalg.norm(moved[:3, 3] - nominal[:3, 3]) == pytest.approx(0.02, abs=1e-9)
    assert np.rad2deg(rotation_angle(moved, nominal)) == pytest.approx(1.0, abs=1e-6)
    T_wo = np.asarray(rec["T_world_object"])
    np.testing.assert_allclose(T_wo, moved @ np.asarray(rec["T_workcell_object"]), atol=1e-12)
    frame = cam.read()
    pts, _ = _world_points(frame, T)
    assert _distance(_scene(cam.world.meshes()), pts).max() < 1e-4
    empty = frame.ground_truth["mask"] == 0
    diff = np.abs(frame.depth - bg.depth)[empty & (bg.depth > 0) & (frame.depth > 0)]
    assert np.median(diff) > 0.003
    cam.world.begin_pass("background")
    np.testing.assert_array_equal(cam.world.T_world_workcell, nominal)


def test_restore_reproduces_a_round_exactly():
    opts = dict(workcell="shelf_bin", lighting_change=0.3, background_shift_m=0.015, seed=9)
    a = _camera(**opts)
    T = _center_view(a)
    a.set_pose(T)
    a.world.begin_pass("round")
    records = json.loads(
        json.dumps(a.world.place(["cloth", "eraser"], rng=np.random.default_rng(2)))
    )
    fa = a.world.render(T, a.intrinsics)
    b = _camera(**opts)
    b.world.begin_pass("round")
    b.world.begin_pass("round")  # a different round's conditions, overridden by restore
    b.world.restore(records)
    fb = b.world.render(T, b.intrinsics)
    for x, y in zip(fa, fb, strict=True):
        np.testing.assert_array_equal(x, y)
    assert b.world.records() == records


def test_frames_are_deterministic_for_a_seed():
    def frames(seed):
        cam = _camera("tote", seed=seed)
        cam.set_pose(_center_view(cam))
        cam.world.place(["soda_can", "cloth"], rng=np.random.default_rng(0))
        return [cam.read() for _ in range(2)]

    a, b, c = frames(4), frames(4), frames(5)
    for fa, fb in zip(a, b, strict=True):
        np.testing.assert_array_equal(fa.color, fb.color)
        np.testing.assert_array_equal(fa.depth, fb.depth)
    assert not np.array_equal(a[0].depth, a[1].depth)  # fresh noise per frame
    assert not np.array_equal(a[0].color, c[0].color)


class _ReportingArm:
    """The two pose queries SimCamera uses; true_tool_pose only when `true` is given."""

    def __init__(self, reported: np.ndarray, true: np.ndarray | None = None):
        self.reported = reported
        if true is not None:
            self.true_tool_pose = lambda: true

    def tool_pose(self) -> np.ndarray:
        return self.reported


def test_follow_renders_from_the_true_tool_pose():
    cam = _camera("shelf_bin")
    T_world_camera = _center_view(cam)
    T_tool_camera = make_pose(t=[0.0, 0.0, 0.06])
    true_tool = T_world_camera @ np.linalg.inv(T_tool_camera)
    reported = true_tool @ make_pose(t=[0.001, 0.0, 0.0])
    cam.follow(_ReportingArm(reported, true_tool), T_tool_camera)
    np.testing.assert_allclose(cam.current_pose(), T_world_camera, atol=1e-12)
    cam.follow(_ReportingArm(reported), T_tool_camera)
    np.testing.assert_allclose(cam.current_pose(), reported @ T_tool_camera, atol=1e-12)
    frame = cam.read()
    assert frame.color.shape == (480, 640, 3) and frame.depth.dtype == np.float32


def test_device_contract():
    cam = SimCamera()
    assert cam.info() == {"model": "robolabel-sim", "serial": "sim-0000"}
    assert cam.intrinsics.fx == 615.0 and cam.intrinsics.width == 640
    with pytest.raises(RobotIOError, match="not connected"):
        cam.read()
    with cam, pytest.raises(RobotIOError, match="no pose"):
        cam.read()
    with pytest.raises(RobotIOError, match="unknown SimWorld condition"):
        SimWorld(WorkcellSpec.tote(), fog=1.0)
    with pytest.raises(RobotIOError, match="pass kind"):
        cam.world.begin_pass("foreground")


def test_bench_sim_reports_per_stage_cost():
    result = bench_sim_frames(frames=3)
    assert (result["width"], result["height"]) == (640, 480)
    assert result["frames"] == 3 and result["reference_all_triangles"]["frames"] == 3
    ms = result["ms_per_frame"]
    assert set(ms) == {"render", "sensor", "total"}
    # each frame's total is its render + sensor time, so the medians are ordered (how fast
    # is for `robolabel bench sim` to print; a loaded machine must not fail this test)
    assert 0 < ms["render"] <= ms["total"] and 0 < ms["sensor"] <= ms["total"]
    assert 0 < result["raycast_ms"] <= ms["render"]  # the first-surface search is in render
    read = result["read"]
    assert set(read["conditions"]) == set(SENSOR_CONDITIONS) and read["frames"] == 3
    assert read["nominal"]["ms"] > 0 and read["nominal"]["cpu_ms"] > 0
    for t in read["conditions"].values():
        assert set(t) == {"ms", "cpu_ms", "extra_ms", "extra_cpu_ms"} and t["ms"] > 0
