"""The light patch (preditor3d.extract.simplify): an error-bounded decimation keeps its open border
bit-exact; simplifying a marching-cubes surface with a thin fin and a speck makes it much lighter within
the error bound (checked independently, exact distances), keeps it closed, keeps the speck as decoded, and
refines only where the bound broke."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from conftest import point_mesh_distance
from skimage import measure

from preditor3d.extract import simplify as S

H = 1.0 / 48  # voxel size of the test grid


def decoded_surface() -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes (voxel ``H``) of a sphere with a thin fin (0.6 voxel thick) and a speck apart."""
    x = (np.arange(48) + 0.5) * H - 0.5
    p = np.stack(np.meshgrid(x, x, x, indexing="ij"), axis=-1)
    ball = np.linalg.norm(p - [-0.05, 0, 0], axis=-1) - 0.28
    # one row of voxel centres inside the fin, those either side outside: 0.6 voxel thick once decoded
    fin = np.maximum(np.abs(p[..., 2] - x[24]) - 0.3 * H,
                     np.maximum(np.abs(p[..., 1]) - 0.1, np.abs(p[..., 0] - 0.2) - 0.12))
    speck = np.linalg.norm(p - x[39], axis=-1) - 0.8 * H
    sdf = np.minimum(np.minimum(ball, fin), speck)
    v, f, _, _ = measure.marching_cubes(sdf, 0.0, spacing=(H, H, H), allow_degenerate=False)
    return v + x[0], f.astype(np.int64)


@pytest.fixture(scope="module")
def surface():
    return decoded_surface()


def edge_counts(faces: np.ndarray) -> np.ndarray:
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0, return_counts=True)[1]


def test_bounded_decimate_keeps_the_border_bit_exact_and_a_plane_flat():
    grid = trimesh.creation.box().subdivide().subdivide().subdivide()  # flat faces, finely split
    top = grid.faces[grid.triangles_center[:, 2] > 0.49]  # the top: an open square sheet
    used = np.unique(top)
    v, f = grid.vertices[used] * 0.37, np.searchsorted(used, top)
    border = np.unique(trimesh.Trimesh(v, f, process=False).edges[
        trimesh.grouping.group_rows(np.sort(trimesh.Trimesh(v, f, process=False).edges, axis=1), require_count=1)])
    out_v, out_f = S.bounded_decimate(v, f, tolerance=1e-3)
    assert len(out_f) < 0.5 * len(f)
    # every border vertex is still there, bit for bit (the power-of-two scaling is exact)
    have = {r.tobytes() for r in out_v}
    assert all(v[i].tobytes() in have for i in border)
    np.testing.assert_array_equal(out_v[:, 2], v[0, 2])  # a plane stays the plane
    # a tolerance of zero leaves the mesh alone
    same_v, same_f = S.bounded_decimate(v, f, tolerance=0.0)
    assert same_f is f and same_v is v


def test_simplify_is_light_closed_and_within_the_bound(surface):
    v, f = surface
    max_error = 0.5 * H
    out_v, out_f, err = S.simplify(v, f, None, max_error, density=1.0)
    assert 0 < err <= max_error
    assert len(out_f) < 0.3 * len(f)
    # independently: exact distances of dense samples both ways, and of every output vertex
    decoded, light = trimesh.Trimesh(v, f, process=False), trimesh.Trimesh(out_v, out_f, process=False)
    there = trimesh.sample.sample_surface(light, 20000, seed=5)[0]
    back = trimesh.sample.sample_surface(decoded, 20000, seed=6)[0]
    assert point_mesh_distance(out_v, decoded).max() <= max_error
    assert point_mesh_distance(there, decoded).max() <= 1.1 * max_error
    assert point_mesh_distance(back, light).max() <= 1.1 * max_error
    # closed in, closed out: the levels' decimations meet exactly along their kept borders
    assert (edge_counts(f) == 2).all() and (edge_counts(out_f) == 2).all()
    # the speck (a piece of a few faces) is kept as decoded, bit for bit
    label = S.components(v, f)
    speck = np.flatnonzero(np.bincount(label) <= S.SMALL_PIECE)
    assert len(speck) == 1
    have = {t.tobytes() for t in np.sort(out_v[out_f].reshape(len(out_f), -1).view("V24"), axis=1)}
    mine = np.sort(v[f[label == speck[0]]].reshape(-1, 3).copy().view("V24").reshape(-1, 3), axis=1)
    assert all(t.tobytes() in have for t in mine)


def test_refinement_is_local(surface, monkeypatch):
    v, f = surface
    max_error = 0.5 * H
    levels = []
    real = S._by_level

    def spy(vertices, faces, level, *rest):
        levels.append(level.copy())
        return real(vertices, faces, level, *rest)

    # a first tolerance far too loose (and no thin-part head start): the check must catch it, and fix it
    # where it broke, not everywhere
    monkeypatch.setattr(S, "LEVELS", (12.0, 1.0, 0.5))
    monkeypatch.setattr(S, "THIN_LEVEL", 0)
    monkeypatch.setattr(S, "_by_level", spy)
    out_v, out_f, err = S.simplify(v, f, None, max_error, density=1.0)
    assert err <= max_error and len(levels) >= 2
    last = levels[-1]
    assert (levels[0][levels[0] < len(S.LEVELS)] == 0).all()
    assert 0 < (last > 0).sum() and (last == 0).mean() > 0.5  # most faces still at the first level
    assert len(out_f) < 0.5 * len(f)
    decoded = trimesh.Trimesh(v, f, process=False)
    assert point_mesh_distance(out_v, decoded).max() <= max_error


def test_thin_parts_and_the_cut_band_start_finer(surface):
    v, f = surface
    thin = S._thin(v, f, H)
    tri = v[f].mean(axis=1)
    in_fin = (np.abs(tri[:, 0] - 0.2) < 0.11) & (np.abs(tri[:, 1]) < 0.09) & (tri[:, 0] > 0.25)
    assert thin[in_fin].mean() > 0.9  # the fin's two sides face each other 0.6 voxel apart
    ball = np.linalg.norm(tri - [-0.05, 0, 0], axis=1) < 0.3
    assert thin[ball & (np.abs(tri[:, 2]) > 0.05)].mean() < 0.01  # the ball is no sheet
    band = S._band(v, f, lambda p: p[:, 0] < 0.0, 0)
    corners = v[f][:, :, 0] < 0.0
    np.testing.assert_array_equal(band, corners.any(axis=1) & ~corners.all(axis=1))
    assert S._band(v, f, lambda p: p[:, 0] < 0.0, 1).sum() > band.sum()


def test_a_given_count_wins_whatever_the_error(surface):
    v, f = surface
    _out_v, out_f, err = S.simplify(v, f, 200, 0.5 * H)
    assert len(out_f) <= 2 * 200 and err > 0
