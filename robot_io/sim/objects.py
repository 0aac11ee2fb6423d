"""The simulator's object catalog, its materials, procedural textures and triangle meshes.

An object's local frame is the center of its bounding box, axes along `size` (meters);
`size[2]` is its height in the "z_up" rest. Every mesh carries per-triangle texture
coordinates in texels of a 256 x 256 texture tile (see `TILE`) and a material per triangle;
the world packs the tiles of everything into one atlas.

Categories used by the labeler benchmark: "textured", "plain", "thin" (<= 5 mm),
"no_depth" (no return: transparent, black), "dark_specular", "deformable", "small"
(<= 3 cm), plus descriptive ones ("box", "book", "cylinder", ...).
"""

from __future__ import annotations

import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cache
from typing import Any

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from robot_io.errors import RobotIOError

TILE = 256  # texels per side of a texture tile

# How a material answers the depth sensor.
DEPTH_OK, DEPTH_NONE, DEPTH_TRANSPARENT, DEPTH_SPECULAR = 0, 1, 2, 3


@dataclass(frozen=True)
class Material:
    """Shading and sensor behaviour of a surface.

    specular: Blinn-Phong weight (0 = matte), shininess: its exponent. depth: DEPTH_OK,
    DEPTH_NONE (black: no IR return), DEPTH_TRANSPARENT (IR sees what is behind) or
    DEPTH_SPECULAR (holes and outliers where the highlight is strong). tint: RGB transmission
    of a transparent material.
    """

    name: str
    specular: float = 0.0
    shininess: float = 20.0
    depth: int = DEPTH_OK
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)


MATERIALS: dict[str, Material] = {
    m.name: m
    for m in [
        Material("sky"),  # what a ray that hits nothing sees
        Material("wood"),
        Material("cardboard"),
        Material("fabric"),
        Material("plastic_tote", specular=0.12, shininess=12.0),
        Material("print", specular=0.08, shininess=16.0),
        Material("glossy_print", specular=0.35, shininess=45.0),
        Material("paper"),
        Material("plastic", specular=0.15, shininess=20.0),
        Material("glossy_plastic", specular=0.6, shininess=60.0, depth=DEPTH_SPECULAR),
        Material("metal", specular=1.1, shininess=45.0, depth=DEPTH_SPECULAR),
        Material("black_foam", depth=DEPTH_NONE),
        Material(
            "glass", specular=0.9, shininess=80.0, depth=DEPTH_TRANSPARENT, tint=(0.80, 0.90, 0.86)
        ),
        Material("cloth"),
    ]
}
MATERIAL_IDS: dict[str, int] = {name: i for i, name in enumerate(MATERIALS)}


# --------------------------------------------------------------------------- meshes


@dataclass
class Mesh:
    """Triangles with per-triangle texture coordinates, tile names and materials.

    vertices (V, 3) float64 in the mesh's frame; triangles (T, 3) int64, counter-clockwise
    seen from outside; uv (T, 3, 2) float32 texel coordinates in [0, TILE) of the triangle's
    tile; vnormals (T, 3, 3) float32 unit vertex normals (smooth shading of highlights);
    tri_tile / tri_mat (T,) indices into `tiles` / `materials` (names).
    """

    vertices: np.ndarray
    triangles: np.ndarray
    uv: np.ndarray
    vnormals: np.ndarray
    tri_tile: np.ndarray
    tri_mat: np.ndarray
    tiles: list[str] = field(default_factory=list)
    materials: list[str] = field(default_factory=list)

    @property
    def n_triangles(self) -> int:
        return len(self.triangles)

    @staticmethod
    def concat(meshes: list[Mesh]) -> Mesh:
        """One mesh from several; tile and material names are merged."""
        tiles: list[str] = []
        materials: list[str] = []
        parts = []
        offset = 0
        for m in meshes:
            tmap = np.array([_index(tiles, t) for t in m.tiles], dtype=np.int64)
            mmap = np.array([_index(materials, x) for x in m.materials], dtype=np.int64)
            parts.append(
                (
                    m.vertices,
                    m.triangles + offset,
                    m.uv,
                    m.vnormals,
                    tmap[m.tri_tile],
                    mmap[m.tri_mat],
                )
            )
            offset += len(m.vertices)
        v, t, uv, vn, tt, tm = (np.concatenate(x) for x in zip(*parts, strict=True))
        return Mesh(v, t, uv, vn, tt, tm, tiles, materials)

    def transformed(self, T: np.ndarray) -> Mesh:
        """The mesh moved by a (4, 4) rigid transform."""
        R, t = T[:3, :3], T[:3, 3]
        vn = (self.vnormals.reshape(-1, 3) @ R.T).reshape(self.vnormals.shape).astype(np.float32)
        return Mesh(
            self.vertices @ R.T + t, self.triangles, self.uv, vn, self.tri_tile, self.tri_mat,
            list(self.tiles), list(self.materials),
        )  # fmt: skip

    def face_normals(self) -> np.ndarray:
        """(T, 3) unit normals from the winding."""
        p = self.vertices[self.triangles]
        n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.vertices.min(axis=0), self.vertices.max(axis=0)


def _index(names: list[str], name: str) -> int:
    if name not in names:
        names.append(name)
    return names.index(name)


def _quad(c, a, b, tile: str, material: str, uv_rect=(0.0, 0.0, 1.0, 1.0)) -> Mesh:
    """A rectangle centered at c with half-axes a (texture u) and b (texture v, up in the
    image); normal a x b. uv_rect: (u0, v0, u1, v1) fraction of the tile it maps to."""
    c, a, b = (np.asarray(x, dtype=np.float64) for x in (c, a, b))
    v = np.array([c - a - b, c + a - b, c + a + b, c - a + b])
    u0, v0, u1, v1 = (x * (TILE - 0.01) for x in uv_rect)
    tex = np.array([[u0, v1], [u1, v1], [u1, v0], [u0, v0]], dtype=np.float32)
    tris = np.array([[0, 1, 2], [0, 2, 3]])
    n = np.cross(a, b)
    n = (n / np.linalg.norm(n)).astype(np.float32)
    return Mesh(
        v, tris, tex[tris], np.broadcast_to(n, (2, 3, 3)).copy(),
        np.zeros(2, np.int64), np.zeros(2, np.int64), [tile], [material],
    )  # fmt: skip


def box_mesh(
    size, center=(0.0, 0.0, 0.0), tiles: dict[str, str] | str = "", material: str = "cardboard",
    skip: tuple[str, ...] = (),
) -> Mesh:  # fmt: skip
    """An axis-aligned box. tiles: one tile name, or {"top", "bottom", "sides", "front",
    "back", "left", "right"} -> tile name (missing faces fall back to "sides" then "top").
    skip: faces to leave out ("+x", "-x", "+y", "-y", "+z", "-z")."""
    sx, sy, sz = (s / 2 for s in size)
    c = np.asarray(center, dtype=np.float64)
    if isinstance(tiles, str):
        tiles = {"top": tiles}

    def tile(*keys: str) -> str:
        for k in (*keys, "sides", "top"):
            if k in tiles:
                return tiles[k]
        return ""

    X, Y, Z = np.eye(3)
    faces = {
        "+z": (c + sz * Z, sx * X, sy * Y, tile("top")),
        "-z": (c - sz * Z, sx * X, -sy * Y, tile("bottom")),
        "-y": (c - sy * Y, sx * X, sz * Z, tile("front")),
        "+y": (c + sy * Y, -sx * X, sz * Z, tile("back")),
        "+x": (c + sx * X, sy * Y, sz * Z, tile("right")),
        "-x": (c - sx * X, -sy * Y, sz * Z, tile("left")),
    }
    return Mesh.concat(
        [_quad(f[0], f[1], f[2], f[3], material) for k, f in faces.items() if k not in skip]
    )


def cylinder_mesh(
    radius: float, height: float, side_tile: str, cap_tile: str, material: str,
    segments: int = 32, cap_material: str | None = None,
) -> Mesh:  # fmt: skip
    """A closed cylinder along z centered at the origin; the side tile wraps around once."""
    th = np.linspace(0.0, 2 * np.pi, segments + 1)
    ring = np.column_stack([np.cos(th), np.sin(th)])  # (n+1, 2), last = first
    n = segments
    h = height / 2
    bottom = np.column_stack([radius * ring, np.full(n + 1, -h)])
    top = np.column_stack([radius * ring, np.full(n + 1, h)])
    v = np.concatenate([bottom, top])  # side vertices: i (bottom), n+1+i (top)
    i = np.arange(n)
    tris = np.concatenate(
        [np.column_stack([i, i + 1, n + 2 + i]), np.column_stack([i, n + 2 + i, n + 1 + i])]
    )
    u = (th / (2 * np.pi) * (TILE - 0.01)).astype(np.float32)
    tex_v = np.array([TILE - 0.01] * (n + 1) + [0.0] * (n + 1), np.float32)
    tex_u = np.concatenate([u, u])
    uv = np.stack([tex_u, tex_v], axis=-1)[tris]
    nrm = np.column_stack([ring, np.zeros(n + 1)]).astype(np.float32)
    vn = np.concatenate([nrm, nrm])[tris]
    side = Mesh(
        v,
        tris,
        uv,
        vn,
        np.zeros(2 * n, np.int64),
        np.zeros(2 * n, np.int64),
        [side_tile],
        [material],
    )

    caps = []
    for sign in (1.0, -1.0):
        cv = np.concatenate(
            [[[0.0, 0.0, sign * h]], np.column_stack([radius * ring[:n], np.full(n, sign * h)])]
        )
        j = np.arange(n)
        ring_next = (j + 1) % n + 1
        ct = np.column_stack([np.zeros(n, int), j + 1, ring_next])
        if sign < 0:
            ct = ct[:, [0, 2, 1]]
        cuv = ((cv[:, :2] / radius * 0.5 + 0.5) * (TILE - 0.01)).astype(np.float32)
        cuv[:, 1] = TILE - 0.01 - cuv[:, 1]
        cn = np.broadcast_to(np.array([0, 0, sign], np.float32), (n, 3, 3)).copy()
        caps.append(
            Mesh(cv, ct, cuv[ct], cn, np.zeros(n, np.int64), np.zeros(n, np.int64), [cap_tile],
                 [cap_material or material])
        )  # fmt: skip
    return Mesh.concat([side, *caps])


def heightfield_mesh(
    z: np.ndarray, size_xy: tuple[float, float], bottom: float, tile: str, material: str,
) -> Mesh:  # fmt: skip
    """A top surface z[j, i] over a regular grid spanning size_xy centered at the origin,
    closed by vertical skirts down to z = bottom (no bottom face)."""
    ny, nx = z.shape
    xs = np.linspace(-size_xy[0] / 2, size_xy[0] / 2, nx)
    ys = np.linspace(-size_xy[1] / 2, size_xy[1] / 2, ny)
    X, Y = np.meshgrid(xs, ys)
    v = np.column_stack([X.ravel(), Y.ravel(), z.ravel()])
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = (
        idx[:-1, :-1].ravel(),
        idx[:-1, 1:].ravel(),
        idx[1:, 1:].ravel(),
        idx[1:, :-1].ravel(),
    )
    tris = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    tex = np.column_stack(
        [
            (X.ravel() / size_xy[0] + 0.5) * (TILE - 0.01),
            (0.5 - Y.ravel() / size_xy[1]) * (TILE - 0.01),
        ]
    ).astype(np.float32)
    # smooth vertex normals from the height gradient
    gy, gx = np.gradient(z, ys, xs)
    vn = np.column_stack([-gx.ravel(), -gy.ravel(), np.ones(nx * ny)])
    vn = (vn / np.linalg.norm(vn, axis=1, keepdims=True)).astype(np.float32)
    top = Mesh(v, tris, tex[tris], vn[tris], np.zeros(len(tris), np.int64),
               np.zeros(len(tris), np.int64), [tile], [material])  # fmt: skip
    # skirts: walk the border counter-clockwise seen from above, outward normals
    border = np.concatenate([idx[0, :-1], idx[:-1, -1], idx[-1, :0:-1], idx[:0:-1, 0]])
    pts = v[border]
    nb = len(border)
    low = pts.copy()
    low[:, 2] = bottom
    sv = np.concatenate([pts, low])
    k = np.arange(nb)
    k1 = (k + 1) % nb
    st = np.concatenate([np.column_stack([nb + k, nb + k1, k1]), np.column_stack([nb + k, k1, k])])
    skirt = Mesh(sv, st, np.zeros((len(st), 3, 2), np.float32) + TILE / 2, np.zeros((len(st), 3, 3), np.float32),
                 np.zeros(len(st), np.int64), np.zeros(len(st), np.int64), [tile], [material])  # fmt: skip
    fn = skirt.face_normals().astype(np.float32)
    skirt.vnormals = np.repeat(fn[:, None, :], 3, axis=1)
    return Mesh.concat([top, skirt])


# --------------------------------------------------------------------------- textures


def smooth_noise(rng: np.random.Generator, shape: tuple[int, int], cells: int) -> np.ndarray:
    """(H, W) float32 noise in about [-1, 1], smooth over ~shape/cells texels."""
    g = rng.standard_normal((cells + 1, cells + 1)).astype(np.float32)
    return cv2.resize(g, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC) / 1.5


def _rgb(c) -> np.ndarray:
    return np.asarray(c, dtype=np.float32)


def _fill(color, rng: np.random.Generator | None = None, grain: float = 0.0) -> np.ndarray:
    img = np.empty((TILE, TILE, 3), np.float32)
    img[:] = _rgb(color)
    if rng is not None and grain > 0:
        img += rng.normal(0.0, grain, (TILE, TILE, 1)).astype(np.float32)
        img += grain * 1.5 * smooth_noise(rng, (TILE, TILE), 6)[..., None]
    return img


def _to_u8(img: np.ndarray) -> np.ndarray:
    return np.clip(img, 0, 255).astype(np.uint8)


def tex_plain(color, seed: int, grain: float = 2.0) -> np.ndarray:
    return _to_u8(_fill(color, np.random.default_rng(seed), grain))


def _text_lines(
    img: np.ndarray, rng: np.random.Generator, x0, y0, x1, y1, color, size: int = 5
) -> None:
    """Rows of word-like dark blocks, like printed text."""
    y = y0
    while y + size <= y1:
        x = x0 + int(rng.integers(0, 6))
        while x < x1 - 4:
            w = int(rng.integers(size, size * 5))
            img[y : y + size, x : min(x + w, x1)] = color
            x += w + int(rng.integers(2, size + 2))
        y += size + int(rng.integers(3, size + 3))


def tex_print(seed: int, base=None, palette=None) -> np.ndarray:
    """Packaging artwork: a colored background, bands, a logo, a product photo-ish blob and text."""
    rng = np.random.default_rng(seed)
    pal = palette or [
        (rng.integers(30, 230), rng.integers(30, 230), rng.integers(30, 230)) for _ in range(4)
    ]
    img = _fill(base or pal[0], rng, 3.0)
    yy, xx = np.mgrid[0:TILE, 0:TILE]
    # diagonal or horizontal bands
    for _ in range(int(rng.integers(1, 3))):
        a, w = rng.uniform(-0.6, 0.6), rng.uniform(15, 45)
        off = rng.uniform(0, TILE)
        band = np.abs((yy - off) - a * (xx - TILE / 2)) < w / 2
        img[band] = _rgb(pal[int(rng.integers(1, len(pal)))])
    # a logo: ring + disc
    cx, cy, r = rng.uniform(60, 196), rng.uniform(50, 120), rng.uniform(22, 45)
    d = np.hypot(xx - cx, yy - cy)
    img[d < r] = _rgb(pal[2])
    img[(d < r * 0.75) & (d > r * 0.55)] = _rgb((250, 250, 245))
    # a "photo": smooth colorful blob
    bx, by = int(rng.integers(20, 120)), int(rng.integers(140, 190))
    blob = smooth_noise(rng, (60, 100), 3)
    col = (
        _rgb(pal[3]) * (0.7 + 0.3 * blob[..., None])
        + 60 * smooth_noise(rng, (60, 100), 4)[..., None]
    )
    img[by : by + 60, bx : bx + 100] = col
    # text
    ink = (20, 20, 25) if img.mean() > 110 else (245, 245, 240)
    _text_lines(img, rng, 10, 8, 246, 40, ink, size=7)
    _text_lines(img, rng, 130, 140, 246, 246, ink, size=4)
    return _to_u8(img)


def tex_wood(seed: int, base=(176, 132, 88)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:TILE, 0:TILE].astype(np.float32)
    warp = 25 * smooth_noise(rng, (TILE, TILE), 4)
    grain = np.sin((yy + warp) * 0.35 + 3 * smooth_noise(rng, (TILE, TILE), 12))
    fine = rng.normal(0, 1, (TILE, TILE)).astype(np.float32)
    shade = 1.0 + 0.10 * grain + 0.03 * fine + 0.06 * smooth_noise(rng, (TILE, TILE), 3)
    return _to_u8(_rgb(base) * shade[..., None])


def tex_cardboard(seed: int, base=(190, 150, 105)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    yy = np.arange(TILE, dtype=np.float32)[:, None]
    shade = 1.0 + 0.025 * np.sin(yy * 1.3) + 0.05 * smooth_noise(rng, (TILE, TILE), 5)
    shade += 0.03 * rng.normal(0, 1, (TILE, TILE)).astype(np.float32)
    return _to_u8(_rgb(base) * shade[..., None])


def tex_fabric(seed: int, base=(70, 82, 110), check=(90, 100, 135)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:TILE, 0:TILE]
    weave = ((xx // 2 + yy // 2) % 2).astype(np.float32)
    img = _rgb(base) * (1 - 0.5 * weave[..., None]) + _rgb(check) * (0.5 * weave[..., None])
    img *= (1.0 + 0.05 * smooth_noise(rng, (TILE, TILE), 8))[..., None]
    return _to_u8(img)


def tex_plastic(seed: int, base=(60, 95, 150)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:TILE, 0:TILE]
    ribs = 1.0 - 0.05 * ((xx % 32) < 3)  # molded ribs
    shade = ribs * (1.0 + 0.03 * smooth_noise(rng, (TILE, TILE), 6))
    shade += 0.015 * rng.normal(0, 1, (TILE, TILE))
    return _to_u8(_rgb(base) * shade[..., None])


def tex_book_pages(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = _fill((236, 230, 212), rng, 2.0)
    lines = (np.arange(TILE) % 3 == 0)[:, None] & np.ones((1, TILE), bool)
    img[lines] *= 0.93
    return _to_u8(img)


def tex_envelope(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = _fill((238, 236, 226), rng, 1.5)
    _text_lines(img, rng, 100, 130, 220, 175, (40, 40, 90), size=5)  # address
    img[20:52, 200:236] = (200, 60, 60)  # stamp
    img[24:48, 204:232] = (230, 200, 120)
    _text_lines(img, rng, 16, 16, 110, 40, (60, 60, 60), size=3)  # sender
    return _to_u8(img)


def tex_index_card(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = _fill((248, 248, 244), rng, 1.5)
    for y in range(60, TILE, 18):
        img[y : y + 2] = (140, 170, 215)
    img[40:43] = (220, 90, 100)
    _text_lines(img, rng, 10, 62, 200, 150, (30, 40, 110), size=4)
    return _to_u8(img)


def tex_dice(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = _fill((242, 240, 232), rng, 1.5)
    yy, xx = np.mgrid[0:TILE, 0:TILE]
    for cx, cy in [(64, 64), (192, 192), (128, 128), (64, 192), (192, 64)]:
        img[np.hypot(xx - cx, yy - cy) < 22] = (25, 25, 30)
    return _to_u8(img)


def tex_can(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = _fill((200, 30, 40), rng, 2.0)
    yy, xx = np.mgrid[0:TILE, 0:TILE]
    wave = np.abs(yy - 128 - 25 * np.sin(xx / TILE * 4 * np.pi)) < 10
    img[wave] = (245, 245, 245)
    img[:14] = img[-14:] = (185, 188, 192)  # bare metal rims
    _text_lines(img, rng, 30, 60, 120, 90, (250, 250, 250), size=9)
    return _to_u8(img)


def tex_can_lid(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = _fill((190, 192, 196), rng, 3.0)
    yy, xx = np.mgrid[0:TILE, 0:TILE]
    d = np.hypot(xx - 128, yy - 128)
    img[(d > 100) & (d < 110)] *= 0.8
    img[(np.abs(xx - 128) < 18) & (yy > 60) & (yy < 120)] *= 0.7  # tab
    return _to_u8(img)


def tex_towel(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:TILE, 0:TILE]
    terry = rng.normal(0, 1, (TILE, TILE)).astype(np.float32)
    img = _rgb((60, 150, 140)) * (1.0 + 0.08 * terry)[..., None]
    stripe = (yy % 64) < 10
    img[stripe] = _rgb((235, 225, 200)) * (1.0 + 0.06 * terry[stripe])[..., None]
    return _to_u8(img)


def tex_tube(seed: int) -> np.ndarray:
    return tex_print(
        seed,
        base=(200, 40, 35),
        palette=[(200, 40, 35), (250, 220, 60), (40, 40, 40), (230, 190, 120)],
    )


def tex_spool(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = _fill((40, 120, 200), rng, 2.0)
    img[::3] *= 0.85  # thread windings
    return _to_u8(img)


# Tile name -> generator; the world builds one atlas of all of them (see `all_tiles`).
TILE_GENERATORS: dict[str, Callable[[], np.ndarray]] = {}


def register_tile(name: str, make: Callable[[], np.ndarray]) -> str:
    TILE_GENERATORS[name] = make
    return name


@cache
def tile_image(name: str) -> np.ndarray:
    """(TILE, TILE, 3) uint8 RGB texture of a registered tile (cached)."""
    if name not in TILE_GENERATORS:
        raise RobotIOError(f"expected a registered texture tile, got {name!r}")
    img = TILE_GENERATORS[name]()
    assert img.shape == (TILE, TILE, 3) and img.dtype == np.uint8, name
    return img


def _seed(name: str) -> int:
    return zlib.crc32(name.encode())


# --------------------------------------------------------------------------- catalog

REST_ROTATIONS: dict[str, np.ndarray] = {
    "z_up": np.eye(3),
    "y_up": Rotation.from_euler("x", 90, degrees=True).as_matrix(),  # local y -> up
    "x_up": Rotation.from_euler("y", -90, degrees=True).as_matrix(),  # local x -> up
}


@dataclass(frozen=True)
class ObjectSpec:
    """One object of the catalog.

    size: (3,) bounding box in meters of the mesh in its local frame; shape: "box",
    "cylinder" (axis = local z, diameter size[0]) or "cloth" (a new wrinkled heightfield per
    placement, height up to size[2]); rests: allowed resting orientations (keys of
    REST_ROTATIONS: which local axis points up). tiles: texture tile names by face
    ("top", "sides", ...) for boxes, ("side", "cap") for cylinders.
    """

    name: str
    categories: tuple[str, ...]
    size: tuple[float, float, float]
    material: str
    shape: str = "box"
    rests: tuple[str, ...] = ("z_up",)
    tiles: dict[str, str] = field(default_factory=dict, compare=False, hash=False)
    cap_material: str | None = None
    description: str = ""

    def summary(self) -> dict[str, Any]:
        """Row of `robolabel sim objects`."""
        return {
            "name": self.name,
            "categories": list(self.categories),
            "size_mm": " x ".join(f"{s * 1000:.0f}" for s in self.size),
            "material": self.material,
        }

    @property
    def deformable(self) -> bool:
        return self.shape == "cloth"

    def rest_extent(self, rest: str) -> np.ndarray:
        """(3,) bounding box size after the rest rotation (x, y footprint, z height)."""
        R = REST_ROTATIONS[rest]
        return np.abs(R) @ np.asarray(self.size)

    def mesh(self, shape_seed: int | None = None) -> Mesh:
        """The object's triangles in its local frame (cloth: wrinkles drawn from shape_seed)."""
        sx, sy, sz = self.size
        if self.shape == "box":
            return box_mesh(self.size, tiles=self.tiles, material=self.material)
        if self.shape == "cylinder":
            return cylinder_mesh(
                sx / 2, sz, self.tiles["side"], self.tiles["cap"], self.material,
                cap_material=self.cap_material,
            )  # fmt: skip
        if self.shape == "cloth":
            return _cloth(self, np.random.default_rng(shape_seed or 0))
        raise RobotIOError(
            f"{self.name}: expected shape box, cylinder or cloth, got {self.shape!r}"
        )


def _cloth(spec: ObjectSpec, rng: np.random.Generator) -> Mesh:
    """A folded towel lying on the floor: a wrinkled heightfield of 2-size[2] mm height."""
    sx, sy, sz = spec.size
    nx, ny = 22, 18
    yy, xx = np.meshgrid(np.linspace(0, 1, ny), np.linspace(0, 1, nx), indexing="ij")
    z = 0.45 + 0.25 * smooth_noise(rng, (ny, nx), 3)
    for _ in range(3):  # wrinkles: ridges along random directions
        a = rng.uniform(0, np.pi)
        f = rng.uniform(2.0, 5.0)
        z += rng.uniform(0.08, 0.2) * np.sin(
            2 * np.pi * f * (np.cos(a) * xx + np.sin(a) * yy) + rng.uniform(0, 6.3)
        )
    edge = np.minimum.reduce([xx, 1 - xx, yy, 1 - yy])
    z *= np.clip(edge / 0.12, 0.25, 1.0)  # thinner at the hem
    z = np.clip(z, 0.12, 1.0)
    z = -sz / 2 + 0.002 + (sz - 0.002) * (z - z.min()) / max(z.max() - z.min(), 1e-6) * 0.999
    return heightfield_mesh(z, (sx, sy), -sz / 2, spec.tiles["top"], spec.material)


def _obj(name, categories, size, material, tiles, **kw) -> ObjectSpec:
    return ObjectSpec(name, tuple(categories), tuple(size), material, tiles=tiles, **kw)


def _t(obj: str, part: str, make: Callable[[int], np.ndarray]) -> str:
    name = f"obj:{obj}:{part}"
    return register_tile(name, lambda: make(_seed(name)))


CATALOG: dict[str, ObjectSpec] = {
    o.name: o
    for o in [
        _obj("cracker_box", ["textured", "box"], (0.16, 0.21, 0.06), "print",
             {"top": _t("cracker_box", "top", lambda s: tex_print(s, base=(210, 40, 35))),
              "sides": _t("cracker_box", "sides", lambda s: tex_print(s + 1, base=(230, 200, 60)))},
             description="a cereal-style cracker box lying on its back"),
        _obj("tea_box", ["textured", "box"], (0.14, 0.07, 0.065), "print",
             {"top": _t("tea_box", "top", lambda s: tex_print(s, base=(40, 120, 70))),
              "sides": _t("tea_box", "sides", lambda s: tex_print(s + 1, base=(230, 230, 210)))},
             rests=("z_up", "y_up")),
        _obj("crayola_box", ["textured", "box"], (0.10, 0.145, 0.025), "print",
             {"top": _t("crayola_box", "top", lambda s: tex_print(s, base=(245, 210, 40))),
              "sides": _t("crayola_box", "sides", lambda s: tex_print(s + 1, base=(40, 150, 60)))}),
        _obj("white_box", ["plain", "box"], (0.12, 0.09, 0.05), "cardboard",
             {"top": _t("white_box", "all", lambda s: tex_plain((232, 232, 226), s))},
             description="an unprinted white carton"),
        _obj("kraft_box", ["plain", "box"], (0.15, 0.10, 0.07), "cardboard",
             {"top": _t("kraft_box", "all", lambda s: tex_cardboard(s, base=(168, 126, 84)))},
             description="an unprinted brown carton, close in color to the shelf"),
        _obj("book", ["textured", "book"], (0.15, 0.22, 0.025), "glossy_print",
             {"top": _t("book", "cover", lambda s: tex_print(s, base=(30, 50, 110))),
              "bottom": _t("book", "back", lambda s: tex_print(s + 1, base=(30, 50, 110))),
              "sides": _t("book", "pages", tex_book_pages)},
             description="a paperback lying flat"),
        _obj("envelope", ["thin", "envelope"], (0.11, 0.22, 0.003), "paper",
             {"top": _t("envelope", "front", tex_envelope),
              "sides": _t("envelope", "edge", lambda s: tex_plain((236, 234, 224), s))},
             description="a 3 mm letter envelope lying flat"),
        _obj("index_cards", ["thin", "cards"], (0.076, 0.127, 0.004), "paper",
             {"top": _t("index_cards", "front", tex_index_card),
              "sides": _t("index_cards", "edge", lambda s: tex_plain((246, 246, 240), s))},
             description="a 4 mm stack of ruled index cards"),
        _obj("water_bottle", ["no_depth", "transparent", "bottle", "cylinder"], (0.066, 0.066, 0.20),
             "glass", {"side": _t("water_bottle", "side", lambda s: tex_plain((230, 240, 240), s)),
                       "cap": _t("water_bottle", "cap", lambda s: tex_plain((40, 90, 190), s))},
             shape="cylinder", rests=("x_up", "y_up"),
             description="a clear plastic bottle lying on its side"),
        _obj("black_foam_block", ["no_depth", "dark_specular", "black", "box"], (0.10, 0.07, 0.04),
             "black_foam", {"top": _t("black_foam_block", "all", lambda s: tex_plain((14, 14, 16), s, 1.0))},
             description="a matte black foam block: no IR return"),
        _obj("soda_can", ["dark_specular", "specular", "can", "cylinder"], (0.066, 0.066, 0.122),
             "metal", {"side": _t("soda_can", "side", tex_can), "cap": _t("soda_can", "lid", tex_can_lid)},
             shape="cylinder", rests=("z_up", "x_up"),
             description="a shiny aluminium can: holes and outliers in its highlights"),
        _obj("glossy_case", ["dark_specular", "specular", "box"], (0.13, 0.09, 0.03), "glossy_plastic",
             {"top": _t("glossy_case", "all", lambda s: tex_plain((28, 32, 48), s, 1.0))},
             description="a dark glossy plastic case"),
        _obj("cloth", ["deformable", "cloth"], (0.20, 0.16, 0.03), "cloth",
             {"top": _t("cloth", "top", tex_towel)}, shape="cloth",
             description="a folded towel, wrinkled differently at every placement"),
        _obj("expo_markers", ["textured", "box"], (0.13, 0.055, 0.02), "print",
             {"top": _t("expo_markers", "top", lambda s: tex_print(s, base=(240, 240, 235))),
              "sides": _t("expo_markers", "sides", lambda s: tex_print(s + 1, base=(30, 60, 160)))},
             description="a blister pack of markers"),
        _obj("dice", ["small", "box"], (0.018, 0.018, 0.018), "plastic",
             {"top": _t("dice", "face", tex_dice)}, description="an 18 mm die"),
        _obj("eraser", ["small", "box"], (0.03, 0.02, 0.011), "plastic",
             {"top": _t("eraser", "all", lambda s: tex_plain((235, 120, 150), s))}),
        _obj("thread_spool", ["small", "cylinder"], (0.028, 0.028, 0.028), "plastic",
             {"side": _t("thread_spool", "side", tex_spool),
              "cap": _t("thread_spool", "cap", lambda s: tex_plain((225, 215, 190), s))},
             shape="cylinder", rests=("z_up", "x_up")),
        _obj("chips_tube", ["textured", "cylinder"], (0.076, 0.076, 0.23), "print",
             {"side": _t("chips_tube", "side", tex_tube),
              "cap": _t("chips_tube", "cap", lambda s: tex_plain((200, 40, 35), s))},
             shape="cylinder", rests=("x_up", "y_up"), description="a chips tube lying on its side"),
    ]
}  # fmt: skip


def get_object(name: str) -> ObjectSpec:
    """The catalog entry `name`; RobotIOError listing the known names otherwise."""
    try:
        return CATALOG[name]
    except KeyError:
        raise RobotIOError(
            f"unknown object {name!r}; the simulator knows: {', '.join(sorted(CATALOG))} "
            "(see `robolabel sim objects`)"
        ) from None


def objects_in(category: str) -> list[str]:
    """Names of the catalog objects that have `category`."""
    return [n for n, o in CATALOG.items() if category in o.categories]
