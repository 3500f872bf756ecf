"""Lifting 2D regions to a 3D mask: ground-truth part masks, the visibility rule, input checks."""

from __future__ import annotations

import numpy as np
import pytest

from preditor3d.asset import asset_from_parts
from preditor3d.cameras import four_view_rig
from preditor3d.fields import from_mesh
from preditor3d.lift import lift, lift_region
from preditor3d.render import render
from preditor3d.types import GridSpec, Mask3D, Regions2D
from preditor3d.voxels import project, visibility

from conftest import sphere_and_hat


@pytest.fixture(scope="module")
def scene(hat_assets):
    asset, _ = hat_assets
    rig = four_view_rig(asset.radius, 128)
    views = render(asset, rig)
    spec = GridSpec.unit(64)
    field = from_mesh(asset, spec)
    hat_faces = np.flatnonzero(asset.face_part == 1)
    hat_px = np.isin(views.face_id, hat_faces)  # ground-truth 2D region: the hat's own pixels
    both, _ = sphere_and_hat()
    hat_only = asset_from_parts([both[1]], frame=asset.frame)
    hat_field = from_mesh(hat_only, spec)
    return asset, rig, views, spec, field, hat_px, hat_field


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_lifted_part_mask_matches_the_part(scene):
    asset, rig, views, spec, field, hat_px, hat_field = scene
    m = lift_region(field, hat_px, rig, depth=views.depth)
    assert isinstance(m, Mask3D) and m.spec == spec and m.data.dtype == bool
    # the hat's voxels: the object and its truncation band (sdf < trunc), where the hat is the nearest part
    truth = (field.sdf < field.trunc) & (hat_field.sdf <= field.sdf + 1e-6)
    solid = field.sdf < 0
    assert iou(m.data & solid, truth & solid) > 0.97  # the hat's solid
    # the band outside the surface only where views can tell (not beside the silhouette)
    assert (m.data & truth & ~solid).sum() > 0.5 * (truth & ~solid).sum()
    assert (m.data & ~truth).sum() < 0.02 * truth.sum()
    # nothing of the body: body voxels more than 2 voxels from the hat are never in the mask
    far_from_hat = (hat_field.sdf >= hat_field.trunc) & (field.sdf < field.trunc)
    assert not (m.data & far_from_hat).any()
    # the mask holds object and band voxels only
    assert (field.sdf[m.data] < field.trunc).all()


def test_lift_without_depth_uses_the_fields_own(scene):
    _, rig, views, spec, field, hat_px, hat_field = scene
    with_depth = lift_region(field, hat_px, rig, depth=views.depth)
    without = lift_region(field, hat_px, rig)
    assert iou(with_depth.data, without.data) > 0.95


def test_body_region_lifts_to_the_body(scene):
    asset, rig, views, spec, field, hat_px, hat_field = scene
    body_px = views.silhouette & ~hat_px
    m = lift_region(field, body_px, rig, depth=views.depth)
    h = spec.voxel_size
    assert not (m.data & (hat_field.sdf < -h)).any()  # the hat's inside is never lifted
    body_truth = (field.sdf < field.trunc) & (hat_field.sdf > field.sdf + 1e-6)
    solid = field.sdf < 0
    assert iou(m.data & solid, body_truth & solid) > 0.97
    assert (m.data & ~body_truth).sum() < 0.02 * body_truth.sum()


def test_empty_regions_give_an_empty_mask(scene):
    _, rig, views, spec, field, hat_px, _ = scene
    m = lift_region(field, np.zeros_like(hat_px), rig, depth=views.depth)
    assert m.count == 0 and m.data.shape == spec.shape


def test_regions_outside_the_object_lift_to_nothing(scene):
    _, rig, views, spec, field, _, _ = scene
    corner = np.zeros_like(views.silhouette)
    corner[:, :6, :6] = True  # image corners, far from the object
    assert not (corner & views.silhouette).any()
    assert lift_region(field, corner, rig, depth=views.depth).count == 0


@pytest.mark.parametrize("shape", [(3, 128, 128), (4, 64, 64), (4, 128), (4, 128, 127)])
def test_wrong_shape_is_a_value_error(scene, shape):
    _, rig, views, spec, field, _, _ = scene
    with pytest.raises(ValueError, match="regions must be"):
        lift_region(field, np.ones(shape, dtype=bool), rig)


def test_visibility_rule_a_view_that_sees_a_voxel_outside_its_region_excludes_it(scene):
    """Clear the region in view 0 (the hat stays visible there): no voxel that view 0 sees is lifted,
    while the hat voxels view 0 cannot see still are."""
    _, rig, views, spec, field, hat_px, hat_field = scene
    tol = 2.0 * spec.voxel_size
    regions = hat_px.copy()
    regions[0] = False
    m = lift_region(field, regions, rig, depth=views.depth)
    idx = np.flatnonzero(m.data)
    assert len(idx) > 100
    vis, _ = visibility(project(spec.flat_centers(idx), rig), views.depth, tol)
    assert not vis[0].any()
    full = lift_region(field, hat_px, rig, depth=views.depth)
    fidx = np.flatnonzero(full.data)
    fvis, _ = visibility(project(spec.flat_centers(fidx), rig), views.depth, tol)
    assert fvis[0].sum() > 50  # those voxels were lifted with view 0's region set
    assert m.data[full.data].sum() < full.count and not (m.data & ~full.data).any()


def test_hidden_voxels_need_the_hull(scene):
    """Inner voxels seen by no view are lifted only when every view whose image they fall in covers them:
    drop the hat's region in one view and its hidden core leaves the mask."""
    asset, rig, views, spec, field, hat_px, hat_field = scene
    hat = asset.vertices[asset.faces[asset.face_part == 1]].reshape(-1, 3)
    lo, hi = hat.min(axis=0) + 2.5 * spec.voxel_size, hat.max(axis=0) - 2.5 * spec.voxel_size
    c = spec.flat_centers(np.arange(spec.resolution**3))
    core = np.all((c > lo) & (c < hi), axis=1).reshape(spec.shape)  # deep inside the hat: seen by no view
    assert core.sum() > 10
    vis, _ = visibility(project(spec.flat_centers(np.flatnonzero(core)), rig), views.depth, 2 * spec.voxel_size)
    assert not vis.any()
    full = lift_region(field, hat_px, rig, depth=views.depth)
    assert full.data[core].all()
    regions = hat_px.copy()
    regions[2] = False
    partial = lift_region(field, regions, rig, depth=views.depth)
    assert not partial.data[core].any()


def test_lift_is_deterministic_and_leaves_inputs_alone(scene):
    _, rig, views, spec, field, hat_px, _ = scene
    before_sdf, before_px = field.sdf.copy(), hat_px.copy()
    a = lift_region(field, hat_px, rig, depth=views.depth)
    b = lift_region(field, hat_px, rig, depth=views.depth)
    np.testing.assert_array_equal(a.data, b.data)
    np.testing.assert_array_equal(field.sdf, before_sdf)
    np.testing.assert_array_equal(hat_px, before_px)


def test_lift_geometry_change_adds_the_reconstructions_evidence(scene):
    """Voxels the reconstruction emptied join M_i where a 'went' region covers them in some view, voxels it
    filled join M_e where a 'came' region covers them; changes outside every region stay out."""
    from preditor3d.lift import lift_geometry_change
    from preditor3d.types import Field

    _, rig, views, spec, field, hat_px, hat_field = scene
    hat = hat_field.sdf < 0
    emptied = Field(spec, np.where(hat, field.trunc, field.sdf).astype(np.float32), field.color, field.trunc)
    empty = Mask3D(spec, np.zeros(spec.shape, bool))
    none = np.zeros_like(hat_px)
    m_i, m_e = lift_geometry_change(field, emptied, hat_px, none, rig, empty, empty)
    assert m_i.data[hat].all() and m_i.count == hat.sum()  # exactly the emptied voxels
    assert m_e.count == 0
    # the same change with a region elsewhere in the image adds nothing
    elsewhere = np.zeros_like(hat_px)
    elsewhere[:, -10:, :10] = True
    m_i2, _ = lift_geometry_change(field, emptied, elsewhere, none, rig, empty, empty)
    assert m_i2.count == 0
    # filling: the roles swap; existing mask voxels are kept, inputs untouched
    seed = np.zeros(spec.shape, bool)
    seed[0, 0, 0] = True
    m_i3, m_e3 = lift_geometry_change(emptied, field, none, hat_px, rig, empty, Mask3D(spec, seed))
    assert m_i3.count == 0 and m_e3.data[hat].all() and m_e3.data[0, 0, 0]
    assert seed.sum() == 1


def test_lift_is_one_step_visibility_plus_geometric_evidence(scene):
    """lift() = lift_region on each field, then lift_geometry_change; on an unchanged field only the first."""
    asset, rig, views, spec, field, hat_px, hat_field = scene
    none = np.zeros_like(hat_px)
    m_i, m_e = lift(field, field, Regions2D(hat_px, none), rig, depth=views.depth)
    np.testing.assert_array_equal(m_i.data, lift_region(field, hat_px, rig, depth=views.depth).data)
    assert m_e.count == 0
    emptied_sdf = field.sdf.copy()
    emptied_sdf[m_i.data] = field.trunc
    from preditor3d.types import Field
    emptied = Field(spec, emptied_sdf, field.color, field.trunc)
    from preditor3d.lift import lift_geometry_change
    a_i, a_e = lift(field, emptied, Regions2D(hat_px, none), rig, depth=views.depth)
    b_i, b_e = lift_geometry_change(field, emptied, hat_px, none, rig,
                                    lift_region(field, hat_px, rig, depth=views.depth),
                                    lift_region(emptied, none, rig))
    np.testing.assert_array_equal(a_i.data, b_i.data)
    np.testing.assert_array_equal(a_e.data, b_e.data)


def test_blocks_taken_whole_give_the_voxel_by_voxel_mask(monkeypatch):
    """Solid blocks no view can see are decided whole (taken when wholly in the region's hull, dropped when
    a view shows their footprint off the region): the mask equals the voxel-by-voxel one."""
    import trimesh

    import preditor3d.lift as lift_mod
    from preditor3d.asset import Part

    ball = asset_from_parts([Part("ball", trimesh.creation.icosphere(subdivisions=4, radius=1.0))])
    rig = four_view_rig(ball.radius, 128)
    views = render(ball, rig)
    spec = GridSpec.unit(128)
    field = from_mesh(ball, spec)
    regions = views.silhouette.copy()
    regions[:, :, :50] = False  # part of the ball in each view
    taken, decided = [], []
    real_write, real_call = lift_mod._HiddenBlocks.write, lift_mod._HiddenBlocks.__call__

    def write(self, out):
        taken.extend(self.taken)
        real_write(self, out)

    def call(self, bidx, *a):
        keep = real_call(self, bidx, *a)
        decided.append(int((~keep).sum()))
        return keep

    monkeypatch.setattr(lift_mod._HiddenBlocks, "write", write)
    monkeypatch.setattr(lift_mod._HiddenBlocks, "__call__", call)
    fast = lift_region(field, regions, rig, depth=views.depth)
    n_taken = sum(len(t) for t in taken)
    assert n_taken > 0 and sum(decided) > n_taken  # blocks taken whole, and blocks dropped whole
    monkeypatch.setattr(lift_mod._HiddenBlocks, "__call__", lambda self, bidx, *a: np.ones(len(bidx), bool))
    full = lift_region(field, regions, rig, depth=views.depth)
    np.testing.assert_array_equal(fast.data, full.data)
