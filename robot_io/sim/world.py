"""The simulated world: a workcell, the objects placed in it, the light, and the renderer.

Rendering finds every pixel's first surface once, then shades it from the triangle's
texture (one atlas of 256 x 256 tiles, sampled with `cv2.remap`) times (ambient + diffuse)
of one directional light, plus a Blinn-Phong highlight on shiny materials; rays through a
transparent object are bent and cast again into the opaque part of the scene, so the pixel
shows (tinted, distorted) what lies behind it.

Intersection: the objects' triangles go to Open3D's `RaycastingScene`, rebuilt per frame
in camera coordinates (a few hundred triangles: well under a millisecond) and cast only
over the image rectangle the objects can cover. The workcell is made of large
axis-aligned rectangles (`workcells.Face`), and Embree, through Open3D, spends ~100 ns per
ray inside a box of five of them (~29 ms a frame here) plus ~35 ns of fixed cost per ray
even when it misses; so those faces are intersected exactly in numpy, each over its own
image rectangle (~5 ms). `analytic_workcell=False` casts every triangle with one
RaycastingScene instead: the reference the tests compare the fast path against. Ray
directions have z = 1 in the camera frame, so a hit's ray parameter is its z-depth.

Passes: `begin_pass("background")` restores the nominal workcell pose and light;
`begin_pass("round", index)` applies the configured conditions, drawn for every round from
(seed, round index): `lighting_change` (global gain, color temperature and light
direction change), `background_shift_m` / `background_shift_deg` (a rigid displacement
of the whole workcell and its objects about the workcell's floor center; a number, or a
[lo, hi] range drawn per round), `local_shadow` (a person's or the arm's soft shadow,
robot_io.sim.shadows). The displacement is rendered by moving the camera by its inverse.
`outside_changes` draws things outside the workcell (robot_io.sim.outside) for every pass,
the background pass included, so they appear, move and disappear between passes.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from functools import cache
from typing import Any

import cv2
import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from robot_io.errors import RobotIOError
from robot_io.poses import invert, make_pose
from robot_io.sim.objects import (
    DEPTH_TRANSPARENT,
    MATERIAL_IDS,
    MATERIALS,
    REST_ROTATIONS,
    TILE,
    TILE_GENERATORS,
    Mesh,
    ObjectSpec,
    get_object,
    tile_image,
)
from robot_io.sim.outside import outside_meshes
from robot_io.sim.shadows import LightOccluder, draw_occluder
from robot_io.sim.workcells import WorkcellModel, build_workcell
from robot_io.types import Intrinsics, WorkcellSpec

SKY_RGB = (92.0, 92.0, 98.0)  # what a ray that leaves the scene sees
ATLAS_COLS = 16
PLACE_GAP = 0.005  # minimum clearance between objects and from the walls (m)
SHINY = 0.3  # materials with at least this specular weight get per-pixel highlights
REMOVED_Z = -100.0  # m below the floor: where a removed object is kept (mask values stay)
SHADOW_STEP = 4  # a local shadow's blocked share is computed at every 4th pixel (soft)


@dataclass
class Light:
    """One directional light plus ambient. direction: (3,) unit vector toward the light in
    world coordinates; gain: exposure-like global factor; rgb: (3,) color temperature."""

    direction: np.ndarray
    gain: float = 1.0
    rgb: tuple[float, float, float] = (1.0, 1.0, 1.0)
    ambient: float = 0.45

    def to_dict(self) -> dict[str, Any]:
        return {
            "direction": np.asarray(self.direction).tolist(),
            "gain": float(self.gain),
            "rgb": [float(c) for c in self.rgb],
            "ambient": float(self.ambient),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Light:
        return cls(
            np.asarray(d["direction"], float),
            float(d["gain"]),
            tuple(d["rgb"]),
            float(d["ambient"]),
        )


@dataclass
class Render:
    """Everything one ray cast gives, before the sensor model (H, W = image size).

    color: (H, W, 3) uint8 RGB, noise-free; depth: (H, W)
    float32 exact z-depth in meters of the first surface, 0 where the ray hit nothing;
    instance: (H, W) uint8, k = k-th placed object, 0 = workcell or nothing; material: (H, W)
    uint8 index into MATERIALS; highlight_idx / highlight: flat pixel indices and (n,)
    specular intensity (0..~1) of shiny pixels; behind_idx / behind_depth: flat indices of
    pixels whose first surface is transparent and the z-depth of what the bent ray hit
    behind it (0 = nothing).
    """

    color: np.ndarray
    depth: np.ndarray
    instance: np.ndarray
    material: np.ndarray
    highlight_idx: np.ndarray
    highlight: np.ndarray
    behind_idx: np.ndarray
    behind_depth: np.ndarray


@dataclass
class _Placed:
    spec: ObjectSpec
    T_workcell_object: np.ndarray
    rest: str
    shape_seed: int | None
    mesh: Mesh = field(repr=False)


@cache
def _atlas() -> tuple[np.ndarray, dict[str, int]]:
    """One (rows*TILE, ATLAS_COLS*TILE, 4) uint8 RGBA image (alpha 0) holding every tile."""
    names = sorted(TILE_GENERATORS) + ["__sky__"]
    rows = (len(names) + ATLAS_COLS - 1) // ATLAS_COLS
    atlas = np.zeros((rows * TILE, ATLAS_COLS * TILE, 4), np.uint8)
    index = {}
    for i, name in enumerate(names):
        r, c = divmod(i, ATLAS_COLS)
        img = np.full((TILE, TILE, 3), SKY_RGB, np.uint8) if name == "__sky__" else tile_image(name)
        atlas[r * TILE : (r + 1) * TILE, c * TILE : (c + 1) * TILE, :3] = img
        index[name] = i
    return atlas, index


@cache
def _camera_rays(K: Intrinsics) -> tuple[o3d.core.Tensor, np.ndarray]:
    """Rays from the camera center (camera frame) as an Open3D tensor (H*W, 6), and their
    (H*W, 3) directions with z = 1, so t_hit is the z-depth."""
    d = _camera_dirs(K).reshape(-1, 3)
    rays = np.concatenate([np.zeros_like(d), d], axis=1)
    return o3d.core.Tensor(rays), d


@cache
def _camera_dirs(K: Intrinsics) -> np.ndarray:
    """(H*W, 1, 3) float32 camera-frame ray directions with z = 1 (so t_hit = z-depth) of
    every pixel center; a camera with lens distortion bends them (Intrinsics.rays)."""
    return np.ascontiguousarray(K.rays().reshape(-1, 1, 3).astype(np.float32))


@cache
def _distortion_margin(K: Intrinsics) -> int:
    """Pixels (rounded up) by which lens distortion moves any pixel of the image away from
    where a pinhole camera would put its ray; 0 without distortion."""
    if not K.distorted:
        return 0
    xy = K.normalized()
    pin = np.stack([xy[..., 0] * K.fx + K.cx, xy[..., 1] * K.fy + K.cy], axis=-1)
    u, v = np.meshgrid(np.arange(K.width), np.arange(K.height))
    return int(np.ceil(np.abs(pin - np.stack([u, v], axis=-1)).max()))


def _magnitude(value: Any, rng: np.random.Generator) -> float:
    """A condition given as a number, or as a [lo, hi] range drawn uniformly."""
    if np.ndim(value) == 0:
        return float(value)
    lo, hi = (float(v) for v in value)
    return float(rng.uniform(lo, hi))


def _check_magnitude(name: str, value: Any) -> None:
    if np.ndim(value) == 0:
        ok = float(value) >= 0
    else:
        v = np.asarray(value, float).ravel()
        ok = len(v) == 2 and 0 <= v[0] <= v[1]
    if not ok:
        raise RobotIOError(
            f"expected {name} >= 0 or a range [lo, hi] with 0 <= lo <= hi, got {value!r}"
        )


def _obb_overlap(c1, h1, yaw1, c2, h2, yaw2, gap: float) -> bool:
    """Separating-axis test of two 2D rectangles (center, half sizes, yaw) grown by gap/2."""
    axes = []
    for yaw in (yaw1, yaw2):
        axes += [np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])]

    def radius(h, yaw, axis):
        ex = np.array([np.cos(yaw), np.sin(yaw)]) * (h[0] + gap / 2)
        ey = np.array([-np.sin(yaw), np.cos(yaw)]) * (h[1] + gap / 2)
        return abs(ex @ axis) + abs(ey @ axis)

    d = np.asarray(c2) - np.asarray(c1)
    return all(abs(d @ a) <= radius(h1, yaw1, a) + radius(h2, yaw2, a) for a in axes)


class SimWorld:
    """A workcell with objects, lit, rendered by ray casting.

    conditions (all default off): lighting_change (0..1, strength of the light change of
    object rounds), background_shift_m (translation of the workcell in rounds, m),
    background_shift_deg (its rotation, degrees, applied only when background_shift_m > 0;
    either may be a [lo, hi] range drawn per round), local_shadow (0 = none, 1 = a
    person's or arm's shadow of the strength shadows.py describes, in object rounds),
    outside_changes (things outside the workcell, drawn per pass), threads (ray-casting
    threads, 0 = all cores), analytic_workcell (see the module docstring; False = the
    slower all-triangles reference path).
    """

    CONDITIONS: dict[str, Any] = {
        "lighting_change": 0.0,
        "background_shift_m": 0.0,
        "background_shift_deg": 1.0,
        "local_shadow": 0.0,
        "outside_changes": False,
        "threads": 1,
        "analytic_workcell": True,
    }

    def __init__(self, workcell: WorkcellSpec, seed: int = 0, **conditions: Any) -> None:
        unknown = sorted(set(conditions) - set(self.CONDITIONS))
        if unknown:
            raise RobotIOError(
                f"unknown SimWorld condition(s) {unknown}; known: {', '.join(self.CONDITIONS)}"
            )
        self.conditions = {**self.CONDITIONS, **conditions}
        for name in ("background_shift_m", "background_shift_deg"):
            _check_magnitude(name, self.conditions[name])
        self.workcell = workcell
        self.model: WorkcellModel = build_workcell(workcell)
        self.seed = seed
        self._rng = np.random.default_rng(seed)
        self._rounds_begun = 0
        self._objects: list[_Placed] = []
        self.pass_kind = "background"
        self.pass_index: int | None = None  # the round's index; None in the background pass
        self.displacement = np.eye(4)  # T_world_world': applied to workcell and objects
        self.occluder: LightOccluder | None = None  # world frame; only with local_shadow
        self._outside: list[Mesh] = []  # workcell frame; only with outside_changes
        self._outside_key: list[int] | None = None  # the rng key that drew _outside
        self.nominal_light = Light(workcell.T_world_workcell[:3, :3] @ self.model.light_dir)
        self.light = dataclasses.replace(self.nominal_light)
        self._dirty = True
        self._shade_key: tuple | None = None
        self.last_raycast_s = 0.0  # seconds the last first-surface search took
        self._buffers: dict[str, np.ndarray] = {}

    # ------------------------------------------------------------------ conditions

    @property
    def T_world_workcell(self) -> np.ndarray:
        """(4, 4) where the workcell really is now (nominal pose moved by the displacement)."""
        return self.displacement @ self.workcell.T_world_workcell

    def begin_pass(self, kind: str, index: int | None = None) -> None:
        """ "background": nominal workcell pose and light. "round": draw this round's
        conditions (light change, workcell displacement). With `index` (the round number)
        they are a function of (seed, index) alone, so a resumed session sees the same
        conditions as an uninterrupted one; without it, rounds are counted from 0."""
        if kind not in ("background", "round"):
            raise RobotIOError(f"expected pass kind 'background' or 'round', got {kind!r}")
        self.pass_kind = kind
        self.displacement = np.eye(4)
        self.light = dataclasses.replace(self.nominal_light)
        self.occluder = None
        c = self.conditions
        if kind == "background":
            self.pass_index = None
            self._set_outside([self.seed, 0x0D7, 0] if c["outside_changes"] else None)
            return
        if index is None:
            index = self._rounds_begun
        self._rounds_begun = index + 1
        self.pass_index = index
        self._set_outside([self.seed, 0x0D7, index + 1] if c["outside_changes"] else None)
        rng = np.random.default_rng([self.seed, 0xC0D, index])
        ranges = np.random.default_rng([self.seed, 0xC0D, index, 1])  # only for [lo, hi]
        if np.max(c["background_shift_m"]) > 0:
            shift_m = _magnitude(c["background_shift_m"], ranges)
            shift_deg = _magnitude(c["background_shift_deg"], ranges)
            u = rng.normal(size=3) * np.array([1.0, 1.0, 0.3])
            t = shift_m * u / np.linalg.norm(u)
            axis = rng.normal(size=3) * np.array([0.3, 0.3, 1.0])
            angle = np.deg2rad(shift_deg) * rng.choice([-1.0, 1.0])
            delta = make_pose(
                Rotation.from_rotvec(angle * axis / np.linalg.norm(axis)).as_matrix(), t
            )
            Twc = self.workcell.T_world_workcell
            self.displacement = Twc @ delta @ invert(Twc)
        L = c["lighting_change"]
        if L > 0:
            gain = 1.0 + L * rng.choice([-1.0, 1.0]) * rng.uniform(0.6, 1.0)
            warm = L * 0.15 * rng.uniform(-1.0, 1.0)
            axis = np.cross(self.nominal_light.direction, rng.normal(size=3))
            axis /= np.linalg.norm(axis)
            R = Rotation.from_rotvec(np.deg2rad(35.0 * L) * axis).as_matrix()
            self.light = Light(
                R @ self.nominal_light.direction,
                max(gain, 0.2),
                (1.0 + warm, 1.0, 1.0 - warm),
                self.nominal_light.ambient * (1.0 + 0.2 * L * rng.uniform(-1.0, 1.0)),
            )
        if c["local_shadow"] > 0:
            occ = draw_occluder(
                np.random.default_rng([self.seed, 0x5AD, index]),
                self.model.interior,
                self.T_world_workcell,
                self.light.direction,
            )
            occ.opacity = min(1.0, occ.opacity * float(c["local_shadow"]))
            self.occluder = occ

    def _set_outside(self, key: list[int] | None) -> None:
        """Draw the things outside the workcell from the rng `key` (None: nothing)."""
        if key == self._outside_key:
            return
        self._outside_key = key
        self._outside = (
            [] if key is None else outside_meshes(self.model, np.random.default_rng(key))
        )
        self._dirty = True

    def pass_state(self) -> dict[str, Any]:
        """JSON-able conditions of the current pass: light, displacement, round index, light
        occluder and the draw of the outside things (restore() re-applies it)."""
        return {
            "kind": self.pass_kind,
            "index": self.pass_index,
            "T_displacement": self.displacement.tolist(),
            "light": self.light.to_dict(),
            "occluder": None if self.occluder is None else self.occluder.to_dict(),
            "outside_key": self._outside_key,
        }

    def _apply_pass_state(self, state: dict[str, Any]) -> None:
        self.pass_kind = state.get("kind", "round")
        self.pass_index = state.get("index")
        self.displacement = np.asarray(state["T_displacement"], dtype=np.float64)
        self.light = Light.from_dict(state["light"])
        occ = state.get("occluder")
        self.occluder = None if occ is None else LightOccluder.from_dict(occ)
        self._set_outside(state.get("outside_key"))

    # ------------------------------------------------------------------ objects

    def clear(self) -> None:
        """Remove every object."""
        self._objects = []
        self._dirty = True

    def place(self, names: list[str], rng: np.random.Generator | None = None) -> list[dict]:
        """Clear the workcell, then put each named object in a random resting pose on the
        floor (random yaw; flat things flat), fully inside, not touching the others, near the
        middle when it fits. Returns one JSON-able record per object; record k-1 is mask
        value k."""
        rng = self._rng if rng is None else rng
        specs = [get_object(n) for n in names]
        if len(specs) > 254:
            raise RobotIOError(f"expected at most 254 objects per round, got {len(specs)}")
        z1 = self.model.interior[1, 2]
        rests = []
        for spec in specs:
            rest = str(rng.choice(spec.rests))
            ext = spec.rest_extent(rest)
            if ext[2] > z1 - 0.01:
                raise RobotIOError(
                    f"{spec.name} is {ext[2] * 1000:.0f} mm tall resting {rest}; the "
                    f"{self.workcell.kind} interior is {z1 * 1000:.0f} mm high"
                )
            rests.append((rest, ext))
        # biggest footprint first; retry the whole arrangement when one does not fit
        order = sorted(range(len(specs)), key=lambda i: -rests[i][1][0] * rests[i][1][1])
        poses = None
        for _ in range(30):
            poses = self._arrange([rests[i][1][:2] / 2 for i in order], rng)
            if poses is not None:
                break
        if poses is None:
            raise RobotIOError(
                f"could not place {names} in the {self.workcell.kind} "
                f"({self.workcell.size[0]:.2f} x {self.workcell.size[1]:.2f} m floor) without "
                "overlap; place fewer or smaller objects"
            )
        by_index = dict(zip(order, poses, strict=True))
        self._objects = []
        for i, spec in enumerate(specs):
            (c, yaw), (rest, ext) = by_index[i], rests[i]
            shape_seed = int(rng.integers(2**31)) if spec.deformable else None
            R = Rotation.from_euler("z", yaw).as_matrix() @ REST_ROTATIONS[rest]
            T = make_pose(R, [c[0], c[1], ext[2] / 2])
            self._objects.append(_Placed(spec, T, rest, shape_seed, spec.mesh(shape_seed)))
        self._dirty = True
        return self.records()

    def add(self, name: str, rng: np.random.Generator | None = None) -> list[dict]:
        """Put one more object into the workcell without clearing it (a clutter round):
        stacked on, leaning on or touching the earlier ones (robot_io.sim.clutter). Returns
        the records of every object now placed; the new one is the last (mask value = its
        number)."""
        from robot_io.sim.clutter import clutter_pose

        rng = self._rng if rng is None else rng
        if len(self._objects) >= 254:
            raise RobotIOError("expected at most 254 objects in a scene, got 255")
        spec = get_object(name)
        shape_seed = int(rng.integers(2**31)) if spec.deformable else None
        mesh = spec.mesh(shape_seed)
        earlier = [(p.T_workcell_object, p.mesh) for p in self._objects]
        interior = self.model.interior
        T, rest = clutter_pose(spec, earlier, interior, self.model.center_region, rng)
        self._objects.append(_Placed(spec, T, rest, shape_seed, mesh))
        self._dirty = True
        return self.records()

    def disturb(self, index: int, kind: str, rng: np.random.Generator) -> None:
        """What a careless operator does to placed object `index` (0-based): "remove" takes
        it out of the workcell (it stays in the list, far away, so mask values keep their
        meaning), "move" slides it 5-8 cm across the floor, resting on what is there."""
        from robot_io.sim.clutter import TopSurface, resting_z

        p = self._objects[index]
        T = p.T_workcell_object.copy()
        if kind == "remove":
            T[:3, 3] = [0.0, 0.0, REMOVED_Z]
        elif kind == "move":
            (x0, y0, _), (x1, y1, z1) = self.model.interior
            ext = np.abs(T[:3, :3]) @ np.asarray(p.spec.size)
            a = rng.uniform(0.0, 2 * np.pi)
            c = T[:2, 3] + rng.uniform(0.05, 0.08) * np.array([np.cos(a), np.sin(a)])
            c = np.clip(c, [x0 + ext[0] / 2, y0 + ext[1] / 2], [x1 - ext[0] / 2, y1 - ext[1] / 2])
            others = [q.mesh.transformed(q.T_workcell_object) for q in self._objects if q is not p]
            z = resting_z(T[:3, :3], c, np.asarray(p.spec.size), TopSurface(others, z1 + 0.05))
            T[:3, 3] = [c[0], c[1], z]
        else:
            raise RobotIOError(f"expected a disturbance 'remove' or 'move', got {kind!r}")
        p.T_workcell_object = T
        self._dirty = True

    def silhouettes(self, T_world_camera: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
        """(N, H, W) bool: each placed object's full silhouette, as if it were alone in the
        scene (nothing in front of it; transparent objects count), from an OpenCV camera
        at (4, 4) T_world_camera. Row k-1 is mask value k."""
        K = intrinsics
        H, W = K.height, K.width
        out = np.zeros((len(self._objects), H, W), bool)
        T_cam_world = invert(np.asarray(T_world_camera, np.float64))
        _, dirs = _camera_rays(K)
        for k, mesh in self.meshes()[1:]:
            if self._objects[k - 1].T_workcell_object[2, 3] < REMOVED_Z / 2:
                continue  # taken out of the workcell (disturb "remove")
            v = mesh.vertices @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
            rect = self._face_rect(v, K)
            if rect is None:
                continue
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(
                o3d.core.Tensor(v.astype(np.float32)),
                o3d.core.Tensor(mesh.triangles.astype(np.uint32)),
            )
            rs = np.s_[rect[0] : rect[1], rect[2] : rect[3]]
            d = dirs.reshape(H, W, 3)[rs].reshape(-1, 3)
            t = self._cast(scene, np.concatenate([np.zeros_like(d), d], axis=1))["t_hit"]
            out[k - 1][rs] = np.isfinite(t).reshape(rect[1] - rect[0], rect[3] - rect[2])
        return out

    def _arrange(self, halves: list[np.ndarray], rng: np.random.Generator):
        """Greedy random footprints (center, yaw) for rectangles of half sizes `halves`, all
        inside the interior with PLACE_GAP clearance, none overlapping; None if stuck."""
        (x0, y0, _), (x1, y1, _) = self.model.interior
        out: list[tuple[np.ndarray, float]] = []
        for half in halves:
            placed = None
            for attempt in range(400):
                yaw = float(rng.uniform(0.0, 2 * np.pi))
                ax = abs(np.cos(yaw)) * half[0] + abs(np.sin(yaw)) * half[1] + PLACE_GAP
                ay = abs(np.sin(yaw)) * half[0] + abs(np.cos(yaw)) * half[1] + PLACE_GAP
                lo = np.array([x0 + ax, y0 + ay])
                hi = np.array([x1 - ax, y1 - ay])
                if attempt < 200:  # prefer centers in view of the grid's middle viewpoint
                    region = self.model.center_region
                    lo, hi = np.maximum(lo, region[:, 0]), np.minimum(hi, region[:, 1])
                if np.any(lo > hi):
                    continue
                c = rng.uniform(lo, hi)
                if any(
                    _obb_overlap(c, half, yaw, c2, h2, y2, PLACE_GAP)
                    for (c2, y2), h2 in zip(out, halves, strict=False)
                ):
                    continue
                placed = (c, yaw)
                break
            if placed is None:
                return None
            out.append(placed)
        return out

    def restore(self, records: list[dict]) -> None:
        """Re-place exactly the objects of `records` (as returned by place()), and the pass
        conditions they were captured under (used when a session resumes)."""
        self._objects = []
        state = next((r["sim_pass"] for r in records if "sim_pass" in r), None)
        if state is not None:
            self._apply_pass_state(state)
        for r in records:
            spec = get_object(r["name"])
            if "T_workcell_object" in r:
                T = np.asarray(r["T_workcell_object"], dtype=np.float64)
            elif "T_world_object" in r:
                T = invert(self.T_world_workcell) @ np.asarray(
                    r["T_world_object"], dtype=np.float64
                )
            else:
                raise RobotIOError(
                    f"expected a placement record with T_workcell_object or T_world_object for "
                    f"{r['name']!r}, got keys {sorted(r)}"
                )
            seed = r.get("shape_seed")
            self._objects.append(_Placed(spec, T, r.get("rest", "z_up"), seed, spec.mesh(seed)))
        self._dirty = True

    def records(self) -> list[dict]:
        """JSON-able records of the placed objects (record k-1 = mask value k)."""
        state = self.pass_state()
        out = []
        for k, p in enumerate(self._objects, start=1):
            out.append(
                {
                    "name": p.spec.name,
                    "mask_value": k,
                    "categories": list(p.spec.categories),
                    "material": p.spec.material,
                    "T_world_object": (self.T_world_workcell @ p.T_workcell_object).tolist(),
                    "T_workcell_object": p.T_workcell_object.tolist(),
                    "rest": p.rest,
                    "shape_seed": p.shape_seed,
                    "sim_pass": state,
                }
            )
        return out

    @property
    def triangle_count(self) -> int:
        """Triangles in the ray-casting scene (workcell + objects)."""
        return self.model.mesh.n_triangles + sum(p.mesh.n_triangles for p in self._objects)

    @property
    def objects(self) -> list[str]:
        return [p.spec.name for p in self._objects]

    # ------------------------------------------------------------------ scene

    def meshes(self) -> list[tuple[int, Mesh]]:
        """(instance, mesh) pairs in world coordinates as they are now (displacement
        included); instance 0 is the workcell with the things outside it, k the k-th placed
        object."""
        Twc = self.T_world_workcell
        out = [(0, Mesh.concat([self.model.mesh, *self._outside]).transformed(Twc))]
        out += [
            (k, p.mesh.transformed(Twc @ p.T_workcell_object))
            for k, p in enumerate(self._objects, 1)
        ]
        return out

    def _build(self) -> None:
        """Per-triangle tables and the geometry the renderer casts against.

        Triangle table: the workcell's triangles (two per face, in face order), then each
        object's, then the things outside the workcell (instance 0); index n (one past the
        last) is the "sky" entry that misses map to. The workcell's faces are axis-aligned
        rectangles intersected analytically; the objects' triangles go to Open3D's
        RaycastingScene (rebuilt per frame in camera coordinates). With the condition
        analytic_workcell=False everything goes to the RaycastingScene (the reference path
        the tests compare against).
        """
        atlas, index = _atlas()
        Twc = self.workcell.T_world_workcell
        geoms = [(0, self.model.mesh.transformed(Twc))]
        geoms += [
            (k, p.mesh.transformed(Twc @ p.T_workcell_object))
            for k, p in enumerate(self._objects, 1)
        ]
        geoms += [(0, m.transformed(Twc)) for m in self._outside]  # instance 0, cast like objects
        mesh = Mesh.concat([m for _, m in geoms])
        inst = np.concatenate([np.full(m.n_triangles, k, np.uint8) for k, m in geoms])
        n = mesh.n_triangles
        n_wc = self.model.mesh.n_triangles
        mat = np.array([MATERIAL_IDS[m] for m in mesh.materials])[mesh.tri_mat]
        is_transparent = np.array([MATERIALS[m].depth == DEPTH_TRANSPARENT for m in MATERIALS])
        self._n_tri, self._n_wc = n, n_wc
        self._vertices = mesh.vertices  # nominal world coordinates
        tris = mesh.triangles
        self._all_triangles = o3d.core.Tensor(tris.astype(np.uint32))
        opaque = np.flatnonzero(~is_transparent[mat])
        self._opaque_all = None
        if len(opaque) < n:
            self._opaque_all = (
                o3d.core.Tensor(tris[opaque].astype(np.uint32)),
                np.append(opaque, n).astype(np.intp),
            )
        # objects only (vertices re-indexed), and their opaque part
        obj_tris = tris[n_wc:]
        v0 = int(obj_tris.min()) if len(obj_tris) else 0
        self._obj_vertices = mesh.vertices[v0:]
        sizes = np.cumsum([0] + [len(m.vertices) for _, m in geoms[1:]])
        self._obj_vranges = list(zip(sizes[:-1], sizes[1:], strict=True))
        self._obj_triangles = (
            o3d.core.Tensor((obj_tris - v0).astype(np.uint32)) if len(obj_tris) else None
        )
        obj_opaque = opaque[opaque >= n_wc]
        self._obj_opaque = None
        if len(obj_opaque) and len(obj_opaque) < len(obj_tris):
            self._obj_opaque = (
                o3d.core.Tensor((tris[obj_opaque] - v0).astype(np.uint32)),
                np.append(obj_opaque, n).astype(np.intp),
            )
        elif len(obj_opaque):
            self._obj_opaque = (self._obj_triangles, np.append(obj_opaque, n).astype(np.intp))

        tile = np.array([index[name] for name in mesh.tiles])[mesh.tri_tile]
        tile = np.append(tile, index["__sky__"])
        uv = np.concatenate([mesh.uv, np.full((1, 3, 2), TILE / 2, np.float32)])
        tile_xy = np.stack([tile % ATLAS_COLS, tile // ATLAS_COLS], axis=1) * TILE
        uv = (uv + tile_xy[:, None, :]).astype(np.float32)
        c = uv[..., 0] + 1j * uv[..., 1]  # (n+1, 3) texel coordinates as complex numbers
        self._uv0 = c[:, 0].astype(np.complex64)
        self._uv1 = (c[:, 1] - c[:, 0]).astype(np.complex64)
        self._uv2 = (c[:, 2] - c[:, 0]).astype(np.complex64)
        # analytic faces: texel = scale * in-plane coordinate + offset (+ the tile's place)
        faces = self.model.faces
        self._face_tex = [(f.tex_scale, f.tex_offset + tile_xy[2 * i]) for i, f in enumerate(faces)]
        self._mat = np.append(mat, MATERIAL_IDS["sky"]).astype(np.uint8)
        self._inst = np.append(inst, 0).astype(np.uint8)
        spec = np.array([MATERIALS[m].specular for m in MATERIALS], np.float32)
        flags = np.where(spec >= SHINY, 1, 0) | np.where(is_transparent, 2, 0)
        self._flags = flags.astype(np.uint8)[self._mat]
        self._vn = np.concatenate([mesh.vnormals, np.zeros((1, 3, 3), np.float32)])
        self._normals = np.concatenate([mesh.face_normals(), np.zeros((1, 3))])
        self._atlas = atlas
        self._spec = spec
        self._shin = np.array([MATERIALS[m].shininess for m in MATERIALS], np.float32)
        self._tint = np.array([MATERIALS[m].tint for m in MATERIALS], np.float32)
        self._dirty = False
        self._shade_key = None

    def _shade_table(self, light_dir_scene: np.ndarray) -> np.ndarray:
        """(T+1,) uint32 = 4 uint8 per triangle: (ambient + diffuse) x gain x rgb, x128."""
        L = self.light
        key = (L.ambient, L.gain, *L.rgb, *np.round(light_dir_scene, 9))
        if self._shade_key != key:
            a = L.ambient
            cos = np.clip(self._normals @ light_dir_scene, 0.0, None)
            shade = a + (1.0 - a) * cos
            shade[-1] = 1.0  # sky: not lit, but exposure still applies
            rgba = np.zeros((len(shade), 4), np.float64)
            rgba[:, :3] = shade[:, None] * (L.gain * np.asarray(L.rgb))[None, :]
            self._shade_u32 = np.clip(np.rint(rgba * 128), 0, 255).astype(np.uint8).view(np.uint32)
            self._shade_u32 = self._shade_u32.ravel()
            self._shade_f = shade.astype(np.float32)
            # share of each triangle's light that is the directional part (local shadows)
            self._direct_f = ((shade - a) / np.maximum(shade, 1e-6)).astype(np.float32)
            self._shade_key = key
        return self._shade_u32

    def render(
        self, T_world_camera: np.ndarray, intrinsics: Intrinsics
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(color uint8 (H, W, 3), exact depth float32 (H, W) m, instance uint8 (H, W))."""
        r = self.render_full(T_world_camera, intrinsics)
        return r.color, r.depth, r.instance

    # ------------------------------------------------------------------ ray casting

    def _scene(self, T_cam_scene: np.ndarray, vertices: np.ndarray, triangles):
        """A RaycastingScene of `triangles` over `vertices` (nominal world) in camera frame."""
        v = vertices @ T_cam_scene[:3, :3].T + T_cam_scene[:3, 3]
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), triangles)
        return scene

    def _cast(self, scene, rays: np.ndarray | o3d.core.Tensor) -> dict[str, np.ndarray]:
        if isinstance(rays, np.ndarray):
            rays = o3d.core.Tensor(np.ascontiguousarray(rays, dtype=np.float32))
        ans = scene.cast_rays(rays, nthreads=int(self.conditions["threads"]))
        return {k: v.numpy() for k, v in ans.items()}

    def _hits_embree(self, T: np.ndarray, K: Intrinsics):
        """Reference path: every triangle in one RaycastingScene, every pixel cast."""
        H, W = K.height, K.width
        scene = self._scene(invert(T), self._vertices, self._all_triangles)
        rays, _ = _camera_rays(K)
        t0 = time.perf_counter()
        ans = self._cast(scene, rays)
        self.last_raycast_s = time.perf_counter() - t0
        depth = ans["t_hit"].reshape(H, W)
        tri = ans["primitive_ids"].astype(np.intp)  # misses: 2**32-1, clipped to the sky
        np.minimum(tri, self._n_tri, out=tri)
        bary = ans["primitive_uvs"]
        b1, b2 = bary[:, 0], bary[:, 1]
        uv = self._uv0.take(tri)
        uv += b1 * self._uv1.take(tri)
        uv += b2 * self._uv2.take(tri)
        return depth, tri, b1, b2, uv

    def _buffer(self, name: str, shape: tuple[int, ...], dtype, fill) -> np.ndarray:
        """A per-world scratch array reused between frames (allocating 2.5 MB per frame
        costs more than filling it), filled with `fill`."""
        buf = self._buffers.get(name)
        if buf is None or buf.shape != shape:
            buf = self._buffers[name] = np.empty(shape, dtype)
        buf.fill(fill)
        return buf

    def _face_rect(
        self, corners_cam: np.ndarray, K: Intrinsics
    ) -> tuple[int, int, int, int] | None:
        """Image rows/cols (r0, r1, c0, c1) that (N, 3) camera-frame points can cover; the
        whole image if one is behind the camera, None if they are all out of view."""
        H, W = K.height, K.width
        z = corners_cam[:, 2]
        if np.any(z <= 1e-6):
            return (0, H, 0, W) if np.any(z > 0) else None
        u = K.fx * corners_cam[:, 0] / z + K.cx
        v = K.fy * corners_cam[:, 1] / z + K.cy
        m = 1 + _distortion_margin(K)  # the pinhole rectangle, grown by what distortion moves
        r0, r1 = max(0, int(np.floor(v.min())) - m), min(H, int(np.ceil(v.max())) + 1 + m)
        c0, c1 = max(0, int(np.floor(u.min())) - m), min(W, int(np.ceil(u.max())) + 1 + m)
        if r0 >= r1 or c0 >= c1:
            return None
        return r0, r1, c0, c1

    def _hits_analytic(self, T: np.ndarray, K: Intrinsics):
        """Workcell faces by exact ray-rectangle tests over each face's image rectangle;
        objects by RaycastingScene over the image rectangle they can cover."""
        H, W = K.height, K.width
        Twc = self.workcell.T_world_workcell
        T_wc_cam = invert(Twc) @ T
        T_cam_wc = invert(T_wc_cam)
        o = T_wc_cam[:3, 3]
        dirs = cv2.transform(_camera_dirs(K), T_wc_cam[:3, :3].astype(np.float32))
        D = cv2.split(dirs.reshape(H, W, 3))  # ray directions in workcell coordinates
        depth = np.full((H, W), np.inf, np.float32)  # returned: a fresh array every frame
        tri = self._buffer("tri", (H, W), np.intp, self._n_tri)
        uv = self._buffer("uv", (H, W), np.complex64, self._uv0[-1])  # the sky's texel
        uvf = uv.view(np.float32).reshape(H, W, 2)
        t0 = time.perf_counter()
        for i, face in enumerate(self.model.faces):
            if (o[face.axis] - face.pos) * face.side <= 0:
                continue  # seen from behind
            rect = self._face_rect(face.corners() @ T_cam_wc[:3, :3].T + T_cam_wc[:3, 3], K)
            if rect is None:
                continue
            rs = np.s_[rect[0] : rect[1], rect[2] : rect[3]]
            ua, va = face.uv_axes
            with np.errstate(divide="ignore", invalid="ignore"):
                t = np.float32(face.pos - o[face.axis]) / D[face.axis][rs]
                pu = D[ua][rs] * t
                pu += np.float32(o[ua])
                pv = D[va][rs] * t
                pv += np.float32(o[va])
                m = t < depth[rs]
                m &= t > 0
                m &= pu >= float(face.lo[0])
                m &= pu <= float(face.hi[0])
                m &= pv >= float(face.lo[1])
                m &= pv <= float(face.hi[1])
            np.copyto(depth[rs], t, where=m)
            np.copyto(tri[rs], 2 * i, where=m)
            scale, offset = self._face_tex[i]
            pu *= np.float32(scale[0])
            pu += np.float32(offset[0])
            pv *= np.float32(scale[1])
            pv += np.float32(offset[1])
            np.copyto(uvf[rs][..., 0], pu, where=m)
            np.copyto(uvf[rs][..., 1], pv, where=m)
        b1 = self._buffer("b1", (H * W,), np.float32, 0.0)
        b2 = self._buffer("b2", (H * W,), np.float32, 0.0)
        if self._obj_triangles is not None:
            T_cam_scene = invert(T)
            v_cam = self._obj_vertices @ T_cam_scene[:3, :3].T + T_cam_scene[:3, 3]
            rects = [self._face_rect(v_cam[a:b], K) for a, b in self._obj_vranges]
            scene = None
            _, dirs_cam = _camera_rays(K)
            flat_depth, flat_tri, flat_uv = depth.ravel(), tri.ravel(), uv.ravel()
            for rect in rects:  # one cast per object's image rectangle
                if rect is None:
                    continue
                if scene is None:
                    scene = self._scene(T_cam_scene, self._obj_vertices, self._obj_triangles)
                rs = np.s_[rect[0] : rect[1], rect[2] : rect[3]]
                w = rect[3] - rect[2]
                d = dirs_cam.reshape(H, W, 3)[rs].reshape(-1, 3)
                ans = self._cast(scene, np.concatenate([np.zeros_like(d), d], axis=1))
                t = ans["t_hit"]
                hit = np.flatnonzero(t < depth[rs].ravel())
                if not len(hit):
                    continue
                g = (rect[0] + hit // w) * W + (rect[2] + hit % w)  # flat pixel indices
                k = ans["primitive_ids"][hit].astype(np.intp) + self._n_wc
                c1, c2 = ans["primitive_uvs"][hit, 0], ans["primitive_uvs"][hit, 1]
                flat_depth[g] = t[hit]
                flat_tri[g] = k
                b1[g], b2[g] = c1, c2
                flat_uv[g] = self._uv0[k] + c1 * self._uv1[k] + c2 * self._uv2[k]
        self.last_raycast_s = time.perf_counter() - t0
        return depth, tri.ravel(), b1, b2, uv.ravel()

    def segments_blocked(
        self, T_world_camera: np.ndarray, starts: np.ndarray, ends: np.ndarray
    ) -> np.ndarray:
        """(N,) bool: whether an opaque surface, seen from either side, lies between (N, 3)
        camera-frame points `starts` and `ends` (visibility rays, e.g. from the IR
        projector; transparent objects let them through)."""
        if self._dirty:
            self._build()
        T = invert(self.displacement) @ np.asarray(T_world_camera, dtype=np.float64)
        starts = np.asarray(starts, np.float64)
        t, *_ = self._cast_opaque(T, starts, np.asarray(ends, np.float64) - starts, True)
        return t < 1.0

    def _cast_opaque(
        self, T: np.ndarray, origins: np.ndarray, dirs: np.ndarray, two_sided: bool = False
    ):
        """Secondary rays (camera frame) against everything opaque: (t, tri, b1, b2, uv);
        t in units of each direction's length. The workcell's faces stop rays from their
        front only, unless two_sided."""
        n = len(origins)
        t = np.full(n, np.inf)
        tri = np.full(n, self._n_tri, np.intp)
        b1, b2 = np.zeros(n), np.zeros(n)
        uv = np.zeros(n, np.complex128)
        if self.conditions["analytic_workcell"]:
            T_wc_cam = invert(self.workcell.T_world_workcell) @ T
            o = origins @ T_wc_cam[:3, :3].T + T_wc_cam[:3, 3]
            d = dirs @ T_wc_cam[:3, :3].T
            for i, face in enumerate(self.model.faces):
                ua, va = face.uv_axes
                with np.errstate(divide="ignore", invalid="ignore"):
                    ti = (face.pos - o[:, face.axis]) / d[:, face.axis]
                    pu = o[:, ua] + ti * d[:, ua]
                    pv = o[:, va] + ti * d[:, va]
                    facing = two_sided or (o[:, face.axis] - face.pos) * face.side > 0
                    m = facing & (ti > 0) & (ti < t) & (pu >= face.lo[0]) & (pu <= face.hi[0])
                    m &= (pv >= face.lo[1]) & (pv <= face.hi[1])
                scale, offset = self._face_tex[i]
                t[m] = ti[m]
                tri[m] = 2 * i
                uv[m] = (scale[0] * pu[m] + offset[0]) + 1j * (scale[1] * pv[m] + offset[1])
            objects = self._obj_opaque
            vertices = self._obj_vertices
        else:
            objects = self._opaque_all
            vertices = self._vertices
        if objects is not None:
            scene = self._scene(invert(T), vertices, objects[0])
            ans = self._cast(scene, np.concatenate([origins, dirs], axis=1))
            to = ans["t_hit"]
            m = to < t
            pid = np.minimum(ans["primitive_ids"].astype(np.intp), len(objects[1]) - 1)
            k = objects[1][pid]
            t[m], tri[m] = to[m], k[m]
            c1, c2 = ans["primitive_uvs"][:, 0], ans["primitive_uvs"][:, 1]
            b1[m], b2[m] = c1[m], c2[m]
            uv[m] = self._uv0[k[m]] + c1[m] * self._uv1[k[m]] + c2[m] * self._uv2[k[m]]
        return t, tri, b1, b2, uv

    def render_full(self, T_world_camera: np.ndarray, intrinsics: Intrinsics) -> Render:
        """Ray-cast one frame and shade it; see `Render`. T_world_camera: (4, 4) OpenCV camera."""
        if self._dirty:
            self._build()
        K = intrinsics
        H, W = K.height, K.width
        # the world moved by `displacement` == the camera moved by its inverse
        T = invert(self.displacement) @ np.asarray(T_world_camera, dtype=np.float64)
        if self.conditions["analytic_workcell"]:
            depth, tri, b1, b2, uv = self._hits_analytic(T, K)
        else:
            depth, tri, b1, b2, uv = self._hits_embree(T, K)
        cv2.threshold(depth, 1e6, 0.0, cv2.THRESH_TOZERO_INV, dst=depth)  # misses (inf) -> 0
        _, dirs_cam = _camera_rays(K)
        instance = self._inst.take(tri).reshape(H, W)
        material = self._mat.take(tri).reshape(H, W)
        albedo = cv2.remap(
            self._atlas, uv.view(np.float32).reshape(H, W, 2), None, cv2.INTER_NEAREST
        )
        light = self.light
        Ls = invert(self.displacement)[:3, :3] @ light.direction
        shade = self._shade_table(Ls).take(tri).view(np.uint8).reshape(H, W, 4)
        color4 = cv2.multiply(albedo, shade, scale=1.0 / 128)
        color = cv2.cvtColor(color4, cv2.COLOR_RGBA2RGB)

        special = np.flatnonzero(self._flags.take(tri))
        flat = color.reshape(-1, 3)
        t_hit = depth.ravel()
        behind_idx = np.zeros(0, np.intp)
        behind = np.zeros(0, np.float32)
        hl_idx = np.zeros(0, np.intp)
        hl = np.zeros(0, np.float32)
        if len(special):
            f = self._flags[tri[special]]  # never a miss: the sky has no flags
            behind_idx = special[(f & 2) > 0]
            hl_idx = special[(f & 1) > 0]
            gain = np.asarray(light.rgb, np.float32) * np.float32(light.gain)
            if len(behind_idx):
                # transparent first: bend the ray and look behind; highlights sit on top
                col, behind = self._see_through(behind_idx, tri, b1, b2, dirs_cam, t_hit, T, gain)
                flat[behind_idx] = col
            if len(hl_idx):
                n = self._smooth_normals(tri[hl_idx], b1[hl_idx], b2[hl_idx])
                d = dirs_cam[hl_idx].astype(np.float64) @ T[:3, :3].T  # scene frame
                v = -d / np.linalg.norm(d, axis=1, keepdims=True)
                n *= np.where(np.sum(n * v, axis=1, keepdims=True) < 0, -1.0, 1.0)
                h = v + Ls
                h /= np.linalg.norm(h, axis=1, keepdims=True)
                m = self._mat[tri[hl_idx]]
                cos = np.clip(np.sum(n * h, axis=1), 0.0, 1.0)
                hl = (self._spec[m] * cos ** self._shin[m]).astype(np.float32)
                add = (hl * 255.0)[:, None] * gain
                flat[hl_idx] = np.clip(flat[hl_idx] + add, 0, 255).astype(np.uint8)
        if self.occluder is not None:
            self._cast_shadow(color, depth, tri, dirs_cam, T, Ls)
        return Render(color, depth, instance, material, hl_idx, hl, behind_idx, behind)

    def _cast_shadow(self, color, depth, tri, dirs_cam, T, Ls) -> None:
        """Darken the (H, W, 3) image `color` in place where the light occluder blocks the
        directional light: each pixel keeps its ambient part and loses the blocked share
        of its directional part. The blocked share is smooth (a soft shadow), so it is
        evaluated at every SHADOW_STEP-th pixel and interpolated; the shading it scales is
        each pixel's own."""
        H, W = depth.shape
        k = SHADOW_STEP
        z = depth[k // 2 :: k, k // 2 :: k]
        P = dirs_cam.reshape(H, W, 3)[k // 2 :: k, k // 2 :: k] * z[..., None]
        P = cv2.transform(P, T[:3].astype(np.float32)).reshape(-1, 3)
        occ = self.occluder.transformed(invert(self.displacement))  # world -> scene frame
        s = occ.blocked(P, Ls).reshape(z.shape)
        s[z <= 0] = 0.0
        if not s.any():
            return
        # coarse sample (i, j) sits at full-resolution pixel (k i + k // 2, k j + k // 2)
        M = np.float32([[1.0 / k, 0.0, -(k // 2) / k], [0.0, 1.0 / k, -(k // 2) / k]])
        s_full = cv2.warpAffine(
            s, M, (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REPLICATE,
        )  # fmt: skip
        rows, cols = np.flatnonzero(s_full.any(axis=1)), np.flatnonzero(s_full.any(axis=0))
        box = np.s_[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1]  # where anything is blocked
        keep = 1.0 - s_full[box] * self._direct_f.take(tri.reshape(H, W)[box])
        np.copyto(color[box], (color[box] * keep[..., None] + 0.5).astype(np.uint8))

    def _smooth_normals(self, tri: np.ndarray, b1: np.ndarray, b2: np.ndarray) -> np.ndarray:
        """(n, 3) unit normals interpolated from the vertex normals at barycentrics (b1, b2)."""
        vn = self._vn[tri]  # (n, 3, 3) float32
        b1 = b1.astype(np.float32)[:, None]
        b2 = b2.astype(np.float32)[:, None]
        n = vn[:, 0] * (1.0 - b1 - b2) + vn[:, 1] * b1 + vn[:, 2] * b2
        n /= np.maximum(np.sqrt(np.einsum("ij,ij->i", n, n)), 1e-9)[:, None]
        return n.astype(np.float64)

    def _see_through(self, idx, tri, b1, b2, dirs_cam, t_hit, T, gain):
        """Color of transparent pixels `idx` from a bent secondary ray into the opaque part
        of the scene (camera frame), and the z-depth of what that ray hit (0 if nothing)."""
        n = self._smooth_normals(tri[idx], b1[idx], b2[idx]) @ T[:3, :3]  # to camera frame
        d = dirs_cam[idx].astype(np.float64)
        dn = d / np.linalg.norm(d, axis=1, keepdims=True)
        cos = np.sum(n * dn, axis=1, keepdims=True)
        n = np.where(cos > 0, -n, n)
        cos = np.abs(cos)
        d2 = dn - 0.35 * (n + cos * dn)  # bend by the normal's part across the ray
        d2 /= np.linalg.norm(d2, axis=1, keepdims=True)
        p = d * t_hit[idx][:, None]
        t2, tri2, _, _, uv = self._cast_opaque(T, p + 1e-4 * d2, d2)
        m = uv.astype(np.complex64).view(np.float32).reshape(-1, 1, 2)
        behind = cv2.remap(self._atlas, m, None, cv2.INTER_NEAREST).reshape(-1, 4)[:, :3]
        shade = self._shade_f[tri2][:, None]
        tint = self._tint[self._mat[tri[idx]]]
        fresnel = 0.04 + 0.96 * (1.0 - cos) ** 5
        col = behind.astype(np.float32) * shade * gain * tint * 0.92
        col += fresnel * 200.0 * self.light.gain
        hit = np.isfinite(t2)
        z = p[:, 2] + d2[:, 2] * np.where(hit, t2, 0.0)
        return np.clip(col, 0, 255).astype(np.uint8), np.where(hit, z, 0.0).astype(np.float32)
