"""Extraction and assembly: unchanged fields give back the input's own triangles; a local change replaces
only the faces there, seamlessly; the patch is light and textured; written GLBs pass the Khronos
validator and re-open with trimesh."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import trimesh
from conftest import CHARACTER, coloured, point_mesh_distance
from scipy import ndimage

from preditor3d.asset import (
    Part,
    asset_from_parts,
    linear_to_srgb,
    load_asset,
    srgb_to_linear,
    write_scene,
)
from preditor3d.extract import (
    ExtractConfig,
    assemble,
    changed_region,
    decode_unit_mesh,
    faces_in,
)
from preditor3d.extract.cut import added_open_edges, open_edges
from preditor3d.fields import from_mesh
from preditor3d.types import Field, GridSpec, Mask3D

#: The patch an artist gets with --seamless --simplify --patch-colors texture (the defaults are the fast path).
FULL = ExtractConfig(patch_colors="texture", seamless=True, simplify=True)


def fine_box(extents=(2.0, 1.2, 1.6), offset=(3.0, -1.0, 0.5)) -> trimesh.Trimesh:
    """A box in its own (non-unit) frame, subdivided so that a local change touches few faces."""
    box = trimesh.creation.box(extents=extents)
    for _ in range(4):
        box = box.subdivide()
    box.apply_translation(offset)
    return coloured(box, (180, 90, 40))


@pytest.fixture(scope="module")
def box_case():
    asset = asset_from_parts([Part("box", fine_box())])
    assert asset.frame.scale == pytest.approx(0.5) and np.abs(asset.frame.center).max() > 1  # a real frame
    spec = GridSpec.unit(48)
    return asset, spec, from_mesh(asset, spec)


def notch(field: Field, corner_index: np.ndarray, size: int) -> Field:
    """The field with a cube of ``size`` voxels emptied at ``corner_index`` (the result of some edit)."""
    sdf = field.sdf.copy()
    lo = np.maximum(corner_index - size // 2, 0)
    sdf[tuple(slice(a, a + size) for a in lo)] = field.trunc
    return Field(field.spec, sdf, field.color, field.trunc)


def triangles(mesh: trimesh.Trimesh) -> set:
    return {tuple(np.round(t, 9).ravel()) for t in mesh.vertices[mesh.faces]}


def test_unchanged_field_gives_back_the_original_parts():
    asset = load_asset(CHARACTER)
    spec = GridSpec.unit(48)
    field = from_mesh(asset, spec)
    copy = Field(spec, field.sdf.copy(), field.color.copy(), field.trunc)
    for merged in (field, copy):
        meshes, region = assemble(asset, merged, field, config=FULL)
        assert region.count == 0
        assert list(meshes) == list(asset.part_names)  # no decoded patch
        for part in asset.parts:
            assert meshes[part.name] is part.mesh  # the input's own triangles, visuals and all


def test_a_corner_change_replaces_only_the_faces_there(box_case):
    asset, spec, field = box_case
    occ = np.argwhere(field.sdf < 0)
    corner = occ[np.argmax(occ.sum(axis=1))]  # the solid's (+,+,+) corner
    merged = notch(field, corner, 6)
    meshes, region = assemble(asset, merged, field, config=FULL)
    assert set(meshes) == {"box", "edited_region"}
    kept, patch = meshes["box"], meshes["edited_region"]
    original = asset.parts[0].mesh
    stats = meshes.stats
    cut = meshes.cuts[0]
    # faces away from the cut are the original triangles, untouched; the ones the cut crosses are split
    assert stats["kept_identical"] == cut.whole.sum() and stats["kept_identical"] + stats["split"] + \
        stats["dropped"] == len(original.faces)
    assert 0 < stats["split"] + stats["dropped"] < 0.1 * len(original.faces)
    assert triangles(kept) & triangles(original) == triangles(original.submesh([np.flatnonzero(cut.whole)],
                                                                               append=True))
    # region: around the notch only
    idx = np.argwhere(region.data)
    assert (np.abs(idx - corner).max(axis=1) <= 6 + 2 + 1).all()
    # the patch lies in the region (grown by the smoothing of the cut), in the input's frame
    unit_patch = asset.frame.to_unit(patch.vertices)
    grown = Mask3D(spec, ndimage.binary_dilation(region.data, iterations=1))
    assert faces_in(grown, unit_patch[patch.faces].mean(axis=1)).all()
    # and on the notched box: within a voxel of the new surface (input frame: voxel / scale)
    h_in = spec.voxel_size / asset.frame.scale
    lo, hi = original.bounds
    cut_lo = asset.frame.from_unit(spec.centers(np.maximum(corner - 3, 0)[None]) - 0.5 * spec.voxel_size)[0]
    q = np.maximum(np.maximum(lo - patch.vertices, patch.vertices - hi), 0)
    outside_box = np.linalg.norm(q, axis=1)
    assert outside_box.max() < h_in  # never outside the original box
    assert (patch.vertices >= cut_lo - 2 * h_in).any(axis=1).all()
    # seamless: the box was closed, and so is the output (kept triangles and patch share the cut line)
    assert added_open_edges([original], [kept, patch], tol=1e-9) == 0
    assert not open_edges([kept, patch], tol=1e-9)


def test_decode_everything_without_keep_original(box_case):
    asset, spec, field = box_case
    meshes, region = assemble(asset, field, field, keep_original=False)
    assert list(meshes) == ["decoded"] and region.data.all()
    decoded = meshes["decoded"]
    # in the input's frame, within a voxel of the input surface
    d = point_mesh_distance(decoded.vertices[::7], asset.parts[0].mesh)
    assert d.max() < spec.voxel_size / asset.frame.scale


def test_decoded_colours_survive_a_glb_round_trip(box_case, tmp_path):
    """A recoloured corner: the patch stores its sRGB colours as glTF's linear COLOR_0; reading the GLB
    back gives the new sRGB colour (faces on the block's boundary blend old and new)."""
    asset, spec, field = box_case
    occ = np.argwhere(field.sdf < 0)
    corner = occ[np.argmax(occ.sum(axis=1))]
    new = np.array([0.1, 0.7, 0.3], dtype=np.float32)
    color = field.color.copy()
    block = tuple(slice(c - 5, c + 3) for c in corner)
    color[block] = new
    meshes, region = assemble(asset, Field(spec, field.sdf, color, field.trunc), field,
                              config=ExtractConfig(patch_colors="vertex", patch_faces=10 ** 9))  # not simplified
    assert region.count > 0 and "edited_region" in meshes
    out = tmp_path / "out.glb"
    write_scene(meshes, out)
    back = load_asset(out)
    sel = np.flatnonzero(back.face_part == back.part_names.index("edited_region"))
    srgb = back.sample_color(sel, np.full((len(sel), 3), 1 / 3, np.float32))
    old = linear_to_srgb(np.array([180, 90, 40]) / 255.0)
    # every colour lies between the old and the new one (8-bit linear storage costs a few sRGB steps in
    # the darks); most are the new one, as stored: sRGB → linear → 8 bits → sRGB
    t = (srgb - old) @ (new - old) / np.dot(new - old, new - old)
    residual = srgb - (old + t[:, None] * (new - old))
    assert np.abs(residual).max() < 0.03 and t.min() > -0.03 and t.max() < 1.03
    # faces deep inside the recoloured block have the new colour, as stored (sRGB 8 bits → linear 8 bits →
    # sRGB: a few steps in the darks); faces clear of it keep the old one
    stored = linear_to_srgb(np.round(srgb_to_linear(np.round(new * 255) / 255) * 255) / 255)
    centroid = back.vertices[back.faces[sel]].mean(axis=1)
    idx = spec.to_index(centroid)
    lo, hi = np.array([b.start for b in block]), np.array([b.stop for b in block])
    deep = np.all((idx >= lo + 1) & (idx < hi - 1), axis=1)
    clear = np.any((idx < lo - 1) | (idx >= hi + 1), axis=1)
    assert deep.sum() > 5 and clear.sum() > 5
    np.testing.assert_allclose(srgb[deep], np.broadcast_to(stored, (deep.sum(), 3)), atol=2.5 / 255)
    np.testing.assert_allclose(srgb[clear], np.broadcast_to(old, (clear.sum(), 3)), atol=2.5 / 255)


def test_decode_unit_mesh_for_non_gltf_outputs(box_case):
    asset, spec, field = box_case
    from preditor3d.extract import marching_cubes

    unit = marching_cubes(field)
    glb = decode_unit_mesh(unit, asset, gltf=True)
    ply = decode_unit_mesh(unit, asset, gltf=False)
    np.testing.assert_allclose(glb.vertices, asset.frame.from_unit(unit.vertices))
    np.testing.assert_array_equal(ply.visual.vertex_colors, unit.visual.vertex_colors)  # sRGB as is
    assert (glb.visual.vertex_colors[:, :3] <= ply.visual.vertex_colors[:, :3]).all()  # linear ≤ sRGB


def test_changed_region_sees_colour_only_changes(box_case):
    asset, spec, field = box_case
    color = field.color.copy()
    band = np.argwhere(field.band)
    surf = band[len(band) // 2]
    color[tuple(surf)] = 1 - color[tuple(surf)]
    region = changed_region(Field(spec, field.sdf, color, field.trunc), field, margin_voxels=1)
    assert region.data[tuple(surf)] and region.count == 7  # the voxel and its 6 neighbours
    assert changed_region(field, field).count == 0
    # tiny distance differences below the tolerance are no change
    nudged = Field(spec, field.sdf + np.float32(1e-8), field.color, field.trunc)
    assert changed_region(nudged, field).count == 0


def test_character_output_validates_as_gltf(tmp_path, gltf_validator):
    asset = load_asset(CHARACTER)
    spec = GridSpec.unit(48)
    field = from_mesh(asset, spec)
    antenna = asset.part_names.index("antenna")
    pts = asset.vertices[asset.faces[asset.face_part == antenna]].reshape(-1, 3)
    idx = spec.to_index(pts.mean(axis=0, keepdims=True))[0]
    merged = notch(field, idx, 8)  # remove most of the antenna
    meshes, region = assemble(asset, merged, field, config=FULL)
    assert "edited_region" in meshes or "antenna" not in meshes or len(meshes["antenna"].faces) < 120
    untouched = [p for p in asset.parts if p.name in meshes and meshes[p.name] is p.mesh]
    assert len(untouched) >= 3
    out = tmp_path / "character-edited.glb"
    write_scene(meshes, out)
    report = gltf_validator(out)
    assert report["issues"]["numErrors"] == 0, report["issues"]["messages"]
    assert report["info"]["version"] == "2.0"
    scene = trimesh.load(out, force="scene", process=False)
    assert set(scene.geometry) == set(meshes)
    for name, mesh in meshes.items():
        assert len(scene.geometry[name].faces) == len(mesh.faces)
    # kept parts keep their texture and UVs
    for part in untouched:
        got = scene.geometry[part.name]
        assert isinstance(got.visual, trimesh.visual.TextureVisuals)
        np.testing.assert_allclose(got.visual.uv, part.mesh.visual.uv, atol=1e-6)
        np.testing.assert_allclose(got.vertices, part.mesh.vertices, atol=1e-6)


def test_face_centroids_match_the_triangle_mean():
    from preditor3d.extract import face_centroids

    m = trimesh.creation.icosphere(subdivisions=2)
    np.testing.assert_array_equal(face_centroids(m.vertices, m.faces, chunk=17), m.vertices[m.faces].mean(axis=1))


def _sphere_case(resolution: int = 48):
    sphere = coloured(trimesh.creation.icosphere(subdivisions=4, radius=0.8), (40, 160, 90))
    asset = asset_from_parts([Part("ball", sphere)])
    spec = GridSpec.unit(resolution)
    field = from_mesh(asset, spec)
    top = spec.to_index(np.array([[0.0, 0.5, 0.0]]))[0]
    sdf = field.sdf.copy()
    sdf[top[0] - 4:top[0] + 5, top[1] - 3:, top[2] - 4:top[2] + 5] = field.trunc  # flatten the top
    color = field.color.copy()
    color[top[0] - 6:top[0] + 7, top[1] - 6:, top[2] - 6:top[2] + 7] = (0.9, 0.1, 0.1)
    return asset, spec, field, Field(spec, sdf, color, field.trunc)


@pytest.fixture(scope="module")
def sphere_case():
    return _sphere_case()


def test_seamless_cut_keeps_a_closed_surface_closed(sphere_case):
    asset, spec, field, merged = sphere_case
    meshes, _ = assemble(asset, merged, field, config=FULL)
    ball = asset.parts[0].mesh
    assert not open_edges([ball], tol=1e-9)
    assert not open_edges(list(meshes.values()), tol=1e-9)  # no crack along the cut
    st = meshes.stats
    assert st["split"] > 0 and st["stretches_zipped"] >= 1
    assert st["kept_identical"] + st["split"] + st["dropped"] == len(ball.faces)
    # the kept vertices are the input's own, bit for bit; the new ones lie on the input's triangles
    kept = meshes["ball"]
    orig = {v.tobytes() for v in np.asarray(ball.vertices)}
    is_orig = np.array([v.tobytes() in orig for v in np.asarray(kept.vertices)])
    assert is_orig.sum() >= len(np.unique(ball.faces[meshes.cuts[0].whole]))
    d = point_mesh_distance(kept.vertices[~is_orig], ball)
    assert d.max() < 1e-9
    # without the stitching the old crack is back
    loose, _ = assemble(asset, merged, field, config=replace(FULL, seamless=False))
    assert added_open_edges([ball], list(loose.values()), tol=1e-9) > 0


def test_patch_is_light_and_within_half_a_voxel(sphere_case):
    from preditor3d.extract import marching_cubes
    from preditor3d.fields.grid import dilate_local

    asset, spec, field, merged = sphere_case
    meshes, region = assemble(asset, merged, field, config=FULL)
    st = meshes.stats
    patch = meshes.patch
    assert st["simplified_faces"] < 0.5 * st["decoded_faces"]
    assert st["simplification_error_voxels"] <= 0.5
    # independently: the patch's own vertices lie within half a voxel (and a little for sampling) of the
    # full-resolution decoded surface
    dense = marching_cubes(merged, dilate_local(region.data, 4))
    own = asset.frame.to_unit(patch.vertices[~patch.seam])
    assert point_mesh_distance(own, dense).max() <= 0.55 * spec.voxel_size
    # the user's own count wins
    few, _ = assemble(asset, merged, field, config=replace(FULL, patch_faces=40))
    assert few.stats["simplified_faces"] <= 2 * 40 < st["simplified_faces"]  # as close as the pieces allow


def test_textured_patch_bakes_the_field_colour(sphere_case):
    from preditor3d.asset import bilinear

    asset, spec, field, merged = sphere_case
    meshes, _ = assemble(asset, merged, field, config=FULL)
    mesh = meshes["edited_region"]
    assert isinstance(mesh.visual, trimesh.visual.TextureVisuals)
    mat = mesh.visual.material
    assert isinstance(mat, trimesh.visual.material.PBRMaterial) and list(mat.baseColorFactor) == [255] * 4
    patch = meshes.patch
    tex = patch.texture.astype(np.float32) / 255.0
    got = bilinear(tex, patch.uv.astype(np.float32))
    from preditor3d.fields.grid import trilinear

    want = np.clip(trilinear(merged.color, spec, asset.frame.to_unit(patch.vertices)), 0, 1)
    err = np.abs(got - want).max(axis=1)
    assert np.median(err) < 3 / 255 and np.quantile(err, 0.95) < 0.08
    # the red top is red in the texture
    top = spec.to_index(np.array([[0.0, 0.5, 0.0]]))[0]
    idx = spec.to_index(asset.frame.to_unit(patch.vertices))
    deep = (np.abs(idx[:, [0, 2]] - top[[0, 2]]).max(axis=1) <= 4) & (idx[:, 1] >= top[1] - 4)
    assert deep.sum() > 10
    np.testing.assert_allclose(got[deep], np.broadcast_to([0.9, 0.1, 0.1], (deep.sum(), 3)), atol=2 / 255)


def test_vertex_colour_patch_and_config_checks(sphere_case):
    asset, spec, field, merged = sphere_case
    meshes, _ = assemble(asset, merged, field, config=replace(FULL, patch_colors="vertex"))
    mesh = meshes["edited_region"]
    assert isinstance(mesh.visual, trimesh.visual.ColorVisuals) and mesh.visual.kind == "vertex"
    assert meshes.patch.texture is None and meshes.patch.colors.shape == (len(mesh.vertices), 3)
    for bad, msg in (({"patch_faces": 2}, "patch_faces"), ({"patch_colors": "uv"}, "patch_colors"),
                     ({"max_error_voxels": 0}, "max_error_voxels")):
        with pytest.raises(ValueError, match=msg):
            ExtractConfig(**bad)


def test_artist_patch_is_decimated_after_the_zip_with_the_seam_fixed(sphere_case):
    """The artist path decimates the zipped patch once: its cut line and strip coarsen too, while the
    copies of the kept cut line (its open border) stay bit-identical to the kept vertices they copy."""
    from preditor3d.extract.output import PATCH_NAME
    from preditor3d.extract.simplify import sampled_distance

    asset, spec, field, merged = sphere_case
    meshes, _ = assemble(asset, merged, field, config=FULL)
    patch, st = meshes.patch, meshes.stats
    kept_all = meshes.cuts[0].values(np.asarray(asset.parts[0].mesh.vertices, np.float64))
    seam = np.flatnonzero(patch.seam)
    assert len(seam) and (patch.seam_part[seam] == 0).all() and (patch.seam_part[~patch.seam] == -1).all()
    np.testing.assert_array_equal(patch.vertices[seam], kept_all[patch.seam_local[seam]])  # bit for bit
    # the patch's open border is made of the copies only (its own cut line is inside, zipped)
    border = {p for e in open_edges([meshes[PATCH_NAME]], tol=1e-12) for p in e}
    copies = {tuple(x) for x in np.round(patch.vertices[seam] / 1e-12).astype(np.int64)}
    assert border and border <= copies
    # light: well under the zipped patch as decoded, and within half a voxel of it
    raw, _ = assemble(asset, merged, field, config=replace(FULL, simplify=False))
    assert st["patch_faces"] < 0.5 * raw.stats["patch_faces"]
    assert st["simplified_faces"] == st["patch_faces"] and 0 < st["simplification_error_voxels"] <= 0.5
    to_unit = asset.frame.to_unit
    d = sampled_distance((to_unit(patch.vertices), patch.faces), (to_unit(raw.patch.vertices), raw.patch.faces),
                         spec.voxel_size / 4)
    assert d <= 0.5 * spec.voxel_size


def test_simplify_zipped_keeps_the_copies_bit_exact_and_maps_them_back():
    from preditor3d.extract.output import _simplify_zipped

    # a finely triangulated spherical cap; its rim plays the copies of the kept cut line
    ball = trimesh.creation.icosphere(4, 0.4)
    v = np.asarray(ball.vertices)
    keep = v[:, 1] > 0.25
    faces = np.asarray(ball.faces)[keep[ball.faces].all(axis=1)]
    used = np.unique(faces)
    v, faces = v[used], np.searchsorted(used, faces)
    rim = _border_vertices(v, faces)
    own_ids = np.setdiff1d(np.arange(len(v)), rim)
    # the kept mesh's vertex table: the rim's vertices at scattered indices
    kept_unit = np.random.default_rng(0).normal(size=(500, 3))
    copy_ids = np.random.default_rng(1).choice(500, len(rim), replace=False)
    kept_unit[copy_ids] = v[rim]
    new_index = np.empty(len(v), np.int64)
    new_index[own_ids] = np.arange(len(own_ids))
    new_index[rim] = len(own_ids) + np.arange(len(rim))
    h = 0.02
    own, f, ids, err, done = _simplify_zipped(v[own_ids], new_index[faces], kept_unit, copy_ids, 0.5 * h, 0.0)
    assert done and len(f) < 0.5 * len(faces) and 0 < err <= 0.5 * h
    assert sorted(ids) == sorted(copy_ids)  # every copy back once
    out = np.concatenate([own, kept_unit[ids]])
    # the rim is the same set of points, bit for bit, and still the open border
    assert {p.tobytes() for p in out[len(own):]} == {p.tobytes() for p in v[rim]}
    assert set(_border_vertices(out, f)) == set(range(len(own), len(out)))


def _border_vertices(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Vertices on edges used by one face only."""
    edges = trimesh.Trimesh(vertices, faces, process=False).edges_sorted
    return np.unique(edges[trimesh.grouping.group_rows(edges, require_count=1)])


def test_an_added_part_pasted_as_signs_only_is_decoded_closed(sphere_case):
    """An add pasted into the original's field as signs only (+trunc next to -trunc, no band: what the
    merge writes where the edited field's band misses the original's): the decoded surface must still be
    closed deep inside the region. Marching cubes masked by the band grown 6-connected skipped the cubes
    whose sign change lies on their far corner, and the patch had holes there."""
    asset, spec, field, _ = sphere_case
    h = spec.voxel_size
    centres = spec.lo + (np.indices(spec.shape).reshape(3, -1).T + 0.5) * h
    blob = np.linalg.norm(centres - np.array([0.03, 0.4, 0.02]), axis=1).reshape(spec.shape) < 0.13
    sdf = field.sdf.copy()
    sdf[blob] = -field.trunc  # a ball on top, signs only
    sdf[ndimage.binary_dilation(blob, iterations=2) & ~blob & (sdf > 0)] = field.trunc
    merged = Field(spec, sdf, field.color, field.trunc)
    meshes, region = assemble(asset, merged, field, config=ExtractConfig(seamless=True))
    assert meshes.stats["patch_faces"] > 0 and region.data[blob & (field.sdf > 0)].all()
    assert not open_edges(list(meshes.values()), tol=1e-9)


def test_simplify_zipped_sets_aside_the_faces_round_a_copy_inside_the_patch():
    """A copy of a kept vertex that the fill left inside the patch (not on its open border) would be
    decimated away: the faces round it are set aside and put back, so the patch is still decimated and
    every copy comes back bit-exact."""
    from preditor3d.extract.output import _simplify_zipped

    ball = trimesh.creation.icosphere(4, 0.4)
    v = np.asarray(ball.vertices)
    faces = np.asarray(ball.faces)[(v[ball.faces][:, :, 1] > 0.25).all(axis=1)]
    used = np.unique(faces)
    v, faces = v[used], np.searchsorted(used, faces)
    rim = _border_vertices(v, faces)
    inner = int(np.argmax(v[:, 1]))  # the cap's top: inside the patch
    copies = np.concatenate([rim, [inner]])
    own_ids = np.setdiff1d(np.arange(len(v)), copies)
    new_index = np.empty(len(v), np.int64)
    new_index[own_ids] = np.arange(len(own_ids))
    new_index[copies] = len(own_ids) + np.arange(len(copies))
    kept_unit, copy_ids = v[copies], np.arange(len(copies))
    h = 0.02
    own, f, ids, err, done = _simplify_zipped(v[own_ids], new_index[faces], kept_unit, copy_ids, 0.5 * h, 0.0)
    assert done and len(f) < 0.5 * len(faces) and 0 < err <= 0.5 * h
    assert sorted(ids) == sorted(copy_ids)
    out = np.concatenate([own, kept_unit[ids]])
    assert {p.tobytes() for p in out[len(own):]} == {p.tobytes() for p in v[copies]}
    top = len(own) + int(np.flatnonzero(ids == len(rim))[0])  # the inner copy, now inside again
    assert set(_border_vertices(out, f)) == set(range(len(own), len(out))) - {top}
    assert len(open_edges([trimesh.Trimesh(out, f, process=False)], 1e-12)) == len(rim)  # no hole round it
