"""Changes outside the workcell between passes: what a real camera sees around the bin.

A real shelf bin or tote is not alone in the frame: the neighbouring bins hold items that
stick out of their fronts, people rest a hand on the shelf, cables hang across its face,
labels get stuck on it; beside a tote stand another tote with items in it, boxes and
cables on the table. Between the background pass and an object round these things
appear, move or disappear. They are part of the world (instance 0 in the ground truth),
never inside the workcell interior, so a labeler must not label them.

`outside_meshes(model, rng)` draws one arrangement (each kind of item present with
probability 0.6, at a random place) in workcell coordinates. No item enters the prism that
the opening sweeps toward the cameras (in front of a shelf bin's opening, above a tote's),
and the viewpoint grids put every camera inside that prism, nearer than any item. So a ray
from the camera through an item meets the opening's plane beyond the item, outside the
opening (the opening is convex and the camera is over it): every item's image lies outside
the interior's projected outline, and no item hides any of the interior.

What is in view depends on the camera: the shelf grid's views (0.38 m before the face) see
the face around the opening; the tote grid's (0.35 m above the rim) see little beyond the
rim, a camera higher above the tote (the ARC 2017 pair was taken from ~0.5 m above it)
sees the neighbouring tote and the table.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from robot_io.sim.objects import (
    CATALOG,
    Mesh,
    box_mesh,
    cylinder_mesh,
    register_tile,
    tex_plain,
    tex_plastic,
    tex_print,
)
from robot_io.sim.workcells import TOTE_RIM, TOTE_WALL, WorkcellModel

PRESENT_PROB = 0.6  # each kind of item is there in a given pass with this probability
EDGE_MARGIN = 0.015  # shelf: clearance of every item from the opening's edge (m)
MAX_PROTRUSION = 0.045  # shelf: how far an item stands out of the front face at most (m)
RIM_MARGIN = 0.01  # tote: clearance of every item from the opening's edge (m)

T_SKIN = register_tile("outside:skin", lambda: tex_plain((214, 162, 132), 31, 3.0))
T_CABLE = register_tile("outside:cable", lambda: tex_plain((34, 34, 38), 32, 1.5))
T_LABEL = register_tile("outside:label", lambda: tex_print(33, base=(250, 246, 210)))
T_TOTE2 = register_tile("outside:tote2", lambda: tex_plastic(34, base=(70, 110, 80)))
BOXES = ("cracker_box", "tea_box", "white_box", "kraft_box", "crayola_box", "expo_markers")


def outside_meshes(model: WorkcellModel, rng: np.random.Generator) -> list[Mesh]:
    """One arrangement of things outside the interior, (workcell frame) meshes."""
    if model.spec.kind == "shelf_bin":
        return _shelf(model, rng)
    return _tote(model, rng)


def _posed(mesh: Mesh, R: np.ndarray, t) -> Mesh:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return mesh.transformed(T)


def _flipped(mesh: Mesh) -> Mesh:
    """The same surface seen from the other side (inner faces of an open box)."""
    return Mesh(
        mesh.vertices, mesh.triangles[:, ::-1].copy(), mesh.uv[:, ::-1].copy(),
        -mesh.vnormals[:, ::-1], mesh.tri_tile, mesh.tri_mat, mesh.tiles, mesh.materials,
    )  # fmt: skip


def _cable(points: np.ndarray, radius: float = 0.004) -> Mesh:
    """A cable along the (N, 3) polyline: one thin cylinder per segment."""
    parts = []
    for p, q in zip(points[:-1], points[1:], strict=True):
        d = q - p
        n = float(np.linalg.norm(d))
        c = cylinder_mesh(radius, n, T_CABLE, T_CABLE, "plastic", segments=8)
        R = Rotation.align_vectors([d / n], [[0.0, 0.0, 1.0]])[0].as_matrix()
        parts.append(_posed(c, R, (p + q) / 2))
    return Mesh.concat(parts)


def _catalog_box(rng: np.random.Generator) -> tuple[Mesh, np.ndarray]:
    spec = CATALOG[str(rng.choice(BOXES))]
    return spec.mesh(), np.asarray(spec.size, float)


def _shelf(model: WorkcellModel, rng: np.random.Generator) -> list[Mesh]:
    """Front-face items: a product sticking out of a neighbouring bin, a hand on the beam
    below the opening, a cable down a side post, a label. Face plane y = -D/2 (normal -y);
    the opening spans |x| <= W/2, 0 <= z <= H."""
    W, D, H = model.spec.size
    y0 = -D / 2
    side = lambda: float(rng.choice([-1.0, 1.0]))  # noqa: E731
    out: list[Mesh] = []
    if rng.random() < PRESENT_PROB:  # an item in the neighbouring bin, its front standing out
        mesh, size = _catalog_box(rng)
        # stand it up: local x across, local z (its thin side) toward the robot, local y up
        R = Rotation.from_euler("x", -90, degrees=True).as_matrix()
        R = Rotation.from_euler("y", rng.uniform(-8, 8), degrees=True).as_matrix() @ R
        ext = np.abs(R) @ size / 2
        x = side() * (W / 2 + EDGE_MARGIN + ext[0] + rng.uniform(0.0, 0.08))
        z = rng.uniform(0.0, H)
        y = y0 - rng.uniform(0.01, MAX_PROTRUSION) + ext[1]
        out.append(_posed(mesh, R, [x, y, z]))
    if rng.random() < PRESENT_PROB:  # a hand resting on the beam below the opening
        hand = box_mesh((0.085, 0.022, 0.17), tiles=T_SKIN, material="cloth")
        R = Rotation.from_euler("y", rng.uniform(-70, 70), degrees=True).as_matrix()
        ext = np.abs(R) @ np.array([0.085, 0.022, 0.17]) / 2
        x = rng.uniform(-W / 2, W / 2)
        z = -EDGE_MARGIN - ext[2] - rng.uniform(0.0, 0.04)
        out.append(_posed(hand, R, [x, y0 - ext[1] - 0.001, z]))
    if rng.random() < PRESENT_PROB:  # a cable hanging down a side post
        s = side()
        x_top = s * (W / 2 + EDGE_MARGIN + rng.uniform(0.01, 0.12))
        x_bot = s * (W / 2 + EDGE_MARGIN + rng.uniform(0.01, 0.12))
        zs = np.linspace(H + 0.15, -0.15, 5)
        xs = np.linspace(x_top, x_bot, 5) + s * np.abs(rng.normal(0.0, 0.01, 5))
        ys = y0 - 0.005 - rng.uniform(0.0, 0.01, 5)
        out.append(_cable(np.column_stack([xs, ys, zs])))
    if rng.random() < PRESENT_PROB:  # a label stuck on the face above the opening
        w, h = rng.uniform(0.05, 0.09), rng.uniform(0.03, 0.05)
        label = box_mesh((w, 0.001, h), tiles=T_LABEL, material="paper")
        x = rng.uniform(-W / 2 + w / 2, W / 2 - w / 2)
        z = H + EDGE_MARGIN + h / 2 + rng.uniform(0.0, 0.04)
        out.append(_posed(label, np.eye(3), [x, y0 - 0.0006, z]))
    return out


def _tote(model: WorkcellModel, rng: np.random.Generator) -> list[Mesh]:
    """Around the tote: a neighbouring tote right beside it with items in it, a hand on the
    rim, a cable along the rim, a box standing on the table. The table is at z =
    -TOTE_WALL; the rim spans W/2 < |x| <= W/2 + TOTE_WALL + TOTE_RIM (and so in y) at z = H;
    nothing comes within RIM_MARGIN of the opening."""
    W, D, H = model.spec.size
    table = -TOTE_WALL
    Wo, Do = W / 2 + TOTE_WALL + TOTE_RIM, D / 2 + TOTE_WALL + TOTE_RIM
    side = lambda: float(rng.choice([-1.0, 1.0]))  # noqa: E731
    out: list[Mesh] = []
    if rng.random() < PRESENT_PROB:  # a neighbouring tote beside an x side, items in it
        s = side()
        size = np.array([0.36, rng.uniform(0.36, 0.44), rng.uniform(0.17, 0.27)])
        cx = s * (Wo + rng.uniform(0.005, 0.03) + size[0] / 2)
        cy = rng.uniform(-0.04, 0.04)
        c = [cx, cy, table + size[2] / 2]
        outer = box_mesh(size, c, tiles=T_TOTE2, material="plastic_tote", skip=("+z",))
        inner = box_mesh(size - [0.012, 0.012, 0.0], np.add(c, [0, 0, 0.006]), tiles=T_TOTE2,
                         material="plastic_tote", skip=("+z",))  # fmt: skip
        out += [outer, _flipped(inner)]
        floor = table + 0.012
        for _ in range(int(rng.integers(1, 4))):
            mesh, bsize = _catalog_box(rng)
            yaw = Rotation.from_euler("z", rng.uniform(0, 180), degrees=True).as_matrix()
            half = (np.abs(yaw) @ bsize)[:2] / 2
            room = size[:2] / 2 - 0.015 - half
            if np.any(room <= 0):
                continue
            px = cx + rng.uniform(-room[0], room[0])
            py = cy + rng.uniform(-room[1], room[1])
            out.append(_posed(mesh, yaw, [px, py, floor + bsize[2] / 2]))
    if rng.random() < PRESENT_PROB:  # a hand on the rim of an x side, fingers outward
        hand = box_mesh((0.17, 0.085, 0.025), tiles=T_SKIN, material="cloth")
        R = Rotation.from_euler("z", rng.uniform(-30, 30), degrees=True).as_matrix()
        half = (np.abs(R) @ np.array([0.17, 0.085, 0.025])) / 2
        x = side() * (W / 2 + RIM_MARGIN + half[0])
        y = rng.uniform(-D / 2 + half[1], D / 2 - half[1])
        out.append(_posed(hand, R, [x, y, H + half[2]]))
    if rng.random() < PRESENT_PROB:  # a cable lying along the rim of an x side
        s = side()
        ys = np.linspace(-Do - 0.1, Do + 0.1, 6)
        xs = s * (W / 2 + RIM_MARGIN + rng.uniform(0.0, 0.01) + np.abs(rng.normal(0.0, 0.004, 6)))
        zs = np.where(np.abs(ys) < Do, H + 0.004, H - 0.03)  # over the rim, then down
        out.append(_cable(np.column_stack([xs, ys, zs])))
    if rng.random() < PRESENT_PROB:  # a box standing on the table beside an x side
        mesh, size = _catalog_box(rng)
        R = Rotation.from_euler("x", 90, degrees=True).as_matrix()  # stood on its end
        R = Rotation.from_euler("z", rng.uniform(0, 180), degrees=True).as_matrix() @ R
        half = (np.abs(R) @ size) / 2
        x = side() * (Wo + 0.01 + half[0] + rng.uniform(0.0, 0.03))
        out.append(_posed(mesh, R, [x, rng.uniform(-D / 2, D / 2), table + half[2]]))
    return out
