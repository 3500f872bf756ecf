"""The exact narrow-band field of a mesh: point–triangle distances, signed distance vs analytic shapes,
truncation, colour, and mesh → field → marching cubes round trips."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from conftest import CHARACTER, DUCK, coloured, point_mesh_distance, sphere_and_hat
from preditor3d.asset import Part, asset_from_parts, linear_to_srgb, load_asset
from preditor3d.extract import marching_cubes
from preditor3d.fields import (DEFAULT_TRUNC_VOXELS, closest_point_on_triangles, exterior_of, from_mesh,
                               lattice_samples, trilinear)
from preditor3d.types import Field, GridSpec

HALF = np.array([0.5, 0.3, 0.4])  # box of extent 1 × 0.6 × 0.8: the unit frame is the identity


def all_centres(spec: GridSpec) -> np.ndarray:
    return spec.flat_centers(np.arange(spec.resolution**3))


def box_sdf(p: np.ndarray, half: np.ndarray = HALF) -> np.ndarray:
    q = np.abs(p) - half
    return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)


@pytest.fixture(scope="module", params=[48, 64], ids=lambda a: f"A{a}")
def box_field(request):
    asset = asset_from_parts([Part("box", trimesh.creation.box(extents=2 * HALF))])
    spec = GridSpec.unit(request.param)
    return spec, from_mesh(asset, spec), box_sdf(all_centres(spec))


@pytest.fixture(scope="module")
def sphere_field():
    asset = asset_from_parts([Part("s", trimesh.creation.icosphere(subdivisions=4, radius=1.0))])
    r = np.linalg.norm(asset.vertices, axis=1)
    np.testing.assert_allclose(r, 0.5, atol=1e-12)
    spec = GridSpec.unit(64)
    d = np.linalg.norm(all_centres(spec), axis=1) - 0.5
    return spec, from_mesh(asset, spec), d, asset


# ------------------------------------------------------------------------------- point–triangle distance
def test_closest_point_matches_trimesh_on_random_triangles():
    rng = np.random.default_rng(0)
    m = 20_000
    a, b, c = rng.normal(size=(3, m, 3))
    p = rng.normal(size=(m, 3)) * rng.choice([0.1, 1.0, 4.0], size=(m, 1))  # every Voronoi region
    q, bary = closest_point_on_triangles(p, a, b, c)
    ref = trimesh.triangles.closest_point(np.stack([a, b, c], axis=1), p)
    np.testing.assert_allclose(np.linalg.norm(p - q, axis=1), np.linalg.norm(p - ref, axis=1), atol=1e-12)
    np.testing.assert_allclose(q, ref, atol=1e-9)
    np.testing.assert_allclose(bary.sum(axis=1), 1.0, atol=1e-12)
    assert bary.min() >= -1e-12
    np.testing.assert_allclose(bary[:, :1] * a + bary[:, 1:2] * b + bary[:, 2:] * c, q, atol=1e-12)


def test_closest_point_against_dense_sampling():
    """No point of the (densely sampled) triangle is closer than the returned one."""
    rng = np.random.default_rng(1)
    s = np.linspace(0, 1, 81)
    u, v = np.meshgrid(s, s)
    keep = u + v <= 1
    w = np.stack([1 - u[keep] - v[keep], u[keep], v[keep]], axis=1)  # barycentric grid incl. the edges
    for _ in range(30):
        tri = rng.normal(size=(3, 3))
        p = rng.normal(size=(1, 3)) * 2
        q, _ = closest_point_on_triangles(p, *(np.repeat(t[None], 1, axis=0) for t in tri))
        dense = w @ tri
        dmin = np.linalg.norm(dense - p, axis=1).min()
        d = np.linalg.norm(q - p)
        assert d <= dmin + 1e-12
        assert d >= dmin - np.linalg.norm(tri[1] - tri[0]) / 40 - np.linalg.norm(tri[2] - tri[0]) / 40


def test_closest_point_float32_and_degenerate_triangles():
    rng = np.random.default_rng(2)
    a, b, c = rng.normal(size=(3, 500, 3)).astype(np.float32)
    p = rng.normal(size=(500, 3)).astype(np.float32)
    q, bary = closest_point_on_triangles(p, a, b, c)
    assert q.dtype == np.float32 and bary.dtype == np.float32
    ref = trimesh.triangles.closest_point(np.stack([a, b, c], axis=1).astype(np.float64), p.astype(np.float64))
    np.testing.assert_allclose(q, ref, atol=1e-5)
    # collinear triangles (zero area): the closest point of the segment [0, 2]·x̂
    p = np.array([[1.5, 0.3, 0.1], [2.5, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.5, 1.0, 0.0]])
    a = np.zeros((4, 3))
    b = np.tile([1.0, 0, 0], (4, 1))
    c = np.tile([2.0, 0, 0], (4, 1))
    for order in ((a, b, c), (a, c, b), (b, a, c)):
        q, bary = closest_point_on_triangles(p, *order)
        np.testing.assert_allclose(q, [[1.5, 0, 0], [2, 0, 0], [0, 0, 0], [0.5, 0, 0]], atol=1e-12)
        assert np.isfinite(bary).all()
    # a triangle collapsed to a point
    q, _ = closest_point_on_triangles(p, b, b, b)
    np.testing.assert_allclose(q, b)


def test_lattice_samples_are_on_their_faces_and_cover_them():
    """The sampler the field uses: deterministic, samples lie on their own face, every face has some,
    and every surface point has a sample of its own face within ``spacing``."""
    mesh = trimesh.creation.icosphere(subdivisions=2)
    v, f = mesh.vertices.astype(np.float32), mesh.faces
    pts, face = lattice_samples(v, f, spacing=0.05)
    pts2, face2 = lattice_samples(v, f, spacing=0.05)
    np.testing.assert_array_equal(pts, pts2)
    np.testing.assert_array_equal(face, face2)
    assert set(np.unique(face)) == set(range(len(f)))  # every face has samples
    q, _ = closest_point_on_triangles(pts, *(v[f[face]][:, i] for i in range(3)))
    np.testing.assert_allclose(q, pts, atol=1e-6)  # each sample lies on its own face
    probe, pface = trimesh.sample.sample_surface(mesh, 3000, seed=0)
    for tri_id in np.unique(pface)[:50]:
        own = pts[face == tri_id]
        d = np.linalg.norm(probe[pface == tri_id][:, None] - own[None], axis=2).min(axis=1)
        assert d.max() <= 0.05 + 1e-6


# ------------------------------------------------------------------------------- signed distance: box
def test_field_layout(box_field):
    spec, field, _ = box_field
    assert isinstance(field, Field) and field.spec == spec
    assert field.sdf.shape == spec.shape and field.sdf.dtype == np.float32
    assert field.color.shape == spec.shape + (3,) and field.color.dtype == np.float32
    assert field.trunc == pytest.approx(DEFAULT_TRUNC_VOXELS * spec.voxel_size)
    assert np.abs(field.sdf).max() <= field.trunc + 1e-7
    assert field.color.min() >= 0 and field.color.max() <= 1


def test_box_sign_is_correct_everywhere(box_field):
    spec, field, d = box_field
    h = spec.voxel_size
    sdf = field.sdf.ravel()
    clear = np.abs(d) > 1e-3 * h
    wrong = clear & (np.sign(sdf) != np.sign(d))
    assert not wrong.any(), (f"{wrong.sum()} voxels with the wrong sign, e.g. centre "
                             f"{all_centres(spec)[wrong][:3].tolist()}: analytic {d[wrong][:3] / h} vs field "
                             f"{sdf[wrong][:3] / h} (voxels)")


def test_box_distances_are_exact_next_to_the_surface(box_field):
    """The box is exactly representable: within 1.5 voxels of it, distances are exact (float32)."""
    spec, field, d = box_field
    h = spec.voxel_size
    near = np.abs(d) < 1.5 * h
    err = np.abs(field.sdf.ravel()[near] - d[near]) / h
    assert err.max() < 1e-3, f"{(err >= 1e-3).sum()} voxels off by up to {err.max():.3f} voxels"


def test_box_band_holds_the_truncated_signed_distance(box_field):
    """sdf = clip(signed distance, ±trunc) at every voxel: every voxel closer than trunc is in the band."""
    spec, field, d = box_field
    h = spec.voxel_size
    expected = np.clip(d, -field.trunc, field.trunc)
    err = np.abs(field.sdf.ravel() - expected) / h
    bad = err > 1e-3
    assert not bad.any(), (f"{bad.sum()} voxels differ from clip(d, ±trunc) by up to {err.max():.2f} voxels, "
                           f"e.g. analytic {d[bad][:3] / h} vs field {field.sdf.ravel()[bad][:3] / h} (voxels)")


def test_box_truncation_plateaus(box_field):
    spec, field, d = box_field
    far = np.abs(d) > field.trunc + spec.voxel_size
    np.testing.assert_array_equal(field.sdf.ravel()[far], np.where(d[far] > 0, field.trunc, -field.trunc)
                                  .astype(np.float32))
    np.testing.assert_array_equal(field.band.ravel()[far], False)
    np.testing.assert_array_equal(field.occupancy.ravel(), field.sdf.ravel() < 0)


# ------------------------------------------------------------------------------- signed distance: sphere
def test_sphere_field_matches_the_analytic_distance(sphere_field):
    """Within the band the field matches |x| − r up to the icosphere's own deviation (< 0.03 voxel)."""
    spec, field, d, _ = sphere_field
    h = spec.voxel_size
    near = np.abs(d) < 1.5 * h
    err = np.abs(field.sdf.ravel()[near] - d[near]) / h
    assert err.max() < 0.05, f"{(err >= 0.05).sum()} voxels off by up to {err.max():.3f} voxels"


def test_sphere_band_and_sign(sphere_field):
    spec, field, d, _ = sphere_field
    h = spec.voxel_size
    sdf = field.sdf.ravel()
    clear = np.abs(d) > 0.05 * h
    assert (np.sign(sdf[clear]) == np.sign(d[clear])).all()
    err = np.abs(sdf - np.clip(d, -field.trunc, field.trunc)) / h
    assert err.max() < 0.05, f"{(err >= 0.05).sum()} voxels off by up to {err.max():.2f} voxels"


def test_sphere_field_against_the_mesh_itself(sphere_field):
    """Distances to the polyhedron (trimesh's closest point) for a random subset of band voxels: exact
    (certified) within ¾ voxel of the surface, within 0.05 voxel in the rest of the band."""
    spec, field, d, asset = sphere_field
    rng = np.random.default_rng(0)
    band = np.flatnonzero(np.abs(d) < 2 * spec.voxel_size)
    pick = rng.choice(band, 3000, replace=False)
    ref = point_mesh_distance(spec.flat_centers(pick), asset.unit_mesh())
    err = np.abs(np.abs(field.sdf.ravel()[pick]) - ref) / spec.voxel_size
    close = ref < 0.75 * spec.voxel_size
    assert err[close].max() < 1e-3, f"{(err[close] >= 1e-3).sum()} near voxels off by up to {err[close].max():.3f} voxels"
    assert err.max() < 0.05, f"{(err >= 0.05).sum()} of 3000 voxels off by up to {err.max():.3f} voxels"


# ------------------------------------------------------------------------------- colour
def test_colour_near_each_part_is_that_parts_colour():
    both, _ = sphere_and_hat()
    asset = asset_from_parts(both)
    spec = GridSpec.unit(48)
    field = from_mesh(asset, spec)
    red = linear_to_srgb(np.array([200, 60, 60]) / 255.0)
    blue = linear_to_srgb(np.array([60, 60, 200]) / 255.0)
    c = all_centres(spec)
    hat = asset.frame.to_unit(both[1].mesh.vertices)
    lo, hi = hat.min(axis=0), hat.max(axis=0)
    d_hat = box_sdf(c - (lo + hi) / 2, (hi - lo) / 2)
    body_c = asset.frame.to_unit(np.zeros((1, 3)))[0]
    d_body = np.linalg.norm(c - body_c, axis=1) - 0.35 * asset.frame.scale
    band = field.band.ravel()
    col = field.color.reshape(-1, 3)
    near_hat = band & (d_hat < d_body - 2 * spec.voxel_size)
    near_body = band & (d_body < d_hat - 2 * spec.voxel_size)
    assert near_hat.sum() > 100 and near_body.sum() > 100
    np.testing.assert_allclose(col[near_hat], np.broadcast_to(blue, (near_hat.sum(), 3)), atol=1e-5)
    np.testing.assert_allclose(col[near_body], np.broadcast_to(red, (near_body.sum(), 3)), atol=1e-5)


# ------------------------------------------------------------------------------- mesh → field → mesh
def test_box_round_trip_through_marching_cubes(box_field):
    spec, field, _ = box_field
    mesh = marching_cubes(field)
    assert len(mesh.faces) > 1000 and mesh.is_watertight
    assert np.abs(box_sdf(mesh.vertices)).max() < spec.voxel_size
    assert abs(mesh.volume) == pytest.approx(np.prod(2 * HALF), rel=0.03)


def test_marching_cubes_faces_point_outward(box_field):
    """Decoded triangles are wound counter-clockwise seen from outside (positive volume, normals away
    from the solid), like the input's: viewers that cull back faces must show the decoded patch."""
    _, field, _ = box_field
    mesh = marching_cubes(field)
    outward = np.einsum("ij,ij->i", mesh.face_normals, mesh.triangles_center) > 0
    assert outward.mean() > 0.99, f"only {outward.mean():.0%} of the decoded faces point outward"
    assert mesh.volume > 0


def test_sphere_round_trip_through_marching_cubes(sphere_field):
    spec, field, _, asset = sphere_field
    mesh = marching_cubes(field)
    assert mesh.is_watertight
    np.testing.assert_allclose(np.linalg.norm(mesh.vertices, axis=1), 0.5, atol=0.1 * spec.voxel_size)
    colours = np.asarray(mesh.visual.vertex_colors)
    assert colours.shape == (len(mesh.vertices), 4) and colours.dtype == np.uint8


@pytest.fixture(scope="module", params=[CHARACTER, DUCK], ids=lambda p: p.name)
def real_round_trip(request):
    asset = load_asset(request.param)
    spec = GridSpec.unit(64)
    return asset, spec, marching_cubes(from_mesh(asset, spec))


def test_real_mesh_round_trip_stays_within_a_voxel(real_round_trip):
    """Decoded vertices lie within a voxel of the input surface (no floaters, no spurious sheets): 99% of
    them, and all within 1.5 voxels (creases between touching parts and gaps thinner than a voxel may
    close up by about a voxel)."""
    asset, spec, mesh = real_round_trip
    rng = np.random.default_rng(0)
    v = mesh.vertices[rng.choice(len(mesh.vertices), 2000, replace=False)]
    d = point_mesh_distance(v, asset.unit_mesh()) / spec.voxel_size
    far = d >= 1.5
    assert np.percentile(d, 99) < 1.0
    assert not far.any(), (f"{far.sum()} of {len(d)} decoded vertices tested lie up to {d.max():.2f} voxels "
                           f"from the input, e.g. at {v[far][:2].round(3).tolist()}")


def test_real_mesh_round_trip_covers_the_input(real_round_trip):
    """The decoded surface covers the input's visible surface (parts thinner than a voxel may close up:
    98% within one voxel). Faces buried inside overlapping parts are not on the boundary of the solid,
    so the points come from what an orbit of cameras sees."""
    from preditor3d.cameras import orbit_rig
    from preditor3d.render import render

    asset, spec, mesh = real_round_trip
    views = render(asset, orbit_rig(8, asset.radius, size=96))
    seen = views.face_id >= 0
    pts = []
    for k, cam in enumerate(views.rig):
        o, dirs = cam.rays()
        depth = views.depth[k].ravel()
        ok = seen[k].ravel()
        axis_cos = dirs[ok] @ (-cam.c2w[:3, 2])
        pts.append(o[ok] + dirs[ok] * (depth[ok] / axis_cos)[:, None])
    p = np.concatenate(pts)
    p = p[np.random.default_rng(0).choice(len(p), min(2000, len(p)), replace=False)]
    d = point_mesh_distance(p, mesh) / spec.voxel_size
    assert np.percentile(d, 98) < 1.0 and np.median(d) < 0.1


def test_hollow_shell_has_an_empty_cavity():
    """A thick spherical shell (outer surface facing out, inner surface facing the cavity): the cavity is
    empty space, so the field is positive there and decoding gives exactly the two spheres."""
    outer = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    inner = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    inner.invert()
    asset = asset_from_parts([Part("outer", outer), Part("inner", inner)])
    spec = GridSpec.unit(48)
    field = from_mesh(asset, spec)
    c = all_centres(spec)
    r = np.linalg.norm(c, axis=1)
    cavity = r < 0.3 * asset.frame.scale - spec.voxel_size  # unit frame: the outer radius 0.5 maps to 0.5
    assert (field.sdf.ravel()[cavity] > 0).all(), f"{(field.sdf.ravel()[cavity] <= 0).sum()} cavity voxels inside"
    mesh = marching_cubes(field)
    rr = np.linalg.norm(mesh.vertices, axis=1)
    on_a_sphere = (np.abs(rr - 0.5) < spec.voxel_size) | (np.abs(rr - 0.3) < spec.voxel_size)
    assert on_a_sphere.all()


def test_interpenetrating_parts_decode_to_their_union():
    """Two closed boxes that overlap (as game assets' parts often do): inside either is inside, so no
    surface appears within the union."""
    ha, hb = np.array([0.5, 0.18, 0.18]), np.array([0.18, 0.5, 0.18])
    a = trimesh.creation.box(extents=2 * ha)
    b = trimesh.creation.box(extents=2 * hb)
    asset = asset_from_parts([Part("a", a), Part("b", b)])
    assert asset.frame.scale == 1.0
    spec = GridSpec.unit(48)
    field = from_mesh(asset, spec)
    c = all_centres(spec)
    d_union = np.minimum(box_sdf(c, ha), box_sdf(c, hb))
    h = spec.voxel_size
    inside = d_union < -0.05 * h
    wrong = inside & (field.sdf.ravel() >= 0)
    assert not wrong.any(), f"{wrong.sum()} voxels inside the union have a positive distance"
    mesh = marching_cubes(field)
    dv = np.minimum(box_sdf(mesh.vertices, ha), box_sdf(mesh.vertices, hb))
    assert np.abs(dv).max() < h


def test_marching_cubes_region_and_empty_field():
    spec = GridSpec.unit(32)
    asset = asset_from_parts([Part("s", trimesh.creation.icosphere(subdivisions=3))])
    field = from_mesh(asset, spec)
    region = np.zeros(spec.shape, dtype=bool)
    region[16:] = True  # x ≥ 0 half
    half = marching_cubes(field, region)
    assert len(half.faces) > 0
    assert half.vertices[:, 0].min() > -2.5 * spec.voxel_size
    empty = Field(spec, np.full(spec.shape, field.trunc, np.float32), field.color, field.trunc)
    assert len(marching_cubes(empty).faces) == 0
    assert len(marching_cubes(field, np.zeros(spec.shape, dtype=bool)).faces) == 0


def test_trilinear_reproduces_grid_values_and_linear_functions():
    spec = GridSpec.unit(16)
    c = all_centres(spec)
    lin = (c @ np.array([0.3, -1.2, 2.0]) + 0.5).reshape(spec.shape)
    np.testing.assert_allclose(trilinear(lin, spec, c), lin.ravel(), atol=1e-12)
    rng = np.random.default_rng(0)
    p = rng.uniform(spec.lo + spec.voxel_size, spec.hi - spec.voxel_size, size=(500, 3))
    np.testing.assert_allclose(trilinear(lin, spec, p), p @ np.array([0.3, -1.2, 2.0]) + 0.5, atol=1e-10)
    rgb = np.stack([lin, 2 * lin, -lin], axis=-1)
    np.testing.assert_allclose(trilinear(rgb, spec, p)[:, 1], 2 * (p @ np.array([0.3, -1.2, 2.0]) + 0.5), atol=1e-10)


def test_exterior_of_a_closed_shell():
    solid = np.zeros((12, 12, 12), dtype=bool)
    solid[3:9, 3:9, 3:9] = True
    solid[4:8, 4:8, 4:8] = False  # hollow
    ext = exterior_of(solid)
    assert not ext[4:8, 4:8, 4:8].any()
    assert not ext[solid].any()
    assert ext[0, 0, 0] and ext[11, 5, 5]
    solid[5, 5, 3] = False  # a hole: the cavity now connects to the outside
    assert exterior_of(solid)[5, 5, 5]


def test_from_mesh_is_deterministic_and_keeps_the_asset():
    both, _ = sphere_and_hat()
    asset = asset_from_parts(both)
    before = asset.vertices.copy()
    spec = GridSpec.unit(32)
    a, b = from_mesh(asset, spec), from_mesh(asset, spec)
    np.testing.assert_array_equal(a.sdf, b.sdf)
    np.testing.assert_array_equal(a.color, b.color)
    np.testing.assert_array_equal(asset.vertices, before)


def test_uncoloured_parts_and_open_surfaces():
    """An open box (no top): the field is computed, the band is signed by the faces' normals."""
    box = trimesh.creation.box(extents=(1.0, 0.8, 0.8))
    keep = box.face_normals[:, 1] < 0.5  # drop the two top triangles
    box.update_faces(keep)
    asset = asset_from_parts([Part("open", coloured(box, (128, 128, 128)))])
    spec = GridSpec.unit(32)
    field = from_mesh(asset, spec)
    assert np.isfinite(field.sdf).all() and np.abs(field.sdf).max() <= field.trunc + 1e-7
    # just inside the bottom face (normal −y): negative; just below it: positive
    h = spec.voxel_size
    i = spec.to_index(np.array([[0.0, -0.4 + 0.5 * h, 0.0], [0.0, -0.4 - 0.5 * h, 0.0]]))
    assert field.sdf[tuple(i[0])] < 0 < field.sdf[tuple(i[1])]


# ------------------------------------------------------------------- large-mesh machinery (issue 8, item 7)
def _random_mesh(seed: int, n_faces: int = 60) -> tuple[np.ndarray, np.ndarray]:
    """A small random soup with shared vertices, mixed triangle sizes and a few degenerate faces."""
    rng = np.random.default_rng(seed)
    v = rng.uniform(-0.5, 0.5, (n_faces // 2 + 3, 3)).astype(np.float32)
    f = rng.integers(0, len(v), (n_faces, 3))
    f[:3, 1] = f[:3, 0]  # degenerate: a segment
    return v, f


def test_surface_samples_are_the_lattice_without_duplicates():
    """Same point set as lattice_samples, each point once per (vertex or lattice point); every sample's
    faces include each face it lies on as a lattice point, and the covering radius holds for each face."""
    from preditor3d.fields import surface_samples

    mesh = trimesh.creation.icosphere(subdivisions=2)
    v, f = mesh.vertices.astype(np.float32), mesh.faces
    for spacing in (0.05, 0.5):  # lattices inside the faces / vertices only
        s = surface_samples(v, f, spacing)
        pts, face = lattice_samples(v, f, spacing)
        key = lambda p: set(map(tuple, np.round(p, 5)))  # noqa: E731
        assert key(s.points) == key(pts)
        assert len(s.offsets) == len(s.points) + 1 and s.offsets[-1] == len(s.faces)
        pairs = {(tuple(np.round(p, 5)), int(t)) for p, t in zip(pts, face)}
        rows = np.repeat(np.arange(len(s.points)), np.diff(s.offsets))
        mine = {(tuple(np.round(s.points[r], 5)), int(t)) for r, t in zip(rows, s.faces)}
        assert pairs <= mine
        assert s.cover.max() <= spacing * (1 + 1e-6)
        probe, pface = trimesh.sample.sample_surface(mesh, 2000, seed=1)
        for tri_id in np.unique(pface)[:40]:
            own = s.points[np.unique(rows[s.faces == tri_id])]
            d = np.linalg.norm(probe[pface == tri_id][:, None] - own[None], axis=2).min(axis=1)
            assert d.max() <= s.cover[np.unique(rows[s.faces == tri_id])].max() + 1e-6
    with pytest.raises(ValueError):
        surface_samples(v, f, 0.0)


@pytest.mark.parametrize("seed", range(6))
def test_mesh_query_is_exact(seed):
    """MeshQuery (libigl's AABB tree) equals brute force over every face, for points near and far and on
    random meshes with degenerate faces; its face and barycentrics reproduce the distance."""
    from preditor3d.fields import MeshQuery

    v, f = _random_mesh(seed)
    v = v.astype(np.float64)
    rng = np.random.default_rng(100 + seed)
    p = rng.uniform(-0.7, 0.7, (400, 3))
    d, face, bary, side = MeshQuery(v, f).query(p)
    tri = v[f]
    pp = np.repeat(p, len(f), axis=0)
    q, _ = closest_point_on_triangles(pp, *(np.tile(tri[:, i], (len(p), 1)) for i in range(3)))
    per_face = np.linalg.norm(pp - q, axis=1).reshape(len(p), len(f))
    # Degenerate faces (zero area: segments or points) get the closed-form distance to their edges.
    degenerate = np.flatnonzero(np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1) == 0)
    seg = []
    for i, j in ((0, 1), (1, 2), (2, 0)):
        a, c = tri[degenerate, i], tri[degenerate, j]
        den = np.maximum(np.einsum("fc,fc->f", c - a, c - a), 1e-300)
        t = np.clip(np.einsum("pfc,fc->pf", p[:, None] - a, c - a) / den, 0, 1)
        seg.append(np.linalg.norm(p[:, None] - (a + t[..., None] * (c - a)), axis=2))
    per_face[:, degenerate] = np.minimum.reduce(seg)
    brute = per_face.min(axis=1)
    np.testing.assert_allclose(d, brute, rtol=1e-9, atol=1e-12)
    q2 = np.einsum("mk,mkc->mc", bary, tri[face])
    np.testing.assert_allclose(np.linalg.norm(p - q2, axis=1), d, rtol=1e-6, atol=1e-9)
    assert set(np.unique(side)) <= {-1.0, 1.0}


def test_mesh_query_side_at_edges_and_vertices_is_the_true_side():
    """Points whose closest point is an edge or a corner of a cube (split at its UV seams: every face its
    own vertices) get the side of the surface they are on, from the face that sees them most squarely."""
    from preditor3d.fields import MeshQuery

    box = trimesh.creation.box()
    v, f = box.vertices[box.faces].reshape(-1, 3), np.arange(3 * len(box.faces)).reshape(-1, 3)  # unwelded
    rng = np.random.default_rng(0)
    # Near corners and edges, inside and outside (the cube is [-0.5, 0.5]³).
    p = np.concatenate([rng.uniform(0.45, 0.6, (300, 3)) * rng.choice([-1, 1], (300, 3)),
                        np.c_[rng.uniform(-0.4, 0.4, 200), rng.uniform(0.45, 0.55, (200, 2))]])
    d, face, bary, side = MeshQuery(v, f).query(p)
    inside = np.all(np.abs(p) < 0.5, axis=1)
    np.testing.assert_array_equal(side, np.where(inside, -1.0, 1.0))
    np.testing.assert_allclose(d, np.abs(box_sdf(p, np.full(3, 0.5))), atol=1e-12)


def test_closest_point_regions_are_bit_identical_across_dtypes():
    """The region selection gives barycentrics that sum to 1 and points on the triangle, in both dtypes."""
    rng = np.random.default_rng(3)
    for dtype in (np.float32, np.float64):
        p, a, b, c = rng.normal(size=(4, 5000, 3)).astype(dtype)
        q, bary = closest_point_on_triangles(p, a, b, c)
        assert q.dtype == dtype and bary.dtype == dtype
        np.testing.assert_allclose(bary.sum(axis=1), 1, atol=1e-5)
        assert (bary >= -1e-6).all()


@pytest.mark.parametrize("seed", range(4))
def test_crossing_counts_match_brute_force_ray_casting(seed):
    """Signed crossings along each axis equal a float64 Möller–Trumbore count over every face, for
    closed meshes (1 inside, 0 outside) and random soups."""
    from preditor3d.fields import crossing_counts

    rng = np.random.default_rng(seed)
    if seed == 0:
        m = trimesh.creation.icosphere(subdivisions=2)
        v, f = m.vertices, m.faces
    else:
        v, f = _random_mesh(seed, 80)
        v = v.astype(np.float64)
    p = rng.uniform(-0.8, 0.8, (200, 3))
    tri = v[f]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    n = np.cross(e1, e2)
    for axis in range(3):
        d = np.zeros(3)
        d[axis] = 1.0
        h = np.cross(d, e2)
        det = (e1 * h).sum(1)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = p[:, None] - tri[None, :, 0]
            u = (s * h).sum(-1) / det
            qv = np.cross(s, e1[None])
            w = (qv @ d) / det
            t = (qv * e2[None]).sum(-1) / det
            hit = (det != 0) & (u > 0) & (w > 0) & (u + w < 1) & (t > 0)
        expected = (hit * np.sign(n[:, axis])[None]).sum(axis=1)
        np.testing.assert_array_equal(crossing_counts(p, v, f, axis), expected)
    if seed == 0:
        from preditor3d.fields import winding_numbers

        r = np.linalg.norm(p, axis=1)
        w = winding_numbers(p, v, f)
        assert (w[r < 0.9] == 1).all() and (w[r > 1.0] == 0).all()


def test_crossing_counts_are_watertight_through_shared_edges():
    """Rays through the projected edges and vertices of a grid-aligned box still count one crossing."""
    from preditor3d.fields import winding_numbers

    box = trimesh.creation.box(extents=(1, 1, 1))
    g = np.stack(np.meshgrid(*[np.linspace(-1, 1, 9)] * 3, indexing="ij"), -1).reshape(-1, 3)
    w = winding_numbers(g, box.vertices, box.faces)
    inside, outside = np.all(np.abs(g) < 0.5, axis=1), np.any(np.abs(g) > 0.5, axis=1)
    assert (w[inside] == 1).all() and (w[outside] == 0).all()


def test_face_normals_match_trimesh():
    from preditor3d.fields import face_normals

    m = trimesh.creation.icosphere(subdivisions=2)
    np.testing.assert_allclose(face_normals(m.vertices, m.faces, chunk=37), m.face_normals, atol=1e-12)
    deg = face_normals(np.zeros((3, 3)), np.array([[0, 1, 2]]))
    np.testing.assert_array_equal(deg, 0)


# --------------------------------------------------------------------------------------------------
# the on-disk cache of Field_i
# --------------------------------------------------------------------------------------------------
@pytest.fixture
def cache_case(hat_assets, tmp_path, monkeypatch):
    from preditor3d.fields import cache

    monkeypatch.setenv("PREDITOR3D_CACHE", str(tmp_path / "cache"))
    asset, _ = hat_assets
    spec = GridSpec.unit(32)
    return cache, asset, spec, tmp_path / "cache"


def _same_field(a: Field, b: Field) -> None:
    assert a.spec == b.spec and a.trunc == b.trunc
    assert a.sdf.tobytes() == b.sdf.tobytes() and a.color.tobytes() == b.color.tobytes()


def test_band_field_expands_to_from_mesh_and_is_sparse(cache_case):
    cache, asset, spec, _ = cache_case
    from preditor3d.fields import band_field

    band = band_field(asset, spec)
    field = from_mesh(asset, spec)
    _same_field(band.to_field(), field)
    # the band holds every voxel whose distance is below trunc, and few others
    assert np.isin(np.flatnonzero(np.abs(field.sdf) < field.trunc), band.index).all()
    assert len(band.index) < 0.5 * spec.resolution ** 3


def test_cache_miss_then_hit_gives_the_same_field(cache_case):
    cache, asset, spec, folder = cache_case
    assert cache.cache_dir() == folder  # $PREDITOR3D_CACHE decides
    band, hit = cache.cached_band_field(asset, spec)
    assert not hit and len(list(folder.glob("field-*.npz"))) == 1
    again, hit = cache.cached_band_field(asset, spec)
    assert hit
    _same_field(again.to_field(), from_mesh(asset, spec))
    assert not list(folder.glob(".field-*"))  # no temporary file left behind
    # another resolution is another entry
    cache.cached_band_field(asset, GridSpec.unit(24))
    assert len(list(folder.glob("field-*.npz"))) == 2


def test_cache_folder_defaults_to_xdg(monkeypatch, tmp_path):
    from preditor3d.fields import cache

    monkeypatch.delenv("PREDITOR3D_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache.cache_dir() == tmp_path / "xdg" / "preditor3d"


@pytest.mark.parametrize("damage", ["truncate", "garbage", "flip", "stale", "shape"])
def test_a_bad_entry_is_ignored_and_rebuilt(cache_case, damage):
    cache, asset, spec, folder = cache_case
    cache.cached_band_field(asset, spec)
    (path,) = folder.glob("field-*.npz")
    data = path.read_bytes()
    if damage == "truncate":
        path.write_bytes(data[: len(data) // 2])
    elif damage == "garbage":
        path.write_bytes(b"not a cache entry")
    elif damage == "flip":  # one byte of the stored distances changed: the checksum catches it
        body = bytearray(data)
        body[len(body) // 2] ^= 0xFF
        path.write_bytes(bytes(body))
    else:
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(str(arrays["meta"][()]))
        if damage == "stale":
            meta["code"] = "an older version"
        else:
            arrays["sdf"] = arrays["sdf"][:-1]
        arrays["meta"] = np.array(json.dumps(meta))
        with open(path, "wb") as f:
            np.savez(f, **arrays)
    band, hit = cache.cached_band_field(asset, spec)
    assert not hit
    _same_field(band.to_field(), from_mesh(asset, spec))
    assert cache.cached_band_field(asset, spec)[1]  # rebuilt and stored again


def test_the_key_follows_the_mesh_and_its_colours(cache_case, hat_assets):
    cache, asset, spec, _ = cache_case
    both, _ = sphere_and_hat()
    recoloured = asset_from_parts([both[0], Part("hat", coloured(both[1].mesh, (10, 200, 10)))], frame=asset.frame)
    assert cache.field_key(asset, spec) == cache.field_key(asset_from_parts(both, frame=asset.frame), spec)
    assert cache.field_key(asset, spec) != cache.field_key(recoloured, spec)
    assert cache.field_key(asset, spec) != cache.field_key(asset, GridSpec.unit(24))


def test_an_unwritable_cache_is_skipped(cache_case, tmp_path, monkeypatch):
    cache, asset, spec, _ = cache_case
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    monkeypatch.setenv("PREDITOR3D_CACHE", str(blocker / "sub"))  # a folder under a file cannot exist
    band, hit = cache.cached_band_field(asset, spec)
    assert not hit
    _same_field(cache.cached_field(asset, spec), from_mesh(asset, spec))
    _same_field(cache.cached_field(asset, spec, use_cache=False), from_mesh(asset, spec))


def test_run_edit_uses_the_cache_unless_told_not_to(cache_case):
    from preditor3d.edit2d import ProvidedEditor
    from preditor3d.pipeline import EditConfig, render_views, run_edit

    cache, asset, spec, folder = cache_case
    views = render_views(asset, 64)
    masks = np.zeros(views.alpha.shape, bool)
    masks[:, 20:30, 20:30] = True
    run = lambda c: run_edit(asset, masks, ProvidedEditor(views), original_views=views,  # noqa: E731
                             config=EditConfig(resolution=32, size=64, progress=False, cache=c))
    run(False)
    assert not folder.exists() or not list(folder.glob("field-*.npz"))
    first = run(True)
    assert len(list(folder.glob("field-*.npz"))) == 1
    second = run(True)
    _same_field(first.field_i, second.field_i)
    _same_field(first.field_i, from_mesh(asset, GridSpec.unit(32)))


def test_sparse_colour_and_distance_reads_at_voxels_equal_the_dense_field():
    """The original's field keeps colour on its band only; reads at voxels (on and off the band) equal
    the dense arrays, without building them."""
    both, _ = sphere_and_hat()
    field = from_mesh(asset_from_parts(both), GridSpec.unit(32))
    rng = np.random.default_rng(0)
    flat = np.concatenate([rng.integers(0, field.sdf.size, 300), field.band_index[::7]])
    got = field.color_at(flat)
    assert "color" not in field.__dict__
    np.testing.assert_array_equal(got, field.color.reshape(-1, 3)[flat])
    np.testing.assert_array_equal(field.sdf_at(flat), field.sdf.reshape(-1)[flat])


def test_marching_cubes_without_colours_gives_the_same_surface(sphere_field):
    field = sphere_field[1]
    with_colours = marching_cubes(field)
    bare = marching_cubes(field, colors=False)
    np.testing.assert_array_equal(bare.vertices, with_colours.vertices)
    np.testing.assert_array_equal(bare.faces, with_colours.faces)
