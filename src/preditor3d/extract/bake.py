"""A textured patch: its own UV atlas (xatlas) and its colour baked into a texture from the field."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

MAX_TEXTURE = 2048


def uv_atlas(vertices: np.ndarray, faces: np.ndarray, texels_per_unit: float
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int]]:
    """xatlas charts and packing: (vertex map into the input's vertices, faces, UVs (OpenGL, v up), size
    (width, height) of the texture the packing was made for)."""
    import xatlas

    tpu = float(texels_per_unit)
    for _ in range(8):
        atlas = xatlas.Atlas()
        atlas.add_mesh(np.asarray(vertices, np.float32), np.asarray(faces, np.uint32))
        pack = xatlas.PackOptions()
        pack.texels_per_unit = tpu
        pack.padding = 2
        pack.bilinear = True
        atlas.generate(pack_options=pack)
        if max(atlas.width, atlas.height) <= MAX_TEXTURE and atlas.atlas_count == 1:
            break
        tpu *= 0.5 * MAX_TEXTURE / max(atlas.width, atlas.height, 1)
    vmap, idx, uv = atlas[0] if hasattr(atlas, "__getitem__") else atlas.get_mesh(0)
    return (np.asarray(vmap, np.int64), np.asarray(idx, np.int64), np.asarray(uv, np.float64),
            (int(atlas.width), int(atlas.height)))


def rasterize(uv: np.ndarray, faces: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Texels whose centres lie in a UV triangle: (row, column, face) and barycentric coordinates (N,3)."""
    w, h = size
    px = np.stack([uv[:, 0] * w - 0.5, (1.0 - uv[:, 1]) * h - 0.5], axis=1)  # texel-centre coordinates
    tri = px[faces]  # (F,3,2)
    lo = np.floor(tri.min(axis=1)).astype(np.int64)
    hi = np.ceil(tri.max(axis=1)).astype(np.int64)
    lo = np.clip(lo, 0, [w - 1, h - 1])
    hi = np.clip(hi, 0, [w - 1, h - 1])
    nx, ny = hi[:, 0] - lo[:, 0] + 1, hi[:, 1] - lo[:, 1] + 1
    counts = nx * ny
    face = np.repeat(np.arange(len(faces)), counts)
    k = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    x = lo[face, 0] + k % nx[face]
    y = lo[face, 1] + k // nx[face]
    a, b, c = tri[face, 0], tri[face, 1], tri[face, 2]
    p = np.stack([x, y], axis=1).astype(np.float64)
    v0, v1, v2 = b - a, c - a, p - a
    den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
    ok = np.abs(den) > 1e-12
    den = np.where(ok, den, 1.0)
    l1 = (v2[:, 0] * v1[:, 1] - v1[:, 0] * v2[:, 1]) / den
    l2 = (v0[:, 0] * v2[:, 1] - v2[:, 0] * v0[:, 1]) / den
    bary = np.stack([1 - l1 - l2, l1, l2], axis=1)
    inside = ok & (bary.min(axis=1) >= -1e-6)
    return y[inside], x[inside], face[inside], bary[inside]


def bake(positions: np.ndarray, faces: np.ndarray, uv: np.ndarray, size: tuple[int, int], color_at) -> np.ndarray:
    """An (h,w,3) uint8 sRGB texture: ``color_at(points) -> (N,3) sRGB`` at each covered texel's surface
    point; uncovered texels take the nearest covered one (so filtering never bleeds a background in)."""
    w, h = size
    rows, cols, face, bary = rasterize(uv, faces, size)
    image = np.zeros((h, w, 3), dtype=np.float32)
    covered = np.zeros((h, w), dtype=bool)
    if len(face):
        pts = np.einsum("nk,nkd->nd", bary, positions[faces[face]])
        image[rows, cols] = color_at(pts)
        covered[rows, cols] = True
    # corners' colours where a sliver covers no texel centre
    corner_uv = uv[faces].reshape(-1, 2)
    cx = np.clip((corner_uv[:, 0] * w).astype(np.int64), 0, w - 1)
    cy = np.clip(((1 - corner_uv[:, 1]) * h).astype(np.int64), 0, h - 1)
    free = ~covered[cy, cx]
    if free.any():
        image[cy[free], cx[free]] = color_at(positions[faces.reshape(-1)][free])
        covered[cy[free], cx[free]] = True
    if covered.any() and not covered.all():
        _, (iy, ix) = ndimage.distance_transform_edt(~covered, return_indices=True)
        image = image[iy, ix]
    return np.round(np.clip(image, 0, 1) * 255).astype(np.uint8)
