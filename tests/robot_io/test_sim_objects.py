"""The simulator's object catalog: coverage of the hard cases, meshes, textures, errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from robot_io.errors import RobotIOError
from robot_io.sim.objects import (
    CATALOG,
    DEPTH_NONE,
    DEPTH_SPECULAR,
    DEPTH_TRANSPARENT,
    MATERIALS,
    TILE,
    get_object,
    objects_in,
    tile_image,
)
from robot_io.sim.workcells import build_workcell
from robot_io.types import WorkcellSpec

BENCHMARK_CATEGORIES = [
    "textured",
    "plain",
    "thin",
    "no_depth",
    "dark_specular",
    "deformable",
    "small",
]


def test_catalog_covers_the_hard_cases():
    assert len(CATALOG) >= 12
    for cat in [*BENCHMARK_CATEGORIES, "box", "book", "cylinder", "envelope", "cards"]:
        assert objects_in(cat), f"no object in category {cat!r}"
    for name in objects_in("thin"):
        assert min(CATALOG[name].size) <= 0.005, name
    for name in objects_in("small"):
        assert max(CATALOG[name].size) <= 0.03, name
    depth_modes = {MATERIALS[CATALOG[n].material].depth for n in objects_in("no_depth")}
    assert depth_modes == {DEPTH_NONE, DEPTH_TRANSPARENT}  # a black and a transparent object
    assert any(MATERIALS[CATALOG[n].material].depth == DEPTH_SPECULAR for n in CATALOG)
    assert any(
        CATALOG[n].shape == "cylinder" and MATERIALS[CATALOG[n].material].depth == DEPTH_SPECULAR
        for n in CATALOG
    )
    assert all(CATALOG[n].deformable for n in objects_in("deformable"))
    book = get_object("book")
    assert book.rests == ("z_up",) and book.size[2] < min(book.size[:2])  # lies flat


def test_get_object_error_lists_the_known_names():
    with pytest.raises(RobotIOError) as e:
        get_object("flux_capacitor")
    msg = str(e.value)
    assert "flux_capacitor" in msg
    for name in CATALOG:
        assert name in msg


def test_summary_is_what_the_cli_prints():
    for spec in CATALOG.values():
        s = spec.summary()
        assert set(s) == {"name", "categories", "size_mm", "material"}
        assert isinstance(s["categories"], list) and all(
            isinstance(c, str) for c in s["categories"]
        )
        assert isinstance(s["size_mm"], str) and s["size_mm"].count("x") == 2
        assert s["material"] in MATERIALS
    from robolabel import app

    result = CliRunner().invoke(app, ["sim", "objects", "--json"])
    assert result.exit_code == 0, result.output
    rows = json.loads(result.output)
    assert [r["name"] for r in rows] == list(CATALOG)


@pytest.mark.parametrize("name", sorted(CATALOG))
def test_meshes_match_their_size_and_face_outward(name):
    spec = CATALOG[name]
    mesh = spec.mesh(shape_seed=1)
    lo, hi = mesh.bounds()
    size = np.asarray(spec.size)
    if spec.deformable:
        assert np.all(hi - lo <= size + 1e-9)
        assert hi[2] - lo[2] > 0.4 * size[2]
    else:
        np.testing.assert_allclose(hi - lo, size, atol=1e-9)
    np.testing.assert_allclose((hi + lo)[:2] / 2, 0, atol=1e-9)  # centered
    assert np.all(mesh.uv >= 0) and np.all(mesh.uv < TILE)
    assert mesh.triangles.min() >= 0 and mesh.triangles.max() < len(mesh.vertices)
    n = mesh.face_normals()
    assert np.allclose(np.linalg.norm(n, axis=1), 1)
    if spec.shape in ("box", "cylinder"):  # convex: every face normal points away from the center
        c = mesh.vertices[mesh.triangles].mean(axis=1)
        assert np.all(np.sum(n * c, axis=1) > 0)
        # closed: every edge is shared by exactly two triangles (after merging positions)
        _, inv = np.unique(np.round(mesh.vertices, 9), axis=0, return_inverse=True)
        t = inv.ravel()[mesh.triangles]
        edges = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
        _, counts = np.unique(edges, axis=0, return_counts=True)
        assert np.all(counts == 2)
    else:  # cloth: the top faces up
        assert (n[:, 2] > 0.3).mean() > 0.7
    vn = np.linalg.norm(mesh.vnormals, axis=2)
    assert np.allclose(vn, 1, atol=1e-5)


def test_cloth_wrinkles_differently_at_every_placement():
    cloth = get_object("cloth")
    a, b, c = cloth.mesh(1), cloth.mesh(1), cloth.mesh(2)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    assert np.abs(a.vertices[:, 2] - c.vertices[:, 2]).max() > 0.003
    top = a.vertices[a.vertices[:, 2] > a.vertices[:, 2].min() + 1e-6]
    assert top[:, 2].std() > 0.002  # wrinkled, not flat


def test_textures_are_deterministic_and_look_like_their_kind():
    textured = tile_image("obj:cracker_box:top")
    assert textured.shape == (TILE, TILE, 3) and textured.dtype == np.uint8
    assert textured.std() > 30
    plain = tile_image("obj:white_box:all")
    assert plain.std() < 6 and plain.mean() > 200
    black = tile_image("obj:black_foam_block:all")
    assert black.mean() < 25
    tile_image.cache_clear()
    np.testing.assert_array_equal(tile_image("obj:cracker_box:top"), textured)
    with pytest.raises(RobotIOError, match="texture tile"):
        tile_image("obj:nothing")


@pytest.mark.parametrize("kind", ["shelf_bin", "tote"])
def test_workcell_interior_is_the_spec(kind):
    spec = WorkcellSpec.default(kind)
    model = build_workcell(spec)
    np.testing.assert_allclose(model.interior[1] - model.interior[0], spec.size)
    v = model.mesh.vertices
    # the interior floor is at z = 0 and nothing of the workcell intrudes into the interior
    c = model.mesh.vertices[model.mesh.triangles].mean(axis=1)
    lo, hi = model.interior
    inside = np.all((c > lo + 1e-6) & (c < hi - 1e-6), axis=1)
    if kind == "shelf_bin":  # only the lip sits inside, along the front edge of the floor
        assert np.all(c[inside][:, 1] < lo[1] + 0.02) and np.all(c[inside][:, 2] < 0.02)
    else:
        assert not inside.any()
    assert v[:, 2].min() < 0.0 + 1e-9
    assert np.isclose(np.linalg.norm(model.light_dir), 1)
    # faces on the interior box face into it; the faces of the mesh are the faces
    center = (lo + hi) / 2
    n_interior = 0
    for i, f in enumerate(model.faces):
        on_box = np.isclose(f.pos, lo[f.axis]) or np.isclose(f.pos, hi[f.axis])
        spans = np.all(f.lo <= np.delete(center, f.axis)) and np.all(
            f.hi >= np.delete(center, f.axis)
        )
        if on_box and spans:
            n_interior += 1
            assert f.side * (center[f.axis] - f.pos) > 0, f"face {i} faces away from the interior"
        np.testing.assert_allclose(model.mesh.face_normals()[2 * i, f.axis], f.side)
    assert n_interior == 5  # floor, back or ceiling, and walls: the open face has none
