"""The textured patch (preditor3d.extract.bake): the UV atlas covers every face once, without overlaps,
within the texture size; the rasteriser finds exactly the texels whose centres a UV triangle holds; the
baked texture gives back the colour function at the surface (sampled as a viewer samples it)."""

from __future__ import annotations

import numpy as np
import trimesh

from preditor3d.asset import bilinear
from preditor3d.extract import bake as B


def surface() -> tuple[np.ndarray, np.ndarray]:
    """A bumpy open sheet (an atlas of several charts)."""
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.4)
    keep = mesh.triangles_center[:, 2] > -0.2
    used = np.unique(mesh.faces[keep])
    return mesh.vertices[used], np.searchsorted(used, mesh.faces[keep])


def colour(points: np.ndarray) -> np.ndarray:
    """A smooth colour field (sRGB in [0,1])."""
    return np.clip(0.5 + 1.2 * points[:, [0, 1, 2]] * [1.0, -1.0, 0.7], 0, 1).astype(np.float32)


def brute_force(uv: np.ndarray, faces: np.ndarray, size: tuple[int, int]) -> set:
    """Every (row, column, face) whose texel centre has barycentrics ≥ -1e-6 in the face (every texel
    tested against every face)."""
    w, h = size
    rows, cols = np.divmod(np.arange(w * h), w)
    centre = np.stack([(cols + 0.5) / w, 1.0 - (rows + 0.5) / h], axis=1)
    out = set()
    for k, (a, b, c) in enumerate(uv[faces]):
        m = np.array([b - a, c - a]).T
        if abs(np.linalg.det(m)) * w * h < 1e-12:
            continue
        lam = np.linalg.solve(m, (centre - a).T).T
        bary = np.concatenate([1 - lam.sum(axis=1, keepdims=True), lam], axis=1)
        hit = np.flatnonzero(bary.min(axis=1) >= -1e-6)
        out |= {(int(rows[i]), int(cols[i]), k) for i in hit}
    return out


def test_rasterize_finds_exactly_the_texel_centres_in_each_triangle():
    rng = np.random.default_rng(3)
    uv = rng.uniform(-0.3, 1.3, (300, 2))  # partly off the texture
    uv[:20] = np.round(uv[:20] * 16) / 16  # corners and edges through texel centres, rows along edges
    faces = rng.integers(0, 300, (200, 3))
    faces[:5, 2] = faces[:5, 1]  # degenerate: no texels
    size = (24, 16)
    rows, cols, face, bary = B.rasterize(uv, faces, size)
    np.testing.assert_allclose(bary.sum(axis=1), 1.0, atol=1e-12)
    centre = np.stack([(cols + 0.5) / 24, 1.0 - (rows + 0.5) / 16], axis=1)
    np.testing.assert_allclose(np.einsum("nk,nkd->nd", bary, uv[faces[face]]), centre, atol=1e-9)
    got = set(zip(rows.tolist(), cols.tolist(), face.tolist()))
    assert len(got) == len(rows)  # each texel once per face
    assert got == brute_force(uv, faces, size)
    assert not (face < 5).any()


def test_atlas_covers_each_face_once_within_the_texture():
    v, f = surface()
    vmap, faces, uv, (w, h) = B.uv_atlas(v, f, texels_per_unit=200.0)
    assert len(faces) == len(f) and max(w, h) <= B.MAX_TEXTURE
    np.testing.assert_allclose(v[vmap][faces], v[f], atol=1e-6)  # the same triangles, in order
    assert uv.min() >= 0 and uv.max() <= 1
    rows, cols, face, _ = B.rasterize(uv, faces, (w, h))
    texel = rows * w + cols
    assert len(np.unique(texel)) == len(texel)  # no texel in two faces: charts do not overlap
    assert len(np.unique(face)) > 0.9 * len(faces)
    # far too many texels per unit for one texture: the atlas shrinks to fit
    _, _, _, size = B.uv_atlas(v, f, texels_per_unit=1e5)
    assert max(size) <= B.MAX_TEXTURE


def test_bake_gives_back_the_colour_at_the_surface():
    v, f = surface()
    vmap, faces, uv, size = B.uv_atlas(v, f, texels_per_unit=300.0)
    texture = B.bake(v[vmap], faces, uv, size, colour)
    assert texture.dtype == np.uint8 and texture.shape == (size[1], size[0], 3)
    # at sample points inside the faces, as a viewer reads them (bilinear, OpenGL v up)
    rng = np.random.default_rng(0)
    bary = rng.dirichlet([2.0, 2.0, 2.0], size=len(faces))
    points = np.einsum("nk,nkd->nd", bary, v[vmap][faces])
    got = bilinear(texture.astype(np.float32) / 255, np.einsum("nk,nkd->nd", bary, uv[faces]).astype(np.float32))
    err = np.abs(got - colour(points)).max(axis=1)
    assert np.median(err) < 2 / 255 and np.quantile(err, 0.95) < 6 / 255
    # and at the corners, where the charts' padding takes the nearest covered texel
    at_corners = bilinear(texture.astype(np.float32) / 255, uv.astype(np.float32))
    assert np.median(np.abs(at_corners - colour(v[vmap])).max(axis=1)) < 4 / 255
