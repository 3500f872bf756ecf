"""Voxels seen through a rig: projection, lookups, coarse-to-fine candidates vs brute force, depth."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from preditor3d.asset import Part, asset_from_parts
from preditor3d.cameras import Camera, Rig, four_view_rig, orbit_rig
from preditor3d.fields import from_mesh
from preditor3d.render import render
from preditor3d.types import Field, GridSpec
from preditor3d.voxels import (Projection, coarse_field, field_depth, hull_candidates, project, project_voxels,
                              visibility)


@pytest.mark.parametrize("resolution", [16, 33])
def test_project_voxels_is_project_of_the_centres(resolution):
    """The per-axis-table projection of voxel centres equals projecting the centre points: the same pixel
    except within float32 rounding of a pixel border, the same depth to rounding."""
    spec = GridSpec.unit(resolution)
    rig = four_view_rig(0.9, 48)
    flat = np.arange(spec.resolution ** 3)
    a, b = project_voxels(spec, flat, rig), project(spec.flat_centers(flat), rig)
    np.testing.assert_allclose(a.depth, b.depth, rtol=1e-6, atol=1e-6)
    uv = np.stack([cam.project(spec.flat_centers(flat))[0] for cam in rig])  # (N,P,2) float64
    border = (np.abs(uv - np.round(uv)) < 1e-3).any(axis=-1)
    same = (a.pixel(48, 48) == b.pixel(48, 48)) & (a.inside == b.inside)
    assert np.all(same | border | ~b.inside)
    assert np.array_equal(a.inside | border, b.inside | border)


def brute_candidates(spec: GridSpec, rig: Rig, any_masks=None, all_masks=None, within=None) -> np.ndarray:
    """Every voxel centre projected at full resolution (no coarse pass), tested by direct indexing."""
    flat = np.arange(spec.resolution**3)
    proj = project_voxels(spec, flat, rig)
    px = proj.pixel(*rig.size)
    ok = proj.inside.any(axis=0)
    if any_masks is not None:
        ok &= (proj.inside & any_masks.reshape(-1)[px]).any(axis=0)
    if all_masks is not None:
        ok &= (~proj.inside | all_masks.reshape(-1)[px]).all(axis=0)
    if within is not None:
        ok &= within.ravel()
    return flat[ok]


def sparse_masks(rng, n: int, h: int, w: int, dots: int = 8) -> np.ndarray:
    """Single pixels scattered over the image, including its four borders: the hardest case for a
    coarse pass (nothing to dilate into, projections leaving the image)."""
    m = np.zeros((n, h, w), dtype=bool)
    for k in range(n):
        m[k, rng.integers(0, h, dots), rng.integers(0, w, dots)] = True
        m[k, 0, rng.integers(0, w)] = m[k, h - 1, rng.integers(0, w)] = True
        m[k, rng.integers(0, h), 0] = m[k, rng.integers(0, h), w - 1] = True
    return m


RIGS = {
    "four-default": lambda: four_view_rig(size=64),
    "four-r0.6": lambda: four_view_rig(0.6, 64),
    "four-r0.5-48px": lambda: four_view_rig(0.5, 48),
    "orbit5-r0.7": lambda: orbit_rig(5, 0.7, 40),
}


@pytest.mark.parametrize("rig_name", list(RIGS))
@pytest.mark.parametrize("resolution", [32, 37, 64])
def test_hull_candidates_any_equals_brute_force(rig_name, resolution):
    rig = RIGS[rig_name]()
    spec = GridSpec.unit(resolution)
    rng = np.random.default_rng(resolution)
    masks = sparse_masks(rng, len(rig), *rig.size)
    got = hull_candidates(spec, rig, any_masks=masks)
    ref = brute_candidates(spec, rig, any_masks=masks)
    missed = np.setdiff1d(ref, got)
    in_cube = (np.abs(spec.flat_centers(missed)).max(axis=1) <= 0.5).sum()
    assert len(missed) == 0, (f"coarse-to-fine missed {len(missed)} of {len(ref)} voxels ({in_cube} inside the "
                              f"unit cube), e.g. voxel {np.unravel_index(missed[:1], spec.shape)}")
    np.testing.assert_array_equal(got, ref)


@pytest.mark.parametrize("rig_name", list(RIGS))
def test_hull_candidates_all_equals_brute_force(rig_name):
    rig = RIGS[rig_name]()
    spec = GridSpec.unit(40)
    rng = np.random.default_rng(7)
    n, h, w = len(rig), *rig.size
    yy, xx = np.mgrid[:h, :w]
    # a disc per view, at a random place (sometimes crossing the border), plus random speckle
    masks = np.zeros((n, h, w), dtype=bool)
    for k in range(n):
        cy, cx, r = rng.uniform(0, h), rng.uniform(0, w), rng.uniform(0.2, 0.5) * h
        masks[k] = (yy - cy) ** 2 + (xx - cx) ** 2 < r**2
    masks |= rng.random(masks.shape) < 0.02
    got = hull_candidates(spec, rig, all_masks=masks)
    np.testing.assert_array_equal(got, brute_candidates(spec, rig, all_masks=masks))
    both = hull_candidates(spec, rig, any_masks=sparse_masks(rng, n, h, w, 40), all_masks=masks)
    assert len(both) <= len(got)


def test_hull_candidates_any_all_within_equals_brute_force():
    rig = four_view_rig(0.7, 64)
    spec = GridSpec.unit(48)
    rng = np.random.default_rng(3)
    any_m = sparse_masks(rng, 4, 64, 64, 30)
    all_m = any_m.copy()
    all_m[:, 8:56, 8:56] = True
    within = rng.random(spec.shape) < 0.3
    got = hull_candidates(spec, rig, any_masks=any_m, all_masks=all_m, within=within)
    ref = brute_candidates(spec, rig, any_masks=any_m, all_masks=all_m, within=within)
    np.testing.assert_array_equal(got, ref)
    assert len(ref) > 50


def test_hull_candidates_silhouette_hull_of_a_sphere():
    """Masks = a sphere's silhouettes: the hull holds every voxel inside the sphere."""
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    asset = asset_from_parts([Part("s", sphere)])
    rig = four_view_rig(asset.radius, 64)
    views = render(asset, rig)
    spec = GridSpec.unit(40)
    got = hull_candidates(spec, rig, any_masks=views.silhouette, all_masks=views.silhouette)
    np.testing.assert_array_equal(got, brute_candidates(spec, rig, views.silhouette, views.silhouette))
    inside = np.flatnonzero(np.linalg.norm(spec.flat_centers(np.arange(40**3)), axis=1) < 0.45)
    assert np.isin(inside, got).all()


def test_hull_candidates_edge_cases():
    rig = four_view_rig(size=32)
    spec = GridSpec.unit(32)
    with pytest.raises(ValueError, match="any_masks, all_masks"):
        hull_candidates(spec, rig)
    empty = np.zeros((4, 32, 32), dtype=bool)
    assert len(hull_candidates(spec, rig, any_masks=empty)) == 0
    full = np.ones((4, 32, 32), dtype=bool)
    assert len(hull_candidates(spec, rig, any_masks=full, within=np.zeros(spec.shape, bool))) == 0
    everything = hull_candidates(spec, rig, any_masks=full)
    np.testing.assert_array_equal(everything, brute_candidates(spec, rig, any_masks=full))
    assert everything.dtype.kind == "i" and (np.diff(everything) > 0).all()  # sorted, unique


# ----------------------------------------------------------------------------------------- projection
def test_project_matches_the_cameras():
    rig = four_view_rig(size=48)
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.5, 0.5, (500, 3))
    proj = project(pts, rig)
    assert isinstance(proj, Projection)
    assert proj.row.shape == proj.col.shape == proj.inside.shape == proj.depth.shape == (4, 500)
    for k, cam in enumerate(rig):
        row, col, inside = cam.pixel_index(pts)
        _, depth = cam.project(pts)
        # same pixel except, at most, for points within float32 rounding of a pixel border
        uv, _ = cam.project(pts)
        clear = (np.abs(uv - np.round(uv)) > 1e-4).all(axis=1)
        np.testing.assert_array_equal(proj.row[k][clear], row[clear])
        np.testing.assert_array_equal(proj.col[k][clear], col[clear])
        np.testing.assert_array_equal(proj.inside[k][clear], inside[clear])
        np.testing.assert_allclose(proj.depth[k], depth, rtol=1e-6)


def test_lookup_fill_behaviour():
    rig = Rig("t", (Camera.orbit(0, 0, 40, 2.0, 8, 6), Camera.orbit(90, 0, 40, 2.0, 8, 6)))
    pts = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 0.0, 10.0]])  # centre; off to +x; towards +z
    proj = project(pts, rig)
    np.testing.assert_array_equal(proj.inside, [[True, False, False], [True, False, False]])
    img = np.arange(2 * 6 * 8, dtype=np.float32).reshape(2, 6, 8)
    vals = proj.lookup(img, fill=-7)
    assert vals.dtype == np.float32 and vals.shape == (2, 3)
    np.testing.assert_array_equal(vals[:, 1:], -7)
    np.testing.assert_array_equal(vals[:, 0], img[:, 3, 4])  # the origin lands on pixel (3, 4)
    rgb = np.random.default_rng(0).random((2, 6, 8, 3)).astype(np.float32)
    v3 = proj.lookup(rgb, fill=1.0)
    assert v3.shape == (2, 3, 3)
    np.testing.assert_array_equal(v3[:, 1:], 1.0)
    np.testing.assert_array_equal(v3[:, 0], rgb[:, 3, 4])
    masks = np.ones((2, 6, 8), dtype=bool)
    assert proj.lookup(masks, fill=False).tolist() == [[True, False, False], [True, False, False]]
    assert proj.lookup(masks, fill=True).all()
    depth = np.zeros((2, 6, 8), dtype=np.float32)
    assert np.isinf(proj.lookup(depth, fill=np.inf)[:, 1:]).all()


def test_visibility_against_a_depth_map():
    cam = Camera.orbit(0, 0, 40, 2.0, 16, 16)
    rig = Rig("t", (cam,))
    depth = np.full((1, 16, 16), 1.5, dtype=np.float32)  # a wall at z = 0.5
    pts = np.array([[0, 0, 0.5], [0, 0, 0.45], [0, 0, 0.0], [0, 0, 0.9], [0, 0, 0.52]])
    vis, occ = visibility(project(pts, rig), depth, tol=0.03)
    assert vis[0].tolist() == [True, False, False, False, True]
    assert occ[0].tolist() == [False, True, True, False, False]  # behind the wall
    # in front of the wall by more than tol: neither visible nor occluded
    bg = np.full((1, 16, 16), np.inf, dtype=np.float32)
    vis, occ = visibility(project(pts, rig), bg, tol=0.03)
    assert not vis.any() and not occ.any()


# ----------------------------------------------------------------------------------------- depth
@pytest.fixture(scope="module")
def sphere_scene():
    asset = asset_from_parts([Part("s", trimesh.creation.icosphere(subdivisions=4, radius=1.0))])
    spec = GridSpec.unit(64)
    rig = four_view_rig(asset.radius, 96)
    return asset, spec, from_mesh(asset, spec), rig, render(asset, rig)


def test_field_depth_matches_the_renderer(sphere_scene):
    asset, spec, field, rig, views = sphere_scene
    fd = field_depth(field, rig)
    assert fd.shape == views.depth.shape and fd.dtype == np.float32
    both = np.isfinite(fd) & np.isfinite(views.depth)
    union = np.isfinite(fd) | np.isfinite(views.depth)
    assert both.sum() / union.sum() > 0.98  # same silhouettes up to the rim
    err = np.abs(fd[both] - views.depth[both]) / spec.voxel_size
    assert np.percentile(err, 99) < 0.5 and np.median(err) < 0.05
    # away from the rim (where rays graze the sphere) the depth is within a quarter voxel
    o, d = zip(*(c.rays() for c in rig))
    o, d = np.stack(o), np.stack(d)
    b = np.einsum("nij,nij->ni", o, d)
    disc = (b**2 - (np.einsum("nij,nij->ni", o, o) - 0.25)).reshape(fd.shape)
    frontal = both & (disc > 0.05)
    assert (np.abs(fd[frontal] - views.depth[frontal]) < 0.25 * spec.voxel_size).all()


def test_field_depth_is_cached_per_rig(sphere_scene):
    _, _, field, rig, _ = sphere_scene
    a = field_depth(field, rig)
    assert field_depth(field, rig) is a
    other = four_view_rig(0.5, 32)
    b = field_depth(field, other)
    assert b.shape == (4, 32, 32) and field_depth(field, rig) is a


def test_field_depth_of_an_empty_field():
    spec = GridSpec.unit(16)
    f = Field(spec, np.full(spec.shape, 0.1, np.float32), np.ones(spec.shape + (3,), np.float32), 0.1)
    assert np.isinf(field_depth(f, four_view_rig(size=8))).all()


def test_coarse_field_samples_every_kth_voxel_centre():
    spec = GridSpec.unit(200)
    rng = np.random.default_rng(0)
    sdf = rng.standard_normal(spec.shape).astype(np.float32)
    f = Field(spec, sdf, np.zeros(spec.shape + (3,), np.float32), 1.0)
    c = coarse_field(f, 128)
    assert c.spec.resolution == 100
    np.testing.assert_array_equal(c.sdf, sdf[::2, ::2, ::2])
    idx = rng.integers(0, 100, (50, 3))
    np.testing.assert_allclose(c.spec.centers(idx), spec.centers(2 * idx), atol=1e-12)
    small = Field(GridSpec.unit(64), np.zeros((64,) * 3, np.float32), np.zeros((64,) * 3 + (3,), np.float32), 1.0)
    assert coarse_field(small) is small


def test_band_blocks_of_sparse_patched_and_dense_fields():
    """Which b³ blocks hold band voxels: from a sparse field's band list, from a patched field's base plus
    its patch, and from a dense field — each equal to the blocks of the dense band."""
    from conftest import sphere_and_hat
    from preditor3d.asset import asset_from_parts
    from preditor3d.fields import from_mesh
    from preditor3d.types import Field, GridSpec, PatchedField
    from preditor3d.voxels import band_blocks

    both, _ = sphere_and_hat()
    spec = GridSpec.unit(32)
    sparse = from_mesh(asset_from_parts(both), spec)

    def brute(f, b):
        band = np.abs(f.sdf) < f.trunc
        n = spec.resolution // b
        return band.reshape(n, b, n, b, n, b).any(axis=(1, 3, 5))

    box = (slice(5, 19), slice(9, 30), slice(0, 13))
    shape = tuple(sl.stop - sl.start for sl in box)
    patch = np.full(shape, sparse.trunc, np.float32)
    patch[3:5, 4:6, 2:3] = 0.0  # a speck of new surface, and the old surface in the box erased
    patched = PatchedField(sparse, box, patch, np.ones(shape + (3,), np.float32))
    dense = Field(spec, np.array(sparse.sdf), np.ones(spec.shape + (3,), np.float32), sparse.trunc)
    got = {(id(f), b): band_blocks(f, b) for f in (sparse, patched, dense) for b in (2, 4)}
    assert "sdf" not in patched.__dict__  # the patched field's map came from its base and its patch
    for f in (sparse, patched, dense):
        for b in (2, 4):
            np.testing.assert_array_equal(got[id(f), b], brute(f, b))
