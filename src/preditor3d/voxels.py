"""Voxels seen through a rig: projection of voxel centres into views, visibility against depth maps, and
coarse-to-fine candidate search so that only voxels that can matter are ever projected at full resolution.

Shared by the reconstruction and lifting stages (neither imports the other).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy import ndimage

from ._parallel import for_chunks
from .cameras import Rig
from .types import Field, GridSpec, PatchedField


@dataclass(frozen=True)
class Projection:
    """Voxel centres (P of them) projected into N views: pixel row/col (N,P), whether the pixel is in the
    image (N,P) and the depth along each camera's axis (N,P). A projection made for one image size
    (:func:`project_voxels`) holds that size's pixel index instead of row/col (None)."""

    row: np.ndarray | None
    col: np.ndarray | None
    inside: np.ndarray
    depth: np.ndarray

    @cached_property
    def _pixels(self) -> dict:
        return {}

    def pixel(self, height: int, width: int) -> np.ndarray:
        """(N,P) flat index into (N,height,width) images of each projection (clamped to the image; computed
        once per image size)."""
        hit = self._pixels.get((height, width))
        if hit is None:
            if self.row is None or self.col is None:
                raise ValueError(f"this projection was made for {next(iter(self._pixels), '?')} images, "
                                 f"not {(height, width)}")
            n = self.row.shape[0]
            dtype = np.int32 if n * height * width < 2 ** 31 else np.int64
            r = np.clip(self.row, 0, height - 1).astype(dtype, copy=False)
            r *= width
            r += np.clip(self.col, 0, width - 1)
            r += (np.arange(n, dtype=dtype) * (height * width))[:, None]
            hit = self._pixels[(height, width)] = r
        return hit

    def subset(self, keep: np.ndarray) -> Projection:
        """The projections of the points selected by ``keep`` (bool or indices over P); the pixel
        indices already computed come along."""
        out = Projection(None if self.row is None else self.row[:, keep], None if self.col is None else self.col[:, keep],
                         self.inside[:, keep], self.depth[:, keep])
        for size, pixel in self._pixels.items():
            out._pixels[size] = pixel[:, keep]
        return out

    @staticmethod
    def concat(parts: "list[Projection]") -> "Projection":
        """The projections of several point sets, one after the other (pixel indices computed for all of
        them come along)."""
        def cat(name: str) -> np.ndarray | None:
            arrays = [getattr(p, name) for p in parts]
            return None if any(a is None for a in arrays) else np.concatenate(arrays, axis=1)

        out = Projection(cat("row"), cat("col"), cat("inside"), cat("depth"))
        for size in set.intersection(*(set(p._pixels) for p in parts)):
            out._pixels[size] = np.concatenate([p._pixels[size] for p in parts], axis=1)
        return out

    def lookup(self, images: np.ndarray, fill=0) -> np.ndarray:
        """Per-view values of (N,H,W[,C]) images at the projections; ``fill`` where outside the image."""
        n, h, w = images.shape[:3]
        flat = images.reshape((n * h * w,) + images.shape[3:])
        pixel = self.pixel(h, w)
        vals = np.empty(pixel.shape + images.shape[3:], dtype=images.dtype)

        def gather(sl: slice) -> None:
            vals[:, sl] = flat[pixel[:, sl]]

        for_chunks(pixel.shape[1], gather, step=1 << 17)
        if vals.dtype == bool and vals.ndim == 2 and isinstance(fill, (bool, np.bool_)):
            return vals & self.inside if not fill else vals | ~self.inside
        out = np.where(self.inside if vals.ndim == 2 else self.inside[..., None], vals, fill)
        return out.astype(images.dtype, copy=False)


def _folded(cam) -> np.ndarray:
    """(3,4) rows giving depth, u·depth and v·depth of a point (x, y, z, 1) for ``cam`` (the camera's
    projection with its focal length and image centre folded in)."""
    w2c, f = cam.w2c, float(cam.focal)
    return np.stack([-w2c[2], f * w2c[0] - cam.width / 2.0 * w2c[2], -f * w2c[1] - cam.height / 2.0 * w2c[2]])[:, :4]


def project(points: np.ndarray, rig: Rig, margin: float = 0.0) -> Projection:
    """Project unit-frame points (P,3) into every view of ``rig`` (float32 arithmetic). With ``margin``
    (pixels), points up to that far outside the image count as inside and look up the nearest border
    pixel."""
    pts = np.asarray(points, dtype=np.float32)
    n, p = len(rig), len(pts)
    row, col = np.empty((n, p), dtype=np.int64), np.empty((n, p), dtype=np.int64)
    inside, depth = np.empty((n, p), dtype=bool), np.empty((n, p), dtype=np.float32)
    for k, cam in enumerate(rig):
        rows = _folded(cam)
        duv = pts @ rows[:, :3].T.astype(np.float32) + rows[:, 3].astype(np.float32)  # (P,3)
        d = duv[:, 0]
        safe = np.where(np.abs(d) < 1e-12, np.float32(1e-12), d)
        u, v = duv[:, 1] / safe, duv[:, 2] / safe
        if margin > 0:
            inside[k] = (d > 0) & (u > -margin) & (u < cam.width + margin) & (v > -margin) & (v < cam.height + margin)
        col[k], row[k], depth[k] = np.floor(u), np.floor(v), d
        if margin <= 0:
            inside[k] = (d > 0) & (col[k] >= 0) & (col[k] < cam.width) & (row[k] >= 0) & (row[k] < cam.height)
    return Projection(row, col, inside, depth)


def project_voxels(spec: GridSpec, flat: np.ndarray, rig: Rig, margin: float = 0.0) -> Projection:
    """:func:`project` of the centres of voxels given by flat indices, without forming the points: a
    centre's camera coordinates are sums of per-axis tables (the grid is axis-aligned), a few gathers and
    adds per voxel and view instead of a matrix product (the same float32 arithmetic up to rounding).
    The pixel index into the rig's images is filled in the same pass; ``margin`` as for :func:`project`."""
    a = spec.resolution
    flat = np.asarray(flat)
    axis = spec.lo + (np.arange(a) + 0.5) * spec.voxel_size
    n, p = len(rig), len(flat)
    (height, width) = rig.size
    index = np.int32 if n * height * width < 2 ** 31 else np.int64
    inside, depth = np.empty((n, p), dtype=bool), np.empty((n, p), dtype=np.float32)
    pixel = np.empty((n, p), dtype=index)
    tables = []
    for cam in rig:
        rows = _folded(cam)  # depth, u·depth and v·depth are sums of per-axis terms
        # (x, y) part with the offset, per (i, j) (A² entries), and the z part per k: two gathers a value.
        xy = rows[:, 0, None, None] * axis[:, None] + rows[:, 1, None, None] * axis[None, :] + rows[:, 3, None, None]
        tables.append((xy.reshape(3, -1).astype(np.float32), (rows[:, 2, None] * axis).astype(np.float32)))
    idx_type = np.int32 if a ** 3 < 2 ** 31 else np.int64

    def chunk(sl: slice) -> None:  # chunks whose temporaries stay in cache, on every core
        ij, k = np.divmod(flat[sl].astype(idx_type, copy=False), a)
        for m, cam in enumerate(rig):
            xy, z = tables[m]
            d, u, v = (xy[c][ij] + z[c][k] for c in range(3))
            depth[m, sl] = d
            safe = np.where(np.abs(d) < 1e-12, np.float32(1e-12), d)
            u /= safe
            v /= safe
            if margin > 0:
                inside[m, sl] = ((d > 0) & (u > -margin) & (u < cam.width + margin) & (v > -margin)
                                 & (v < cam.height + margin))
            np.floor(u, out=u)
            np.floor(v, out=v)
            # Far outside the image the pixel is clamped anyway: keep the integers in range.
            np.clip(u, -1, cam.width, out=u)
            np.clip(v, -1, cam.height, out=v)
            c, r = u.astype(np.int32), v.astype(np.int32)
            if margin <= 0:
                inside[m, sl] = (d > 0) & (c >= 0) & (c < cam.width) & (r >= 0) & (r < cam.height)
            np.clip(r, 0, height - 1, out=r)
            np.clip(c, 0, width - 1, out=c)
            pixel[m, sl] = r * width + c + m * height * width

    for_chunks(p, chunk)
    proj = Projection(None, None, inside, depth)
    proj._pixels[(height, width)] = pixel
    return proj


def _subset(proj: Projection, keep: np.ndarray) -> Projection:
    return proj.subset(keep)


def _grow_masks(masks: np.ndarray | None, px: int) -> np.ndarray | None:
    """Each view's mask grown by ``px`` pixels (a (2px+1)² square, as ``px`` 8-neighbour dilations)."""
    if masks is None or px <= 0:
        return masks
    return footprint_max(masks, px)


def footprint_max(images: np.ndarray, px: int, cval=0) -> np.ndarray:
    """Each view's (N,H,W) maximum over the (2px+1)² square around every pixel (``cval`` off the image):
    what a block whose pixels lie within ``px`` of its centre's can see at most. Bool images stay bool."""
    return _footprint(ndimage.maximum_filter, images, px, cval)


def footprint_min(images: np.ndarray, px: int, cval=1) -> np.ndarray:
    """As :func:`footprint_max`, the minimum (``cval`` off the image)."""
    return _footprint(ndimage.minimum_filter, images, px, cval)


def _footprint(op, images: np.ndarray, px: int, cval) -> np.ndarray:
    size = (1, 2 * px + 1, 2 * px + 1)
    if images.dtype == bool:
        return op(images.view(np.uint8), size=size, mode="constant", cval=int(cval)).view(bool)
    return op(images, size=size, mode="constant", cval=cval)


def block_sides(field: Field, bidx: np.ndarray, b: int) -> tuple[np.ndarray, np.ndarray]:
    """For blocks (M,3, in blocks of b voxels): whether each holds a band voxel (:func:`band_blocks`), and
    whether its first voxel is solid — the side of every voxel of a block off the band."""
    band = band_blocks(field, b)[tuple(bidx.T)]
    solid = field.sdf_at(np.ravel_multi_index(tuple((bidx * b).T), field.spec.shape)) < 0
    return band, solid


def hull_candidates(spec: GridSpec, rig: Rig, any_masks: np.ndarray | None = None,
                    all_masks: np.ndarray | None = None, within: np.ndarray | None = None,
                    coarse: int = 4, return_projection: bool = False, block_test=None):
    """Flat indices of voxels whose centre projects into ``any_masks`` in at least one view and into
    ``all_masks`` in every view whose image it falls in, optionally restricted to the bool grid ``within``
    (sorted). With ``return_projection`` also their :class:`Projection` (so callers need not project again).
    ``block_test(bidx, blocks, b, rad_px)`` may drop more blocks of the finest level: it gets their indices
    (M,3, in blocks of b voxels), the projection of their centres and the footprint radius in pixels
    that bounds their voxels' pixels, and returns which to keep.

    Coarse-to-fine: blocks of ``4·coarse``³, ``coarse``³ and ``(coarse/2)``³ voxels are tested first
    against masks dilated by the block's projected radius, so the fine test touches only voxels that can
    pass.
    """
    if any_masks is None and all_masks is None:
        raise ValueError("hull_candidates needs any_masks, all_masks or both")
    a = spec.resolution
    empty = np.zeros(0, dtype=np.int64)
    near = max(min(float(cam.distance) - 0.9 for cam in rig), 1e-3)  # nearest possible depth
    sizes = [b for b in (4 * coarse, coarse) if 1 < b < a]
    bidx = np.zeros((1, 3), dtype=np.int64)
    parent = a  # blocks of the previous level (the whole grid at first)
    block_maps = _block_maps(within, sizes) if within is not None else {}
    for b in sizes:
        # The children of the kept blocks, as blocks of size b.
        r = -(-parent // b)
        off = np.stack(np.meshgrid(*(np.arange(r),) * 3, indexing="ij"), axis=-1).reshape(-1, 3)
        bidx = (bidx[:, None, :] * (parent // b) + off[None]).reshape(-1, 3)
        bidx = bidx[np.all(bidx * b < a, axis=1)]
        if within is not None:
            bidx = bidx[block_maps[b][tuple(bidx.T)]]
        if len(bidx) == 0:
            return (empty, None) if return_projection else empty
        bh = spec.voxel_size * b
        # Block radius in pixels at the nearest possible depth, plus one pixel.
        rad_px = int(np.ceil(rig[0].focal * (np.sqrt(3) / 2 * bh) / near)) + 1
        # A block whose centre falls just off the image can still hold voxels on mask pixels at the border.
        if a % b == 0:  # the blocks are the voxels of a coarser grid over the same box
            nb = a // b
            blocks = project_voxels(GridSpec(nb, spec.lo, spec.lo + nb * bh), bidx @ np.array([nb * nb, nb, 1]),
                                    rig, margin=rad_px)
        else:
            blocks = project(spec.lo + (bidx + 0.5) * bh, rig, margin=rad_px)
        keep = hull_test(blocks, _grow_masks(any_masks, rad_px), _grow_masks(all_masks, rad_px))
        if block_test is not None and b == sizes[-1] and keep.any():
            keep[keep] = block_test(bidx[keep], blocks.subset(keep), b, rad_px)
        bidx = bidx[keep]
        if len(bidx) == 0:
            return (empty, None) if return_projection else empty
        parent = b
    # Expand kept blocks to their voxels.
    off = np.stack(np.meshgrid(*(np.arange(parent),) * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    if a % parent == 0:  # whole blocks: flat indices by integer arithmetic, in int32 where they fit
        dtype = np.int32 if a ** 3 < 2 ** 31 else np.int64
        strides = np.array([a * a, a, 1], dtype=dtype)
        flat = ((bidx * parent).astype(dtype) @ strides)[:, None] + (off.astype(dtype) @ strides)[None]
        flat = np.sort(flat.ravel())
    else:
        vox = (bidx[:, None, :] * parent + off[None]).reshape(-1, 3)
        vox = vox[np.all(vox < a, axis=1)]
        flat = np.sort(np.ravel_multi_index(tuple(vox.T), spec.shape))
    if within is not None:
        flat = flat[within.ravel()[flat]]
    # The fine test chunk by chunk (on every core): only the voxels that pass keep their projection.
    step = 1 << 16
    parts: list = [None] * (-(-len(flat) // step))

    def fine(sl: slice) -> None:
        f = flat[sl]
        proj = project_voxels(spec, f, rig)
        ok = hull_test(proj, any_masks, all_masks)
        parts[sl.start // step] = (f[ok].astype(np.int64), proj.subset(ok) if return_projection else None)

    for_chunks(len(flat), fine, step=step)
    if not parts:
        return (empty, None) if return_projection else empty
    cand = np.concatenate([c for c, _ in parts])
    if return_projection:
        return cand, Projection.concat([pr for _, pr in parts])
    return cand


def _block_any(mask: np.ndarray, b: int) -> np.ndarray:
    """(⌈n/b⌉,)*3 bool: which b³ blocks of a cubic bool grid (n³) hold a True voxel (the grid padded with
    False up to whole blocks). Axis by axis; along the contiguous last axis a block of 2, 4 or 8 bools is
    read as one integer."""
    n = mask.shape[0]
    nb = -(-n // b)
    m = mask if nb * b == n else np.pad(mask, [(0, nb * b - n)] * 3)
    if b in (2, 4, 8):
        m = np.ascontiguousarray(m).view(np.dtype(f"u{b}")) != 0  # (N, N, nb)
    else:
        m = m.reshape(nb * b, nb * b, nb, b).any(axis=3)
    m = m.reshape(nb * b, nb, b, nb).any(axis=2)
    return m.reshape(nb, b, nb, nb).any(axis=1)


def band_blocks(field: Field, b: int) -> np.ndarray:
    """(⌈A/b⌉,)*3 bool: which b³ blocks hold a voxel of the field's band (|sdf| < trunc). From a sparse
    field's band list when it has one; for a patched field its base's map (made once per base) with the
    blocks that meet the patch recomputed; otherwise from the dense distance."""
    key = ("band_blocks", b)
    hit = field.cache.get(key)
    if hit is not None:
        return hit
    a = field.spec.resolution
    index = getattr(field, "band_index", None)
    if index is not None:
        index = index[np.abs(field.sdf_at(index)) < field.trunc]  # the list also holds voxels at ±trunc
        hit = np.zeros((-(-a // b),) * 3, dtype=bool)
        hit[tuple(i // b for i in np.unravel_index(index, field.spec.shape))] = True
    elif isinstance(field, PatchedField) and "sdf" not in field.__dict__ and a % b == 0:
        hit = band_blocks(field.base, b).copy()
        lo = [sl.start // b for sl in field.box]
        hi = [-(-sl.stop // b) for sl in field.box]
        sub = np.abs(field.sdf_in(tuple(slice(x * b, y * b) for x, y in zip(lo, hi)))) < field.trunc
        n = [y - x for x, y in zip(lo, hi)]
        hit[tuple(slice(x, y) for x, y in zip(lo, hi))] = sub.reshape(n[0], b, n[1], b, n[2], b).any(axis=(1, 3, 5))
    else:
        hit = _block_any(np.abs(field.sdf) < field.trunc, b)
    field.cache[key] = hit
    return hit


def _block_maps(within: np.ndarray, sizes: list[int]) -> dict[int, np.ndarray]:
    """:func:`_block_any` of ``within`` for each block size; a size that a smaller one divides is
    derived from that one's (smaller) map."""
    maps: dict[int, np.ndarray] = {}
    for b in sorted(sizes):
        finer = [c for c in maps if b % c == 0]
        if finer:
            c = max(finer)
            # Blocks of b are blocks of (b/c)³ blocks of c (padding with False changes nothing).
            maps[b] = _block_any(maps[c], b // c)
        else:
            maps[b] = _block_any(within, b)
    return maps


def hull_test(proj: Projection, any_masks: np.ndarray | None, all_masks: np.ndarray | None) -> np.ndarray:
    """:func:`hull_candidates`' test of projected points: in some view's image, in ``any_masks`` in some
    view and in ``all_masks`` in every view whose image they fall in."""
    ok = proj.inside.any(axis=0)
    if any_masks is not None:
        ok &= proj.lookup(any_masks, fill=False).any(axis=0)
    if all_masks is not None:
        ok &= (proj.lookup(all_masks, fill=False) | ~proj.inside).all(axis=0)
    return ok


#: Visibility needs depth to about a voxel of 128³; finer grids are subsampled for it.
DEPTH_RESOLUTION = 128


def depth_voxel(spec: GridSpec, max_resolution: int = DEPTH_RESOLUTION) -> float:
    """The voxel size that :func:`field_depth`'s surface is accurate to on ``spec`` (visibility tests
    should not be stricter than that)."""
    k = -(-spec.resolution // max_resolution)
    return spec.voxel_size * max(k, 1)


def coarse_field(field: Field, max_resolution: int = DEPTH_RESOLUTION) -> Field:
    """The field sampled at every k-th voxel centre so that its resolution is ≤ ``max_resolution``
    (exact values at those centres; colour is dropped). A patched field is its base's coarse field (made
    once per base) with the patch's samples written in: no dense copy of the fine field."""
    k = -(-field.spec.resolution // max_resolution)
    if k <= 1:
        return field
    if isinstance(field, PatchedField):
        base = field.base.cache.get(("coarse", k))
        if base is None:
            base = field.base.cache[("coarse", k)] = coarse_field(field.base, max_resolution)
        sdf = base.sdf.copy()
        first = [-(-sl.start // k) * k for sl in field.box]  # the first sampled index in the box, per axis
        if all(f < sl.stop for f, sl in zip(first, field.box)):
            src = tuple(slice(f - sl.start, None, k) for f, sl in zip(first, field.box))
            part = field.patch_sdf[src]
            sdf[tuple(slice(f // k, f // k + n) for f, n in zip(first, part.shape))] = part
        return Field(spec=base.spec, sdf=sdf, color=base.color, trunc=field.trunc)
    h = field.spec.voxel_size
    sdf = np.ascontiguousarray(field.sdf[::k, ::k, ::k])
    a = sdf.shape[0]
    lo = field.spec.lo + 0.5 * h - 0.5 * k * h
    spec = GridSpec(a, lo, lo + a * k * h)
    return Field(spec=spec, sdf=sdf, color=np.zeros(spec.shape + (3,), np.float32), trunc=field.trunc)


def within_band(field: Field) -> np.ndarray:
    """(A,A,A) bool: voxels inside the object or its truncation band (sdf < trunc). For a patched field,
    its base's grid (made once per base) with the patch box written in."""
    if isinstance(field, PatchedField) and "sdf" not in field.__dict__:
        base = field.base.cache.get("within_band")
        if base is None:
            base = field.base.cache["within_band"] = within_band(field.base)
        out = base.copy()
        out[field.box] = field.patch_sdf < field.trunc
        return out
    return field.sdf < field.trunc


_RAYS: dict = {}


def _rays(rig: Rig) -> list[tuple[np.ndarray, np.ndarray]]:
    """Every camera's pixel rays (origins, directions), kept for the last few rigs seen."""
    key = rig_key(rig)
    hit = _RAYS.get(key)
    if hit is None:
        if len(_RAYS) >= 4:
            _RAYS.pop(next(iter(_RAYS)))
        hit = _RAYS[key] = [cam.rays() for cam in rig]
    return hit


def field_depth(field: Field, rig: Rig) -> np.ndarray:
    """(N,H,W) depth of the field's zero level set in each view (inf where nothing is hit): marching cubes
    (at most 128³), then exact ray casting of that surface. Cached on the field per rig."""
    from .extract.marching import marching_cubes  # decoding helper only; extract imports no stage
    from .render import cast, intersector  # the renderer is a leaf module (no stage above it)

    key = ("depth", rig_key(rig))
    hit = field.cache.get(key)
    if hit is not None:
        return hit
    mesh = marching_cubes(coarse_field(field))
    n, (h, w) = len(rig), rig.size
    depth = np.full((n, h * w), np.inf, dtype=np.float32)
    if len(mesh.faces) == 0:
        return depth.reshape(n, h, w)
    engine = intersector(mesh)
    for k, (cam, (o, d)) in enumerate(zip(rig, _rays(rig))):
        face, pts = cast(mesh, o, d, engine)
        hit = face >= 0
        depth[k, hit] = (pts[hit] - cam.position) @ (-cam.c2w[:3, 2])
    depth = depth.reshape(n, h, w)
    field.cache[key] = depth
    return depth


def rig_key(rig: Rig) -> tuple:
    """A hashable key of a rig's cameras by value (two rigs read from the same cameras.json agree)."""
    return (rig.name,) + tuple((c.width, c.height, c.fov, np.asarray(c.c2w, dtype=np.float64).tobytes())
                               for c in rig)


def mark_edited(field: Field, base: Field, box: tuple[slice, slice, slice] | None) -> Field:
    """Record on ``field`` that outside ``box`` it equals ``base`` bit for bit (None: nowhere differs)."""
    field.cache["edited_from"] = (base, box)
    return field


def edited_box(field: Field, base: Field) -> tuple[slice, slice, slice] | None:
    """The box outside which ``field`` equals ``base`` (recorded by :func:`mark_edited`; the whole grid
    when nothing was recorded, None when the two are the same field or nothing differs)."""
    if field is base:
        return None
    if isinstance(field, PatchedField) and field.base is base:
        return field.box
    hit = field.cache.get("edited_from")
    if hit is not None and hit[0] is base:
        return hit[1]
    return tuple(slice(0, n) for n in field.spec.shape)


def visibility(proj: Projection, depth: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """(visible, occluded), each (N,P): a point is visible in a view when it lies within ``tol`` of the
    depth map there, occluded when it lies further than ``tol`` behind it."""
    d = proj.lookup(depth, fill=np.inf)
    visible = proj.inside & (np.abs(proj.depth - d) <= tol)
    occluded = proj.inside & (proj.depth > d + tol)
    return visible, occluded
