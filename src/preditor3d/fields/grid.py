"""Grid helpers: bounding boxes of bool grids, local (bounding-box) dilation, components that touch the
border, and trilinear sampling of voxel-centred grids."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from ..types import GridSpec

def dilate_cube(mask: np.ndarray, r: int) -> np.ndarray:
    """Dilation by a (2r+1)³ cube, as three separable 1D maximum filters (fast on large grids)."""
    out = mask.view(np.uint8)
    for axis in range(3):
        out = ndimage.maximum_filter1d(out, size=2 * r + 1, axis=axis, mode="constant")
    return out.astype(bool)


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


def trilinear(grid: np.ndarray, spec, points: np.ndarray) -> np.ndarray:
    """Interpolate a (A,A,A[,C]) grid at unit-frame points (M,3) (voxel values live at voxel centres)."""
    coords = (np.asarray(points) - spec.lo) / spec.voxel_size - 0.5
    if grid.ndim == 3:
        return ndimage.map_coordinates(grid, coords.T, order=1, mode="nearest")
    return np.stack([ndimage.map_coordinates(grid[..., c], coords.T, order=1, mode="nearest")
                     for c in range(grid.shape[-1])], axis=1)


