"""The seamless cut: both sides of a cut tile the input surface exactly, the cut never makes a T-junction
(a closed surface cut in two stays closed when the halves are put back together), large triangles that
the cut pierces are split, and the zipper closes the gap between two nearly parallel cut lines."""

from __future__ import annotations

import numpy as np
import trimesh

from preditor3d.extract.cut import (
    chains,
    cut_function,
    cut_mesh,
    open_edges,
    zip_lines,
    zip_plan,
)
from preditor3d.types import GridSpec, Mask3D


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
    t = np.linspace(0, 2 * np.pi, 61)[:-1]
    ring = lambda cx: np.stack([cx + np.cos(t), np.sin(t), 0 * t], 1)  # noqa: E731
    a, b = ring(-0.9), ring(0.9)
    # the union's outline, counter-clockwise, slightly outside: the left ring's left arc, the right's right arc
    left = np.stack([-0.9 + 1.01 * np.cos(t), 1.01 * np.sin(t), 0 * t], 1)[(t > np.pi / 3) & (t < 5 * np.pi / 3)]
    right = np.stack([0.9 + 1.01 * np.cos(t), 1.01 * np.sin(t), 0 * t], 1)
    right = np.concatenate([right[t >= 5 * np.pi / 3], right[t <= np.pi / 3]])
    outline = np.concatenate([right, left])
    pos = np.concatenate([a, b, outline])
    kept = [(np.arange(60), True), (60 + np.arange(60), True)]
    patch = [(120 + np.arange(len(outline))[::-1], True)]  # a patch's boundary runs against the kept one's
    plan = zip_plan(kept, pos, patch, pos, 0.1)
    assert len(plan) == 2 and not any(closed for _, _, closed in plan)
    zipped = [set(line.tolist()) for line, _, _ in plan]
    assert zipped[0].isdisjoint(zipped[1])
    assert {min(z) // 60 for z in zipped} == {0, 1}  # one stretch on each ring
    for line, q, _ in plan:  # each stretch lies on its ring
        assert np.linalg.norm(pos[line][:, None] - pos[q][None], axis=2).min(axis=1).max() < 0.12
