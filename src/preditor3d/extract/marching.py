"""Marching cubes on a field's truncation band (scikit-image), with trilinear vertex colours."""

from __future__ import annotations

import numpy as np
import trimesh
from scipy import ndimage
from skimage import measure

from ..fields.grid import bounding_box, trilinear
from ..types import Field


def marching_cubes(field: Field, region: np.ndarray | None = None, colors: bool = True) -> trimesh.Trimesh:
    """The zero level set of ``field`` in the unit frame with sRGB vertex colours (``visual.vertex_colors``
    holds them as 8-bit sRGB). ``region`` restricts the surface to voxels of a bool grid; ``colors=False``
    skips the colours (for callers that colour the surface themselves)."""
    spec, h = field.spec, field.spec.voxel_size
    # Work in the bounding box of the region (or of the band): marching cubes never leaves it.
    box = bounding_box(region if region is not None else field.band, pad=2)
    if box is None:
        return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), process=False)
    sdf = field.sdf_in(box)
    # every sign change between neighbours (also where a merge put +trunc next to -trunc, outside any
    # band): a cube that holds a surface has two edge-adjacent corners of opposite signs
    inside = sdf < 0
    jump = np.zeros_like(inside)
    for axis in range(3):
        a = [slice(None)] * 3
        b = [slice(None)] * 3
        a[axis], b[axis] = slice(1, None), slice(None, -1)
        d = inside[tuple(a)] != inside[tuple(b)]
        jump[tuple(a)] |= d
        jump[tuple(b)] |= d
    # dilated by a full 3×3×3 step: scikit-image reads a cube's mask at its first corner only, which is
    # within one such step of every corner of its cube (a 6-connected step skipped cubes whose sign change
    # lies on their far edge: holes deep inside a patch); cubes without a sign change give nothing, so
    # the band itself is not needed
    mask = ndimage.maximum_filter(jump, size=3)  # the 3×3×3 dilation, as three 1-D passes
    if region is not None:
        mask &= ndimage.maximum_filter(region[box], size=3)
    if not mask.any() or sdf[mask].min() >= 0 or sdf[mask].max() <= 0:
        return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), process=False)
    verts, faces, _, _ = measure.marching_cubes(sdf, level=0.0, spacing=(h, h, h), mask=mask,
                                                allow_degenerate=False)
    origin = np.array([sl.start for sl in box], dtype=np.float64)
    verts = verts + spec.lo + (origin + 0.5) * h
    # scikit-image's default ("descent") orientation already points the faces outward for a field that
    # grows outward.
    # Colours from the box's own colour (the vertices lie at least a voxel inside it, so trilinear reads
    # stay in it): integer-shifted coordinates give the same weights as on the whole grid.
    mesh = trimesh.Trimesh(verts, faces, process=False)
    if not colors:
        return mesh
    colors = np.clip(trilinear(field.color_in(box), spec, verts, origin=origin), 0, 1)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.round(colors * 255).astype(np.uint8))
    return mesh
