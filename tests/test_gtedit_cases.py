"""Ground-truth case folders on real meshes (preditor3d.gtedit.cases): the four kinds on three meshes."""

import json

import numpy as np
import pytest
import trimesh
from PIL import Image
from scipy import ndimage

from preditor3d.asset import flatten_parts
from preditor3d.gtedit import LAYOUT, load_case, make_case, make_cases, region_mask
from preditor3d.gtedit.masks import CLEARANCE_PX
from preditor3d.types import GridSpec

SIZE = 96
SPECS = {  # ≥ 3 real meshes, all four kinds
    "replace": ("character", None),
    "remove": ("alien", "armLeft"),
    "recolour": ("robot", "Head"),
    "add": ("cow", None),
}


@pytest.fixture(scope="module")
def cases(tmp_path_factory):
    root = tmp_path_factory.mktemp("gtcases")
    out = {}
    for kind, (mesh, part) in SPECS.items():
        make_case(mesh, kind, root / kind, part=part, seed=7, size=SIZE)
        out[kind] = load_case(root / kind)
    return out


def _png(path):
    return np.asarray(Image.open(path))


def _nodes(path):
    """Node name → (vertices, faces, visual) of a mesh file, transforms applied."""
    return {p.name: p.mesh for p in flatten_parts(trimesh.load(str(path), force="scene", process=False))}


def test_layout_and_case_json(cases):
    for kind, case in cases.items():
        for rel in LAYOUT.values():
            assert (case.dir / rel).exists(), rel
        data = json.loads((case.dir / "case.json").read_text())
        assert data["kind"] == kind and data["size"] == SIZE and data["seed"] == 7
        assert data["source_prompt"] and data["target_prompt"] != data["source_prompt"]
        lo, hi = np.asarray(data["region"]["bbox_unit"])
        assert np.all(lo < hi)
        assert data["disturbance"]["alpha_changed"] is False
        assert len(data["masks"]["views"]) == 4 and len(data["disturbance"]["views"]) == 4
    rec = cases["recolour"].info
    colour = rec.data["edit"]["colour"]
    assert rec.part == "Head" and rec.target_prompt.startswith("a robot with a")
    assert rec.target_prompt.endswith(f"{colour} head")
    assert cases["remove"].info.target_prompt == "a cartoon alien without its left arm"
    assert cases["add"].info.part is None and cases["add"].info.old_parts == ()


def test_meshes_reopen_and_differ_exactly_in_the_region(cases):
    for kind, case in cases.items():
        orig, edit = _nodes(case.original_path), _nodes(case.edited_path)
        region = _nodes(case.region_path)
        assert orig and edit and region
        old, new = set(case.info.old_parts), set(case.info.new_parts)
        assert old <= set(orig) and new <= set(edit)
        untouched = set(orig) - old
        assert untouched <= set(edit)
        for name in untouched:  # untouched parts are bit-identical
            np.testing.assert_array_equal(orig[name].vertices, edit[name].vertices)
            np.testing.assert_array_equal(orig[name].faces, edit[name].faces)
        if kind in ("replace", "remove"):
            assert not old & set(edit)
        assert set(edit) == untouched | new if kind != "recolour" else set(edit) == set(orig)
        assert set(region) == {f"old:{n}" for n in old} | ({f"new:{n}" for n in new} if kind != "recolour" else set())


def test_recolour_keeps_geometry_changes_colour(cases):
    case = cases["recolour"]
    orig, edit = _nodes(case.original_path), _nodes(case.edited_path)
    for name in orig:
        np.testing.assert_array_equal(orig[name].vertices, edit[name].vertices)
        np.testing.assert_array_equal(orig[name].faces, edit[name].faces)
    o, e = case.original_views(), case.edited_views(clean=True)
    np.testing.assert_array_equal(o.alpha, e.alpha)
    reg = case.regions()
    assert np.array_equal(reg.original, reg.edited)
    assert np.median(np.abs(o.rgb - e.rgb).max(-1)[reg.original]) > 0.3  # a very different colour


def test_views_line_up_outside_the_true_region(cases):
    for kind, case in cases.items():
        reg = case.regions()
        union = reg.original | reg.edited
        for k, name in enumerate(case.rig.view_names):
            o = _png(case.path("views_original") / f"{name}.png")
            e = _png(case.path("views_edited_clean") / f"{name}.png")
            assert np.array_equal(o[~union[k]], e[~union[k]]), (kind, name)
        o, e = case.original_views(), case.edited_views(clean=True)
        # The true region is what changed: its pixels show the region's parts on their side.
        assert (reg.original <= o.silhouette).all() and (reg.edited <= e.silhouette).all()
        assert union.any()
        if kind != "remove":  # new surfaces are flat colours far from what they cover
            assert (np.abs(o.rgb - e.rgb).max(-1)[union] > 0.15).mean() > 0.8, kind
        for side in ("views_original", "views_edited", "views_edited_clean"):  # all in the original's frame
            meta = json.loads((case.path(side) / "cameras.json").read_text())
            np.testing.assert_allclose(meta["frame"]["center"], case.frame.center)
            assert meta["frame"]["scale"] == pytest.approx(case.frame.scale)
    assert not cases["remove"].regions().edited.any()
    assert not cases["add"].regions().original.any()


def test_user_masks_are_rough_supersets(cases):
    for case in cases.values():
        reg = case.regions()
        union = reg.original | reg.edited
        m = case.user_masks()
        assert (m | ~union).all()
        for k in range(4):
            assert m[k].any() == union[k].any()  # empty only where the region is invisible
            if union[k].any():
                assert m[k].sum() > union[k].sum() + 50
                grown = ndimage.distance_transform_edt(~union[k]) <= 6.0
                assert (m[k] | ~grown).all()


def test_disturbance_only_inside_masks_outside_region(cases):
    for case in cases.values():
        reg = case.regions()
        union = reg.original | reg.edited
        m = case.user_masks()
        clean, dist = case.edited_views(clean=True), case.edited_views()
        np.testing.assert_array_equal(clean.alpha, dist.alpha)
        changed = np.abs(clean.rgb - dist.rgb).max(-1) > 0
        near = np.stack([ndimage.distance_transform_edt(~u) <= CLEARANCE_PX if u.any() else np.zeros_like(u)
                         for u in union])
        allowed = m & ~near & clean.silhouette
        assert not (changed & ~allowed).any()
        assert changed.sum() > 0.5 * allowed.sum() > 0
        # Mild: the smooth part stays ≤ 0.08 (+ 8-bit rounding); only small speckles go beyond.
        big = np.abs(clean.rgb - dist.rgb).max(-1) > 0.08 + 1.5 / 255
        assert big.sum() <= 5 * 4 * np.pi * 2.5 ** 2


def test_region_mask_covers_the_region(cases):
    spec = GridSpec.unit(48)
    for kind, case in cases.items():
        mask = region_mask(case.dir, spec, margin_voxels=1)
        nodes = _nodes(case.region_path)
        pts = np.concatenate([trimesh.sample.sample_surface(m, 2000, seed=0)[0] for m in nodes.values()])
        idx = spec.to_index(case.frame.to_unit(pts))
        assert ((idx >= 0) & (idx < spec.resolution)).all()
        assert mask.data[idx[:, 0], idx[:, 1], idx[:, 2]].all(), kind
        assert mask.count < 0.25 * spec.resolution ** 3
    # The added object is closed: its centre voxel is inside the mask, not just its shell.
    add = cases["add"]
    centre = np.asarray(add.info.data["edit"]["centre_unit"])
    i, j, k = spec.to_index(centre[None])[0]
    tight = region_mask(add, spec, margin_voxels=0)  # a loaded Case works too
    assert tight.data[i, j, k]
    assert tight.count < region_mask(add.dir, spec, margin_voxels=1).count


def test_deterministic_for_a_seed(cases, tmp_path):
    case = cases["replace"]
    again = make_case("character", "replace", tmp_path / "again", seed=7, size=SIZE)
    for rel in ("case.json", "edited.glb", "region.glb", "masks/view_0.png", "views/edited/view_1.png"):
        assert (case.dir / rel).read_bytes() == (again.dir / rel).read_bytes(), rel
    other = make_case("character", "replace", tmp_path / "other", seed=8, size=SIZE)
    assert (case.dir / "masks/view_0.png").read_bytes() != (other.dir / "masks/view_0.png").read_bytes()


def test_input_errors(tmp_path):
    with pytest.raises(ValueError, match="kind must be one of replace, remove, recolour, add, got 'paint'"):
        make_case("alien", "paint", tmp_path / "x")
    with pytest.raises(ValueError, match="part is not used by an 'add' edit"):
        make_case("alien", "add", tmp_path / "x", part="head")
    with pytest.raises(ValueError, match="size must be an integer of at least 32"):
        make_case("alien", "remove", tmp_path / "x", size=8)
    with pytest.raises(ValueError, match="part 'tail' is not in the mesh"):
        make_case("alien", "remove", tmp_path / "x", part="tail", size=32)
    with pytest.raises(ValueError, match="needs a mesh with named parts"):
        make_case("duck", "remove", tmp_path / "x", size=32)
    with pytest.raises(ValueError, match="mesh file not found"):
        make_case(tmp_path / "missing.glb", "add", tmp_path / "x")
    with pytest.raises(ValueError, match="not a ground-truth case folder"):
        load_case(tmp_path)


def test_make_cases_standard_set_subset(tmp_path):
    infos = make_cases(tmp_path, meshes=("alien", "duck"), kinds=("remove", "add"), size=48)
    assert [i.dir.name for i in infos] == ["alien-remove", "alien-add", "duck-add"]
    assert all(load_case(i.dir).info.kind == i.kind for i in infos)
    with pytest.raises(ValueError, match="kinds must be a non-empty subset"):
        make_cases(tmp_path, kinds=("paint",))


def test_only_some_cases_are_made_with_the_seeds_of_the_whole_set(tmp_path):
    from preditor3d.gtedit import case_plan

    plan = case_plan(("alien", "duck"), kinds=("remove", "add"))
    assert [(name, kind, seed) for _, name, kind, seed in plan] == [
        ("alien-remove", "remove", 1), ("alien-add", "add", 3), ("duck-add", "add", 103)]
    whole = make_cases(tmp_path / "whole", meshes=("alien", "duck"), kinds=("remove", "add"), size=48)
    some = make_cases(tmp_path / "some", meshes=("alien", "duck"), kinds=("remove", "add"), size=48,
                      only={"duck-add"})
    assert [i.dir.name for i in some] == ["duck-add"] and not (tmp_path / "some" / "alien-add").exists()
    same = next(i for i in whole if i.dir.name == "duck-add")
    assert (some[0].dir / "case.json").read_text() == (same.dir / "case.json").read_text()
