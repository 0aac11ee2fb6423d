"""Workcell geometry for the simulator: an APC-style shelf bin and a tote.

Built from a `WorkcellSpec` (robot_io/types.py): workcell frame origin at the center of the
interior floor, x across, y away from the robot, z up. The shelf bin opens toward the robot
(y = -depth/2), has a lip along the front edge of its floor and sits in the shelf's front
face (posts and beams around the opening); the tote opens upward, has a rim, and stands on
a table. Textures are procedural (wood for the shelf, molded plastic for the tote)
with a little ambient occlusion baked in toward edges and corners.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from robot_io.sim.objects import (
    TILE,
    Mesh,
    _quad,
    register_tile,
    smooth_noise,
    tex_cardboard,
    tex_fabric,
    tex_plastic,
    tex_wood,
)
from robot_io.types import WorkcellSpec

SHELF_PANEL = 0.45  # how far the shelf's front face extends around the opening (m)
SHELF_LIP = (0.012, 0.018)  # lip along the front edge of each floor: (depth, height) in m
TOTE_WALL = 0.008  # tote wall and floor thickness (m)
TOTE_RIM = 0.02  # outward rim along the top edge (m)


def _ao(img: np.ndarray, strength: float = 0.35, width: float = 0.18) -> np.ndarray:
    """Darken toward the tile's edges: the corners of a box interior get less ambient light."""
    t = np.linspace(0.0, 1.0, TILE)
    e = np.minimum(t, 1 - t)
    ex = np.clip(e / width, 0, 1) ** 0.6
    occ = 1.0 - strength * (1.0 - np.minimum.outer(ex, ex))
    return np.clip(img.astype(np.float32) * occ[..., None], 0, 255).astype(np.uint8)


def _back_fade(img: np.ndarray, strength: float = 0.3) -> np.ndarray:
    """Darker toward the tile's top rows (the back of a shelf bin floor, v = 0)."""
    f = 1.0 - strength * (1.0 - np.linspace(0.0, 1.0, TILE)) ** 2
    return np.clip(img.astype(np.float32) * f[:, None, None], 0, 255).astype(np.uint8)


def _stain(img: np.ndarray, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    s = 1.0 + 0.07 * smooth_noise(rng, (TILE, TILE), 5)
    return np.clip(img * s[..., None], 0, 255).astype(np.uint8)


T_SHELF_FLOOR = register_tile("wc:shelf_floor", lambda: _back_fade(_ao(tex_wood(11), 0.3)))
T_SHELF_WALL = register_tile("wc:shelf_wall", lambda: _ao(tex_wood(12, base=(186, 146, 100)), 0.35))
T_SHELF_CEIL = register_tile(
    "wc:shelf_ceiling", lambda: _ao(tex_wood(13, base=(150, 112, 76)), 0.4)
)
T_SHELF_BACK = register_tile(
    "wc:shelf_back", lambda: _ao(tex_fabric(14, (74, 74, 84), (96, 94, 104)), 0.4)
)
T_SHELF_EDGE = register_tile(
    "wc:shelf_edge", lambda: _stain(tex_cardboard(15, (205, 175, 130)), 16)
)
T_SHELF_FRONT = register_tile("wc:shelf_front", lambda: _shelf_front(17))
T_TOTE_FLOOR = register_tile("wc:tote_floor", lambda: _ao(tex_plastic(21), 0.3))
T_TOTE_WALL = register_tile("wc:tote_wall", lambda: _ao(tex_plastic(22), 0.3))
T_TOTE_OUT = register_tile("wc:tote_outside", lambda: tex_plastic(23, base=(52, 82, 130)))
T_TABLE = register_tile("wc:table", lambda: tex_wood(24, base=(120, 96, 72)))


def _shelf_front(seed: int) -> np.ndarray:
    """The shelf's front face: light wood posts and beams framing darker bin fronts."""
    img = tex_wood(seed, base=(196, 160, 112)).astype(np.float32)
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:TILE, 0:TILE]
    grooves = ((xx % 128) < 4) | ((yy % 96) < 4)
    img[grooves] *= 0.72
    img *= (1.0 + 0.04 * smooth_noise(rng, (TILE, TILE), 4))[..., None]
    return np.clip(img, 0, 255).astype(np.uint8)


class Face:
    """An axis-aligned rectangle of the workcell, seen from the side its normal points to.

    Given like `_quad`: center c, half-axes a (texture u) and b (texture v, up in the
    image), normal a x b, all in workcell coordinates. The renderer intersects rays with it
    analytically (see `SimWorld`); `quad()` is the same rectangle as two triangles.
    axis/pos/side: the normal's axis, the plane's coordinate on it and the normal's sign;
    uv_axes: the in-plane axes that texture u and v run along; lo/hi: the rectangle's
    bounds on those two axes; tex_scale/tex_offset: texel = scale * coordinate + offset.
    """

    def __init__(self, c, a, b, tile: str, material: str) -> None:
        self.c, self.a, self.b = (np.asarray(x, dtype=np.float64) for x in (c, a, b))
        self.tile, self.material = tile, material
        n = np.cross(self.a, self.b)
        self.axis = int(np.argmax(np.abs(n)))
        self.side = float(np.sign(n[self.axis]))
        self.pos = float(self.c[self.axis])
        ua, va = int(np.argmax(np.abs(self.a))), int(np.argmax(np.abs(self.b)))
        self.uv_axes = (ua, va)
        ha, hb = float(self.a[ua]), float(self.b[va])  # signed half sizes
        self.lo = np.array([self.c[ua] - abs(ha), self.c[va] - abs(hb)])
        self.hi = np.array([self.c[ua] + abs(ha), self.c[va] + abs(hb)])
        # _quad maps c - a - b to texel (0, TILE) and c + a + b to (TILE, 0), scaled by
        # (TILE - 0.01): u = k (1 + (p_ua - c_ua) / ha) / 2, v = k (1 - (p_va - c_va) / hb) / 2
        k = (TILE - 0.01) / 2
        self.tex_scale = np.array([k / ha, -k / hb])
        self.tex_offset = np.array([k - k * self.c[ua] / ha, k + k * self.c[va] / hb])

    def quad(self) -> Mesh:
        return _quad(self.c, self.a, self.b, self.tile, self.material)

    def corners(self) -> np.ndarray:
        """(4, 3) corners in workcell coordinates."""
        c, a, b = self.c, self.a, self.b
        return np.array([c - a - b, c + a - b, c + a + b, c - a + b])


@dataclass
class WorkcellModel:
    """The faces of a workcell in its own frame, its light, and where objects may go.

    faces: axis-aligned rectangles (mesh: the same as triangles, two per face in order).
    light_dir: (3,) unit vector toward the main light, workcell frame. interior: (2, 3)
    min/max corners of the interior box. center_region: (2, 2) x/y range preferred for
    object centers (in view of the grid's center viewpoint, clear of the lip and the back).
    """

    spec: WorkcellSpec
    faces: list[Face]
    light_dir: np.ndarray
    interior: np.ndarray
    center_region: np.ndarray
    mesh: Mesh = field(init=False)

    def __post_init__(self) -> None:
        self.mesh = Mesh.concat([f.quad() for f in self.faces])


def build_workcell(spec: WorkcellSpec) -> WorkcellModel:
    if spec.kind == "shelf_bin":
        return _shelf_bin(spec)
    return _tote(spec)


def _shelf_bin(spec: WorkcellSpec) -> WorkcellModel:
    """The bin's five interior faces, the lip along the front of its floor, and the shelf's
    front face around the opening (posts, beams and the neighbouring bins' fronts), all as
    single quads: ray-casting cost grows with every surface a ray passes near, so the
    structure a camera in front of the bin never sees is left out."""
    W, D, H = spec.size
    X, Y, Z = np.eye(3)
    ld, lh = SHELF_LIP
    ext = SHELF_PANEL
    y = -D / 2
    faces = [
        Face((0, 0, 0), W / 2 * X, D / 2 * Y, T_SHELF_FLOOR, "wood"),
        Face((0, 0, H), W / 2 * X, -D / 2 * Y, T_SHELF_CEIL, "wood"),
        Face((-W / 2, 0, H / 2), D / 2 * Y, H / 2 * Z, T_SHELF_WALL, "wood"),
        Face((W / 2, 0, H / 2), -D / 2 * Y, H / 2 * Z, T_SHELF_WALL, "wood"),
        Face((0, D / 2, H / 2), W / 2 * X, H / 2 * Z, T_SHELF_BACK, "fabric"),
        # the lip: top, front and back faces of a bar along the front edge of the floor
        Face((0, y + ld / 2, lh), W / 2 * X, ld / 2 * Y, T_SHELF_EDGE, "wood"),
        Face((0, y, lh / 2), W / 2 * X, lh / 2 * Z, T_SHELF_EDGE, "wood"),
        Face((0, y + ld, lh / 2), -W / 2 * X, lh / 2 * Z, T_SHELF_EDGE, "wood"),
        # the shelf's front face around the opening (normal toward the robot, -y)
        Face((0, y, H + ext / 2), (W / 2 + ext) * X, ext / 2 * Z, T_SHELF_FRONT, "wood"),
        Face((0, y, -ext / 2), (W / 2 + ext) * X, ext / 2 * Z, T_SHELF_FRONT, "wood"),
        Face((-W / 2 - ext / 2, y, H / 2), ext / 2 * X, H / 2 * Z, T_SHELF_FRONT, "wood"),
        Face((W / 2 + ext / 2, y, H / 2), ext / 2 * X, H / 2 * Z, T_SHELF_FRONT, "wood"),
    ]
    light = np.array([0.15, -0.7, 0.7])
    margin_front = ld + 0.04
    return WorkcellModel(
        spec,
        faces,
        light / np.linalg.norm(light),
        np.array([[-W / 2, -D / 2, 0.0], [W / 2, D / 2, H]]),
        np.array([[-0.3 * W, 0.3 * W], [-D / 2 + margin_front, 0.15 * D]]),
    )


def _tote(spec: WorkcellSpec) -> WorkcellModel:
    """Floor and four inner walls, the rim, the outer walls and the table, as quads."""
    W, D, H = spec.size
    X, Y, Z = np.eye(3)
    t, rim = TOTE_WALL, TOTE_RIM
    Wo, Do = W / 2 + t + rim, D / 2 + t + rim  # outer half sizes of the rim
    faces = [
        Face((0, 0, 0), W / 2 * X, D / 2 * Y, T_TOTE_FLOOR, "plastic_tote"),
        Face((-W / 2, 0, H / 2), D / 2 * Y, H / 2 * Z, T_TOTE_WALL, "plastic_tote"),
        Face((W / 2, 0, H / 2), -D / 2 * Y, H / 2 * Z, T_TOTE_WALL, "plastic_tote"),
        Face((0, -D / 2, H / 2), -W / 2 * X, H / 2 * Z, T_TOTE_WALL, "plastic_tote"),
        Face((0, D / 2, H / 2), W / 2 * X, H / 2 * Z, T_TOTE_WALL, "plastic_tote"),
        # rim: a flat frame at z = H around the opening
        Face((0, -(D / 2 + Do) / 2, H), Wo * X, (Do - D / 2) / 2 * Y, T_TOTE_OUT, "plastic_tote"),
        Face((0, (D / 2 + Do) / 2, H), Wo * X, (Do - D / 2) / 2 * Y, T_TOTE_OUT, "plastic_tote"),
        Face((-(W / 2 + Wo) / 2, 0, H), (Wo - W / 2) / 2 * X, D / 2 * Y, T_TOTE_OUT, "plastic_tote"),
        Face(((W / 2 + Wo) / 2, 0, H), (Wo - W / 2) / 2 * X, D / 2 * Y, T_TOTE_OUT, "plastic_tote"),
        # outer walls below the rim, down to the table
        Face((0, -Do, H / 2 - t), Wo * X, (H / 2 + t) * Z, T_TOTE_OUT, "plastic_tote"),
        Face((0, Do, H / 2 - t), -Wo * X, (H / 2 + t) * Z, T_TOTE_OUT, "plastic_tote"),
        Face((-Wo, 0, H / 2 - t), -Do * Y, (H / 2 + t) * Z, T_TOTE_OUT, "plastic_tote"),
        Face((Wo, 0, H / 2 - t), Do * Y, (H / 2 + t) * Z, T_TOTE_OUT, "plastic_tote"),
        # the table
        Face((0, 0, -t), (W / 2 + 0.5) * X, (D / 2 + 0.4) * Y, T_TABLE, "wood"),
    ]  # fmt: skip
    light = np.array([0.25, -0.35, 0.9])
    return WorkcellModel(
        spec,
        faces,
        light / np.linalg.norm(light),
        np.array([[-W / 2, -D / 2, 0.0], [W / 2, D / 2, H]]),
        np.array([[-0.3 * W, 0.3 * W], [-0.3 * D, 0.3 * D]]),
    )
