"""End to end on the CPU: removal edits with edited views rendered from a ground-truth edited mesh."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from scipy import ndimage

from conftest import CHARACTER, chamfer, concat, point_mesh_distance
from preditor3d.asset import asset_from_parts, load_asset
from preditor3d.edit2d import ProvidedEditor
from preditor3d.merge import MergeConfig
from preditor3d.pipeline import EditConfig, EditResult, remerge, render_views, run_edit
from preditor3d.render import render

STAGES = ("render", "edit 2D", "regions 2D", "field", "reconstruct", "lift", "merge", "extract")


def removal_case(asset, part_names):
    """Original views, views of the asset without ``part_names`` (same frame and rig), user masks (the
    parts' pixels grown by 4 px, as a user paints roughly) and the ground-truth edited mesh."""
    keep = [p for p in asset.parts if p.name not in part_names]
    edited = asset_from_parts(keep, frame=asset.frame)
    views = render_views(asset, 128)
    gone = np.isin(asset.part_names, part_names)
    part_px = np.isin(views.face_id, np.flatnonzero(gone[asset.face_part]))
    masks = ndimage.binary_dilation(part_px, np.ones((1, 3, 3), bool), iterations=4)
    return views, render(edited, views.rig), masks, concat(p.mesh for p in keep), part_px


def run(asset, views, edited, masks, mode="average", **kw) -> EditResult:
    config = EditConfig(resolution=64, size=128, merge=MergeConfig(mode=mode), progress=False, **kw)
    return run_edit(asset, masks, ProvidedEditor(edited), config=config, original_views=views)


@pytest.fixture(scope="module")
def hat_removal(hat_assets):
    asset, _ = hat_assets
    views, edited, masks, gt, part_px = removal_case(asset, ["hat"])
    return asset, views, edited, masks, gt, {m: run(asset, views, edited, masks, m) for m in ("none", "average")}


def test_result_holds_every_stage(hat_removal):
    asset, views, edited, masks, gt, results = hat_removal
    r = results["average"]
    assert isinstance(r, EditResult)
    assert tuple(r.timings) == STAGES and all(v >= 0 for v in r.timings.values())
    assert r.original_views is views
    np.testing.assert_array_equal(r.edited_views.rgb, edited.rgb)
    assert r.field_i.spec.resolution == 64 and r.merged.spec == r.field_i.spec == r.field_e.spec
    assert r.m_i.count > 0 and r.decoded_region.count > 0
    assert r.regions.original.shape == masks.shape


def test_remerge_is_a_run_with_that_merge(hat_removal):
    """Merging an earlier run again (what the bench does for each merge mode) gives what a whole run with
    that merge gives, to the bit; only merge and extract are timed anew."""
    asset, views, edited, masks, gt, results = hat_removal
    config = EditConfig(resolution=64, size=128, merge=MergeConfig(mode="average"), progress=False)
    again = remerge(asset, results["none"], config)
    fresh = results["average"]
    assert list(again.meshes) == list(fresh.meshes)
    for name, mesh in fresh.meshes.items():
        np.testing.assert_array_equal(again.meshes[name].vertices, mesh.vertices)
        np.testing.assert_array_equal(again.meshes[name].faces, mesh.faces)
    np.testing.assert_array_equal(again.merged.sdf, fresh.merged.sdf)
    np.testing.assert_array_equal(again.decoded_region.data, fresh.decoded_region.data)
    assert tuple(again.timings) == STAGES
    assert {k: again.timings[k] for k in STAGES[:6]} == {k: results["none"].timings[k] for k in STAGES[:6]}
    with pytest.raises(ValueError, match="feature-space merge needs run_edit"):
        remerge(asset, fresh, EditConfig(resolution=64, merge_space="features"))


def test_the_reconstruction_is_told_what_goes_away(hat_removal):
    """The pipeline lifts M_i before reconstructing and hands it over (``removed``); the M_i it merges
    with holds it (plus the reconstruction's own evidence)."""
    from preditor3d.reconstruct import CarveReconstructor

    asset, views, edited, masks, _, results = hat_removal
    told = []

    class Spy(CarveReconstructor):
        def reconstruct(self, *args, removed=None):
            told.append(removed)
            return super().reconstruct(*args, removed=removed)

    config = EditConfig(resolution=64, size=128, progress=False)
    r = run_edit(asset, masks, ProvidedEditor(edited), reconstructor=Spy(), config=config, original_views=views)
    (removed,) = told
    assert removed.spec == r.field_i.spec and removed.count > 0
    assert not (removed.data & ~r.m_i.data).any()
    np.testing.assert_array_equal(r.m_i.data, results["average"].m_i.data)


def test_a_replaced_part_leaves_none_of_its_triangles_inside_the_new_one(tmp_path):
    """The character's antenna replaced by a box that holds it: carving keeps the antenna's voxels solid
    inside the box's hull, and its tip's distance unchanged where nothing new lies beside it, so its own
    triangles stayed (a purple spot on the orange box). Told what goes away, carving re-distances them
    and none of the antenna's triangles is left."""
    from preditor3d.evaluate.runner import RECON_EXTRACT
    from preditor3d.gtedit import load_case, make_cases
    from preditor3d.reconstruct import CarveReconstructor
    from preditor3d.segment import GivenRegions

    case = load_case(make_cases(tmp_path, meshes=["character"], kinds=("replace",))[0].dir)
    original = load_asset(case.dir / "original.glb")
    views = render(original, case.edited_views().rig)
    regions = case.regions()
    detector = GivenRegions(regions.original, regions.edited)

    class Blind(CarveReconstructor):
        def reconstruct(self, *args, removed=None):
            return super().reconstruct(*args)

    faces = {}
    for name, rec in (("told", CarveReconstructor()), ("blind", Blind())):
        config = EditConfig(resolution=128, progress=False, extract=RECON_EXTRACT)
        r = run_edit(original, case.user_masks(), ProvidedEditor(case.edited_views()),
                     detector, rec, config=config, original_views=views)
        faces[name] = len(r.meshes["antenna"].faces) if "antenna" in r.meshes else 0
    assert faces["blind"] > 0 and faces["told"] == 0


def test_removal_keeps_the_rest_exactly(hat_removal):
    """Outside the decoded region the output is the input's own triangles, unchanged."""
    asset, views, edited, masks, gt, results = hat_removal
    meshes = results["average"].meshes
    assert "hat" not in meshes  # the removed part is gone
    body = asset.parts[asset.part_names.index("body")].mesh
    kept = meshes["body"]
    assert len(kept.faces) >= 0.9 * len(body.faces)
    orig_tris = {tuple(t.ravel()) for t in body.vertices[body.faces]}
    cut = meshes.cuts.get(asset.part_names.index("body"))
    split = 0 if cut is None else len(cut.faces)  # the faces the cut split (none without --seamless)
    assert sum(tuple(t.ravel()) not in orig_tris for t in kept.vertices[kept.faces]) <= split  # identical
    # faces far from the hat are all kept
    hat = asset.parts[asset.part_names.index("hat")].mesh
    far = body.triangles_center[:, 1] < hat.bounds[0, 1] - 0.15
    kept_set = {tuple(t.ravel()) for t in kept.vertices[kept.faces]}
    assert all(tuple(t.ravel()) in kept_set for t in body.vertices[body.faces[far]])
    # nothing of the output is left where the hat was (more than a voxel away from the body)
    out = concat(meshes.values())
    h = results["average"].field_i.spec.voxel_size / asset.frame.scale
    lo, hi = hat.bounds
    inside_hat = np.all((out.vertices > lo + h) & (out.vertices < hi - h), axis=1)
    assert not inside_hat.any()
    # and every output vertex lies within a voxel of the ground-truth edited mesh (no remnants)
    assert point_mesh_distance(out.vertices, gt).max() < h


def test_average_merge_is_much_closer_to_the_truth_than_none(hat_removal):
    asset, views, edited, masks, gt, results = hat_removal
    h = results["average"].field_i.spec.voxel_size / asset.frame.scale
    c_avg = chamfer(concat(results["average"].meshes.values()), gt, n=1500)
    c_none = chamfer(concat(results["none"].meshes.values()), gt, n=1500)
    assert c_avg < 0.5 * c_none
    assert c_avg < 0.05 * h and c_none < 0.5 * h  # both are good; average is exact where kept
    assert list(results["none"].meshes) == ["decoded"]


def test_character_minus_its_antenna():
    asset = load_asset(CHARACTER)
    views, edited, masks, gt, part_px = removal_case(asset, ["antenna"])
    avg = run(asset, views, edited, masks, "average")
    none = run(asset, views, edited, masks, "none")
    out = concat(avg.meshes.values())
    assert "antenna" not in avg.meshes
    untouched = [p for p in asset.parts if p.name != "antenna" and avg.meshes.get(p.name) is p.mesh]
    assert len(untouched) >= 3  # arms and legs are the input's own meshes
    c_avg, c_none = chamfer(out, gt, n=1000), chamfer(concat(none.meshes.values()), gt, n=1000)
    assert c_avg < 0.5 * c_none
    # the antenna's tip is gone: no output within it
    antenna = asset.parts[asset.part_names.index("antenna")].mesh
    top = antenna.vertices[antenna.vertices[:, 1] > np.percentile(antenna.vertices[:, 1], 80)]
    h = avg.field_i.spec.voxel_size / asset.frame.scale
    assert point_mesh_distance(top, out).min() > h
    # no remnant anywhere: every output vertex lies within a voxel of the ground-truth edited mesh
    d = point_mesh_distance(out.vertices, gt)
    assert d.max() < h, f"{(d >= h).sum()} output vertices up to {d.max() / h:.1f} voxels from the truth"


def test_no_edit_returns_the_input_meshes(hat_assets):
    """Edited views identical to the renders: nothing is detected, the output is the input's parts."""
    asset, _ = hat_assets
    views = render_views(asset, 128)
    masks = np.zeros(views.alpha.shape, dtype=bool)
    masks[:, 30:60, 50:80] = True
    r = run(asset, views, views, masks)
    assert r.m_i.count == 0 and r.m_e.count == 0 and r.decoded_region.count == 0
    assert list(r.meshes) == list(asset.part_names)
    for p in asset.parts:
        assert r.meshes[p.name] is p.mesh
    np.testing.assert_array_equal(r.merged.sdf, r.field_i.sdf)


def test_pipeline_input_errors(hat_assets):
    asset, body = hat_assets
    views = render_views(asset, 64)
    editor = ProvidedEditor(render(body, views.rig))
    cfg = EditConfig(resolution=32, size=64, progress=False)
    with pytest.raises(ValueError, match="all user masks are empty"):
        run_edit(asset, np.zeros((4, 64, 64), bool), editor, config=cfg, original_views=views)
    with pytest.raises(ValueError, match="user masks must be 4 masks of 64×64"):
        run_edit(asset, np.ones((3, 64, 64), bool), editor, config=cfg, original_views=views)
    with pytest.raises(ValueError, match="user masks must be"):
        run_edit(asset, np.ones((4, 32, 32), bool), editor, config=cfg, original_views=views)
    small = ProvidedEditor(render(body, render_views(asset, 32).rig))
    with pytest.raises(ValueError, match="edited views"):
        run_edit(asset, np.ones((4, 64, 64), bool), small, config=cfg, original_views=views)


def test_pipeline_renders_when_no_views_are_given(hat_assets):
    asset, body = hat_assets
    views = render_views(asset, 64)
    masks = np.zeros((4, 64, 64), bool)
    masks[:, 5:25, 20:44] = True
    cfg = EditConfig(resolution=32, size=64, progress=False)
    r = run_edit(asset, masks, ProvidedEditor(render(body, views.rig)), config=cfg)
    np.testing.assert_array_equal(r.original_views.rgb, views.rgb)
    assert r.original_views.size == (64, 64)


def test_core_imports_no_torch():
    code = ("import sys, preditor3d.pipeline, preditor3d.cli, preditor3d.viewsio, preditor3d.segment, "
            "preditor3d.edit2d, preditor3d.reconstruct; "
            "print(sorted(m for m in ('torch', 'diffusers', 'transformers') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_a_replaced_wheel_goes_whole(tmp_path, monkeypatch):
    """The truck's back wheel replaced by a cone: the wheel's inner half is hidden in every view (behind
    the wheel's face from the side, behind the body from the front and the other side), so visibility
    lifting leaves it and it showed beside the cone from every other side. The wheel is a piece of its
    own (triangles joined by corners) that the region covers: M_i holds all of it, the reconstruction is
    told it goes (its pixels show background now), and what is left of it is what fit keeps for the
    cone's silhouettes."""
    from preditor3d import pipeline
    from preditor3d.evaluate.runner import RECON_EXTRACT, references
    from preditor3d.fields import from_mesh
    from preditor3d.gtedit import load_case, make_case, region_mask
    from preditor3d.reconstruct import FitReconstructor
    from preditor3d.segment import GivenRegions

    case = load_case(make_case("truck", "replace", tmp_path / "truck-replace", seed=300).dir)  # the set's
    refs = references(case)
    original, edited = refs["original"], refs["truth"]  # the truth in the original's frame
    views = render(original, case.edited_views().rig)
    regions = case.regions()
    config = EditConfig(resolution=64, progress=False, extract=RECON_EXTRACT)

    def run() -> tuple[float, int]:
        r = run_edit(original, case.user_masks(), ProvidedEditor(case.edited_views()),
                     GivenRegions(regions.original, regions.edited), FitReconstructor(), config=config,
                     original_views=views)
        spec = r.field_i.spec
        old = (r.field_i.sdf < 0) & ~(from_mesh(edited, spec).sdf < 0) & region_mask(case, spec, margin_voxels=2).data
        assert old.sum() > 300  # the wheel's volume that the cone does not hold
        return float(r.m_i.data[old].mean()), int(((r.merged.sdf < 0) & old).sum())

    went_whole, left_whole = run()
    monkeypatch.setattr(pipeline.MeshPieces, "of", classmethod(lambda cls, asset, views: None))
    went_seen, left_seen = run()
    # M_i: the wheel's volume (less what lies in the pieces that stay, the axle) against what the views see
    assert went_whole > 0.85 and went_seen < went_whole - 0.15  # measured 0.88 against 0.66
    assert left_whole < 0.9 * left_seen  # what fit keeps of it: 197 against 241 voxels (929 / 1979 at A = 128)
