"""The model-free ``fit`` reconstruction: carving's hull reduced to the largest-ball shape its silhouettes
allow. A sphere added on a box comes out a sphere (not the rounded box of the hull), inside the hull,
with the edited views' silhouettes kept and the field the original's bit for bit away from the edit."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from conftest import coloured
from scipy import ndimage

from preditor3d.asset import Part, asset_from_parts
from preditor3d.cameras import four_view_rig
from preditor3d.fields import from_mesh
from preditor3d.lift import lift_region
from preditor3d.reconstruct import CarveReconstructor
from preditor3d.reconstruct.fit import FitReconstructor, _levels, fragments, opening_radius, slice_ellipses
from preditor3d.render import render
from preditor3d.types import GridSpec, PatchedField, UserMasks
from preditor3d.voxels import hull_candidates, project


@pytest.fixture(scope="module")
def scene():
    """A pedestal and a pole at a corner (the original, spanning the unit cube) and a ball resting on the
    pedestal, overhanging it (the edit), 4 views of 128 px, A = 64."""
    slab = trimesh.creation.box(extents=(0.3, 0.3, 0.3))
    slab.apply_translation([0.0, -0.35, 0.0])
    pole = trimesh.creation.box(extents=(0.08, 1.0, 0.08))
    pole.apply_translation([0.46, 0.0, 0.46])
    box = coloured(trimesh.util.concatenate([slab, pole]), (200, 180, 60))
    ball = coloured(trimesh.creation.icosphere(subdivisions=4, radius=0.2), (40, 60, 220))
    ball.apply_translation([0.0, -0.2 + 0.19, 0.0])
    original = asset_from_parts([Part("box", box)])
    frame = original.frame
    edited = asset_from_parts([Part("box", box), Part("ball", ball)], frame=frame)
    ball_only = asset_from_parts([Part("ball", ball)], frame=frame)
    rig = four_view_rig(edited.radius, 128)
    views_o, views_e = render(original, rig), render(edited, rig)
    ball_px = np.isin(views_e.face_id, np.flatnonzero(edited.face_part == 1))
    masks = UserMasks.of(ndimage.binary_dilation(ball_px, np.ones((1, 3, 3), bool), iterations=4), views_o)
    spec = GridSpec.unit(64)
    field_o = from_mesh(original, spec)
    out = dict(rig=rig, spec=spec, views_o=views_o, views_e=views_e, masks=masks, field_o=field_o,
               truth=from_mesh(edited, spec), ball=from_mesh(ball_only, spec))
    out["carve"] = CarveReconstructor().reconstruct(views_e, views_o, field_o, masks)
    fit = FitReconstructor()
    out["fit"] = fit.reconstruct(views_e, views_o, field_o, masks)
    out["hull"] = fit.carve.reconstruct(views_e, views_o, field_o, masks)  # the hull fit starts from
    for prior in ("balls", "discs"):
        out[f"fit_{prior}"] = FitReconstructor(prior=prior).reconstruct(views_e, views_o, field_o, masks)
    return out


def _iou(a, b) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


@pytest.mark.parametrize("prior, extra", [("slices", 0.25), ("discs", 0.25), ("balls", 0.2)])
def test_the_added_ball_is_a_ball_not_the_hull(scene, prior, extra):
    s = scene
    near = ndimage.binary_dilation(s["ball"].sdf < 0, iterations=4)
    truth = (s["truth"].sdf < 0) & near
    carve, fit = (s["carve"].sdf < 0) & near, (s[{"slices": "fit"}.get(prior, f"fit_{prior}")].sdf < 0) & near
    assert _iou(fit, truth) > _iou(carve, truth) and _iou(fit, truth) > 0.85
    # the hull's extra volume (its corners, seen from 45°, and the skirt every view sees hidden under the
    # ball) is gone, at the price of a few voxels where the ball meets the pedestal (a ball is exact for
    # balls; discs leave a little more at the 15° views' tilted slices: 22 % of carving's extra at A = 64)
    assert (fit & ~truth).sum() < extra * (carve & ~truth).sum()
    assert (truth & ~fit).sum() < 0.25 * truth.sum()


def test_fit_stays_inside_the_hull_and_keeps_the_original(scene):
    """Up to the smoothing of the re-computed distance (a voxel at the surface may flip), nothing grows
    outside the hull it starts from and no voxel of the original is removed."""
    s = scene
    h = s["spec"].voxel_size
    fit, carve, orig = s["fit"].sdf < 0, s["hull"].sdf < 0, s["field_o"].sdf < 0
    grown, lost = fit & ~carve, orig & ~fit & carve
    assert grown.sum() < 0.01 * carve.sum() and (np.abs(s["hull"].sdf[grown]) < h).all()
    assert lost.sum() < 0.01 * orig.sum() and (np.abs(s["field_o"].sdf[lost]) < h).all()


def test_every_silhouette_pixel_keeps_a_voxel(scene):
    """The new-content pixels that carving's voxel centres cover are still covered after fitting."""
    s = scene
    spec, rig = s["spec"], s["rig"]

    def covered(field):
        flat = np.flatnonzero((field.sdf < 0).ravel())
        proj = project(spec.flat_centers(flat), rig)
        img = np.zeros(len(rig) * 128 * 128, bool)
        img[proj.pixel(128, 128)[proj.inside]] = True
        return img.reshape(len(rig), 128, 128)

    new_px = s["views_e"].silhouette & ~s["views_o"].silhouette
    before, after = covered(s["carve"]) & new_px, covered(s["fit"]) & new_px
    assert before.sum() > 500
    assert (after & before).sum() >= 0.98 * before.sum()


def test_far_from_the_masks_the_field_is_the_original_bit_for_bit(scene):
    s = scene
    fe, orig = s["fit"], s["field_o"]
    assert isinstance(fe, PatchedField) and fe.base is orig
    hull = np.zeros(s["spec"].shape, dtype=bool)
    hull.ravel()[hull_candidates(s["spec"], s["rig"], any_masks=np.asarray(s["masks"]))] = True
    zone = ~ndimage.binary_dilation(hull, iterations=int(np.ceil(orig.trunc / s["spec"].voxel_size)) + 3)
    assert zone.sum() > 0.3 * zone.size
    np.testing.assert_array_equal(fe.sdf[zone], orig.sdf[zone])
    np.testing.assert_array_equal(fe.color[zone], orig.color[zone])


def test_the_new_surface_takes_the_ball_colour(scene):
    s = scene
    fe, h = s["fit"], s["spec"].voxel_size
    surf = (np.abs(fe.sdf) < 0.5 * h) & (s["ball"].sdf < h) & (s["field_o"].sdf >= s["field_o"].trunc)
    ball_rgb = np.median(s["views_e"].rgb[s["views_e"].silhouette & ~s["views_o"].silhouette], axis=0)
    err = np.abs(fe.color[surf] - ball_rgb).max(axis=1)
    assert surf.sum() > 200 and np.median(err) < 0.02 and np.percentile(err, 90) < 0.1


def test_empty_masks_return_the_original(scene):
    s = scene
    empty = np.zeros(np.asarray(s["masks"]).shape, bool)
    assert FitReconstructor().reconstruct(s["views_e"], s["views_o"], s["field_o"], empty) is s["field_o"]


def test_identical_views_change_almost_nothing(scene):
    s = scene
    fe = FitReconstructor().reconstruct(s["views_o"], s["views_o"], s["field_o"], s["masks"])
    flips = (fe.sdf < 0) != (s["field_o"].sdf < 0)
    assert flips.sum() <= 60  # silhouette-edge voxels, where pixel and voxel centres disagree
    assert (np.abs(s["field_o"].sdf[flips]) < 2 * s["spec"].voxel_size).all()


def test_opening_radius_of_a_ball_and_of_the_hull_of_a_ball():
    a, r = 48, 14.0
    g = np.indices((a, a, a)) - (a - 1) / 2
    ball = (g ** 2).sum(axis=0) < r * r
    rho = opening_radius(ball, 20.0)
    core = (g ** 2).sum(axis=0) < (r - 2) ** 2
    assert rho[core].min() >= r - 1.5 and np.median(rho[ball]) >= r - 1.5 and (rho[~ball] == 0).all()
    # two orthogonal cylinders (a ball's hull from views along x and z) opened at the ball's radius: the ball
    hull = (g[0] ** 2 + g[1] ** 2 < r * r) & (g[1] ** 2 + g[2] ** 2 < r * r)
    rho = opening_radius(hull, 20.0)
    opened = rho >= rho.max()  # the largest level (radius levels are 1/8 of the radius apart up there)
    assert _iou(opened, ball) > _iou(hull, ball) + 0.05 and _iou(opened, ball) > 0.8


@pytest.mark.parametrize("slices", [False, True])
def test_opening_radius_is_its_definition(slices):
    """ρ(x) is the largest radius level r with a centre c (distance to the empty ≥ r) closer to x than
    r + tol: checked against every (voxel, centre) pair on two overlapping balls off the grid's centre
    (each level's transform runs in its centres' box only)."""
    g = np.indices((22, 18, 26)).astype(float)
    solid = (((g - np.array([8, 8, 9])[:, None, None, None]) ** 2).sum(0) < 36) | (
        ((g - np.array([14, 10, 17])[:, None, None, None]) ** 2).sum(0) < 49)
    tol = 1.0
    rho = opening_radius(solid, 10.0, slices=slices, tol=tol)
    sampling = (1.0, 1e6, 1.0) if slices else None
    d = ndimage.distance_transform_edt(solid, sampling=sampling)
    pts = np.argwhere(solid).astype(float)
    scale = np.array([1.0, 1e6, 1.0]) if slices else np.ones(3)
    dist = np.sqrt((((pts[:, None, :] - pts[None, :, :]) * scale) ** 2).sum(-1))  # (x, c)
    d_c = d[solid]
    expect = np.ones(len(pts), np.float32)
    for r in _levels(min(float(d.max()), 10.0)):
        expect[((d_c[None, :] >= r) & (dist < r + tol)).any(axis=1)] = r
    np.testing.assert_array_equal(rho[solid], expect)
    assert (rho[~solid] == 0).all()


def test_fragments_are_small_floating_pieces_of_new_matter_alone():
    """A speck of new matter floating free goes; the same speck touching what stays, or the box's face
    (beyond which it may join something), stays, and so does a floating piece large enough to be a part."""
    occ = np.zeros((40, 40, 40), bool)
    new = np.zeros_like(occ)
    occ[5:20, 5:20, 5:20] = True  # what stays
    occ[20:30, 8:16, 8:16] = new[20:30, 8:16, 8:16] = True  # the new part, on it
    occ[33:35, 30:32, 30:32] = new[33:35, 30:32, 30:32] = True  # a floating speck (8 voxels)
    occ[20:22, 17:19, 17:19] = new[20:22, 17:19, 17:19] = True  # a speck touching what stays
    occ[38:40, 0:2, 36:38] = new[38:40, 0:2, 36:38] = True  # a speck on the box's faces
    occ[30:40, 25:35, 2:12] = False
    occ[31:37, 26:32, 3:9] = new[31:37, 26:32, 3:9] = True  # a floating piece of 216 voxels
    drop = fragments(occ, new, 0.05)
    assert drop[33:35, 30:32, 30:32].all() and drop.sum() == 8
    assert not fragments(occ, new, 0.0).any()


def test_slice_ellipses_of_a_rectangle_and_of_a_disc():
    """Each piece of a horizontal slice is measured against the ellipse inscribed in its bounding
    rectangle: a 29 × 11 rectangle's inscribed ellipse counts fully and its corners less (about 1/√2 at
    the very corner); a disc counts fully throughout; pieces of one slice and of other slices apart."""
    g = np.indices((60, 3, 60)).astype(float)
    rect = (np.abs(g[0] - 20) <= 14.5) & (np.abs(g[2] - 12) <= 5.5) & (g[1] == 0)
    disc = ((g[0] - 45) ** 2 + (g[2] - 45) ** 2 < 8 ** 2) & (g[1] == 0)
    disc_above = ((g[0] - 20) ** 2 + (g[2] - 12) ** 2 < 4 ** 2) & (g[1] == 2)
    rho = slice_ellipses(rect | disc | disc_above)
    q = ((g[0] - 20) / 14.5) ** 2 + ((g[2] - 12) / 5.5) ** 2  # half-widths to the voxels' outer faces
    assert (rho[rect & (q <= 1)] == 1).all() and (rho[rect & (q > 1)] < 1).all()
    assert abs(rho[rect].min() - 1 / np.sqrt((14 / 14.5) ** 2 + (5 / 5.5) ** 2)) < 1e-6
    assert rho[disc].min() > 0.95 and rho[disc_above].min() > 0.95
    assert (rho[~(rect | disc | disc_above)] == 0).all()


def test_shape_errors(scene):
    s = scene
    with pytest.raises(ValueError, match="user masks must be"):
        FitReconstructor().reconstruct(s["views_e"], s["views_o"], s["field_o"], np.asarray(s["masks"])[:3])


@pytest.fixture(scope="module")
def replaced_head():
    """A body with a wide box head (the original) whose head is replaced by an upright cone as wide and as
    tall as the box (the edit): from the 4 views each slice of the cone's hull is a square, so the box's
    corners stay unless the reconstruction is told the head goes. 4 views of 128 px, A = 64."""
    body = trimesh.creation.box(extents=(0.4, 0.5, 0.3))
    body.apply_translation([0.0, -0.25, 0.0])
    head = trimesh.creation.box(extents=(0.4, 0.3, 0.4))
    head.apply_translation([0.0, 0.15, 0.0])
    cone = trimesh.creation.cone(radius=0.2, height=0.3, sections=48)
    cone.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))
    body = Part("body", coloured(body, (200, 180, 60)))
    original = asset_from_parts([body, Part("head", coloured(head, (60, 200, 90)))])
    frame = original.frame
    edited = asset_from_parts([body, Part("cone", coloured(cone, (220, 40, 40)))], frame=frame)
    rig = four_view_rig(original.radius, 128)
    views_o, views_e = render(original, rig), render(edited, rig)
    head_px = np.isin(views_o.face_id, np.flatnonzero(original.face_part == 1))
    cone_px = np.isin(views_e.face_id, np.flatnonzero(edited.face_part == 1))
    masks = UserMasks.of(ndimage.binary_dilation(head_px | cone_px, np.ones((1, 3, 3), bool), iterations=3), views_o)
    spec = GridSpec.unit(64)
    field_o = from_mesh(original, spec)
    removed = lift_region(field_o, head_px, rig, depth=views_o.depth)
    head_only = asset_from_parts([original.parts[1]], frame=frame)
    return dict(spec=spec, views_o=views_o, views_e=views_e, masks=masks, field_o=field_o, removed=removed,
                truth=from_mesh(edited, spec), head=from_mesh(head_only, spec))


def test_a_removed_part_gives_its_place_to_the_new_one(replaced_head):
    """Told what goes away, fit drops the old head's corners that the cone's silhouettes do not need; not
    told, it keeps every voxel of the original the hull keeps (the robot's square cone in issue 10)."""
    s = replaced_head
    args = (s["views_e"], s["views_o"], s["field_o"], s["masks"])
    told = FitReconstructor().reconstruct(*args, removed=s["removed"]).sdf < 0
    blind = FitReconstructor().reconstruct(*args).sdf < 0
    kept_off = FitReconstructor(reshape_removed=False).reconstruct(*args, removed=s["removed"]).sdf < 0
    truth, head = s["truth"].sdf < 0, s["head"].sdf < 0
    corners = head & ~truth  # the box's volume outside the cone
    assert corners.sum() > 1000 and s["removed"].data[corners].mean() > 0.9
    np.testing.assert_array_equal(kept_off, blind)
    assert (told & corners).sum() < 0.4 * (blind & corners).sum()  # measured 0.26
    assert _iou(told & (head | truth), truth & head) > _iou(blind & (head | truth), truth & head)
    body = (s["field_o"].sdf < 0) & ~head
    assert (body & ~told).sum() <= 0.01 * body.sum()  # the body stays


def test_removed_must_be_on_the_grid(replaced_head):
    from preditor3d.types import Mask3D

    s = replaced_head
    other = Mask3D(GridSpec.unit(32), np.zeros((32,) * 3, bool))
    with pytest.raises(ValueError, match="removed must be on the original field's grid"):
        FitReconstructor().reconstruct(s["views_e"], s["views_o"], s["field_o"], s["masks"], removed=other)


def test_a_recolour_with_stray_new_matter_keeps_the_parts_shape(replaced_head):
    """The box head recoloured, with a speck of new silhouette beside it (a 2D editor's collateral
    damage): the few new voxels are no replacement, so the head is not reshaped like new matter."""
    from preditor3d.types import Views

    s = replaced_head
    views_o = s["views_o"]
    rgb, alpha = views_o.rgb.copy(), views_o.alpha.copy()
    head = s["removed"].data
    recolour = ndimage.binary_erosion(views_o.silhouette, iterations=1) & (views_o.rgb[..., 1] > 0.5)  # green head
    rgb[recolour] = [0.2, 0.3, 0.9]
    ys, xs = np.nonzero(recolour[1])
    y, x = ys.min() + 2, xs.max() + 3  # just right of the head in view 1, on the background
    rgb[1, y:y + 2, x:x + 2] = [0.2, 0.3, 0.9]
    alpha[1, y:y + 2, x:x + 2] = 1.0
    edited = Views(rgb=rgb, alpha=alpha, rig=views_o.rig)
    args = (edited, views_o, s["field_o"], s["masks"])
    kept = FitReconstructor().reconstruct(*args, removed=s["removed"]).sdf < 0
    reshaped = FitReconstructor(reshape_min_change=0.0).reconstruct(*args, removed=s["removed"]).sdf < 0
    box = s["field_o"].sdf < 0
    lost_reshaped, lost_kept = (head & box & ~reshaped).sum(), (head & box & ~kept).sum()
    assert lost_reshaped > 20 * max(lost_kept, 1)  # measured 4057 against 32 of the head's voxels


def test_an_edit_that_changes_no_shape_is_carvings(replaced_head):
    """A pure recolour of the head changes no silhouette: fit has no new matter to shape, and its field is
    carving's, bit for bit (so a recolour costs and scores what carving does)."""
    from preditor3d.types import Views

    s = replaced_head
    views_o = s["views_o"]
    rgb = views_o.rgb.copy()
    rgb[ndimage.binary_erosion(views_o.silhouette, iterations=1) & (views_o.rgb[..., 1] > 0.5)] = [0.2, 0.3, 0.9]
    edited = Views(rgb=rgb, alpha=views_o.alpha.copy(), rig=views_o.rig)
    args = (edited, views_o, s["field_o"], s["masks"])
    fit = FitReconstructor().reconstruct(*args, removed=s["removed"])
    carve = CarveReconstructor().reconstruct(*args, removed=s["removed"])
    np.testing.assert_array_equal(fit.sdf, carve.sdf)
    np.testing.assert_array_equal(fit.color, carve.color)
    assert (np.abs(fit.color - s["field_o"].color).max(axis=-1) > 0.1).sum() > 100  # it was recoloured
