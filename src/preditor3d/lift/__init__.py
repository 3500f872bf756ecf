"""Stage 6: lift the 2D regions to 3D masks, M_i on the original field and M_e on the edited one.

:func:`lift` is the step: each region is lifted on its field by visibility (:func:`lift_region`), then
the reconstruction's own geometric evidence is added (:func:`lift_geometry_change`).

A voxel of the object or of its truncation band outside it (sdf < trunc) belongs to a region when

* some view sees it (it lies on the depth map there) and **every** view that sees it has the region
  mask set at its pixel; or
* no view sees it (it is inside the object or hidden) and it lies in the masks' visual hull: every view
  whose image it falls into has the mask set.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from ..cameras import Rig
from ..types import Field, Mask3D, Regions2D
from ..voxels import (
    block_sides,
    depth_voxel,
    edited_box,
    field_depth,
    footprint_max,
    footprint_min,
    hull_candidates,
    project_voxels,
    visibility,
    within_band,
)
from .pieces import MeshPieces

#: Depth tolerance for "this view sees this voxel", in voxels.
VISIBILITY_TOL_VOXELS = 2.0
#: Region masks are grown by this many pixels before lifting: a voxel on the region's surface whose
#: centre projects just off the silhouette (onto background) still belongs to it.
GROW_PX = 1


def lift(field_i: Field, field_e: Field, regions: Regions2D, rig: Rig, depth: np.ndarray | None = None,
         tol_voxels: float = VISIBILITY_TOL_VOXELS, m_i: Mask3D | None = None,
         pieces: MeshPieces | None = None) -> tuple[Mask3D, Mask3D]:
    """M_i (what went away, on ``field_i``) and M_e (what came, on ``field_e``) from the 2D ``regions``.
    ``depth`` (N,H,W) is the original's depth per view (the renderer's, exact); the edited field's depth
    is computed from it unless the reconstruction changed nothing (``field_e is field_i``). ``m_i``: the
    original's region already lifted by visibility (:func:`lift_region`, as the pipeline does before
    reconstructing). ``pieces``: the original mesh's pieces (:class:`~.pieces.MeshPieces`); a piece that a
    region covers joins its mask whole, hidden side included: the hidden half of a replaced wheel goes with
    it, and a recoloured wheel is refilled whole from Field_e."""
    if m_i is None:
        m_i = lift_region(field_i, regions.original, rig, depth=depth, tol_voxels=tol_voxels)
    m_e = lift_region(field_e, regions.edited, rig, depth=depth if field_e is field_i else None,
                      tol_voxels=tol_voxels)
    went = grow_regions(np.asarray(regions.original, dtype=bool))
    taken = pieces.taken(went) if pieces is not None and went.any() else np.zeros(0, np.int64)
    if len(taken):
        came = grow_regions(np.asarray(regions.edited, dtype=bool))
        whole = pieces.voxels(taken, field_i.spec)
        added = whole & ~m_i.data
        m_i = Mask3D(m_i.spec, m_i.data | whole)
        # A piece the came region covers too (recoloured, or held by what replaces it) is M_e's whole; of
        # the others, the hidden rest that Field_e holds under the came region is the new part's (a cone's
        # back in the old wheel's place): M_e takes both from Field_e, so the merge does not empty them.
        both = np.intersect1d(taken, pieces.taken(came)) if came.any() else np.zeros(0, np.int64)
        if len(both) == 0:
            data = m_e.data.copy()
        elif len(both) == len(taken):
            data = m_e.data | whole
        else:
            data = m_e.data | pieces.voxels(both, field_i.spec)
        if field_e is not field_i and came.any():
            flat = np.flatnonzero(added & ~data)
            flat = flat[field_e.sdf_at(flat) < 0]
            if len(flat):
                covered = project_voxels(field_i.spec, flat, rig).lookup(came, fill=False).any(axis=0)
                data.ravel()[flat[covered]] = True
        m_e = Mask3D(m_e.spec, data)
    return lift_geometry_change(field_i, field_e, regions.original, regions.edited, rig, m_i, m_e)


def lift_region(field: Field, regions: np.ndarray, rig: Rig, depth: np.ndarray | None = None,
                tol_voxels: float = VISIBILITY_TOL_VOXELS) -> Mask3D:
    """3D mask of ``regions`` (N,H,W bool) on ``field``. ``depth`` (N,H,W) is the field's depth per view
    (e.g. the renderer's exact depth of the original mesh); computed from the field when omitted."""
    regions = np.asarray(regions, dtype=bool)
    if regions.shape != (len(rig),) + rig.size:
        raise ValueError(f"regions must be {(len(rig),) + rig.size} (views, height, width), got {regions.shape}")
    spec = field.spec
    out = np.zeros(spec.shape, dtype=bool)
    if not regions.any():
        return Mask3D(spec, out)
    regions = grow_regions(regions)
    if depth is None:
        depth = field_depth(field, rig)
    tol = tol_voxels * depth_voxel(spec)
    hidden = _HiddenBlocks(field, regions, depth, tol)
    cand, proj = hull_candidates(spec, rig, any_masks=regions, within=within_band(field),
                                 return_projection=True, block_test=hidden)
    hidden.write(out)
    if len(cand) == 0:
        return Mask3D(spec, out)
    inmask = proj.lookup(regions, fill=False)
    # One tolerance for M_i and M_e alike (the edited field's depth is only as fine as field_depth's grid),
    # so the two masks agree wherever the two fields agree.
    visible, _ = visibility(proj, depth, tol)
    seen = visible.any(axis=0)
    agree = (inmask | ~visible).all(axis=0)
    hull = (inmask | ~proj.inside).all(axis=0) & proj.inside.any(axis=0)
    member = np.where(seen, agree, hull)
    out.ravel()[cand[member]] = True
    return Mask3D(spec, out)


class _HiddenBlocks:
    """A ``block_test`` for :func:`~preditor3d.voxels.hull_candidates` that decides whole blocks without a
    voxel-by-voxel test. It looks at solid blocks off the band that no view can see (behind the depth
    map by more than the tolerance all over their footprint), whose voxels the hull rule decides: such a
    block is taken when its footprint lies in the region mask wherever it is on the image, wholly on the
    image in some view (:meth:`write` sets its voxels), and dropped when some view holds its footprint
    wholly on the image with no region pixel in it (the tube behind a region seen in one view only)."""

    def __init__(self, field: Field, regions: np.ndarray, depth: np.ndarray, tol: float) -> None:
        self.field, self.regions, self.depth, self.tol = field, regions, depth, tol
        self.taken: list[np.ndarray] = []
        self.b = 0

    def __call__(self, bidx: np.ndarray, blocks, b: int, rad_px: int) -> np.ndarray:
        field, spec = self.field, self.field.spec
        if spec.resolution % b:  # partial blocks at the border: test every voxel
            return np.ones(len(bidx), dtype=bool)
        self.b = b
        band, solid = block_sides(field, bidx, b)
        solid &= ~band
        in_mask = blocks.lookup(footprint_min(self.regions, rad_px), fill=True)
        any_mask = blocks.lookup(footprint_max(self.regions, rad_px), fill=False)
        d_max = blocks.lookup(footprint_max(self.depth, rad_px, cval=-np.inf), fill=-np.inf)
        on = blocks.inside
        hidden = (~on | (blocks.depth - np.sqrt(3) / 2 * b * spec.voxel_size > d_max + self.tol)).all(axis=0)
        h, w = self.regions.shape[1:]
        pix = blocks.pixel(h, w) % (h * w)
        row, col = pix // w, pix % w
        whole = on & (row >= rad_px) & (row < h - rad_px) & (col >= rad_px) & (col < w - rad_px)
        take = solid & hidden & (in_mask | ~on).all(axis=0) & whole.any(axis=0)
        drop = solid & hidden & (whole & ~any_mask).any(axis=0)
        self.taken.append(bidx[take])
        return ~(take | drop)

    def write(self, out: np.ndarray) -> None:
        """Set the voxels of the blocks taken whole in ``out`` (A³ bool)."""
        taken = np.concatenate(self.taken) if self.taken else np.zeros((0, 3), np.int64)
        if len(taken):
            b, a = self.b, out.shape[0]
            view = out.reshape(a // b, b, a // b, b, a // b, b)
            view[taken[:, 0], :, taken[:, 1], :, taken[:, 2], :] = True


def grow_regions(regions: np.ndarray, px: int = GROW_PX) -> np.ndarray:
    """Grow each view's mask by ``px`` pixels (8-neighbourhood), never across views (as lifting does)."""
    if px <= 0:
        return regions
    return ndimage.binary_dilation(regions, structure=np.ones((1, 3, 3), bool), iterations=px)


def lift_geometry_change(field_i: Field, field_e: Field, regions_i: np.ndarray, regions_e: np.ndarray,
                         rig: Rig, m_i: Mask3D, m_e: Mask3D) -> tuple[Mask3D, Mask3D]:
    """Add the reconstruction's own evidence to the lifted masks.

    Voxels the reconstruction emptied (solid in Field_i, empty in Field_e) that some view's "went" region
    covers join M_i; voxels it filled (empty in Field_i, solid in Field_e) that some view's "came" region
    covers join M_e. This catches what a colour-based 2D region misses where the content behind a
    removed part looks like the part (the view that sees it then disagrees and the visibility rule of
    :func:`lift` drops the voxel), while geometry changes outside every region stay out.
    """
    spec = field_i.spec
    if field_e is field_i:
        return m_i, m_e
    # Occupancy can only differ where the reconstruction wrote: its box (the whole grid if unknown).
    box = edited_box(field_e, field_i)
    if box is None:
        return m_i, m_e
    occ_i, occ_e = field_i.sdf_in(box) < 0, field_e.sdf_in(box) < 0
    out = []
    for mask, change, regions in ((m_i, occ_i & ~occ_e, regions_i), (m_e, occ_e & ~occ_i, regions_e)):
        local = np.unravel_index(np.flatnonzero(change), change.shape)
        flat = np.ravel_multi_index(tuple(i + sl.start for i, sl in zip(local, box)), spec.shape)
        data = mask.data
        if len(flat) and regions.any():
            proj = project_voxels(spec, flat, rig)
            covered = proj.lookup(grow_regions(np.asarray(regions, bool)), fill=False).any(axis=0)
            if covered.any():
                data = data.copy()
                data.ravel()[flat[covered]] = True
        out.append(Mask3D(spec, data))
    return out[0], out[1]
