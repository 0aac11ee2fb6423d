"""Workcell geometry for the simulator: an APC-style shelf bin and a tote.

Built from a `WorkcellSpec` (robot_io/types.py): workcell frame origin at the center of the
interior floor, x across, y away from the robot, z up. The shelf bin opens toward the robot
(y = -depth/2) and sits in a 3 x 3 block of identical bins (its neighbours show at the edge
of the image), with a lip along the front edge of every floor; the tote opens upward and
stands on a table. Textures are procedural (wood for the shelf, molded plastic for the tote)
with a little ambient occlusion baked in toward edges and corners.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robot_io.sim.objects import (
    TILE,
    Mesh,
    box_mesh,
    register_tile,
    smooth_noise,
    tex_cardboard,
    tex_fabric,
    tex_plastic,
    tex_wood,
)
from robot_io.types import WorkcellSpec

SHELF_WALL = 0.012  # divider thickness between neighbouring bins (m)
SHELF_SLAB = 0.02  # floor/ceiling slab thickness (m)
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
T_TOTE_FLOOR = register_tile("wc:tote_floor", lambda: _ao(tex_plastic(21), 0.3))
T_TOTE_WALL = register_tile("wc:tote_wall", lambda: _ao(tex_plastic(22), 0.3))
T_TOTE_OUT = register_tile("wc:tote_outside", lambda: tex_plastic(23, base=(52, 82, 130)))
T_TABLE = register_tile("wc:table", lambda: tex_wood(24, base=(120, 96, 72)))


@dataclass
class WorkcellModel:
    """The triangles of a workcell in its own frame, its light, and where objects may go.

    light_dir: (3,) unit vector toward the main light, workcell frame. interior: (2, 3)
    min/max corners of the interior box. center_region: (2, 2) x/y range preferred for
    object centers (in view of the grid's center viewpoint, clear of the lip and the back).
    """

    spec: WorkcellSpec
    mesh: Mesh
    light_dir: np.ndarray
    interior: np.ndarray
    center_region: np.ndarray


def build_workcell(spec: WorkcellSpec) -> WorkcellModel:
    if spec.kind == "shelf_bin":
        return _shelf_bin(spec)
    return _tote(spec)


def _bin_cell(W: float, D: float, H: float, dx: float, dz: float) -> list[Mesh]:
    """One bin of the shelf block, offset by (dx, 0, dz); walls half as thick as between bins
    so that neighbouring cells meet without overlapping."""
    w2, s2 = SHELF_WALL / 2, SHELF_SLAB / 2
    ox = W / 2 + w2 / 2
    parts = [
        box_mesh((W + SHELF_WALL, D, s2), (dx, 0, dz - s2 / 2),
                 {"top": T_SHELF_FLOOR, "front": T_SHELF_EDGE, "sides": T_SHELF_EDGE}, "wood"),
        box_mesh((W + SHELF_WALL, D, s2), (dx, 0, dz + H + s2 / 2),
                 {"bottom": T_SHELF_CEIL, "front": T_SHELF_EDGE, "sides": T_SHELF_EDGE}, "wood"),
        box_mesh((w2, D, H), (dx - ox, 0, dz + H / 2),
                 {"right": T_SHELF_WALL, "front": T_SHELF_EDGE, "sides": T_SHELF_EDGE}, "wood"),
        box_mesh((w2, D, H), (dx + ox, 0, dz + H / 2),
                 {"left": T_SHELF_WALL, "front": T_SHELF_EDGE, "sides": T_SHELF_EDGE}, "wood"),
        box_mesh((W, 0.01, H), (dx, D / 2 + 0.005, dz + H / 2),
                 {"front": T_SHELF_BACK, "sides": T_SHELF_EDGE}, "fabric"),
        box_mesh((W, SHELF_LIP[0], SHELF_LIP[1]), (dx, -D / 2 + SHELF_LIP[0] / 2, dz + SHELF_LIP[1] / 2),
                 {"sides": T_SHELF_EDGE}, "wood", skip=("-z",)),
    ]  # fmt: skip
    return parts


def _shelf_bin(spec: WorkcellSpec) -> WorkcellModel:
    W, D, H = spec.size
    px, pz = W + SHELF_WALL, H + SHELF_SLAB
    parts: list[Mesh] = []
    for i in (-1, 0, 1):
        for k in (-1, 0, 1):
            parts += _bin_cell(W, D, H, i * px, k * pz)
    light = np.array([0.15, -0.7, 0.7])
    margin_front = SHELF_LIP[0] + 0.04
    return WorkcellModel(
        spec,
        Mesh.concat(parts),
        light / np.linalg.norm(light),
        np.array([[-W / 2, -D / 2, 0.0], [W / 2, D / 2, H]]),
        np.array([[-0.3 * W, 0.3 * W], [-D / 2 + margin_front, 0.15 * D]]),
    )


def _tote(spec: WorkcellSpec) -> WorkcellModel:
    W, D, H = spec.size
    t = TOTE_WALL
    parts = [
        box_mesh((W + 2 * t, D + 2 * t, t), (0, 0, -t / 2), {"top": T_TOTE_FLOOR, "sides": T_TOTE_OUT}, "plastic_tote"),
        box_mesh((t, D + 2 * t, H), (-W / 2 - t / 2, 0, H / 2), {"right": T_TOTE_WALL, "sides": T_TOTE_OUT}, "plastic_tote"),
        box_mesh((t, D + 2 * t, H), (W / 2 + t / 2, 0, H / 2), {"left": T_TOTE_WALL, "sides": T_TOTE_OUT}, "plastic_tote"),
        box_mesh((W, t, H), (0, -D / 2 - t / 2, H / 2), {"back": T_TOTE_WALL, "sides": T_TOTE_OUT}, "plastic_tote"),
        box_mesh((W, t, H), (0, D / 2 + t / 2, H / 2), {"front": T_TOTE_WALL, "sides": T_TOTE_OUT}, "plastic_tote"),
        # rim: four flat bars around the top edge
        box_mesh((W + 2 * t + 2 * TOTE_RIM, TOTE_RIM, t), (0, -D / 2 - t - TOTE_RIM / 2, H - t / 2), T_TOTE_OUT, "plastic_tote"),
        box_mesh((W + 2 * t + 2 * TOTE_RIM, TOTE_RIM, t), (0, D / 2 + t + TOTE_RIM / 2, H - t / 2), T_TOTE_OUT, "plastic_tote"),
        box_mesh((TOTE_RIM, D + 2 * t, t), (-W / 2 - t - TOTE_RIM / 2, 0, H - t / 2), T_TOTE_OUT, "plastic_tote"),
        box_mesh((TOTE_RIM, D + 2 * t, t), (W / 2 + t + TOTE_RIM / 2, 0, H - t / 2), T_TOTE_OUT, "plastic_tote"),
        # the table it stands on
        box_mesh((W + 0.8, D + 0.6, 0.03), (0, 0, -t - 0.015), T_TABLE, "wood"),
    ]  # fmt: skip
    light = np.array([0.25, -0.35, 0.9])
    return WorkcellModel(
        spec,
        Mesh.concat(parts),
        light / np.linalg.norm(light),
        np.array([[-W / 2, -D / 2, 0.0], [W / 2, D / 2, H]]),
        np.array([[-0.3 * W, 0.3 * W], [-0.3 * D, 0.3 * D]]),
    )
