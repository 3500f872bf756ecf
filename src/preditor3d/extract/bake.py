"""A textured patch: its own UV atlas (xatlas) and its colour baked into a texture from the field.

The atlas is made once at a resolution that fits one texture (estimated from the surface's area before
xatlas runs), with xatlas's single chart-growing pass; the bake rasterises scanline spans, so both cost
about what the texels and faces do (benchmarks/bench_patch.py)."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

MAX_TEXTURE = 2048
#: xatlas's chart-growing iterations past the first pass (its default is 1): 0 is about a third faster on
#: 5–15k-face patches for about 10 % more charts, the packing as tight (benchmarks/bench_patch.py)
CHART_ITERATIONS = 0
#: texels by which each scanline span is widened before the barycentric test (which alone decides)
SPAN_SLACK = 1e-2


def uv_atlas(vertices: np.ndarray, faces: np.ndarray, texels_per_unit: float
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int]]:
    """xatlas charts and packing: (vertex map into the input's vertices, faces, UVs (OpenGL, v up), size
    (width, height) of the texture the packing was made for)."""
    import xatlas

    tpu = float(texels_per_unit)
    # the side the atlas would need (charts fill about half of it, with their padding), so that a
    # resolution too fine for one texture is lowered before xatlas packs (and allocates) anything
    tri = np.asarray(vertices, np.float64)[np.asarray(faces, np.int64)]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    side = np.sqrt(2.0 * area) * tpu
    if side > MAX_TEXTURE:
        tpu *= 0.9 * MAX_TEXTURE / side
    charts = xatlas.ChartOptions()
    charts.max_iterations = CHART_ITERATIONS
    for _ in range(8):
        atlas = xatlas.Atlas()
        atlas.add_mesh(np.asarray(vertices, np.float32), np.asarray(faces, np.uint32))
        pack = xatlas.PackOptions()
        pack.texels_per_unit = tpu
        pack.padding = 2
        pack.bilinear = True
        atlas.generate(chart_options=charts, pack_options=pack)
        if max(atlas.width, atlas.height) <= MAX_TEXTURE and atlas.atlas_count == 1:
            break
        tpu *= 0.5 * MAX_TEXTURE / max(atlas.width, atlas.height, 1)
    vmap, idx, uv = atlas[0] if hasattr(atlas, "__getitem__") else atlas.get_mesh(0)
    return (np.asarray(vmap, np.int64), np.asarray(idx, np.int64), np.asarray(uv, np.float64),
            (int(atlas.width), int(atlas.height)))


def rasterize(uv: np.ndarray, faces: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Texels whose centres lie in a UV triangle: (row, column, face) and barycentric coordinates (N,3).

    Scanline by scanline: each row of texel centres a triangle spans gets the span of columns between
    its edges (a little wider, then the barycentric test decides), so the work is the texels covered,
    not the triangles' bounding boxes (many times more for the small and thin triangles of an atlas)."""
    w, h = size
    px = np.stack([uv[:, 0] * w - 0.5, (1.0 - uv[:, 1]) * h - 0.5], axis=1)  # texel-centre coordinates
    tri = px[faces]  # (F,3,2)
    eps = SPAN_SLACK
    y0 = np.clip(np.ceil(tri[:, :, 1].min(axis=1) - eps), 0, h - 1).astype(np.int64)
    y1 = np.clip(np.floor(tri[:, :, 1].max(axis=1) + eps), 0, h - 1).astype(np.int64)
    inside_y = tri[:, :, 1].max(axis=1) >= -eps
    ny = np.where(inside_y & (tri[:, :, 1].min(axis=1) <= h - 1 + eps), np.maximum(y1 - y0 + 1, 0), 0)
    face = np.repeat(np.arange(len(faces)), ny)
    y = y0[face] + np.arange(ny.sum()) - np.repeat(np.cumsum(ny) - ny, ny)
    # the span of x where the row crosses the triangle: between its crossings of the three edges
    xs_lo = np.full(len(face), np.inf)
    xs_hi = np.full(len(face), -np.inf)
    t_row = tri[face]
    for k in range(3):
        p, q = t_row[:, k], t_row[:, (k + 1) % 3]
        dy = q[:, 1] - p[:, 1]
        flat = np.abs(dy) < 1e-12
        t = np.where(flat, 0.0, (y - p[:, 1]) / np.where(flat, 1.0, dy))
        slack = eps / np.maximum(np.abs(dy), 1e-12)
        hit = ~flat & (t >= -slack) & (t <= 1 + slack)
        x = p[:, 0] + np.clip(t, 0, 1) * (q[:, 0] - p[:, 0])
        on = flat & (np.abs(y - p[:, 1]) <= eps)  # an edge along the row: both its ends
        for xx, ok in ((x, hit), (p[:, 0], on), (q[:, 0], on)):
            xs_lo = np.where(ok, np.minimum(xs_lo, xx), xs_lo)
            xs_hi = np.where(ok, np.maximum(xs_hi, xx), xs_hi)
    ok = np.isfinite(xs_lo)
    x0 = np.clip(np.ceil(np.where(ok, xs_lo, 0) - eps), 0, w - 1).astype(np.int64)
    x1 = np.clip(np.floor(np.where(ok, xs_hi, -1) + eps), -1, w - 1).astype(np.int64)
    x1 = np.where(ok & (xs_hi >= -eps) & (xs_lo <= w - 1 + eps), x1, x0 - 1)
    nx = np.maximum(x1 - x0 + 1, 0)
    run = np.repeat(np.arange(len(face)), nx)
    x = x0[run] + np.arange(nx.sum()) - np.repeat(np.cumsum(nx) - nx, nx)
    face, y = face[run], y[run]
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
