"""Cluttered scenes in the simulator: objects added without clearing, stacked and leaning,
with exact per-instance truth (visible masks inside full silhouettes, real occlusion)."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.grids import make_grid
from robot_io.errors import RobotIOError
from robot_io.sim.camera import SimCamera
from robot_io.sim.clutter import TopSurface, box_points

NAMES = ["cracker_box", "kraft_box", "tea_box", "soda_can", "book", "chips_tube"]


@pytest.fixture(scope="module")
def cluttered():
    cam = SimCamera(workcell="tote", full_masks=True, noise=False)
    cam.connect()
    rng = np.random.default_rng(0)
    for name in NAMES:
        records = cam.world.add(name, rng)
    return cam, records


def test_add_keeps_earlier_objects_and_numbers_them(cluttered):
    cam, records = cluttered
    assert [r["name"] for r in records] == NAMES
    assert [r["mask_value"] for r in records] == list(range(1, len(NAMES) + 1))


def test_each_object_rests_on_what_is_under_it(cluttered):
    """Every object's lowest surface point touches the floor or an earlier object (within
    2 mm), none sinks into them, and at least one object is stacked or leaning (off the floor)."""
    cam, _ = cluttered
    objs = cam.world._objects
    lifted = 0
    for i, p in enumerate(objs):
        earlier = [q.mesh.transformed(q.T_workcell_object) for q in objs[:i]]
        top = TopSurface(earlier, 1.0)
        pts = box_points(np.asarray(p.spec.size)) @ p.T_workcell_object[:3, :3].T
        pts += p.T_workcell_object[:3, 3]
        gap = pts[:, 2] - top.height(pts[:, :2])
        assert gap.min() > -1e-4, p.spec.name
        assert gap.min() < 0.002, p.spec.name
        lifted += pts[:, 2].min() > 0.01
    assert lifted >= 1


def test_visible_masks_lie_inside_full_silhouettes_and_objects_occlude(cluttered):
    cam, _ = cluttered
    grid = make_grid(cam.world.workcell, "ten")
    occluded = 0
    for vp in grid.viewpoints[:4]:
        cam.set_pose(vp.T_world_camera)
        f = cam.read()
        mask, full = f.ground_truth["mask"], f.ground_truth["full"]
        assert full.shape == (len(NAMES), *mask.shape)
        for k in range(1, len(NAMES) + 1):
            vis = mask == k
            assert not (vis & ~full[k - 1]).any()  # visible is a part of the silhouette
            if full[k - 1].sum() > 500 and vis.sum() < 0.8 * full[k - 1].sum():
                occluded += 1
    assert occluded >= 2  # objects hide parts of each other


def test_disturb_remove_and_move(cluttered):
    cam, records = cluttered
    world = cam.world
    saved = [p.T_workcell_object.copy() for p in world._objects]
    try:
        world.disturb(0, "remove", np.random.default_rng(1))
        world.disturb(1, "move", np.random.default_rng(1))
        after = world.records()
        assert len(after) == len(records)  # mask values keep their meaning
        moved = np.linalg.norm(np.asarray(after[1]["T_workcell_object"])[:2, 3] - saved[1][:2, 3])
        assert 0.02 < moved < 0.09
        cam.set_pose(make_grid(world.workcell, "ten").viewpoints[0].T_world_camera)
        f = cam.read()
        assert not (f.ground_truth["mask"] == 1).any()
        assert not f.ground_truth["full"][0].any()
        with pytest.raises(RobotIOError, match="remove' or 'move"):
            world.disturb(0, "shake", np.random.default_rng(1))
    finally:
        for p, T in zip(world._objects, saved, strict=True):
            p.T_workcell_object = T
        world._dirty = True
