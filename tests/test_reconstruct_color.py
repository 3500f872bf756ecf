"""Colour of a reconstructed surface from the views (preditor3d.reconstruct.color): a surface point takes
colour only from views that really see it (no spill of an added cylinder's colour onto the legs of a
spider just behind it), views blend without seams, unseen new surface is filled from its neighbours."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from conftest import coloured
from scipy import ndimage

from preditor3d.asset import Part, asset_from_parts
from preditor3d.cameras import four_view_rig
from preditor3d.fields import from_mesh
from preditor3d.reconstruct import CarveReconstructor
from preditor3d.reconstruct.color import ColorConfig, paint_surface
from preditor3d.render import render
from preditor3d.types import GridSpec, PatchedField, UserMasks


def spider(gap: float = 0.025) -> tuple[list[Part], Part]:
    """A body with eight thin legs, and a blue cylinder standing ``gap`` in front of one leg (seen from
    the azimuth-0 camera)."""
    body = trimesh.creation.icosphere(subdivisions=3, radius=0.18)
    body.vertices *= [1.3, 0.7, 1.0]
    body.apply_translation([0, 0.1, 0])
    legs, seg = [], None
    for k in range(8):
        a = np.radians(22.5 + 45 * k)
        d = np.array([np.cos(a), 0, np.sin(a)])
        p0, p1 = np.array([0, 0.1, 0]) + 0.15 * d, np.array([0, -0.15, 0]) + 0.45 * d
        legs.append(trimesh.creation.cylinder(radius=0.018, segment=[p0, p1], sections=12))
        if k == 1:
            seg = (p0, p1)
    p = seg[0] + 0.6 * (seg[1] - seg[0])
    c = p + np.array([0, 0, 0.018 + 0.06 + gap])
    cyl = trimesh.creation.cylinder(radius=0.06, segment=[c - [0, 0.12, 0], c + [0, 0.12, 0]], sections=40)
    return ([Part("body", coloured(body, (120, 80, 40))), Part("legs", coloured(trimesh.util.concatenate(legs),
                                                                                (200, 160, 40)))],
            Part("cylinder", coloured(cyl, (30, 60, 230))))


@pytest.fixture(scope="module")
def spider_scene():
    parts, cyl = spider()
    orig = asset_from_parts(parts)
    edit = asset_from_parts(parts + [cyl], frame=orig.frame)
    rig = four_view_rig(edit.radius, 256)
    views_o, views_e = render(orig, rig), render(edit, rig)
    cyl_px = np.isin(views_e.face_id, np.flatnonzero(edit.face_part == 2))
    masks = UserMasks.of(ndimage.binary_dilation(cyl_px, np.ones((1, 3, 3), bool), iterations=6), views_o)
    spec = GridSpec.unit(128)
    return dict(views_o=views_o, views_e=views_e, masks=masks, spec=spec, field_o=from_mesh(orig, spec),
                legs=from_mesh(asset_from_parts([parts[1]], frame=orig.frame), spec),
                cyl=from_mesh(asset_from_parts([cyl], frame=orig.frame), spec),
                leg_rgb=views_o.rgb[np.isin(views_o.face_id, np.flatnonzero(orig.face_part == 1))].mean(0),
                blue=views_e.rgb[cyl_px].mean(0))


def _spilled(s, field) -> int:
    """Leg surface voxels, still on the surface and not touching the cylinder, coloured closer to blue."""
    h = s["spec"].voxel_size
    legs = np.flatnonzero((np.abs(s["legs"].sdf) < 0.7 * h).ravel())
    legs = legs[(np.abs(field.sdf.ravel()[legs]) < h) & (s["cyl"].sdf.ravel()[legs] > 1.2 * h)]
    c = field.color.reshape(-1, 3)[legs]
    return int((np.linalg.norm(c - s["blue"], axis=1) < np.linalg.norm(c - s["leg_rgb"], axis=1)).sum())


def test_no_spill_onto_the_legs_behind_the_cylinder(spider_scene):
    s = spider_scene
    args = (s["views_e"], s["views_o"], s["field_o"], s["masks"])
    before = _spilled(s, CarveReconstructor().reconstruct(*args))
    after = _spilled(s, CarveReconstructor(paint="views").reconstruct(*args))  # from the views that see
    assert before > 100  # the one-best-view rule paints the legs blue
    assert after <= 0.3 * before


@pytest.fixture(scope="module")
def recoloured():
    """A sphere recoloured from red to green: its field with the original's colour, and the green views."""
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.4)
    red = asset_from_parts([Part("s", coloured(sphere, (200, 40, 40)))])
    green = asset_from_parts([Part("s", coloured(sphere, (40, 200, 40)))], frame=red.frame)
    rig = four_view_rig(red.radius, 128)
    spec = GridSpec.unit(64)
    return from_mesh(red, spec), render(green, rig), render(red, rig)


def _patched(field):
    box = tuple(slice(0, n) for n in field.spec.shape)
    return PatchedField(field, box, field.sdf.copy(), field.color.copy())


def test_seen_surface_takes_the_views_colour_without_seams(recoloured):
    field, green_views, _ = recoloured
    out = _patched(field)
    h = field.spec.voxel_size
    vox = np.flatnonzero((np.abs(field.sdf) < field.trunc).ravel())
    seen = paint_surface(out, field, green_views, vox)
    assert len(seen) > 0.6 * len(vox)
    target = green_views.rgb[green_views.silhouette].mean(0)
    col = out.color.reshape(-1, 3)[seen]
    near = np.abs(out.sdf.ravel()[seen]) < 0.5 * h
    err = np.abs(col[near] - target).max(axis=1)
    assert np.percentile(err, 99) < 0.02  # one flat colour everywhere: blending leaves no seam
    # unseen voxels (the bottom, facing no camera) keep the original's colour: their surface did not change
    unseen = np.setdiff1d(vox, seen)
    np.testing.assert_array_equal(out.color.reshape(-1, 3)[unseen], field.color.reshape(-1, 3)[unseen])


def test_unseen_new_surface_is_filled_from_its_neighbours(recoloured):
    """The surface moved by more than a voxel (in the changed zone): unseen voxels there are new surface."""
    field, green_views, _ = recoloured
    moved = _patched(field)
    moved.patch_sdf[...] = np.clip(field.sdf - 1.5 * field.spec.voxel_size, -field.trunc, field.trunc)
    vox2 = np.flatnonzero((np.abs(moved.patch_sdf) < field.trunc).ravel())
    seen2 = paint_surface(moved, field, green_views, vox2, changed=vox2)
    unseen = np.setdiff1d(vox2, seen2)
    assert len(seen2) and len(unseen) > 0
    target = green_views.rgb[green_views.silhouette].mean(0)
    err = np.abs(moved.color.reshape(-1, 3)[unseen] - target).max(axis=1)
    assert np.median(err) < 0.05


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="invalid colour settings"):
        ColorConfig(tol_voxels=0)
    with pytest.raises(ValueError, match="invalid colour settings"):
        ColorConfig(min_facing=1.5)


def test_unseen_surface_of_the_part_that_goes_is_filled_but_not_what_stays_beside_it(recoloured):
    """M_i (``gone``) holds the sphere's bottom cap, seen by no view: its voxels more than ``gone_margin``
    from the surface of what stays take the new colour of their neighbours (a new box's top replacing an
    antenna ball); those within the margin, where M_i's edge may hold some of what stays, keep theirs."""
    field, green_views, _ = recoloured
    spec, h = field.spec, field.spec.voxel_size
    vox = np.flatnonzero((np.abs(field.sdf) < field.trunc).ravel())
    plain = _patched(field)
    unseen = np.setdiff1d(vox, paint_surface(plain, field, green_views, vox))
    y = spec.flat_centers(unseen)[:, 1]
    cut = np.quantile(y, 0.5)  # the cap: the lower half of the unseen voxels
    gone = (spec.flat_centers(np.arange(spec.shape[0] ** 3))[:, 1] < cut).reshape(spec.shape)
    out = _patched(field)
    paint_surface(out, field, green_views, vox, gone=gone)
    far, near, stays = unseen[y < cut - 3 * h], unseen[(y < cut) & (y > cut - 1.5 * h)], unseen[y >= cut]
    assert len(far) > 20 and len(near) > 20 and len(stays) > 20
    col, col_o = out.color.reshape(-1, 3), field.color.reshape(-1, 3)
    target = green_views.rgb[green_views.silhouette].mean(0)
    assert np.abs(col[far] - target).max(axis=1).max() < 0.05
    np.testing.assert_array_equal(col[stays], col_o[stays])
    assert (col[near] == col_o[near]).all(axis=1).mean() > 0.8  # beside what stays: mostly kept
    with pytest.raises(ValueError, match="invalid colour settings"):
        ColorConfig(gone_margin=-1)
