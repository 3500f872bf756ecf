"""Mesh pieces taken whole by the lifted masks: welding, the share rule, the hidden side, buried feet."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from conftest import coloured

from preditor3d.asset import Part, asset_from_parts
from preditor3d.cameras import four_view_rig
from preditor3d.fields import from_mesh
from preditor3d.lift import lift, lift_region
from preditor3d.lift.pieces import MeshPieces, face_pieces, with_pieces
from preditor3d.render import render
from preditor3d.types import GridSpec, Mask3D, Regions2D, Views
from preditor3d.voxels import project, visibility


def _box(extents, centre, rgb) -> trimesh.Trimesh:
    box = trimesh.creation.box(extents=extents)
    box.apply_translation(centre)
    return coloured(box, rgb)


@pytest.fixture(scope="module")
def wheel_scene():
    """A body box with a wheel box on its +x side whose inner 0.02 is sunk into the body: the wheel's
    core is hidden in every view, and the view from −x sees only the body there."""
    body = _box((0.6, 0.4, 0.6), (0.0, 0.0, 0.0), (60, 160, 90))
    wheel = _box((0.16, 0.3, 0.3), (0.36, -0.02, 0.0), (30, 30, 30))
    asset = asset_from_parts([Part("body", body), Part("wheel", wheel)])
    rig = four_view_rig(asset.radius, 128)
    views = render(asset, rig)
    spec = GridSpec.unit(64)
    field = from_mesh(asset, spec)
    wheel_px = np.isin(views.face_id, np.flatnonzero(asset.face_part == 1))
    # the wheel's own voxels (in the asset's unit frame), less what is sunk into the body
    c = spec.flat_centers(np.arange(spec.resolution**3)).reshape(spec.shape + (3,))
    wv = asset.vertices[asset.faces[asset.face_part == 1]].reshape(-1, 3)
    bv = asset.vertices[asset.faces[asset.face_part == 0]].reshape(-1, 3)
    in_wheel = np.all((c > wv.min(axis=0)) & (c < wv.max(axis=0)), axis=-1)
    in_body = np.all((c > bv.min(axis=0)) & (c < bv.max(axis=0)), axis=-1)
    return asset, rig, views, spec, field, wheel_px, in_wheel, in_body


def test_corners_at_one_position_join_their_faces():
    """Vertices split at a UV seam (same position, two indices) still make one piece; apart, two."""
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0],  # a quad, seam split
                  [5, 5, 5], [6, 5, 5], [5, 6, 5]], dtype=np.float64)
    f = np.array([[0, 1, 2], [3, 5, 4], [6, 7, 8]])
    labels, count = face_pieces(v, f)
    assert count == 2 and labels[0] == labels[1] != labels[2]


def test_a_covered_piece_is_taken_whole_hidden_core_included(wheel_scene):
    asset, rig, views, spec, field, wheel_px, in_wheel, in_body = wheel_scene
    core = in_wheel & ~in_body
    core_idx = np.flatnonzero(core)
    vis, _ = visibility(project(spec.flat_centers(core_idx), rig), views.depth, 2 * spec.voxel_size)
    hidden = core.copy()
    hidden.ravel()[core_idx[vis.any(axis=0)]] = False
    assert hidden.sum() > 20  # the wheel's core: seen by no view
    plain = lift_region(field, wheel_px, rig, depth=views.depth)
    assert plain.data[hidden].mean() < 0.5  # the view from −x sees the body there: visibility alone drops it
    pieces = MeshPieces.of(asset, views)
    whole = with_pieces(plain, pieces, wheel_px)
    assert whole.data[core].all()  # the wheel whole, seen or not
    assert not (plain.data & ~whole.data).any()  # only added to
    # the body stays: the piece adds none of its voxels, not even those of the wheel's foot sunk into it
    assert (in_body & in_wheel).sum() > 20
    assert not (whole.data & ~plain.data & in_body).any()


def test_a_piece_covered_in_part_is_left_to_visibility(wheel_scene):
    asset, rig, views, _, field, wheel_px, _, _ = wheel_scene
    pieces = MeshPieces.of(asset, views)
    half = wheel_px.copy()
    half[1] = False  # the side view sees most of the wheel: without it the region holds well under 90 %
    assert len(pieces.taken(wheel_px)) == 1 and len(pieces.taken(half)) == 0
    m = lift_region(field, half, rig, depth=views.depth)
    assert with_pieces(m, pieces, half) is m
    body_px = np.isin(views.face_id, np.flatnonzero(asset.face_part == 0))
    assert pieces.taken(body_px & (np.arange(128)[None, None, :] < 64)).size == 0  # half the body: not whole


def test_no_face_ids_or_no_region_adds_nothing(wheel_scene):
    asset, rig, views, spec, field, wheel_px, _, _ = wheel_scene
    bare = Views(rgb=views.rgb, alpha=views.alpha, rig=rig)
    assert MeshPieces.of(asset, bare) is None
    m = lift_region(field, wheel_px, rig, depth=views.depth)
    assert with_pieces(m, None, wheel_px) is m
    empty = Mask3D(spec, np.zeros(spec.shape, bool))
    assert with_pieces(empty, MeshPieces.of(asset, views), np.zeros_like(wheel_px)) is empty
    with pytest.raises(ValueError, match="regions must be"):
        MeshPieces.of(asset, views).taken(wheel_px[:2])


def test_lift_takes_pieces_for_both_masks(wheel_scene):
    """A recolour of the whole wheel: M_i and M_e both hold it whole, so the merge refills what it empties."""
    asset, rig, views, _, field, wheel_px, in_wheel, in_body = wheel_scene
    pieces = MeshPieces.of(asset, views)
    m_i, m_e = lift(field, field, Regions2D(wheel_px, wheel_px), rig, depth=views.depth, pieces=pieces)
    assert m_i.data[in_wheel & ~in_body].all() and m_e.data[in_wheel & ~in_body].all()
    assert np.array_equal(m_i.data, m_e.data)


def test_what_the_new_field_holds_in_a_taken_piece_is_the_new_parts(wheel_scene):
    """The wheel replaced by something that shows only in the side view and is solid where the wheel was
    (here Field_e keeps the wheel's shape): M_i takes the wheel whole, and M_e the part of it that Field_e
    holds under the "came" region, so the merge does not empty the new part's hidden back."""
    from preditor3d.types import Field

    asset, rig, views, spec, field, wheel_px, in_wheel, in_body = wheel_scene
    pieces = MeshPieces.of(asset, views)
    came = np.zeros_like(wheel_px)
    came[1] = wheel_px[1]  # seen from the side only: the piece is not covered whole by the came region
    assert len(pieces.taken(came)) == 0
    field_e = Field(spec=spec, sdf=field.sdf.copy(), color=field.color, trunc=field.trunc)
    m_i, m_e = lift(field, field_e, Regions2D(wheel_px, came), rig, depth=views.depth, pieces=pieces)
    core = in_wheel & ~in_body
    assert m_i.data[core].all()
    seen = lift_region(field, wheel_px, rig, depth=views.depth).data
    hidden_core = core & ~seen & (field.sdf < 0)
    assert hidden_core.sum() > 20 and m_e.data[hidden_core].all()


def test_enclosed_is_the_exact_inside_of_closed_surfaces():
    """Winding numbers along columns: voxel centres inside a box, inside the union of two overlapping
    boxes (not their XOR), and inside a box whose faces point inward."""
    from preditor3d.lift.pieces import enclosed

    spec = GridSpec.unit(32)
    box = tuple(slice(0, 32) for _ in range(3))
    c = spec.flat_centers(np.arange(32**3)).reshape(32, 32, 32, 3)
    a = trimesh.creation.box(extents=(0.41, 0.31, 0.51))  # (no voxel centre on a face)
    b = trimesh.creation.box(extents=(0.29, 0.49, 0.21))
    b.apply_translation([0.1, 0.1, 0.05])
    inside_a = np.all(np.abs(c) < [0.205, 0.155, 0.255], axis=-1)
    inside_b = np.all(np.abs(c - [0.1, 0.1, 0.05]) < [0.145, 0.245, 0.105], axis=-1)
    np.testing.assert_array_equal(enclosed(a.vertices, a.faces, spec, box), inside_a)
    both = np.concatenate([a.faces, b.faces + len(a.vertices)])
    np.testing.assert_array_equal(enclosed(np.concatenate([a.vertices, b.vertices]), both, spec, box),
                                  inside_a | inside_b)
    np.testing.assert_array_equal(enclosed(a.vertices, a.faces[:, ::-1], spec, box), inside_a)
    sub = (slice(8, 20), slice(0, 32), slice(10, 30))  # a sub-box reads the same voxels
    np.testing.assert_array_equal(enclosed(a.vertices, a.faces, spec, sub), inside_a[sub])


def test_a_piece_is_gone_when_the_edit_shows_background_where_it_was(wheel_scene):
    """The reconstruction is told a piece's hidden rest only when the edit takes it away: a recolour keeps
    its silhouette; a replacement narrower than it shows background on its pixels."""
    asset, rig, views, _, field, wheel_px, _, _ = wheel_scene
    pieces = MeshPieces.of(asset, views)
    taken = pieces.taken(wheel_px)
    assert pieces.gone(taken, views.silhouette).size == 0
    narrower = views.silhouette & ~(wheel_px & (np.arange(128)[None, :, None] < 64))  # its top half gone
    np.testing.assert_array_equal(pieces.gone(taken, narrower), taken)
    m = lift_region(field, wheel_px, rig, depth=views.depth)
    assert with_pieces(m, pieces, wheel_px, gone_from=views.silhouette) is m
    assert with_pieces(m, pieces, wheel_px, gone_from=narrower).count > m.count
