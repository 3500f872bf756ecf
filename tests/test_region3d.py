"""3D regions as input: a region mesh (the doll's head sphere, VoxHammer's example) or a face selection
clips the edit, so that no output vertex outside the region differs from the input; the views' user
masks come from projecting the region; bad regions fail with one line."""

from __future__ import annotations

import inspect
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from conftest import point_mesh_distance

import preditor3d
from preditor3d import region3d as r3
from preditor3d.asset import Part, asset_from_parts, load_asset
from preditor3d.edit2d import ProvidedEditor
from preditor3d.extract import assemble
from preditor3d.fields.cache import cached_field
from preditor3d.lift import lift
from preditor3d.merge import merge
from preditor3d.pipeline import EditConfig, render_views, run_edit
from preditor3d.reconstruct import RECONSTRUCTORS
from preditor3d.render import render
from preditor3d.segment import ChangeDetector
from preditor3d.types import GridSpec, UserMasks

DOLL = Path(preditor3d.__file__).resolve().parent / "assets" / "meshes" / "doll"
A = 80


def _box_over_head(asset, extents=(0.45, 0.3, 0.45)):
    """The doll with a red box much larger than the region around its head (an edit that, unclipped,
    reaches well outside the region)."""
    box = trimesh.creation.box(extents=extents)
    box.apply_translation(asset.frame.from_unit(np.array([[0.0, 0.3, 0.0]]))[0])
    box.visual = trimesh.visual.ColorVisuals(box, vertex_colors=np.tile([220, 30, 30, 255], (len(box.vertices), 1)))
    return asset_from_parts(list(asset.parts) + [Part("box", box)], frame=asset.frame)


def staged_edit(asset, views, views_e, masks, region, clip=True):
    """The pipeline's stages (as :func:`run_edit` wires them) with the region's two clips inserted where
    the pipeline calls them."""
    spec = GridSpec.unit(A)
    masks = UserMasks.of(masks, views)
    regions = ChangeDetector().detect(views, views_e, masks, "", "")
    field_i = cached_field(asset, spec, use_cache=False)
    field_e = RECONSTRUCTORS.create("carve").reconstruct(views_e, views, field_i, masks)
    m_i, m_e = lift(field_i, field_e, regions, views.rig, depth=views.depth)
    if clip:
        m_i, m_e = region.clip_masks(m_i, m_e)
    merged, written = merge(field_i, field_e, m_i, m_e)
    if clip:
        merged, written = region.clip_merged(merged, written, field_i)
    meshes, decoded = assemble(asset, merged, field_i, where=written.data)
    return meshes, decoded, (m_i, m_e)


@pytest.fixture(scope="module")
def doll():
    asset = load_asset(DOLL / "model.glb")
    views = render_views(asset, 128)
    region = r3.load_region(asset, GridSpec.unit(A), region_mesh=DOLL / "mask.glb")
    return asset, views, region, render(_box_over_head(asset), views.rig)


def _vertex_set(asset) -> set:
    return set(map(tuple, np.concatenate([np.asarray(p.mesh.vertices) for p in asset.parts])))


def _outside_changed(meshes, asset, region_mesh) -> tuple[int, int]:
    """(output vertices outside the region mesh that are not input vertices, output vertices in total)."""
    allv = np.concatenate([np.asarray(m.vertices) for m in meshes.values()])
    out = allv[~region_mesh.contains(allv)]
    orig = _vertex_set(asset)
    return sum(tuple(v) not in orig for v in out), len(allv)


def test_nothing_outside_the_region_mesh_changes(doll):
    asset, views, region, views_e = doll
    masks = r3.user_masks(region, views, 2)
    meshes, decoded, (m_i, m_e) = staged_edit(asset, views, views_e, masks, region)
    region_mesh = r3.read_region_mesh(DOLL / "mask.glb")
    changed, _ = _outside_changed(meshes, asset, region_mesh)
    assert changed == 0
    assert decoded.count > 0 and "edited_region" in meshes  # the edit did happen, inside
    assert not (m_i.data & ~region.core.data).any() and not (m_e.data & ~region.core.data).any()
    # every input face with a vertex outside the region is in the output, bit for bit
    kept = {tuple(sorted(map(tuple, t))) for m in meshes.values() for t in np.asarray(m.vertices)[m.faces]}
    src = np.concatenate([np.asarray(p.mesh.vertices) for p in asset.parts])[asset.faces]
    outside = ~region_mesh.contains(src.reshape(-1, 3)).reshape(-1, 3).any(axis=1)
    assert all(tuple(sorted(map(tuple, t))) in kept for t in src[outside])


def test_without_the_clip_the_same_edit_leaks(doll):
    """The control: the same edit unclipped changes vertices outside the region (so the test above is
    not vacuous)."""
    asset, views, region, views_e = doll
    meshes, _, _ = staged_edit(asset, views, views_e, r3.user_masks(region, views, 2), region, clip=False)
    changed, _ = _outside_changed(meshes, asset, r3.read_region_mesh(DOLL / "mask.glb"))
    assert changed > 100


def test_faces_outside_a_face_selection_are_kept(doll):
    asset, views, _, views_e = doll
    centroids = asset.vertices[asset.faces].mean(axis=1)
    selected = np.flatnonzero(centroids[:, 1] > 0.3)  # the head's faces
    region = r3.region_from_faces(asset, selected, GridSpec.unit(A))
    masks = r3.user_masks(region, views, 2)
    assert masks[np.isin(views.face_id, selected)].all()  # every selected face's pixel may change
    meshes, decoded, _ = staged_edit(asset, views, views_e, masks, region)
    assert decoded.count > 0
    kept = {tuple(sorted(map(tuple, t))) for m in meshes.values() for t in np.asarray(m.vertices)[m.faces]}
    src = np.concatenate([np.asarray(p.mesh.vertices) for p in asset.parts])[asset.faces]
    others = np.setdiff1d(np.arange(len(asset.faces)), selected)
    assert all(tuple(sorted(map(tuple, t))) in kept for t in src[others])


def test_run_edit_takes_a_region(doll, tmp_path):
    """Through the pipeline itself, once it has the ``region`` argument (see the issue-13 report)."""
    if "region" not in inspect.signature(run_edit).parameters:
        pytest.skip("pipeline.run_edit has no region argument yet (the lead adds the 3 lines of the report)")
    asset, views, region, views_e = doll
    config = EditConfig(resolution=A, size=128, progress=False, cache=False)
    result = run_edit(asset, r3.user_masks(region, views, 2), ProvidedEditor(views_e), config=config,
                      original_views=views, region=region)
    changed, _ = _outside_changed(result.meshes, asset, r3.read_region_mesh(DOLL / "mask.glb"))
    assert changed == 0 and result.decoded_region.count > 0


def test_region_voxels_and_projection(doll):
    asset, views, region, _ = doll
    rm = r3.read_region_mesh(DOLL / "mask.glb")
    unit = asset.frame.to_unit(rm.vertices)
    centres = region.spec.flat_centers(np.flatnonzero(region.mask.data))
    # region voxels are inside the sphere; the core keeps 4 voxels from its surface
    assert trimesh.Trimesh(unit, rm.faces).contains(centres).all()
    assert region.core.count > 0 and not (region.core.data & ~region.mask.data).any()
    core_c = region.spec.flat_centers(np.flatnonzero(region.core.data))
    d = point_mesh_distance(core_c, trimesh.Trimesh(unit, rm.faces))
    assert d.min() > r3.CORE_MARGIN_VOXELS * region.spec.voxel_size
    m0, m3 = r3.user_masks(region, views, 0), r3.user_masks(region, views, 3)
    assert m0.any(axis=(1, 2)).all() and (m3 >= m0).all() and m3.sum() > m0.sum()
    # VoxHammer's own 2D mask of the head agrees with the projection in kind: a compact blob at the top
    assert m0[0].any(axis=1).nonzero()[0].max() < 0.5 * m0.shape[1]


# ------------------------------------------------------------------------------------------ bad input
def _write(mesh: trimesh.Trimesh, path: Path) -> Path:
    mesh.export(path)
    return path


def test_open_region_mesh_is_refused(tmp_path):
    sphere = trimesh.creation.icosphere(2, radius=0.1)
    open_mesh = trimesh.Trimesh(sphere.vertices, sphere.faces[1:], process=False)
    with pytest.raises(r3.RegionError, match=r"^region mesh region.glb is not closed: 3 edges bound a hole") as e:
        r3.read_region_mesh(_write(open_mesh, tmp_path / "region.glb"))
    assert "\n" not in str(e.value)


def test_empty_region_mesh_is_refused(tmp_path):
    p = tmp_path / "empty.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(r3.RegionError, match=r"^region mesh empty.obj is empty"):
        r3.read_region_mesh(p)
    with pytest.raises(r3.RegionError, match="region mesh not found"):
        r3.read_region_mesh(tmp_path / "missing.glb")


def test_region_mesh_outside_the_object_is_refused(doll, tmp_path):
    asset = doll[0]
    far = trimesh.creation.icosphere(2, radius=0.1)
    far.apply_translation([3.0, 0, 0])
    with pytest.raises(r3.RegionError, match=r"^region mesh far.glb lies outside the object"):
        r3.load_region(asset, GridSpec.unit(A), region_mesh=_write(far, tmp_path / "far.glb"))


def test_face_indices_are_checked(doll, tmp_path):
    asset = doll[0]
    n = len(asset.faces)
    (tmp_path / "f.txt").write_text(f"3\n1\n# a comment\n{n}\n")
    with pytest.raises(r3.RegionError, match=rf"^f.txt: face index {n} is out of range: the mesh has {n} faces "
                                             rf"\(indices 0 to {n - 1}\)$"):
        r3.read_faces(tmp_path / "f.txt", asset)
    (tmp_path / "neg.json").write_text("[-1, 2]")
    with pytest.raises(r3.RegionError, match="face index -1 is out of range"):
        r3.read_faces(tmp_path / "neg.json", asset)
    (tmp_path / "x.txt").write_text("1\nhead\n")
    with pytest.raises(r3.RegionError, match=r"'head' is not a face index"):
        r3.read_faces(tmp_path / "x.txt", asset)
    (tmp_path / "none.json").write_text('{"faces": []}')
    with pytest.raises(r3.RegionError, match="selects no faces"):
        r3.read_faces(tmp_path / "none.json", asset)
    (tmp_path / "ok.json").write_text(json.dumps({"faces": [5, 2, 5]}))
    assert r3.read_faces(tmp_path / "ok.json", asset).tolist() == [2, 5]
    (tmp_path / "lines.txt").write_text("7\n3\n")
    assert r3.read_faces(tmp_path / "lines.txt", asset).tolist() == [3, 7]


def test_faces_given_as_centroids(doll, tmp_path):
    """An editor that reorders faces on export (Blender's) names them by centroid in the input's frame."""
    asset = doll[0]
    want = np.array([10, 400, 8000])
    pts = asset.frame.from_unit(asset.vertices[asset.faces[want]].mean(axis=1))
    (tmp_path / "p.json").write_text(json.dumps({"points": pts.tolist()}))
    assert r3.read_faces(tmp_path / "p.json", asset).tolist() == want.tolist()
    (tmp_path / "bad.json").write_text(json.dumps({"points": [[9.0, 9.0, 9.0]]}))
    with pytest.raises(r3.RegionError, match="is not the centroid of any face"):
        r3.read_faces(tmp_path / "bad.json", asset)


def test_region_needs_a_merge_that_keeps_the_original():
    with pytest.raises(r3.RegionError, match="needs --keep-original"):
        r3.check_config(keep_original=True, merge_mode="none")
    r3.check_config(keep_original=True, merge_mode="average")


def test_region_checks_the_run(doll):
    region = doll[2]
    with pytest.raises(r3.RegionError, match=r"built on a 80³ grid but the edit runs at --resolution 96"):
        region.check_run(EditConfig(resolution=96))
    with pytest.raises(r3.RegionError, match="--merge-space fields"):
        region.check_run(EditConfig(resolution=A, merge_space="features"))
    region.check_run(EditConfig(resolution=A))
