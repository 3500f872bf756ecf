"""The seamless cut: both sides of a cut tile the input surface exactly, the cut never makes a T-junction
(a closed surface cut in two stays closed when the halves are put back together), large triangles that
the cut pierces are split, the zipper closes the gap between two nearly parallel cut lines, and where the
decoded surface joins separate input parts the junctions and hidden stretches are closed too."""

from __future__ import annotations

import functools
from collections import Counter

import numpy as np
import trimesh

from preditor3d.asset import Part, asset_from_parts
from preditor3d.extract import ExtractConfig, assemble, output
from preditor3d.extract.cut import (
    added_open_edges,
    chains,
    cut_function,
    cut_mesh,
    open_edges,
    zip_lines,
    zip_plan,
)
from preditor3d.fields import from_mesh
from preditor3d.types import Field, GridSpec, Mask3D


def ball_region(spec: GridSpec, centre, radius: float) -> Mask3D:
    idx = np.indices(spec.shape).reshape(3, -1).T
    pts = spec.centers(idx)
    return Mask3D(spec, (np.linalg.norm(pts - np.asarray(centre), axis=1) < radius).reshape(spec.shape))


def pieces(vertices, faces, cut) -> trimesh.Trimesh:
    v = cut.positions(vertices)
    return trimesh.Trimesh(v, np.concatenate([faces[cut.whole], cut.faces]), process=False)


def test_two_sides_of_a_cut_tile_the_surface_without_t_junctions():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.4)
    spec = GridSpec.unit(40)
    g = cut_function(ball_region(spec, (0.0, 0.4, 0.0), 0.15))
    h = spec.voxel_size
    out = cut_mesh(sphere.vertices, sphere.faces, g, h)
    inn = cut_mesh(sphere.vertices, sphere.faces, g, h, keep_inside=True)
    a, b = pieces(sphere.vertices, sphere.faces, out), pieces(sphere.vertices, sphere.faces, inn)
    np.testing.assert_allclose(a.area + b.area, sphere.area, rtol=1e-9)
    assert 0 < b.area < 0.2 * sphere.area
    # each side's boundary is exactly its cut line, and the two halves close up again
    assert len(open_edges([a], 1e-12)) == len(out.segments)
    assert not open_edges([a, b], 1e-12)
    # faces away from the cut are untouched, and the counts add up
    assert out.split > 0 and out.whole.sum() + out.split + out.dropped == len(sphere.faces)
    # new vertices lie on the cut (g = 1/2) and on the input triangles
    seg_pts = a.vertices[np.unique(out.segments)]
    np.testing.assert_allclose(g(seg_pts), 0.5, atol=0.08)
    assert np.abs(np.linalg.norm(a.vertices, axis=1) - 0.4).max() < 0.4 * (1 - np.cos(np.pi / 20)) + 1e-9


def test_a_small_cut_in_a_large_triangle_splits_it():
    quad = trimesh.Trimesh([[-0.4, -0.4, 0], [0.4, -0.4, 0], [0.4, 0.4, 0], [-0.4, 0.4, 0]], [[0, 1, 2], [0, 2, 3]],
                           process=False)
    spec = GridSpec.unit(40)
    g = cut_function(ball_region(spec, (0.1, 0.15, 0.0), 0.06))
    out = cut_mesh(quad.vertices, quad.faces, g, spec.voxel_size)
    kept = pieces(quad.vertices, quad.faces, out)
    assert out.split >= 1 and out.whole.sum() + out.split == 2  # the hole lies in the triangles, not on a corner
    hole = quad.area - kept.area
    assert 0.25 * np.pi * 0.06 ** 2 < hole < 2 * np.pi * 0.1 ** 2  # the smoothed ball, not a voxel
    lines = chains(out.segments, kept.vertices, 1e-12)
    assert len(lines) == 1 and lines[0][1]  # one closed cut line around the hole
    assert len(open_edges([kept], 1e-12)) == 4 + len(out.segments)  # the quad's own rim and the hole


def test_zipping_two_rings_closes_the_gap():
    t = np.linspace(0, 2 * np.pi, 41)[:-1]
    s = np.linspace(0, 2 * np.pi, 29)[:-1] + 0.05
    a = np.stack([np.cos(t), np.sin(t), np.zeros_like(t)], 1)
    q = np.stack([1.02 * np.cos(s), 1.02 * np.sin(s), np.zeros_like(s)], 1)
    tris = zip_lines(a, q, closed=True)
    assert len(tris) == len(a) + len(q)
    pos = np.concatenate([a, q])
    faces = np.array([[i if side == 0 else len(a) + i for side, i in tri] for tri in tris])
    strip = trimesh.Trimesh(pos, faces, process=False)
    assert strip.is_winding_consistent
    # the strip's two rims are the two rings, each edge once, running against the rings' direction
    rim = open_edges([strip], 1e-12)
    assert len(rim) == len(a) + len(q)
    plan = zip_plan([(np.arange(len(a)), True)], pos, [(len(a) + np.arange(len(q))[::-1], True)], pos, 0.1)
    assert len(plan) == 1 and plan[0][2]


def test_a_patch_line_along_two_parts_is_zipped_in_stretches():
    """Two touching parts (two rings) whose decoded union has one outline: it is zipped to each ring
    along the stretch it follows; the rings' inner halves (where the parts meet) are left alone."""
    kept, patch, pos = two_rings_and_their_union()
    plan = zip_plan(kept, pos, patch, pos, 0.1, fill=False)
    assert len(plan) == 2 and not any(closed for _, _, closed in plan)
    zipped = [set(line.tolist()) for line, _, _ in plan]
    assert zipped[0].isdisjoint(zipped[1])
    assert {min(z) // 60 for z in zipped} == {0, 1}  # one stretch on each ring
    for line, q, _ in plan:  # each stretch lies on its ring
        assert np.linalg.norm(pos[line][:, None] - pos[q][None], axis=2).min(axis=1).max() < 0.12


def two_rings_and_their_union():
    """Two overlapping unit rings (kept cut loops of two interpenetrating parts) and the outline of their
    union just outside them, counter-clockwise (the left ring's left arc, the right's right arc): the
    patch's cut loop, which runs against the kept ones."""
    t = np.linspace(0, 2 * np.pi, 61)[:-1]
    a = np.stack([-0.9 + np.cos(t), np.sin(t), 0 * t], 1)
    b = np.stack([0.9 + np.cos(t), np.sin(t), 0 * t], 1)
    left = np.stack([-0.9 + 1.01 * np.cos(t), 1.01 * np.sin(t), 0 * t], 1)[(t > np.pi / 3) & (t < 5 * np.pi / 3)]
    right = np.stack([0.9 + 1.01 * np.cos(t), 1.01 * np.sin(t), 0 * t], 1)
    right = np.concatenate([right[t >= 5 * np.pi / 3], right[t <= np.pi / 3]])
    outline = np.concatenate([right, left])
    pos = np.concatenate([a, b, outline])
    kept = [(np.arange(60), True), (60 + np.arange(60), True)]
    patch = [(120 + np.arange(len(outline))[::-1], True)]
    return kept, patch, pos


def seam_edges(kept, patch, pos, plan) -> Counter:
    """Undirected edge uses of the cut lines (each used once by its own triangles) and of the plan's strips."""
    uses = Counter()
    for line, closed in kept + patch:
        n = len(line)
        for i in range(n if closed else n - 1):
            uses[frozenset((int(line[i]), int(line[(i + 1) % n])))] += 1
    for a, q, how in plan:
        for tri in zip_lines(pos[a], pos[q], how):
            v = [int(a[i]) if side == 0 else int(q[i]) for side, i in tri]
            for k in range(3):
                if v[k] != v[k - 1]:
                    uses[frozenset((v[k], v[k - 1]))] += 1
    return uses


def test_the_fill_closes_the_junctions_and_hidden_stretches():
    """Zipped stretch by stretch, the two rings leave open the junction gaps and their inner halves (hidden
    in the other part); the fill closes all of it, wound consistently, and names both loops in the plan
    (so the caller does not cap them as well)."""
    kept, patch, pos = two_rings_and_their_union()
    loose = seam_edges(kept, patch, pos, zip_plan(kept, pos, patch, pos, 0.1, fill=False))
    assert sum(1 for n in loose.values() if n == 1) > 40  # the inner halves of both rings, and the gaps
    plan = zip_plan(kept, pos, patch, pos, 0.1)
    uses = seam_edges(kept, patch, pos, plan)
    assert all(n == 2 for n in uses.values())
    named = {id(a) for a, _, _ in plan}
    assert all(id(line) in named for line, _ in kept)
    # every edge is used once each way: the fill is wound like the strips
    faces = []
    for a, q, how in plan:
        faces += [[int(a[i]) if side == 0 else int(q[i]) for side, i in tri] for tri in zip_lines(pos[a], pos[q], how)]
    faces = np.array([f for f in faces if len(set(f)) == 3])
    directed = Counter((int(f[k]), int(f[(k + 1) % 3])) for f in faces for k in range(3))
    for line, _ in kept + patch:  # the lines' own triangles use them forwards
        for i in range(len(line)):
            directed[(int(line[i]), int(line[(i + 1) % len(line)]))] += 1
    assert all(n == 1 and directed[(v, u)] == 1 for (u, v), n in directed.items())


def interpenetrating_spheres():
    """Two closed spheres (separate parts) that cross each other, as a character's head and body do, and
    an edit that adds a bump on the ring where they meet: the cut crosses both parts and their junction."""
    parts = []
    for name, x, rgb in (("left", -0.28, (200, 60, 60)), ("right", 0.28, (60, 60, 200))):
        m = trimesh.creation.icosphere(subdivisions=3, radius=0.4)
        m.apply_translation([x, 0.0, 0.0])
        m.visual = trimesh.visual.ColorVisuals(m, vertex_colors=np.tile([*rgb, 255], (len(m.vertices), 1)))
        parts.append(Part(name, m))
    asset = asset_from_parts(parts)
    spec = GridSpec.unit(48)
    field = from_mesh(asset, spec)
    junction = asset.frame.to_unit(np.array([[0.0, np.sqrt(0.4 ** 2 - 0.28 ** 2), 0.0]]))[0]
    centres = spec.centers(np.indices(spec.shape).reshape(3, -1).T)
    bump = (np.linalg.norm(centres - junction, axis=1) - 0.08).reshape(spec.shape)
    sdf = np.clip(np.minimum(field.sdf, bump), -field.trunc, field.trunc).astype(field.sdf.dtype)
    return asset, field, Field(spec, sdf, field.color, field.trunc)


def test_a_cut_across_two_interpenetrating_parts_stays_closed(monkeypatch):
    asset, field, merged = interpenetrating_spheres()
    inputs = [p.mesh for p in asset.parts]
    assert not open_edges(inputs, 1e-9)
    meshes, _ = assemble(asset, merged, field, config=ExtractConfig(seamless=True))
    assert added_open_edges(inputs, list(meshes.values()), 1e-9) == 0
    st = meshes.stats
    assert set(meshes.cuts) == {0, 1} and st["split"] > 0 and st["cut_loops_zipped"] == 2
    assert st["kept_identical"] + st["split"] + st["dropped"] == len(asset.faces)
    # the faces the cut does not reach are the input's own, bit for bit
    for k, part in enumerate(asset.parts):
        src, out = part.mesh, meshes[part.name]
        whole = {t.tobytes() for t in np.asarray(src.vertices)[np.asarray(src.faces)[meshes.cuts[k].whole]]}
        got = {t.tobytes() for t in np.asarray(out.vertices)[np.asarray(out.faces)]}
        assert len(whole) == meshes.cuts[k].whole.sum() and whole <= got
    # zipped stretch by stretch only, the junctions and the hidden stretches are open
    monkeypatch.setattr(output, "zip_plan", functools.partial(zip_plan, fill=False))
    loose, _ = assemble(asset, merged, field, config=ExtractConfig(seamless=True))
    assert added_open_edges(inputs, list(loose.values()), 1e-9) > 20


def test_where_the_input_is_open_at_the_cut_only_the_two_rungs_stay_open():
    """A sheet's cut line runs from its rim to its rim: zipped to the patch's line, the two end rungs are
    the only new open edges (the fill does not bridge the sheet's rim)."""
    x = np.linspace(-1, 1, 41)
    kept_line = np.stack([x, 0 * x, 0 * x], 1)
    patch_line = np.stack([np.linspace(-1, 1, 29), 0 * np.linspace(-1, 1, 29) + 0.03, 0 * np.linspace(-1, 1, 29)], 1)
    pos = np.concatenate([kept_line, patch_line])
    kept = [(np.arange(41), False)]
    patch = [(41 + np.arange(29)[::-1], False)]
    plan = zip_plan(kept, pos, patch, pos, 0.1)
    uses = seam_edges(kept, patch, pos, plan)
    open_ = [tuple(sorted(e)) for e, n in uses.items() if n == 1]
    assert sorted(open_) == [(0, 41), (40, 69)]


def test_edges_used_three_times_are_walked_into_the_loop():
    """Where the input folds over itself a cut edge can be used three times: the open edges then do not
    all run one way, and the walk follows them backwards to close the loop rather than stop."""
    from preditor3d.extract.cut import _cycles

    # a square 0→1→2→3→0 whose edge 1→2 comes the other way (an odd count of uses, net 2→1)
    d = np.array([[0, 1], [2, 1], [2, 3], [3, 0]])
    cycles, paths = _cycles(d)
    assert not paths and len(cycles) == 1 and sorted(cycles[0].tolist()) == [0, 1, 2, 3]
    # a path between two ends of the input's boundary stays a path
    cycles, paths = _cycles(np.array([[5, 6], [6, 7], [7, 8]]))
    assert not cycles and [p.tolist() for p in paths] == [[5, 6, 7, 8]]


def test_cut_function_bounds_hold_over_each_box_and_big_boxes_are_left_open():
    spec = GridSpec.unit(40)
    g = cut_function(ball_region(spec, (0.1, 0.0, -0.05), 0.2))
    h = spec.voxel_size
    rng = np.random.default_rng(3)
    lo = rng.uniform(-0.5, 0.4, (400, 3))
    size = rng.uniform(0, 5 * h, (400, 3))
    g_lo, g_hi = g.range_over(lo, lo + size)
    t = rng.uniform(0, 1, (400, 64, 3))
    vals = g((lo[:, None] + t * size[:, None]).reshape(-1, 3)).reshape(400, 64)
    assert (vals.min(axis=1) >= g_lo - 1e-12).all() and (vals.max(axis=1) <= g_hi + 1e-12).all()
    small = np.isfinite(g_lo)
    assert 0.1 < small.mean() < 1 and not np.isfinite(g_hi[~small]).any()
    # the bound is tight enough to decide: boxes far from the cut have a range on one side of 1/2
    assert ((g_hi < 0.5) | (g_lo > 0.5))[small].mean() > 0.5


def test_faces_the_bound_decides_are_decided_as_sampling_would():
    """The pre-filter (faces whose g range misses 1/2) changes nothing but the time: on a fine surface,
    cut with every face sampled (the range made useless) and with the range, the cuts are identical."""
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.4)
    spec = GridSpec.unit(48)
    g = cut_function(ball_region(spec, (0.0, 0.35, 0.1), 0.18))
    h = spec.voxel_size
    blind = type(g)(g.values, g.origin, g.spec)
    object.__setattr__(blind, "range_over", lambda lo, hi: (np.full(len(lo), -np.inf), np.full(len(lo), np.inf)))
    for inside in (False, True):
        a = cut_mesh(sphere.vertices, sphere.faces, g, h, keep_inside=inside)
        b = cut_mesh(sphere.vertices, sphere.faces, blind, h, keep_inside=inside)
        for k in ("whole", "faces", "face_origin", "vids", "weights", "segments"):
            np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
        assert (a.split, a.dropped) == (b.split, b.dropped)


def test_a_coarser_cut_still_tiles_without_t_junctions_and_stays_fine_where_asked():
    """``max_edge`` = 2 voxels: fewer, longer cut-line edges (the zip strip takes about one triangle
    each), the two sides still tile the surface and close up bit for bit, and the faces the cut does not
    reach are the input's own; near ``fine_near`` points the cut line is as fine as with one voxel."""
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.4)
    spec = GridSpec.unit(40)
    h = spec.voxel_size
    g = cut_function(ball_region(spec, (0.0, 0.4, 0.0), 0.15))
    fine = cut_mesh(sphere.vertices, sphere.faces, g, h)
    out = cut_mesh(sphere.vertices, sphere.faces, g, h, max_edge=2 * h)
    inn = cut_mesh(sphere.vertices, sphere.faces, g, h, keep_inside=True, max_edge=2 * h)
    a, b = pieces(sphere.vertices, sphere.faces, out), pieces(sphere.vertices, sphere.faces, inn)
    np.testing.assert_allclose(a.area + b.area, sphere.area, rtol=1e-9)
    assert len(open_edges([a], 1e-12)) == len(out.segments)
    assert not open_edges([a, b], 1e-12)  # no T-junction, the split points agree bit for bit
    np.testing.assert_array_equal(out.whole, fine.whole)  # the same faces kept untouched
    assert out.split == fine.split and len(out.segments) < 0.75 * len(fine.segments)
    seg = a.vertices[out.segments]
    assert np.linalg.norm(seg[:, 0] - seg[:, 1], axis=1).max() < 2 * h * np.sqrt(2)
    np.testing.assert_allclose(g(a.vertices[np.unique(out.segments)]), 0.5, atol=0.1)
    # one voxel near the given points (one side of the cut line), two elsewhere; both sides still agree
    fine_pieces = pieces(sphere.vertices, sphere.faces, fine)
    pts = fine_pieces.vertices[np.unique(fine.segments)]
    near = pts[pts[:, 0] > 0.05]
    kw = {"max_edge": 2 * h, "fine_near": near, "fine_radius": h}
    mixed = cut_mesh(sphere.vertices, sphere.faces, g, h, **kw)
    m = pieces(sphere.vertices, sphere.faces, mixed)
    m_in = pieces(sphere.vertices, sphere.faces, cut_mesh(sphere.vertices, sphere.faces, g, h, keep_inside=True, **kw))
    assert not open_edges([m, m_in], 1e-12)

    def count(piece, cut):  # cut-line edges on the fine side (x > 0.1), and elsewhere
        right = piece.vertices[cut.segments].mean(axis=1)[:, 0] > 0.1
        return int(right.sum()), int((~right).sum())

    assert count(m, mixed)[0] == count(fine_pieces, fine)[0]
    assert count(m, mixed)[1] < count(fine_pieces, fine)[1], (count(a, out), count(m, mixed), count(fine_pieces, fine))
    assert len(out.segments) < len(mixed.segments) < len(fine.segments)
