"""The model-free ``carve`` reconstruction: removal, addition and recolouring from rendered edited views;
the field stays the original, bit for bit, away from the user's masks."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy import ndimage

from conftest import coloured, sphere_and_hat
from preditor3d.asset import Part, asset_from_parts, linear_to_srgb
from preditor3d.cameras import four_view_rig
from preditor3d.fields import from_mesh
from preditor3d.reconstruct import RECONSTRUCTORS, CarveReconstructor
from preditor3d.reconstruct.carve import resample_sdf, zone_box_of
from preditor3d.render import render
from preditor3d.types import Field, GridSpec, Mask3D
from preditor3d.voxels import hull_candidates, project, visibility


@pytest.fixture(scope="module")
def scene():
    both, body = sphere_and_hat()
    with_hat = asset_from_parts(both)
    frame = with_hat.frame
    no_hat = asset_from_parts(body, frame=frame)
    hat_only = asset_from_parts([both[1]], frame=frame)
    rig = four_view_rig(with_hat.radius, 128)
    spec = GridSpec.unit(64)
    views_hat, views_body = render(with_hat, rig), render(no_hat, rig)
    hat_px = np.isin(views_hat.face_id, np.flatnonzero(with_hat.face_part == 1))
    masks = ndimage.binary_dilation(hat_px, np.ones((1, 3, 3), bool), iterations=3)
    return dict(both=both, frame=frame, rig=rig, spec=spec, views_hat=views_hat, views_body=views_body,
                field_hat=from_mesh(with_hat, spec), field_body=from_mesh(no_hat, spec),
                field_hat_only=from_mesh(hat_only, spec), masks=masks)


def untouched_zone(spec: GridSpec, rig, masks: np.ndarray, margin: int) -> np.ndarray:
    """Voxels more than ``margin`` voxels from every voxel whose centre falls in some view's mask."""
    hull = np.zeros(spec.shape, dtype=bool)
    hull.ravel()[hull_candidates(spec, rig, any_masks=masks)] = True
    return ~ndimage.binary_dilation(hull, iterations=margin)


def iou(a, b) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_registry_has_carve():
    assert isinstance(RECONSTRUCTORS.create("carve"), CarveReconstructor)
    with pytest.raises(ValueError, match="known: .*carve"):
        RECONSTRUCTORS.create("nope")


def test_removal_empties_the_part_and_keeps_the_rest(scene):
    s = scene
    fe = CarveReconstructor().reconstruct(s["views_body"], s["views_hat"], s["field_hat"], s["masks"])
    assert isinstance(fe, Field) and fe.spec == s["spec"] and fe.trunc == s["field_hat"].trunc
    assert iou(fe.occupancy, s["field_body"].occupancy) > 0.99
    hat = s["field_hat_only"].sdf < 0
    assert (fe.sdf[hat] > 0).mean() > 0.99  # the hat's voxels are empty now
    body = s["field_body"].sdf < -s["spec"].voxel_size
    assert (fe.sdf[body] < 0).all()  # the body's inside stays solid


def test_far_from_the_masks_the_field_is_the_original_bit_for_bit(scene):
    s = scene
    orig = s["field_hat"]
    fe = CarveReconstructor().reconstruct(s["views_body"], s["views_hat"], orig, s["masks"])
    zone = untouched_zone(s["spec"], s["rig"], s["masks"], margin=int(np.ceil(orig.trunc / s["spec"].voxel_size)) + 3)
    assert zone.sum() > 0.5 * zone.size
    np.testing.assert_array_equal(fe.sdf[zone], orig.sdf[zone])
    np.testing.assert_array_equal(fe.color[zone], orig.color[zone])


def test_inputs_are_not_modified(scene):
    s = scene
    orig = s["field_hat"]
    sdf, color = orig.sdf.copy(), orig.color.copy()
    rgb = s["views_body"].rgb.copy()
    CarveReconstructor().reconstruct(s["views_body"], s["views_hat"], orig, s["masks"])
    np.testing.assert_array_equal(orig.sdf, sdf)
    np.testing.assert_array_equal(orig.color, color)
    np.testing.assert_array_equal(s["views_body"].rgb, rgb)


def test_addition_builds_the_new_part(scene):
    """Original: the body; edited views: the body with the hat. The hat's voxels become solid."""
    s = scene
    fe = CarveReconstructor().reconstruct(s["views_hat"], s["views_body"], s["field_body"], s["masks"])
    hat = s["field_hat_only"].sdf < 0
    assert (fe.sdf[hat] < 0).mean() > 0.97
    assert iou(fe.occupancy, s["field_hat"].occupancy) > 0.98
    new = fe.occupancy & ~s["field_body"].occupancy
    assert (s["field_hat_only"].sdf[new] < 2 * s["spec"].voxel_size).mean() > 0.95  # new solid is the hat
    # the new surface takes the edited views' colour (the hat's blue) where a view sees it
    blue = linear_to_srgb(np.array([60, 60, 200]) / 255.0)
    h = s["spec"].voxel_size
    surf = np.flatnonzero((np.abs(fe.sdf) < 0.5 * h) & (s["field_hat_only"].sdf < h) & (s["field_body"].sdf > 1.5 * h))
    vis, _ = visibility(project(s["spec"].flat_centers(surf), s["rig"]), s["views_hat"].depth, 2 * h)
    seen = surf[vis.any(axis=0)]
    assert len(seen) > 100
    err = np.abs(fe.color.reshape(-1, 3)[seen] - blue).max(axis=1)
    assert np.median(err) < 0.02 and np.percentile(err, 90) < 0.1


def test_recolour_keeps_the_geometry_and_changes_the_colour(scene):
    s = scene
    both = s["both"]
    green_hat = Part("hat", coloured(both[1].mesh, (40, 200, 40)))
    views_green = render(asset_from_parts([both[0], green_hat], frame=s["frame"]), s["rig"])
    orig = s["field_hat"]
    fe = CarveReconstructor().reconstruct(views_green, s["views_hat"], orig, s["masks"])
    flips = fe.occupancy != orig.occupancy
    assert flips.sum() <= 20  # at most a few silhouette-edge voxels
    # no silhouette grows, so with ``hidden_adds`` nothing joins new matter: the same geometry
    hidden = CarveReconstructor(hidden_adds=True).reconstruct(views_green, s["views_hat"], orig, s["masks"])
    assert np.array_equal(hidden.occupancy, fe.occupancy)
    assert (np.abs(orig.sdf[flips]) < 2 * s["spec"].voxel_size).all()
    green = linear_to_srgb(np.array([40, 200, 40]) / 255.0)
    h = s["spec"].voxel_size
    surf = np.flatnonzero((np.abs(orig.sdf) < 0.5 * h) & (np.abs(s["field_hat_only"].sdf) < 0.5 * h))
    vis, _ = visibility(project(s["spec"].flat_centers(surf), s["rig"]), s["views_hat"].depth, 2 * h)
    seen = surf[vis.any(axis=0)]
    assert len(seen) > 100
    err = np.abs(fe.color.reshape(-1, 3)[seen] - green).max(axis=1)
    assert np.median(err) < 0.02 and np.percentile(err, 90) < 0.1


def test_identical_views_change_almost_nothing(scene):
    """No edit in the views: the occupancy is kept (only voxels within two voxels of the surface, where a
    pixel centre and a voxel centre disagree about the silhouette, may flip)."""
    s = scene
    orig = s["field_hat"]
    fe = CarveReconstructor().reconstruct(s["views_hat"], s["views_hat"], orig, s["masks"])
    flips = fe.occupancy != orig.occupancy
    assert flips.sum() <= 20
    assert (np.abs(orig.sdf[flips]) < 2 * s["spec"].voxel_size).all()


def test_empty_masks_return_the_original(scene):
    s = scene
    orig = s["field_hat"]
    empty = np.zeros_like(s["masks"])
    assert CarveReconstructor().reconstruct(s["views_body"], s["views_hat"], orig, empty) is orig
    # masks only on the background, far from the object: nothing can change either
    corner = empty.copy()
    corner[:, :4, :4] = True
    fe = CarveReconstructor().reconstruct(s["views_body"], s["views_hat"], orig, corner)
    np.testing.assert_array_equal(fe.sdf, orig.sdf)


def test_shape_errors(scene):
    s = scene
    with pytest.raises(ValueError, match="user masks must be"):
        CarveReconstructor().reconstruct(s["views_body"], s["views_hat"], s["field_hat"], s["masks"][:3])
    small = render(asset_from_parts(s["both"]), four_view_rig(0.6, 64))
    with pytest.raises(ValueError, match="edited views"):
        CarveReconstructor().reconstruct(small, s["views_hat"], s["field_hat"], s["masks"])


def test_removed_must_be_on_the_grid(scene):
    s = scene
    other = Mask3D(GridSpec.unit(16), np.zeros((16,) * 3, bool))
    with pytest.raises(ValueError, match="removed must be on the original field's grid"):
        CarveReconstructor().reconstruct(s["views_body"], s["views_hat"], s["field_hat"], s["masks"], removed=other)


def test_works_without_depth_on_the_original_views(scene):
    """Edited views loaded from disk carry no depth; original views rendered elsewhere may not either."""
    s = scene
    from preditor3d.types import Views

    plain = Views(rgb=s["views_hat"].rgb, alpha=s["views_hat"].alpha, rig=s["rig"])
    edited = Views(rgb=s["views_body"].rgb, alpha=s["views_body"].alpha, rig=s["rig"])
    fe = CarveReconstructor().reconstruct(edited, plain, s["field_hat"], s["masks"])
    assert iou(fe.occupancy, s["field_body"].occupancy) > 0.98


@pytest.mark.parametrize("hidden_adds", [False, True])
@pytest.mark.parametrize("edit", ["remove", "add", "recolour", "hanging"])
def test_inert_blocks_are_skipped_without_changing_the_result(scene, ball_on_slab, monkeypatch, edit, hidden_adds):
    """The coarse test drops blocks that no rule can change; the field it gives equals, bit for bit, the
    one of the voxel-by-voxel test on every block (and it does drop blocks)."""
    import preditor3d.reconstruct.carve as carve

    s = scene
    if edit == "hanging":
        b = ball_on_slab
        args = (b["views_e"], b["views_o"], b["field_o"], b["masks"])
    elif edit == "remove":
        args = (s["views_body"], s["views_hat"], s["field_hat"], s["masks"])
    elif edit == "add":
        args = (s["views_hat"], s["views_body"], s["field_body"], s["masks"])
    else:
        green = Part("hat", coloured(s["both"][1].mesh, (40, 200, 40)))
        args = (render(asset_from_parts([s["both"][0], green], frame=s["frame"]), s["rig"]), s["views_hat"],
                s["field_hat"], s["masks"])
    dropped = []
    real = carve.inert_test

    def counting(*a, **k):
        test = real(*a, **k)

        def wrapped(bidx, blocks, b, rad_px):
            keep = test(bidx, blocks, b, rad_px)
            dropped.append(int((~keep).sum()))
            return keep
        return wrapped

    monkeypatch.setattr(carve, "inert_test", counting)
    fast = CarveReconstructor(hidden_adds=hidden_adds).reconstruct(*args)
    monkeypatch.setattr(carve, "inert_test", lambda *a, **k: lambda bidx, *_: np.ones(len(bidx), bool))
    full = CarveReconstructor(hidden_adds=hidden_adds).reconstruct(*args)
    assert sum(dropped) > 0
    np.testing.assert_array_equal(fast.sdf, full.sdf)
    np.testing.assert_array_equal(fast.color, full.color)


def test_flip_clusters_are_far_apart_and_cover_every_flip():
    from preditor3d.reconstruct.carve import _clusters

    rng = np.random.default_rng(3)
    idx = np.concatenate([rng.integers(0, 12, (40, 3)), rng.integers(60, 70, (30, 3)), [[100, 5, 5], [5, 100, 100]]])
    groups = _clusters(idx, 8)
    assert sorted(np.concatenate(groups).tolist()) == list(range(len(idx)))
    assert len(groups) == 4
    for i, g in enumerate(groups):
        for h in groups[i + 1:]:
            gap = np.abs(idx[g][:, None, :] - idx[h][None, :, :]).max(axis=-1)  # Chebyshev distance
            assert gap.min() > 8


def test_redistancing_per_cluster_equals_one_box(scene):
    """The signed distance written around scattered flips, computed per cluster, equals the one computed
    in the flips' common bounding box (to float rounding)."""
    s = scene
    orig = s["field_hat"]
    spec, h = orig.spec, orig.spec.voxel_size
    rng = np.random.default_rng(0)
    near = np.flatnonzero(np.abs(orig.sdf) < h)
    flip = np.sort(rng.choice(near, 12, replace=False))
    rec = CarveReconstructor()
    box = zone_box_of(spec, orig.trunc, flip)
    patch = np.array(orig.sdf_in(box), copy=True)
    _, zone = resample_sdf(patch, box, orig, flip, box, smooth=rec.smooth)
    # the oracle: one distance transform over the whole box
    occ = orig.sdf[box] < 0
    idx = np.stack(np.unravel_index(flip, spec.shape), axis=1) - [sl.start for sl in box]
    occ[tuple(idx.T)] ^= True
    local = np.where(occ, -(ndimage.distance_transform_edt(occ) - 0.5),
                     ndimage.distance_transform_edt(~occ) - 0.5) * h
    local = ndimage.gaussian_filter(local, rec.smooth)
    r = int(np.ceil(orig.trunc / h)) + 2
    seed = np.zeros(occ.shape, bool)
    seed[tuple(idx.T)] = True
    np.testing.assert_array_equal(zone, ndimage.binary_dilation(seed, iterations=r))
    np.testing.assert_allclose(patch[zone], np.clip(local[zone], -orig.trunc, orig.trunc), atol=1e-6)
    np.testing.assert_array_equal(patch[~zone], orig.sdf[box][~zone])


def test_paint_choices(scene):
    """``none`` keeps the original's colours everywhere (the geometry is still carved); a bad choice is a
    one-line error."""
    s = scene
    bare = CarveReconstructor(paint="none").reconstruct(s["views_body"], s["views_hat"], s["field_hat"], s["masks"])
    full = CarveReconstructor().reconstruct(s["views_body"], s["views_hat"], s["field_hat"], s["masks"])
    np.testing.assert_array_equal(bare.sdf, full.sdf)
    np.testing.assert_array_equal(bare.color, s["field_hat"].color)
    with pytest.raises(ValueError, match="paint must be"):
        CarveReconstructor(paint="rainbow")


@pytest.fixture(scope="module")
def ball_on_slab():
    """A wide thin slab (the original) and a ball resting on its middle (the edit). The 15° views look down
    on the slab, so in every view the ball's lower half lies inside the slab's silhouette, in front of its
    top face; only the upper half shows on new silhouette."""
    slab = coloured(trimesh.creation.box(extents=(1.0, 0.1, 1.0)), (200, 180, 60))
    slab.apply_translation([0.0, -0.3, 0.0])
    ball = coloured(trimesh.creation.icosphere(subdivisions=4, radius=0.15), (40, 60, 220))
    ball.apply_translation([0.0, -0.25 + 0.15, 0.0])
    original = asset_from_parts([Part("slab", slab)])
    edited = asset_from_parts([Part("slab", slab), Part("ball", ball)], frame=original.frame)
    rig = four_view_rig(edited.radius, 128)
    spec = GridSpec.unit(64)
    views_o, views_e = render(original, rig), render(edited, rig)
    ball_px = np.isin(views_e.face_id, np.flatnonzero(edited.face_part == 1))
    masks = ndimage.binary_dilation(ball_px, np.ones((1, 3, 3), bool), iterations=3)
    ball_field = from_mesh(asset_from_parts([Part("ball", ball)], frame=original.frame), spec)
    return dict(rig=rig, spec=spec, views_o=views_o, views_e=views_e, masks=masks, field_o=from_mesh(original, spec),
                ball=ball_field.sdf < 0)


def test_hidden_adds_build_the_part_that_hangs_in_front_of_the_original(ball_on_slab):
    """The classic hull rule adds new matter only where it shows on new silhouette in some view, so the
    ball's lower half (inside the slab's silhouette everywhere) stays missing; ``hidden_adds`` adds it,
    joined to the upper half, and the ball comes out whole (the bottom third: 22 % of its voxels solid
    with the classic rule, 99 % with ``hidden_adds``)."""
    s = ball_on_slab
    ball, spec = s["ball"], s["spec"]
    ys = np.nonzero(ball)[1]  # y is up
    lower = ball & (np.arange(spec.resolution)[None, :, None] < ys.min() + 0.35 * (ys.max() - ys.min()))
    classic = CarveReconstructor().reconstruct(s["views_e"], s["views_o"], s["field_o"], s["masks"])
    hidden = CarveReconstructor(hidden_adds=True).reconstruct(s["views_e"], s["views_o"], s["field_o"], s["masks"])
    assert lower.sum() > 500
    assert (classic.sdf[lower] < 0).mean() < 0.3
    assert (hidden.sdf[lower] < 0).mean() > 0.9
    assert iou(hidden.occupancy & ~s["field_o"].occupancy, ball) > iou(classic.occupancy & ~s["field_o"].occupancy, ball)
    # nothing is added away from the ball: every new voxel lies within 2.5 voxels of it
    new = hidden.occupancy & ~s["field_o"].occupancy
    assert (ndimage.distance_transform_edt(~ball)[new] <= 2.5).all()


def test_new_matter_may_take_the_place_of_what_goes_away():
    """A box head replaced by a wider sphere: told the box goes, the hull holds the sphere up to and behind
    the box's old surface; not told, a gap as deep as the depth tolerance stays around the box."""
    from preditor3d.lift import lift_region

    body = trimesh.creation.box(extents=(0.5, 0.4, 0.3))
    body.apply_translation([0.0, -0.3, 0.0])
    head = trimesh.creation.box(extents=(0.26, 0.26, 0.26))
    head.apply_translation([0.0, 0.05, 0.0])
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.2)
    ball.apply_translation([0.0, 0.1, 0.0])
    body = Part("body", coloured(body, (200, 180, 60)))
    original = asset_from_parts([body, Part("head", coloured(head, (60, 200, 90)))])
    edited = asset_from_parts([body, Part("ball", coloured(ball, (20, 20, 20)))], frame=original.frame)
    rig = four_view_rig(original.radius, 128)
    views_o, views_e = render(original, rig), render(edited, rig)
    head_px = np.isin(views_o.face_id, np.flatnonzero(original.face_part == 1))
    ball_px = np.isin(views_e.face_id, np.flatnonzero(edited.face_part == 1))
    masks = ndimage.binary_dilation(head_px | ball_px, np.ones((1, 3, 3), bool), iterations=3)
    spec = GridSpec.unit(64)
    field_o, truth = from_mesh(original, spec), from_mesh(edited, spec).sdf < 0
    removed = lift_region(field_o, head_px, rig, depth=views_o.depth)
    new = truth & ~(field_o.sdf < 0)  # the ball outside the old box
    args = (views_e, views_o, field_o, masks)
    told = CarveReconstructor(hidden_adds=True).reconstruct(*args, removed=removed).sdf < 0
    blind = CarveReconstructor(hidden_adds=True, in_front_of_kept=False).reconstruct(*args, removed=removed).sdf < 0
    assert new.sum() > 2000
    assert (new & ~told).sum() < 0.5 * (new & ~blind).sum()
    assert not (told & ~blind & ~ndimage.binary_dilation(truth | (field_o.sdf < 0), iterations=3)).any()
