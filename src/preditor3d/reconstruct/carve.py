"""Model-free reconstruction of the edited object: silhouette carving with visibility, colour from the
best view.

Only voxels the edit may touch are reconsidered: the *touch region* T holds the voxels that fall in the
user mask of some view and, in every other view, fall in the mask or lie hidden behind the original
surface. Everywhere else the edited field is the original field, exactly. Inside T, with the original
occupancy as the prior:

1. a voxel whose pixel shows background in some edited view is empty (silhouette carving);
2. a voxel in front of the original surface in a view whose pixel did not change is empty (the ray
   still sees what it saw before, so nothing new stands in front of it);
3. an originally empty voxel becomes solid when every edited view covers it, rule 2 never empties it,
   some view sees it, in front of the original surface (of what stays of it, when told the part that
   goes away), at a changed pixel, and some view shows it
   on new silhouette (pixels the edited object covers and the original did not) — new content; a
   recolour, which changes pixels but no silhouette, adds nothing. With ``hidden_adds`` (``fit``'s
   hull) new voxels that two views see in front of the original at changed pixels are added too when
   they join such new content face to face (a part hanging in front of the original in every view).

The signed distance in the changed part comes from a Euclidean distance transform of the new occupancy
(lightly smoothed); colours of the surface voxels in T come from the edited view that sees them most
squarely (or, with ``paint="views"``, from every view that really sees them, :func:`~.color.paint_surface`),
and spread to unseen surface voxels from the nearest seen one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy import ndimage

from .._parallel import threads
from ..fields.grid import bounding_box
from ..types import Field, GridSpec, Mask3D, PatchedField, UserMasks, Views, owned
from ..voxels import (Projection, block_sides, depth_voxel, field_depth, footprint_max, footprint_min,
                      hull_candidates, hull_test, mark_edited, project, project_voxels, rig_key, visibility)
from .color import ColorConfig, paint_surface


@dataclass(frozen=True)
class Carving:
    """What carving rules 1–3 decide, before any distance or colour is written."""

    touch: np.ndarray
    """T: sorted flat indices of the voxels a rule or the recolouring may change (less inert blocks)."""
    flip: np.ndarray
    """The voxels of T whose occupancy differs from the original's (sorted flat indices)."""
    redo: np.ndarray
    """The voxels whose distance is re-computed: the flips, and the part that goes away inside new matter."""
    masks: np.ndarray
    """(N,H,W) bool user masks."""
    depth_o: np.ndarray
    """(N,H,W) depth of the original in the views."""
    tol: float
    """The depth tolerance used (unit frame)."""


@dataclass
class CarveReconstructor:
    """``carve`` backend."""

    color_threshold: float = 0.15
    """A pixel whose colour changed by less than this (0–1, any channel) counts as unchanged (rule 2)."""
    tol_voxels: float = 2.0
    """Depth tolerance, in voxels, for visibility tests."""
    smooth: float = 0.75
    """Gaussian sigma (voxels) that smooths the distance transform of the carved occupancy."""
    paint: Literal["best-view", "views", "none"] = "best-view"
    """How the surface voxels of T take their colour: ``best-view``, from the one edited view that sees
    each most squarely (fast; it can spill onto a surface just behind an occluding contour); ``views``,
    from every view that really sees them, weighted by viewing angle and faded at edges
    (:func:`~.color.paint_surface`: no spill, about 1.3–2× carving's time at A = 256, and on the
    ground-truth cases not more precise, see issue 10's note); ``none``, the original's colours (for a
    caller that paints the surface itself)."""
    color: ColorConfig = field(default_factory=ColorConfig)
    """The ``views`` painting's settings."""
    hidden_adds: bool = False
    """Also add the new voxels that lie inside the original's silhouette in every view (in front of it,
    at changed pixels) when they join, face to face, new matter that shows on new silhouette: the lower
    half of a new head hanging in front of the body. Off, the visual hull's classic rule: new matter
    must show on new silhouette somewhere."""
    in_front_of_kept: bool = True
    """With ``removed``: rule 3's "in front" is in front of what stays (the original less the part that
    goes away), so new matter may take the old part's place, up to its old surface and behind it (a black
    sphere replacing a box head: measured 7.9 → 3.5 ×10⁻³ Chamfer with ``fit``; before, a ring two voxels
    wide around the old surface and the space the box hid stayed empty). Where no view sees under an
    overhang, the hull's skirt then reaches down to what stays (a cone's brim replacing a head)."""
    hidden_views: int = 2
    """With ``hidden_adds``: how many views must see such a voxel in front of the original at a changed
    pixel (one view alone cannot tell new matter from a recolour of what lies behind)."""

    def __post_init__(self) -> None:
        if self.paint not in ("views", "best-view", "none"):
            raise ValueError(f"paint must be views, best-view or none, got {self.paint!r}")

    def reconstruct(self, edited: Views, original_views: Views, original: Field, user_masks: np.ndarray,
                    removed: Mask3D | None = None) -> Field:
        """``removed``: the part that goes away (M_i lifted before the reconstruction). Carving keeps an
        original voxel unless a view shows background at it or sees past it; where new matter came, the
        part's voxels that stay solid are re-distanced and painted with the new matter around them."""
        c = self.carving(edited, original_views, original, user_masks, removed)
        if c is None:
            return original
        spec, rig, cand, redo = original.spec, original_views.rig, c.touch, c.redo
        zone_box = zone_box_of(spec, original.trunc, redo) if len(redo) else None
        # Everything written lies in the box of T and of the re-distanced zone; one voxel more holds the
        # neighbours the colour's gradient reads. Field_e is Field_i plus that box (no A³ copies).
        box = bounding_box_of(spec, cand, None if zone_box is None else (zone_box, None), pad=1)
        sdf = owned(original.sdf_in(box))
        zone = resample_sdf(sdf, box, original, c.flip, zone_box, redo, self.smooth) if len(redo) else None
        if zone is not None:
            # Re-distanced voxels of T in blocks skipped as inert may now lie on the surface: colour them too.
            extra = zone_voxels(spec, zone)
            extra = extra[cand[np.minimum(np.searchsorted(cand, extra), len(cand) - 1)] != extra]
            extra = extra[in_touch(spec, rig, extra, c.masks, original_views.silhouette | edited.silhouette,
                                   c.depth_o, c.tol)]
            cand = np.insert(cand, np.searchsorted(cand, extra), extra)  # sorted, disjoint
        result = PatchedField(original, box, sdf, owned(original.color_in(box)))
        if self.paint == "views":
            paint_surface(result, original, edited, cand, self.color, changed=zone, original_views=original_views,
                          gone=None if removed is None else removed.data)
        elif self.paint == "best-view":
            self._recolor(result, original, edited, cand, c.tol, zone)
        return mark_edited(result, original, box)

    def carving(self, edited: Views, original_views: Views, original: Field, user_masks: np.ndarray,
                removed: Mask3D | None = None) -> Carving | None:
        """Rules 1–3 alone: the touch region and the voxels whose occupancy flips (None when T is empty).
        No distance or colour is computed: ``fit`` shapes this hull before it writes either."""
        rig = original_views.rig
        # The run checked both where it started (a no-op then); direct callers get the same messages.
        original_views.check_matches(edited)
        if removed is not None and removed.spec != original.spec:
            raise ValueError("removed must be on the original field's grid (GridSpec)")
        masks = np.asarray(UserMasks.of(user_masks, original_views, allow_empty=True))
        spec, h = original.spec, original.spec.voxel_size
        tol = self.tol_voxels * h
        depth_o = original_views.depth if original_views.depth is not None else field_depth(original, rig)

        # --- the touch region T, where a rule or the recolouring can act ---------------------------
        changed_px = (np.abs(edited.rgb - original_views.rgb).max(axis=-1) > self.color_threshold) | (
            edited.silhouette != original_views.silhouette)
        grown_px = edited.silhouette & ~original_views.silhouette  # new silhouette
        # New matter may stand where the part that goes away was: it is "in front" of what stays.
        going = (removed is not None and self.in_front_of_kept and (self.hidden_adds or grown_px.any())
                 and removed.data.any())  # (without new silhouette, rule 3 adds nothing but hidden adds)
        depth_k = kept_depth(original, removed, rig) if going else depth_o
        inert = inert_test(original, edited.silhouette, changed_px, grown_px, depth_o, tol, self.hidden_adds,
                           depth_kept=depth_k)
        cand, proj = touch_region(edited, original_views, original, masks, depth_o, tol, block_test=inert)
        if len(cand) == 0:
            return None
        # --- carving rules 1–3 --------------------------------------------------------------------
        cover = proj.lookup(edited.silhouette, fill=True)  # off-image views do not carve
        changed = proj.lookup(changed_px, fill=True)
        d_o = proj.lookup(depth_o, fill=np.inf)
        in_front = proj.inside & (proj.depth < d_o - tol)
        empty_bg = (proj.inside & ~cover).any(axis=0)  # rule 1
        empty_ray = (in_front & ~changed).any(axis=0)  # rule 2
        # (where the part goes away: in front of what stays, also where the old part hid it)
        in_front_k = in_front if depth_k is depth_o else (
            proj.inside & (proj.depth < proj.lookup(depth_k, fill=np.inf) - tol))
        seen_new = (in_front_k & changed).sum(axis=0)  # views that see it in front at a changed pixel
        new_seen = seen_new > 0  # rule 3's evidence
        # ...and new content must show as new silhouette in some view: a changed colour inside the
        # original silhouette everywhere is a recolour, not matter in front (else concavities would fill).
        grown = proj.lookup(grown_px, fill=False).any(axis=0)
        occ_o = original.sdf.ravel()[cand] < 0
        # (cover.all excludes rule 1 for new voxels.)
        fill = cover.all(axis=0) & ~empty_ray & new_seen & ~occ_o
        if self.hidden_adds:  # new matter inside the original's silhouettes, joined to what grew
            grown = _joined(spec, cand, fill & (grown | (seen_new >= self.hidden_views)), fill & grown)
        occ_e = np.where(occ_o, ~(empty_bg | empty_ray), fill & grown)

        flip = cand[occ_e != occ_o]
        redo = flip
        if removed is not None and (occ_e & ~occ_o).any():
            # The part that goes away, where the hull keeps it solid, is inside the new matter now: its
            # distance is re-computed with it (else its own surface, the old antenna's tip in the new box,
            # stays the original's and its triangles are kept) and its surface painted from the views.
            redo = np.union1d(flip, cand[occ_e & occ_o & removed.data.ravel()[cand]])
        return Carving(cand, flip, redo, masks, depth_o, tol)

    def _recolor(self, field: PatchedField, original: Field, edited: Views, cand: np.ndarray, tol: float,
                 zone: tuple[tuple[slice, slice, slice], np.ndarray] | None) -> None:
        """Colour the surface voxels of T from the edited view that sees each most squarely (written into
        ``field``'s patch, whose box holds T)."""
        spec = field.spec
        lo = np.array([sl.start for sl in field.box])

        def at(flat: np.ndarray) -> tuple[np.ndarray, ...]:  # flat grid indices → indices into the patch
            return tuple(i - o for i, o in zip(np.unravel_index(flat, spec.shape), lo))

        # T lies in the patch's box (with a voxel to spare for the gradient): read the patch, not the grid.
        sdf = field.patch_sdf
        near = np.abs(sdf[at(cand)]) < field.trunc
        vox = cand[near]
        if len(vox) == 0:
            return
        rig = edited.rig
        grad = _gradient_at(sdf, np.ravel_multi_index(at(vox), sdf.shape))
        normal = grad / np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-12)
        # The colour of a voxel is that of its closest surface point: step back along the normal.
        pts = spec.flat_centers(vox) - sdf[at(vox)][:, None] * normal
        proj = project(pts, rig)
        depth_e = field_depth(field, rig)
        visible, _ = visibility(proj, depth_e, max(tol, self.tol_voxels * depth_voxel(spec)))
        # Only pixels that show the edited object carry its colour.
        visible &= proj.lookup(edited.silhouette, fill=False)
        to_cam = np.stack([cam.position for cam in rig])[:, None, :] - pts[None]
        to_cam /= np.linalg.norm(to_cam, axis=-1, keepdims=True)
        facing = np.einsum("npc,pc->np", to_cam, normal)
        score = np.where(visible, facing, -np.inf)
        best = np.argmax(score, axis=0)
        seen = np.isfinite(score.max(axis=0))
        rgb = proj.lookup(edited.rgb, fill=1.0)  # (N,P,3)
        patch = field.patch_color
        patch[at(vox[seen])] = rgb[best[seen], np.nonzero(seen)[0]]
        # Unseen surface voxels whose surface may have changed (new, or near a carved/filled voxel) take
        # the nearest seen colour; unseen voxels elsewhere keep the original's colour.
        unseen = vox[~seen]
        unseen = unseen[~(np.abs(original.sdf.ravel()[unseen]) < original.trunc) | _in_zone(spec, unseen, zone)]
        if len(unseen) and seen.any():
            from scipy.spatial import cKDTree

            src = vox[seen]
            _, nn = cKDTree(spec.flat_centers(src)).query(spec.flat_centers(unseen), workers=threads())
            patch[at(unseen)] = patch[at(src[nn])]


def zone_box_of(spec: GridSpec, trunc: float, flip: np.ndarray) -> tuple[slice, slice, slice]:
    """The box in which the signed distance is recomputed around the flipped voxels."""
    r = int(np.ceil(trunc / spec.voxel_size)) + 2
    idx = np.unravel_index(flip, spec.shape)
    lo = [max(int(i.min()) - 2 * r, 0) for i in idx]
    hi = [min(int(i.max()) + 2 * r + 1, spec.resolution) for i in idx]
    return tuple(slice(a, b) for a, b in zip(lo, hi))


def toggled(occ: np.ndarray, flip: np.ndarray, box: tuple[slice, slice, slice], spec: GridSpec) -> np.ndarray:
    """``occ`` (a bool array over ``box``, changed in place) with the ``flip`` voxels (flat grid indices)
    that lie in the box toggled."""
    idx = np.stack(np.unravel_index(flip, spec.shape), axis=1) - np.array([sl.start for sl in box])
    inb = np.all((idx >= 0) & (idx < np.array(occ.shape)), axis=1)
    occ[tuple(idx[inb].T)] ^= True
    return occ


def resample_sdf(patch: np.ndarray, patch_box: tuple[slice, slice, slice], original: Field, flip: np.ndarray,
                 box: tuple[slice, slice, slice], redo: np.ndarray | None = None, smooth: float = 0.75
                 ) -> tuple[tuple[slice, slice, slice], np.ndarray]:
    """Signed distance from the new occupancy (the original's with the ``flip`` voxels toggled),
    written (into ``patch``, the sdf over ``patch_box``) near the ``redo`` voxels (the flips by
    default: where it can differ from the original); returns that zone as (``box``, bool array over
    it). ``smooth``: the Gaussian sigma (voxels) on the distance transform.

    The distance transform runs per cluster of flips, in the cluster's box grown by twice the zone's
    reach: scattered flips (collateral damage far apart) cost a few small boxes, not their common
    bounding box."""
    spec, h, trunc = original.spec, original.spec.voxel_size, original.trunc
    r = int(np.ceil(trunc / h)) + 2
    redo = flip if redo is None else redo
    idx = np.stack(np.unravel_index(redo, spec.shape), axis=1)
    lo = np.array([sl.start for sl in box])
    zone = np.zeros(tuple(sl.stop - sl.start for sl in box), dtype=bool)
    for group in _clusters(idx, 2 * r):  # a handful of clusters, not voxels
        g_lo = np.maximum(idx[group].min(axis=0) - 2 * r, 0)
        g_hi = np.minimum(idx[group].max(axis=0) + 2 * r + 1, spec.resolution)
        g_box = tuple(slice(int(a), int(b)) for a, b in zip(g_lo, g_hi))
        occ = toggled(original.sdf[g_box] < 0, flip, g_box, spec)  # every flip in the box, this cluster's or not
        local_idx = idx - g_lo
        d_out = ndimage.distance_transform_edt(~occ)
        d_in = ndimage.distance_transform_edt(occ)
        local = np.where(occ, -(d_in - 0.5), d_out - 0.5) * h
        if smooth > 0:
            local = ndimage.gaussian_filter(local, smooth)
        g_zone = np.zeros(occ.shape, dtype=bool)
        g_zone[tuple(local_idx[group].T)] = True
        g_zone = ndimage.binary_dilation(g_zone, iterations=r)
        sub = patch[tuple(slice(sl.start - p.start, sl.stop - p.start) for sl, p in zip(g_box, patch_box))]
        sub[g_zone] = np.clip(local[g_zone], -trunc, trunc).astype(np.float32)
        zone[tuple(slice(a - o, b - o) for a, b, o in zip(g_lo, g_hi, lo))] |= g_zone
    return box, zone


def kept_depth(original: Field, removed: Mask3D, rig) -> np.ndarray:
    """(N,H,W) depth of what stays of the original, the ``removed`` voxels (not none) emptied; kept on the
    original per mask and rig, so carve and fit share it."""
    key = ("kept_depth", rig_key(rig))
    hit = original.cache.get(key)
    if hit is not None and hit[0] is removed.data:
        return hit[1]
    box = bounding_box(removed.data)
    sdf = owned(original.sdf_in(box))
    sdf[removed.data[box]] = original.trunc
    depth = field_depth(PatchedField(original, box, sdf, owned(original.color_in(box))), rig)
    original.cache[key] = (removed.data, depth)
    return depth


def _joined(spec: GridSpec, cand: np.ndarray, pool: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """Bool per voxel of ``cand`` (flat indices): in ``pool`` and 6-connected within it to a ``seeds`` voxel."""
    if not seeds.any() or (seeds == pool).all():
        return seeds
    idx = np.stack(np.unravel_index(cand[pool], spec.shape), axis=1)
    idx -= idx.min(axis=0)
    grid = np.zeros(tuple(idx.max(axis=0) + 1), bool)  # the pool's box
    grid[tuple(idx.T)] = True
    labels, _ = ndimage.label(grid)
    lab = labels[tuple(idx.T)]
    keep = np.isin(lab, np.unique(lab[seeds[pool]]))
    out = np.zeros(len(cand), bool)
    out[np.flatnonzero(pool)[keep]] = True
    return out


def touch_region(edited: Views, original_views: Views, original: Field, masks: np.ndarray, depth_o: np.ndarray,
                 tol: float, block_test=None) -> tuple[np.ndarray, Projection | None]:
    """The touch region T: flat indices of the voxels in some view's user mask that in every view fall in
    the mask or lie hidden behind the original surface, and their projection. Candidates come from the
    hull of the masks and both silhouettes (a voxel can only hide behind the original object, and new
    content lies on the edited one). ``block_test`` drops more blocks (:func:`hull_candidates`)."""
    cand, proj = hull_candidates(original.spec, original_views.rig, any_masks=masks,
                                 all_masks=masks | original_views.silhouette | edited.silhouette,
                                 return_projection=True, block_test=block_test)
    if len(cand) == 0:
        return cand, None
    touch = _touches(proj, masks, depth_o, tol)
    if touch.all():
        return cand, proj
    return cand[touch], proj.subset(touch)


def _touches(proj: Projection, masks: np.ndarray, depth_o: np.ndarray, tol: float) -> np.ndarray:
    """T's condition on top of the hull: in every view in the mask, hidden behind the original surface, or
    off the image."""
    ok = proj.lookup(masks, fill=False)
    d_o = proj.lookup(depth_o, fill=np.inf)
    ok |= proj.depth > d_o + tol  # occluded
    ok |= ~proj.inside
    return ok.all(axis=0)


def in_touch(spec: GridSpec, rig, flat: np.ndarray, masks: np.ndarray, silhouettes: np.ndarray,
             depth_o: np.ndarray, tol: float) -> np.ndarray:
    """Whether each voxel (flat indices) is in T (:func:`touch_region`'s test for given voxels);
    ``silhouettes`` is the union of both views' silhouettes."""
    if len(flat) == 0:
        return np.zeros(0, dtype=bool)
    proj = project_voxels(spec, flat, rig)
    return hull_test(proj, masks, masks | silhouettes) & _touches(proj, masks, depth_o, tol)


def inert_test(original: Field, silhouette_e: np.ndarray, changed_px: np.ndarray, grown_px: np.ndarray,
               depth_o: np.ndarray, tol: float, hidden_adds: bool = False, depth_kept: np.ndarray | None = None):
    """A ``block_test`` for :func:`~preditor3d.voxels.hull_candidates` that keeps the blocks a carving rule
    or the recolouring may change and drops the inert ones.

    A block is inert when none of its voxels lies in the original's band (|sdf| < trunc: then all share
    one side of the surface and none is recoloured) and, bounding every voxel's pixel by the block's
    footprint and its depth by the block's extent in each view: a solid block sees no background of the
    edited views (rule 1) and is never in front of the original surface at an unchanged pixel (rule 2);
    an empty block sees no new silhouette, or is never in front of the original surface at a changed
    pixel (rule 3; with ``hidden_adds`` only the latter, as new matter need not show on new silhouette).
    Conservative: an inert voxel would pass the rules unchanged."""
    spec = original.spec

    def test(bidx: np.ndarray, blocks: Projection, b: int, rad_px: int) -> np.ndarray:
        band, solid = block_sides(original, bidx, b)
        # the footprint's min / max of each image at every block (values off the image are masked by ``on``)
        cover_all, changed_all = (blocks.lookup(footprint_min(m, rad_px), fill=False) for m in (silhouette_e, changed_px))
        changed_any, grown_any = (blocks.lookup(footprint_max(m, rad_px), fill=False) for m in (changed_px, grown_px))
        d_max = blocks.lookup(footprint_max(depth_o, rad_px, cval=-np.inf), fill=-np.inf)
        z_min = blocks.depth - np.sqrt(3) / 2 * b * spec.voxel_size
        on = blocks.inside
        never_front = ~on | (z_min >= d_max - tol)
        solid_inert = (~on | (cover_all & (changed_all | never_front))).all(axis=0)
        if depth_kept is not None and depth_kept is not depth_o:  # rule 3 measures against what stays
            d_max = blocks.lookup(footprint_max(depth_kept, rad_px, cval=-np.inf), fill=-np.inf)
            never_front = ~on | (z_min >= d_max - tol)
        empty_inert = (~on | ~changed_any | never_front).all(axis=0)
        if not hidden_adds:
            empty_inert |= ~(on & grown_any).any(axis=0)
        return band | ~np.where(solid, solid_inert, empty_inert)

    return test


def zone_voxels(spec: GridSpec, zone: tuple[tuple[slice, slice, slice], np.ndarray]) -> np.ndarray:
    """Flat grid indices of a zone's voxels (sorted)."""
    box, mask = zone
    local = np.unravel_index(np.flatnonzero(mask), mask.shape)
    return np.ravel_multi_index(tuple(i + sl.start for i, sl in zip(local, box)), spec.shape)


def _gradient_at(sdf: np.ndarray, flat: np.ndarray) -> np.ndarray:
    """Central-difference gradient of a grid at flat voxel indices only (clamped at the border; on a patch
    whose box holds every neighbour the same as on the whole grid)."""
    idx = np.stack(np.unravel_index(flat, sdf.shape), axis=1)
    grad = np.empty((len(flat), 3), dtype=np.float32)
    for axis in range(3):
        up, dn = idx.copy(), idx.copy()
        up[:, axis] = np.minimum(up[:, axis] + 1, sdf.shape[axis] - 1)
        dn[:, axis] = np.maximum(dn[:, axis] - 1, 0)
        grad[:, axis] = sdf[tuple(up.T)] - sdf[tuple(dn.T)]
    return grad


def _clusters(idx: np.ndarray, size: int) -> list[np.ndarray]:
    """Rows of ``idx`` (N,3 voxel indices) grouped into clusters: voxels in touching blocks of ``size``
    voxels share a cluster, so voxels of different clusters lie more than ``size`` voxels apart along
    some axis."""
    blk = idx // size
    blk -= blk.min(axis=0)
    grid = np.zeros(tuple(blk.max(axis=0) + 1), dtype=bool)
    grid[tuple(blk.T)] = True
    cube = np.ones((3, 3, 3), dtype=bool)
    labels, _ = ndimage.label(grid, cube)
    lab = labels[tuple(blk.T)]
    order = np.argsort(lab, kind="stable")
    return np.split(order, np.flatnonzero(np.diff(lab[order])) + 1)


def _in_zone(spec: GridSpec, flat: np.ndarray, zone: tuple[tuple[slice, slice, slice], np.ndarray] | None
             ) -> np.ndarray:
    """Which flat voxel indices fall in ``zone`` (a box and a bool array over it)."""
    if zone is None or len(flat) == 0:
        return np.zeros(len(flat), dtype=bool)
    box, mask = zone
    idx = np.stack(np.unravel_index(flat, spec.shape), axis=1) - np.array([sl.start for sl in box])
    ok = np.all((idx >= 0) & (idx < np.array(mask.shape)), axis=1)
    out = np.zeros(len(flat), dtype=bool)
    out[ok] = mask[tuple(idx[ok].T)]
    return out


def bounding_box_of(spec: GridSpec, flat: np.ndarray, zone: tuple[tuple[slice, slice, slice], np.ndarray] | None,
                    pad: int = 0) -> tuple[slice, slice, slice] | None:
    """The bounding box of flat voxel indices and of a zone's box, grown by ``pad`` voxels within the grid
    (None if both are empty)."""
    los, his = [], []
    if len(flat):
        idx = np.unravel_index(flat, spec.shape)
        los.append([int(i.min()) for i in idx])
        his.append([int(i.max()) + 1 for i in idx])
    if zone is not None:
        los.append([sl.start for sl in zone[0]])
        his.append([sl.stop for sl in zone[0]])
    if not los:
        return None
    lo, hi = np.maximum(np.min(los, axis=0) - pad, 0), np.minimum(np.max(his, axis=0) + pad, spec.resolution)
    return tuple(slice(int(x), int(y)) for x, y in zip(lo, hi))
