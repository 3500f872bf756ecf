"""The camera convention (contract): MVDream's rig, OpenGL axes, projection, rays, framing, cameras.json."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from preditor3d.asset import Part, asset_from_parts
from preditor3d.cameras import (CONVENTION, DEFAULT_ELEVATION, FOUR_VIEW_AZIMUTHS, Camera, Rig, fit_distance,
                                four_view_rig, orbit_rig, rig_from_json, rig_from_spec, rig_to_json)
from preditor3d.render import render


def test_four_view_rig_positions_follow_mvdream():
    rig = four_view_rig(size=64)
    assert rig.name == "four" and len(rig) == 4
    assert [c.azimuth for c in rig] == list(FOUR_VIEW_AZIMUTHS) == [0.0, 90.0, 180.0, 270.0]
    d = rig[0].distance
    e = np.radians(DEFAULT_ELEVATION)
    expected = {0: [0, np.sin(e), np.cos(e)], 90: [np.cos(e), np.sin(e), 0],
                180: [0, np.sin(e), -np.cos(e)], 270: [-np.cos(e), np.sin(e), 0]}
    for cam in rig:
        assert cam.elevation == 15.0
        np.testing.assert_allclose(cam.position, d * np.array(expected[int(cam.azimuth)]), atol=1e-12)
        # the camera height is distance·sin(15°) for every view
        assert cam.position[1] == pytest.approx(d * np.sin(np.radians(15.0)), abs=1e-12)
    # az 0 on +Z, az 90 on +X
    assert rig[0].position[2] > 0 and abs(rig[0].position[0]) < 1e-12
    assert rig[1].position[0] > 0 and abs(rig[1].position[2]) < 1e-12


@pytest.mark.parametrize("az, el", [(0, 15), (90, 15), (180, 15), (270, 15), (33, -20), (200, 60)])
def test_c2w_is_a_look_at_rotation_with_opengl_axes(az, el):
    cam = Camera.orbit(az, el, 40.0, 2.5, 32, 32)
    r, u, b, t = cam.c2w[:3, 0], cam.c2w[:3, 1], cam.c2w[:3, 2], cam.c2w[:3, 3]
    rot = cam.c2w[:3, :3]
    np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-12)  # orthonormal columns
    assert np.linalg.det(rot) == pytest.approx(1.0, abs=1e-12)  # right-handed (right × up = back)
    np.testing.assert_allclose(cam.c2w[3], [0, 0, 0, 1])
    np.testing.assert_allclose(b, t / np.linalg.norm(t), atol=1e-12)  # −forward points away from the origin
    assert abs(r[1]) < 1e-12  # no roll: right stays horizontal
    assert u[1] > 0  # +Y up
    assert np.linalg.norm(t) == pytest.approx(2.5)
    assert not cam.c2w.flags.writeable
    np.testing.assert_allclose(cam.w2c @ cam.c2w, np.eye(4), atol=1e-12)


def test_front_camera_axes():
    """The az-0 camera sits on +Z: its right is +X and it looks down −Z (tilted by the elevation)."""
    cam = four_view_rig(size=32)[0]
    np.testing.assert_allclose(cam.c2w[:3, 0], [1, 0, 0], atol=1e-12)
    e = np.radians(15.0)
    np.testing.assert_allclose(-cam.c2w[:3, 2], [0, -np.sin(e), -np.cos(e)], atol=1e-12)


def test_project_origin_hits_the_image_centre():
    for cam in list(four_view_rig(size=64)) + list(orbit_rig(7, size=48)):
        uv, depth = cam.project(np.zeros((1, 3)))
        np.testing.assert_allclose(uv[0], [cam.width / 2, cam.height / 2], atol=1e-9)
        assert depth[0] == pytest.approx(cam.distance)


def test_project_orientation_and_pixel_index():
    """+Y world (up) goes up the image (smaller v); the az-0 camera's +X goes right (larger u)."""
    cam = four_view_rig(size=64)[0]
    uv, _ = cam.project(np.array([[0.0, 0.2, 0.0], [0.2, 0.0, 0.0]]))
    assert uv[0, 1] < 32 and abs(uv[0, 0] - 32) < 1e-9
    assert uv[1, 0] > 32
    row, col, inside = cam.pixel_index(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 100.0], [50.0, 0.0, 0.0]]))
    assert (row[0], col[0]) == (32, 32) and inside[0]
    assert not inside[1]  # behind the camera
    assert not inside[2]  # outside the image


def test_intrinsics_match_the_field_of_view():
    cam = Camera.orbit(0, 0, 40.0, 3.0, 100, 80)
    K = cam.K
    assert K[0, 2] == 50 and K[1, 2] == 40 and K[0, 0] == K[1, 1] == pytest.approx(cam.focal)
    # the top edge of the image is fov/2 above the axis
    assert np.degrees(np.arctan(40 / cam.focal)) == pytest.approx(20.0)


def test_rays_pass_through_the_projected_points():
    rng = np.random.default_rng(0)
    for cam in [Camera.orbit(30, 20, 40, 2.2, 24, 16), four_view_rig(size=20)[3]]:
        o, d = cam.rays()
        assert o.shape == d.shape == (cam.width * cam.height, 3)
        np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
        np.testing.assert_allclose(o, np.broadcast_to(cam.position, o.shape))
        t = rng.uniform(0.5, 4.0, len(d))
        pts = o + t[:, None] * d
        uv, depth = cam.project(pts)
        i, j = np.divmod(np.arange(len(d)), cam.width)  # row-major
        np.testing.assert_allclose(uv, np.stack([j + 0.5, i + 0.5], axis=1), atol=1e-9)
        forward = -cam.c2w[:3, 2]
        np.testing.assert_allclose(depth, t * (d @ forward), rtol=1e-12)
        row, col, inside = cam.pixel_index(pts)
        assert inside.all() and np.array_equal(row, i) and np.array_equal(col, j)


def test_cameras_json_round_trip():
    for rig in (four_view_rig(0.61, 96), orbit_rig(12, 0.7, 40)):
        data = json.loads(json.dumps(rig_to_json(rig)))
        assert data["convention"] == CONVENTION and data["rig"] == rig.name
        assert [v["name"] for v in data["views"]] == list(rig.view_names)
        back = rig_from_json(data)
        assert back.name == rig.name and len(back) == len(rig) and back.size == rig.size
        for a, b in zip(rig, back):
            assert (a.azimuth, a.elevation, a.fov, a.distance, a.width, a.height) == \
                   (b.azimuth, b.elevation, b.fov, b.distance, b.width, b.height)
            np.testing.assert_array_equal(a.c2w, b.c2w)
            np.testing.assert_array_equal(a.K, b.K)
        np.testing.assert_array_equal(data["views"][1]["intrinsics"], rig[1].K)


def test_cameras_json_rejects_another_convention():
    data = rig_to_json(four_view_rig(size=8))
    data["convention"] = "blender"
    with pytest.raises(ValueError, match="convention 'blender'"):
        rig_from_json(data)


def test_view_names():
    assert four_view_rig(size=8).view_names == ("view_0", "view_1", "view_2", "view_3")
    names = orbit_rig(70, size=8).view_names
    assert names[0] == "view_000" and names[-1] == "view_069" and len(set(names)) == 70


def test_rig_from_spec():
    assert rig_from_spec("four", 0.5, 32).name == "four"
    rig = rig_from_spec("orbit:6", 0.5, 32)
    assert rig.name == "orbit:6" and len(rig) == 6 and rig.size == (32, 32)
    np.testing.assert_allclose([c.azimuth for c in rig], np.arange(6) * 60.0)


@pytest.mark.parametrize("spec, match", [("six", "'four' or 'orbit:N'"), ("orbit:x", "whole number"),
                                         ("orbit:", "whole number"), ("orbit:2.5", "whole number"),
                                         ("orbit:0", "at least 1"), ("orbit:-3", "at least 1"),
                                         ("", "'four' or 'orbit:N'")])
def test_bad_rig_spec(spec, match):
    with pytest.raises(ValueError, match=match):
        rig_from_spec(spec, 0.5, 32)


@pytest.mark.parametrize("radius", [0.0, -1.0, float("nan"), float("inf")])
def test_fit_distance_rejects_bad_radius(radius):
    with pytest.raises(ValueError, match="radius"):
        fit_distance(radius)


def test_fit_distance_frames_a_sphere():
    """With margin 1 the sphere's silhouette touches the top and bottom rows; with the default margin it
    stays inside, with the radius the pinhole model predicts."""
    size, fov, r = 64, 40.0, 0.5
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=r)
    asset = asset_from_parts([Part("s", sphere)])  # unit frame: radius 0.5 about the origin
    np.testing.assert_allclose(np.linalg.norm(asset.vertices, axis=1), r, atol=1e-12)
    for margin in (1.0, 1.05, 1.3):
        d = fit_distance(r, fov, margin)
        rig = Rig("t", (Camera.orbit(0, 0, fov, d, size, size), Camera.orbit(90, 15, fov, d, size, size)))
        views = render(asset, rig)
        f = rig[0].focal
        rho = f * np.tan(np.arcsin(r / d))  # silhouette radius in pixels
        assert rho <= size / 2 + 1e-9
        ii, jj = np.meshgrid(np.arange(size) + 0.5, np.arange(size) + 0.5, indexing="ij")
        dist = np.hypot(ii - size / 2, jj - size / 2)
        for sil in views.silhouette:
            assert not sil[dist > rho + 0.01].any()  # never beyond the predicted silhouette
            assert sil[dist < rho - 0.25].all()  # and fills it
            rows = np.nonzero(sil.any(axis=1))[0]
            if margin == 1.0:
                assert rows.min() == 0 and rows.max() == size - 1  # touches the image border
            else:
                assert rows.min() > 0 and rows.max() < size - 1


def test_default_rig_frames_the_unit_cube():
    """The default rig (radius √3/2) sees all 8 corners of the unit cube in every view."""
    corners = np.array(np.meshgrid([-0.5, 0.5], [-0.5, 0.5], [-0.5, 0.5])).reshape(3, -1).T
    for cam in four_view_rig(size=64):
        _, _, inside = cam.pixel_index(corners)
        assert inside.all()


def test_unproject_inverts_project():
    from preditor3d.cameras import four_view_rig

    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.5, 0.5, (200, 3))
    for cam in four_view_rig(size=64):
        uv, depth = cam.project(pts)
        np.testing.assert_allclose(cam.unproject(uv, depth), pts, atol=1e-9)
        assert np.isnan(cam.unproject(uv[:1], np.array([np.inf]))).all()


def test_unproject_depth_gives_the_rendered_surface(hat_assets):
    """Unprojecting the renderer's depth map lands on the mesh (exactly where the ray hit)."""
    from conftest import point_mesh_distance
    from preditor3d.cameras import four_view_rig
    from preditor3d.render import render

    asset, _ = hat_assets
    views = render(asset, four_view_rig(asset.radius, 48))
    for k, cam in enumerate(views.rig):
        pts = cam.unproject_depth(views.depth[k])
        hit = np.isfinite(views.depth[k])
        assert np.isnan(pts[~hit]).all()
        assert point_mesh_distance(pts[hit], asset.unit_mesh()).max() < 1e-6
    with pytest.raises(ValueError, match="depth must be"):
        views.rig[0].unproject_depth(np.zeros((3, 3)))
