"""The ray-casting renderer against analytic ray–box / ray–plane / ray–sphere intersections."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from conftest import CHARACTER
from preditor3d.asset import Part, asset_from_parts, linear_to_srgb
from preditor3d.cameras import Camera, Rig, four_view_rig
from preditor3d.render import render
from preditor3d.types import Views

HALF = np.array([0.5, 0.3, 0.4])  # a box of extent 1 × 0.6 × 0.8: the unit frame is the identity


def box_asset():
    asset = asset_from_parts([Part("box", trimesh.creation.box(extents=2 * HALF))])
    np.testing.assert_allclose(asset.frame.center, 0, atol=1e-15)
    assert asset.frame.scale == 1.0
    return asset


def make_rig() -> Rig:
    cams = [Camera.orbit(a, 15.0, 40.0, 2.4, 80, 64) for a in (0, 90, 180, 270)]
    cams += [Camera.orbit(37, -40, 40.0, 2.4, 80, 64), Camera.orbit(211, 63, 40.0, 2.4, 80, 64)]
    return Rig("test", tuple(cams))


def slab(o: np.ndarray, d: np.ndarray, half: np.ndarray):
    """Analytic ray–box intersection: (hit, t_enter, normal of the entry face)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-half - o) / d, (half - o) / d
    tn, tf = np.minimum(t1, t2), np.maximum(t1, t2)
    t_enter, t_exit = tn.max(axis=1), tf.min(axis=1)
    hit = (t_exit >= t_enter) & (t_exit > 0)
    axis = tn.argmax(axis=1)
    normal = np.zeros_like(o)
    normal[np.arange(len(o)), axis] = -np.sign(d[np.arange(len(o)), axis])
    return hit, t_enter, normal, t_exit - t_enter


def all_rays(rig: Rig):
    rays = [cam.rays() for cam in rig]
    return np.stack([o for o, _ in rays]), np.stack([d for _, d in rays])  # (N, H*W, 3)


@pytest.fixture(scope="module")
def box_views():
    rig = make_rig()
    return box_asset(), rig, render(box_asset(), rig)


def test_output_types(box_views):
    asset, rig, v = box_views
    n, (h, w) = len(rig), rig.size
    assert isinstance(v, Views) and v.count == n and v.size == (h, w)
    assert v.rgb.shape == (n, h, w, 3) and v.rgb.dtype == np.float32
    assert v.alpha.shape == (n, h, w) and v.alpha.dtype == np.float32
    assert v.depth.shape == (n, h, w) and v.depth.dtype == np.float32
    assert v.normal.shape == (n, h, w, 3) and v.normal.dtype == np.float32
    assert v.face_id.shape == (n, h, w) and v.face_id.dtype == np.int64
    assert set(np.unique(v.alpha)) <= {0.0, 1.0}
    assert v.rig is rig


def test_depth_is_exact_against_ray_box(box_views):
    _, rig, v = box_views
    o, d = all_rays(rig)
    for k, cam in enumerate(rig):
        hit, t, _, _ = slab(o[k], d[k], HALF)
        ours = v.silhouette[k].ravel()
        both = hit & ours
        assert both.sum() > 500
        forward = -cam.c2w[:3, 2]
        expected = t[both] * (d[k][both] @ forward)  # distance along the ray → depth along the axis
        np.testing.assert_allclose(v.depth[k].ravel()[both], expected, atol=2e-5, rtol=0)


def test_alpha_matches_the_analytic_silhouette(box_views):
    _, rig, v = box_views
    o, d = all_rays(rig)
    for k in range(len(rig)):
        hit, _, _, chord = slab(o[k], d[k], HALF)
        ours = v.silhouette[k].ravel()
        wrong = hit != ours
        # disagreement only where a ray grazes the box (a chord shorter than 1e-4): pixel centres on edges
        assert (chord[wrong & hit] < 1e-4).all()
        assert wrong.sum() <= 2
        # alpha, depth, face id and normal agree on what is object
        np.testing.assert_array_equal(v.alpha[k] > 0, v.face_id[k] >= 0)
        np.testing.assert_array_equal(v.alpha[k] > 0, np.isfinite(v.depth[k]))


def test_face_ids_are_the_triangles_hit(box_views):
    """At each object pixel, the ray meets triangle face_id at the rendered depth (Möller–Trumbore)."""
    asset, rig, v = box_views
    o, d = all_rays(rig)
    for k, cam in enumerate(rig):
        fid = v.face_id[k].ravel()
        sel = fid >= 0
        assert fid.max() < len(asset.faces)
        tri = asset.vertices[asset.faces[fid[sel]]]
        oo, dd = o[k][sel], d[k][sel]
        e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
        p = np.cross(dd, e2)
        det = np.einsum("ij,ij->i", e1, p)
        s = oo - tri[:, 0]
        u = np.einsum("ij,ij->i", s, p) / det
        q = np.cross(s, e1)
        w = np.einsum("ij,ij->i", dd, q) / det
        t = np.einsum("ij,ij->i", e2, q) / det
        eps = 1e-5
        assert (u >= -eps).all() and (w >= -eps).all() and (u + w <= 1 + eps).all()
        depth = t * (dd @ -cam.c2w[:3, 2])
        np.testing.assert_allclose(v.depth[k].ravel()[sel], depth, atol=2e-5)


def test_normals_are_unit_face_the_camera_and_match_the_box(box_views):
    _, rig, v = box_views
    o, d = all_rays(rig)
    for k in range(len(rig)):
        hit, _, normal, chord = slab(o[k], d[k], HALF)
        sel = v.silhouette[k].ravel()
        n = v.normal[k].reshape(-1, 3)
        np.testing.assert_allclose(np.linalg.norm(n[sel], axis=1), 1.0, atol=1e-5)
        assert (np.einsum("ij,ij->i", n[sel], d[k][sel]) < 0).all()  # facing the viewer
        clean = sel & hit & (chord > 1e-3)
        # away from edges the normal is the entry face's (edge pixels may show either face)
        agree = np.einsum("ij,ij->i", n[clean], normal[clean]) > 0.999
        assert agree.mean() > 0.99


def test_background_is_white_and_empty(box_views):
    _, _, v = box_views
    bg = ~v.silhouette
    assert bg.sum() > 1000
    assert (v.rgb[bg] == 1.0).all()
    assert np.isinf(v.depth[bg]).all() and (v.depth[bg] > 0).all()
    assert (v.face_id[bg] == -1).all()
    assert (v.normal[bg] == 0).all()


def test_plane_depth_and_back_face_normals():
    """A one-sided square at z=0: depth equals the camera distance on every hit pixel of a frontal view;
    seen from behind, its normal is flipped towards the camera."""
    sq = trimesh.Trimesh([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], [[0, 1, 2], [0, 2, 3]], process=False)
    asset = asset_from_parts([Part("sq", sq)])
    rig = Rig("t", (Camera.orbit(0, 0, 40, 2.0, 64, 64), Camera.orbit(180, 0, 40, 2.0, 64, 64),
                    Camera.orbit(20, 30, 40, 2.0, 64, 64)))
    v = render(asset, rig)
    for k in (0, 1):
        sel = v.silhouette[k]
        # the square spans ±0.5: the frontal view sees the pixels whose centre ray hits |x|,|y| ≤ 0.5
        assert sel.sum() == pytest.approx((2 * 0.5 / 2.0 * rig[0].focal) ** 2, rel=0.08)
        np.testing.assert_allclose(v.depth[k][sel], 2.0, atol=1e-6)
        np.testing.assert_allclose(v.normal[k][sel], np.broadcast_to([0, 0, 1 if k == 0 else -1], (sel.sum(), 3)),
                                   atol=1e-6)
    # oblique view: ray–plane depth
    cam = rig[2]
    o, d = cam.rays()
    sel = v.silhouette[2].ravel()
    t = -o[sel, 2] / d[sel, 2]
    np.testing.assert_allclose(v.depth[2].ravel()[sel], t * (d[sel] @ -cam.c2w[:3, 2]), atol=2e-6)


def test_sphere_depth_and_silhouette():
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=1.0)
    asset = asset_from_parts([Part("s", sphere)])  # radius 0.5 in the unit frame
    rig = four_view_rig(0.5, 64)
    v = render(asset, rig)
    for k, cam in enumerate(rig):
        o, d = cam.rays()
        b = np.einsum("ij,ij->i", o, d)
        disc = b**2 - (np.einsum("ij,ij->i", o, o) - 0.25)
        inside = disc > 0
        t = -b - np.sqrt(np.where(inside, disc, 0))
        sel = v.silhouette[k].ravel()
        assert not (sel & ~inside).any()  # the polyhedron lies inside the sphere
        # the icosphere deviates from the sphere by < 2e-4 (radially): depth error ≤ 2e-4 / cos(incidence)
        cos_inc = np.sqrt(np.maximum(disc, 0)) / 0.5
        err = np.abs(v.depth[k].ravel() - t * (d @ -cam.c2w[:3, 2]))
        assert (err[sel] <= 2e-4 / np.maximum(cos_inc[sel], 1e-3) + 1e-5).all()
        assert sel[disc > 0.01].all()


def test_face_ids_name_the_parts():
    a = trimesh.creation.box(extents=(0.5, 0.5, 0.5))
    b = trimesh.creation.box(extents=(0.5, 0.5, 0.5))
    b.apply_translation([0.75, 0, 0])
    asset = asset_from_parts([Part("a", a), Part("b", b)])
    v = render(asset, four_view_rig(asset.radius, 48))
    fid = v.face_id[0]
    part = np.where(fid >= 0, asset.face_part[np.maximum(fid, 0)], -1)
    cols_a = np.nonzero((part == 0).any(axis=0))[0]
    cols_b = np.nonzero((part == 1).any(axis=0))[0]
    assert cols_a.max() < cols_b.min()  # seen from +Z, part a (at −x) is left of part b


def test_four_views_of_a_100k_face_mesh():
    sphere = trimesh.creation.uv_sphere(radius=0.5, count=[160, 160])
    assert 95_000 <= len(sphere.faces) <= 110_000
    sphere.visual.vertex_colors = [200, 100, 50, 255]
    asset = asset_from_parts([Part("s", sphere)])
    v = render(asset, four_view_rig(asset.radius, 128))
    assert v.count == 4 and v.size == (128, 128)
    fid = v.face_id[v.silhouette]
    assert fid.min() >= 0 and fid.max() < len(sphere.faces)
    assert len(np.unique(fid)) > 5_000  # many distinct faces seen
    # the same disc in every view, filling most of the frame
    areas = v.silhouette.sum(axis=(1, 2))
    assert areas.min() > 0.55 * 128**2 and areas.max() - areas.min() < 0.01 * areas.max()
    expected = linear_to_srgb(np.array([200, 100, 50]) / 255.0)  # in memory, colours are read as glTF's
    np.testing.assert_allclose(v.rgb[v.silhouette], np.broadcast_to(expected, (v.silhouette.sum(), 3)), atol=1e-5)


def test_embree_intersector_answers_as_trimesh_does():
    """The direct Embree scene gives trimesh's RayMeshIntersector's first hits bit for bit (same shift and
    scale into float32), on a real mesh, for rays from every side."""
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    from preditor3d.asset import load_asset
    from preditor3d.cameras import orbit_rig
    from preditor3d.render import EmbreeIntersector

    asset = load_asset(CHARACTER)
    mesh = asset.unit_mesh()
    rays = [cam.rays() for cam in orbit_rig(6, asset.radius, 48)]
    o = np.concatenate([r[0] for r in rays])
    d = np.concatenate([r[1] for r in rays])
    ours = EmbreeIntersector(mesh).intersects_id(o, d)
    theirs = RayMeshIntersector(mesh).intersects_id(o, d, multiple_hits=False)
    assert len(ours[0]) > 1000
    np.testing.assert_array_equal(ours[0], theirs[0])
    np.testing.assert_array_equal(ours[1], theirs[1])
    with pytest.raises(ValueError, match="first hits only"):
        EmbreeIntersector(mesh).intersects_id(o, d, multiple_hits=True)


def test_ray_casting_on_threads_equals_one_thread(monkeypatch):
    """Rays are cast in chunks on the thread pool; the hits are those of one thread, bit for bit."""
    from preditor3d.render import cast, intersector

    mesh = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    rig = four_view_rig(0.6, 128)
    o = np.concatenate([c.rays()[0] for c in rig])
    d = np.concatenate([c.rays()[1] for c in rig])
    engine = intersector(mesh)
    monkeypatch.setenv("PREDITOR3D_THREADS", "2")
    face2, pts2 = cast(mesh, o, d, engine)
    monkeypatch.setenv("PREDITOR3D_THREADS", "1")
    face1, pts1 = cast(mesh, o, d, engine)
    assert (face1 >= 0).sum() > 1000
    np.testing.assert_array_equal(face1, face2)
    np.testing.assert_array_equal(pts1, pts2)
