"""Grid helpers: bounding boxes of bool grids, local (bounding-box) dilation, components that touch the
border, and trilinear sampling of voxel-centred grids."""

from __future__ import annotations

import numpy as np
from scipy import ndimage


def dilate_cube(mask: np.ndarray, r: int) -> np.ndarray:
    """Dilation by a (2r+1)³ cube, separably: a 1D maximum filter along the contiguous last axis, then
    ORs of shifted slices along the other two (whole planes and rows at a time: fast on large grids)."""
    out = ndimage.maximum_filter1d(np.ascontiguousarray(mask).view(np.uint8), size=2 * r + 1, axis=-1,
                                   mode="constant").view(bool)
    for axis in range(mask.ndim - 1):
        out = _shift_or(out, r, axis)
    return out


def _shift_or(x: np.ndarray, r: int, axis: int) -> np.ndarray:
    """OR of ``x`` shifted by −r…r along ``axis`` (False beyond the border)."""
    out = x.copy()
    n = x.shape[axis]

    def part(a: int, b: int) -> tuple[slice, ...]:
        return tuple(slice(a, b) if k == axis else slice(None) for k in range(x.ndim))

    for d in range(1, min(r, n - 1) + 1):
        np.logical_or(out[part(d, n)], x[part(0, n - d)], out=out[part(d, n)])
        np.logical_or(out[part(0, n - d)], x[part(d, n)], out=out[part(0, n - d)])
    return out


def bounding_box(mask: np.ndarray, pad: int = 0) -> tuple[slice, slice, slice] | None:
    """The bounding box of a bool grid grown by ``pad`` voxels (clipped to the grid), or None if empty."""
    if not mask.any():
        return None
    out = []
    for axis in range(mask.ndim):
        hit = np.flatnonzero(mask.any(axis=tuple(a for a in range(mask.ndim) if a != axis)))
        out.append(slice(max(int(hit[0]) - pad, 0), min(int(hit[-1]) + pad + 1, mask.shape[axis])))
    return tuple(out)


def dilate_local(mask: np.ndarray, iterations: int) -> np.ndarray:
    """``scipy.ndimage.binary_dilation(mask, iterations=...)`` (6-connected), computed only in the mask's
    bounding box grown by ``iterations``: identical result, far less work for small masks on big grids."""
    if iterations <= 0 or not mask.any():
        return mask.copy()
    box = bounding_box(mask, pad=iterations)
    out = np.zeros_like(mask)
    out[box] = ndimage.binary_dilation(mask[box], iterations=iterations)
    return out


def _free_components(solid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """6-connected components of the voxels off ``solid``: their labels, and a lookup table (index =
    label) that is True for the components touching the grid's border (label 0, ``solid``, is False)."""
    labels, count = ndimage.label(~solid)
    border = np.unique(np.concatenate([labels[0].ravel(), labels[-1].ravel(), labels[:, 0].ravel(),
                                       labels[:, -1].ravel(), labels[:, :, 0].ravel(), labels[:, :, -1].ravel()]))
    lut = np.zeros(count + 1, dtype=bool)
    lut[border] = True
    lut[0] = False
    return labels, lut


def exterior_of(solid: np.ndarray) -> np.ndarray:
    """Voxels connected to the grid's border without crossing ``solid`` (6-connectivity)."""
    labels, lut = _free_components(solid)
    return lut[labels]


def trilinear(grid: np.ndarray, spec, points: np.ndarray, origin: np.ndarray | None = None) -> np.ndarray:
    """Interpolate a (A,A,A[,C]) grid at unit-frame points (M,3) (voxel values live at voxel centres).
    ``origin`` (3,): ``grid`` is the sub-box of ``spec``'s grid that starts at that voxel index."""
    coords = (np.asarray(points) - spec.lo) / spec.voxel_size - 0.5
    if origin is not None:
        coords = coords - np.asarray(origin, dtype=np.float64)
    if grid.ndim == 3:
        return ndimage.map_coordinates(grid, coords.T, order=1, mode="nearest")
    return np.stack([ndimage.map_coordinates(grid[..., c], coords.T, order=1, mode="nearest")
                     for c in range(grid.shape[-1])], axis=1)


