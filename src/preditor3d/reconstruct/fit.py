"""Model-free reconstruction that goes past the visual hull: ``fit``.

Silhouette carving (:mod:`.carve`) returns the visual hull of the edited views: the largest shape whose
silhouettes match. Four near-horizontal views make a sphere a rounded box (its horizontal slices are
squares), a vertical cylinder a square prism. ``fit`` starts from a hull H that also holds the new
matter hanging in front of the original in every view (carving with ``hidden_adds``: the lower half of
a new head in front of the body), and then takes the *smoothest* shape inside H whose silhouettes are
still those of the edited views:

1. **Inscribed ellipses and largest discs.** Every new voxel x of H (solid in H, empty in the original)
   is measured in its piece of its horizontal slice (the new part of H there). Four views around the
   vertical axis bound that piece by a rectangle, and the roundest shape that fills a rectangle is its
   inscribed ellipse: ρ_e(x) = 1 inside it, 1/√q outside (q: the offset from the centre in
   half-widths). Where the original bites into the piece, its bounding rectangle overstates it, so x
   is also measured by the largest disc inside the piece that holds x (the slice's *opening
   function*: one Euclidean distance transform per radius level), as a share of the piece's largest
   disc: ρ_d(x). ρ = min(ρ_e, ρ_d) is 1 on each piece's inscribed ellipse within its discs, less
   towards its corners. An upright sphere, cylinder, cone, ellipsoid or torus is a stack of such
   slices, and so is what is left of it. The pieces stay out of the original's volume, so a thick body
   cannot lend its width to the hull's phantom next to it (the skirt that every view sees hidden behind
   an added ball). ``prior`` picks ρ_e or ρ_d alone, or the radius of the largest 3D ball (``balls``:
   exact on spheres, rounder on cones and cylinder ends).
2. **Silhouette radius.** Each pixel p that shows new content in an edited view (new silhouette, or a
   changed colour) needs one new voxel on its ray in front of the original surface: the largest ρ it
   allows is r(p) = max ρ over those voxels. A voxel's threshold τ(x) is the smallest r(p) over the
   views in which it can be what the pixel shows.
3. **Keep** the new voxels with ρ(x) ≥ τ(x) (the voxel achieving r(p) always passes, so every
   new-content pixel keeps a voxel, fragments aside): each slice is its inscribed ellipse, grown only
   where a view's silhouette needs a corner or an edge. A new voxel that no view can show (hidden behind the original in
   every view that would see it) has no evidence and goes too. Voxels the original holds are kept,
   except those of the part that goes away (``removed``: M_i, which the pipeline lifts before
   reconstructing, with the hidden rest of the mesh pieces the edit takes away: the far side of a
   replaced wheel): they are shaped like new ones and judged against the depth of what stays, so a
   cone that replaces a wider box head is a cone, not the box's corners. The hull H itself is told
   ``removed`` too: new matter may stand where the old part was, also where the old part hid it (a
   sphere replacing a box head). Nothing grows outside H. A piece of the kept new matter that floats
   free of everything that stays and holds under 5 % of it goes (``fragment_share``): a few pixels the
   hull's phantom explained better than the part did (loose bits beside a cone replacing a wheel).
4. The signed distance is re-computed from the new occupancy near the changed voxels (distance
   transforms per cluster of changes, Gaussian-smoothed, :func:`.carve.resample_sdf`); colour comes from
   :func:`.color.paint_surface` (visibility against the reconstructed field, view-angle weights, no
   spill).

An edit that changes (almost) no silhouette inside the masks, a recolour, has no new shape to fit: its
result is carving's, bit for bit (``reshape_min_change``). The hull is carving's occupancy alone
(:meth:`.carve.CarveReconstructor.carving`): its distance and colours would be thrown away.

Why this and not an SDF optimised against silhouette losses with a curvature prior: four views give
silhouettes only, and the usual minimal-surface prior under silhouette constraints degenerates (the
least-area shape inside a sphere's hull that keeps its silhouettes is a thin diagonal sheet; Kolev and
Cremers need a volume term against it), while a Willmore-type prior that does prefer the sphere is a
stiff fourth-order flow. The inscribed-ellipse prior is what "as round as the silhouettes allow" means
for views around a vertical axis: per slice, the four views bound a near-rectangle and its inscribed
ellipse is the roundest shape that fills it; direct (a few distance transforms, no iterations to
converge, numpy/scipy only; about 1 s at A = 128). It cannot create concavities no silhouette shows (a
torus's hole seen by no view stays filled), and it rounds boxes that the hull had right (four views
cannot tell a box's slice from its inscribed ellipse's).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy import ndimage

from ..fields.grid import bounding_box
from ..types import Field, GridSpec, Mask3D, PatchedField, UserMasks, Views, owned
from ..voxels import (
    mark_edited,
    project,
)
from .carve import (
    CarveReconstructor,
    bounding_box_of,
    kept_depth,
    resample_sdf,
    toggled,
    zone_box_of,
)
from .color import ColorConfig, paint_surface

Box = tuple[slice, slice, slice]


def _hull() -> CarveReconstructor:
    """Carving's rules with hidden adds: ``fit`` takes its occupancy alone (:meth:`~.carve.CarveReconstructor.carving`)."""
    return CarveReconstructor(paint="none", hidden_adds=True)


@dataclass
class FitReconstructor:
    """``fit`` backend: carving's visual hull reduced to its silhouette-constrained largest-ball shape."""

    max_radius_voxels: float = 24.0
    """Largest ball radius (voxels) considered; bigger balls change nothing at the sizes of an edit."""
    smooth: float = 0.75
    """Gaussian sigma (voxels) on the distance transform of the new occupancy."""
    prior: Literal["slices", "discs", "ellipses", "balls"] = "slices"
    """``slices``: each piece of a horizontal slice is the ellipse inscribed in its bounding rectangle,
    within its largest discs (the lesser of ``ellipses`` and ``discs``); ``discs``: the largest discs of
    each piece, its largest counting fully; ``ellipses``: the inscribed ellipses alone; ``balls``: the
    largest 3D balls (exact on spheres, rounds cones and cylinder ends). Issue 10's note has all four."""
    ball_tol: float = 0.0
    """Voxels within this much (voxels) beyond a ball's radius still count as in it (digital staircase)."""
    slack: float = 1.0
    """A voxel goes when its ρ is below ``slack``·τ (< 1 keeps more of the hull near cuts and contacts)."""
    keep_unseen: bool = False
    """Keep new voxels that no view can show (True) or drop them as unsupported (False)."""
    own_balls: bool = True
    """Fit balls inside the new part alone (True) or inside the whole hull, original included (False)."""
    tol_voxels: float = 2.0
    """Depth tolerance (voxels) for "in front of the original surface"."""
    reshape_removed: bool = True
    """Shape the hull's voxels of the part that goes away (``removed``) like new ones (True), or keep
    every voxel of the original that the hull keeps (False; as before ``removed`` was passed)."""
    reshape_min_change: float = 0.02
    """The share of the original's silhouette pixels inside the user masks that the edit must change
    (gained or lost) for it to bring a new shape. Below it (a recolour, perhaps with a speck of collateral
    damage) fit has nothing to shape and the result is carving's (``carving``, exactly); at or above it
    the part that goes away is reshaped like new matter. Reshaping a recoloured robot body for its
    speck (24 new voxels) took it from 0.52 to 4.4 ×10⁻³ Chamfer."""
    fragment_share: float = 0.05
    """A piece of the kept new matter that touches nothing that stays (a fragment floating beside the new
    part, where the hull's phantom explained a few pixels better than the part did) is dropped when it
    holds less than this share of the kept new voxels; 0 keeps every one."""
    carving: CarveReconstructor = field(default_factory=CarveReconstructor)
    """The reconstruction of an edit that changes no shape (below ``reshape_min_change``)."""
    carve: CarveReconstructor = field(default_factory=_hull)
    """The hull it starts from (its rules only: the distance and colour are fit's own)."""
    color: ColorConfig = field(default_factory=ColorConfig)
    """How the new surface is coloured."""

    def reconstruct(self, edited: Views, original_views: Views, original: Field, user_masks: np.ndarray,
                    removed: Mask3D | None = None) -> Field:
        """``removed``: the part that goes away (M_i lifted on the original before the reconstruction);
        its voxels in the hull are shaped like new ones, so a new part takes the old one's place only as
        far as its silhouettes need (a cone replacing a wider box head is a cone, not the box's corners)."""
        original_views.check_matches(edited)
        masks = np.asarray(UserMasks.of(user_masks, original_views, allow_empty=True))
        if _silhouette_change(edited, original_views, masks) < self.reshape_min_change:
            return self.carving.reconstruct(edited, original_views, original, masks, removed=removed)
        c = self.carve.carving(edited, original_views, original, masks, removed=removed)
        if c is None:
            return original
        spec, rig, cand = original.spec, original_views.rig, c.touch
        hull_flip = c.flip

        def occ_hull(b: Box) -> np.ndarray:
            """The hull's occupancy over a box: the original's, carving's flips toggled."""
            return toggled(original.sdf_in(b) < 0, hull_flip, b, spec)

        box = _union_box(spec, [_box_of(cand, spec)], pad=1)  # T holds every flip
        occ_h = occ_hull(box)
        occ_o = original.sdf_in(box) < 0
        new = occ_h & ~occ_o
        depth_kept = c.depth_o
        if removed is not None and self.reshape_removed:
            going = occ_h & occ_o & removed.data[box]
            # the old part's voxels are free, what stays is seen past them: where the edit changes the shape
            # (not a recolour with a speck of collateral damage, which would reshape the whole part)
            if going.any():  # (the edit changes the shape: see reshape_min_change)
                new = new | going
                depth_kept = kept_depth(original, removed, rig)
        occ = occ_h
        if new.any():
            occ = self._largest_balls(occ_hull, original, edited, original_views, depth_kept, box, new)
        local = np.flatnonzero(occ != occ_o)
        flip = np.ravel_multi_index(tuple(i + sl.start for i, sl in zip(np.unravel_index(local, occ.shape), box)),
                                    spec.shape)
        # Field_e = Field_i plus a box holding T, the re-distanced zone and one voxel for gradients.
        zone_box = zone_box_of(spec, original.trunc, flip) if len(flip) else None
        out_box = bounding_box_of(spec, cand, None if zone_box is None else (zone_box, None), pad=1)
        sdf = owned(original.sdf_in(out_box))
        color = owned(original.color_in(out_box))
        zone = None
        if len(flip):  # the distance of the new occupancy, per cluster of flips
            zone = resample_sdf(sdf, out_box, original, flip, zone_box, smooth=self.smooth)
        result = PatchedField(original, out_box, sdf, color)
        vox = cand if zone is None else _union_sorted(spec, out_box, cand, zone)
        paint_surface(result, original, edited, vox, self.color, changed=zone, original_views=original_views,
                      gone=None if removed is None else removed.data)
        return mark_edited(result, original, out_box)

    # ------------------------------------------------------------------------------ step 1–3
    def _largest_balls(self, occ_hull, original: Field, edited: Views, original_views: Views,
                       depth_kept: np.ndarray, box: Box, removable: np.ndarray) -> np.ndarray:
        """The hull's occupancy over ``box`` without the ``removable`` voxels that no silhouette needs;
        ``occ_hull(box)`` gives the hull's occupancy over a box; ``depth_kept`` is the depth of what stays
        fixed (the original, less the part that goes away)."""
        spec = original.spec
        nbox = bounding_box(removable)
        ext = max(sl.stop - sl.start for sl in nbox)
        r_cap = float(min(self.max_radius_voxels, max(2.0, 0.5 * ext)))
        # Balls inside the new part need only its box; balls of the whole hull may come from 2·r_cap away.
        pad = 2 if self.own_balls else int(np.ceil(2 * r_cap)) + 2
        lo = [sl.start + n.start for sl, n in zip(box, nbox)]
        hi = [sl.start + n.stop for sl, n in zip(box, nbox)]
        wbox = tuple(slice(max(a - pad, 0), min(b + pad, spec.resolution)) for a, b in zip(lo, hi))
        occ_w = occ_hull(wbox)
        inner = tuple(slice(max(b.start, w.start), min(b.stop, w.stop)) for b, w in zip(box, wbox))
        in_box = tuple(slice(i.start - b.start, i.stop - b.start) for i, b in zip(inner, box))
        in_w = tuple(slice(i.start - w.start, i.stop - w.start) for i, w in zip(inner, wbox))
        rem_w = np.zeros(occ_w.shape, bool)
        rem_w[in_w] = removable[in_box]  # removable voxels lie in ``box`` and in ``nbox`` ⊂ ``wbox``
        # Balls inside the removable part only: a thick original body must not lend its big balls to the
        # hull's phantom next to it (the skirt that every view sees hidden behind the new part).
        solid = occ_w & rem_w if self.own_balls else occ_w
        occ_w &= self._keep(self._radius(solid, r_cap), occ_w, rem_w, wbox, edited, original_views, depth_kept,
                            original)
        if self.fragment_share > 0:
            occ_w &= ~fragments(occ_w, rem_w, self.fragment_share)
        out = occ_hull(box)
        out[in_box] = occ_w[in_w]
        return out

    def _radius(self, solid: np.ndarray, r_cap: float) -> np.ndarray:
        """ρ per voxel of ``solid`` for the prior. ``discs``: the disc radius as a share of the largest
        disc in the voxel's own piece of its horizontal slice, so that a dome's small top slices count as
        fully as its wide middle ones (in voxels, a ray through a dome's top is explained by a wider slice
        behind it and the cap goes: measured 0.85 of carving's Chamfer against 0.67). ``slices``: the
        lesser of that and :func:`slice_ellipses`: the ellipse gives an elongated piece its shape (the
        discs alone leave a stadium), the discs keep a piece that the original bites into from taking
        the bitten corner (its bounding rectangle's ellipse alone would)."""
        if self.prior == "ellipses":
            return slice_ellipses(solid)
        if self.prior == "balls":
            return opening_radius(solid, r_cap, tol=self.ball_tol)
        rho = opening_radius(solid, r_cap, slices=True, tol=self.ball_tol)
        labels, n = _slice_pieces(solid)
        if n == 0:
            return rho
        top = np.asarray(ndimage.maximum(rho, labels, index=np.arange(1, n + 1)), np.float32)
        out = np.zeros_like(rho)
        out[solid] = rho[solid] / np.maximum(top[labels[solid] - 1], 1e-6)
        return out if self.prior == "discs" else np.minimum(out, slice_ellipses(solid, (labels, n)))

    def _keep(self, rho: np.ndarray, occ_w: np.ndarray, removable: np.ndarray, wbox: Box, edited: Views,
              original_views: Views, depth_fixed: np.ndarray, original: Field) -> np.ndarray:
        """Bool over ``wbox``: False on the removable voxels whose ρ is below their threshold τ."""
        spec, h = original.spec, original.spec.voxel_size
        rig = edited.rig
        n, (ht, wd) = len(rig), rig.size
        cand = np.flatnonzero(removable & occ_w)
        keep = np.ones(occ_w.shape, bool)
        if len(cand) == 0:
            return keep
        idx = np.stack(np.unravel_index(cand, occ_w.shape), axis=1) + np.array([sl.start for sl in wbox])
        proj = project(spec.centers(idx), rig)
        d_fixed = proj.lookup(depth_fixed, fill=np.inf)
        sil_e, sil_o = edited.silhouette, original_views.silhouette
        changed_px = np.abs(edited.rgb - original_views.rgb).max(axis=-1) > self.carve.color_threshold
        new_px = sil_e & (~sil_o | changed_px)
        # A removable voxel can be what a new-content pixel shows when no fixed surface lies in front of it.
        can_show = proj.inside & proj.lookup(new_px, fill=False) & (proj.depth < d_fixed + self.tol_voxels * h)
        rho_c = rho.ravel()[cand].astype(np.float32)
        pix = proj.pixel(ht, wd)
        r_img = np.zeros(n * ht * wd, np.float32)  # r(p): the largest ρ that can show at each pixel
        np.maximum.at(r_img, pix[can_show], np.broadcast_to(rho_c, can_show.shape)[can_show])
        tau = np.where(can_show, r_img[pix], np.inf).min(axis=0)
        # A voxel no view can show is left as the hull has it (no view says anything about it).
        drop = rho_c < self.slack * tau - 1e-6
        if self.keep_unseen:
            drop &= np.isfinite(tau)
        keep.ravel()[cand[drop]] = False
        return keep

def fragments(occ: np.ndarray, new: np.ndarray, share: float) -> np.ndarray:
    """Bool over ``occ``'s box: the pieces of ``occ`` (26-connected) made of ``new`` voxels alone that touch
    neither a voxel that stays (``occ & ~new``) nor the box's faces (beyond which they may join one), and
    hold fewer than ``share`` of the ``new`` voxels of ``occ``."""
    labels, n = ndimage.label(occ, structure=np.ones((3, 3, 3), bool))
    out = np.zeros(occ.shape, bool)
    if n <= 1:
        return out
    size = np.bincount(labels.ravel(), minlength=n + 1)
    attached = np.bincount(labels[occ & ~new], minlength=n + 1) > 0
    for axis in range(3):
        for end in (0, -1):
            attached[np.unique(np.take(labels, end, axis=axis))] = True
    attached[0] = True
    drop = ~attached & (size < share * int((occ & new).sum()))
    if drop.any():
        out = drop[labels]
    return out


def _slice_pieces(solid: np.ndarray) -> tuple[np.ndarray, int]:
    """Labels of the pieces of each horizontal (y) slice of ``solid`` (4-connected in the slice)."""
    flat = np.zeros((3, 3, 3), bool)
    flat[:, 1, :] = ndimage.generate_binary_structure(2, 1)
    return ndimage.label(solid, structure=flat)


def slice_ellipses(solid: np.ndarray, pieces: tuple[np.ndarray, int] | None = None) -> np.ndarray:
    """ρ per voxel of ``solid``: 1 inside the ellipse inscribed in the bounding rectangle of its piece of
    its horizontal slice, 1/√q outside, q = (dx/a)² + (dz/b)² the offset from the rectangle's centre in
    half-widths (a, b, voxel faces included). Four views around the vertical axis bound each slice of
    the hull by such a rectangle, and its inscribed ellipse is the roundest shape that fills it.
    ``pieces``: :func:`_slice_pieces` of ``solid``, where the caller has them."""
    labels, n = _slice_pieces(solid) if pieces is None else pieces
    rho = np.zeros(solid.shape, np.float32)
    if n == 0:
        return rho
    idx = np.nonzero(solid)
    lab = labels[idx] - 1
    centre, half = [], []
    for axis in (0, 2):
        c = idx[axis].astype(np.float64)
        lo, hi = np.full(n, np.inf), np.full(n, -np.inf)
        np.minimum.at(lo, lab, c)
        np.maximum.at(hi, lab, c)
        centre.append((lo + hi) / 2)
        half.append((hi - lo) / 2 + 0.5)
    q = sum(((idx[axis] - centre[k][lab]) / half[k][lab]) ** 2 for k, axis in enumerate((0, 2)))
    rho[idx] = np.sqrt(1.0 / np.maximum(q, 1.0)).astype(np.float32)
    return rho


def opening_radius(solid: np.ndarray, r_max: float, slices: bool = False, tol: float = 1.0) -> np.ndarray:
    """ρ (voxels) per voxel of a bool grid: the radius of the largest ball inside ``solid`` (voxel centres
    strictly closer to its centre than its radius) that holds the voxel; 0 off ``solid``.

    With D the distance of each voxel to the nearest empty one, the balls of radius r that fit are
    centred on {D ≥ r}; their union is the voxels closer than r to that set (one distance transform per
    radius level: steps of ½ voxel up to 4, then 1/8 of the radius, up to ``r_max``). ``tol`` (voxels)
    widens each ball for the solid voxels only, so that the staircase of a digital sphere (a voxel
    poking out of the round surface) does not count as a corner."""
    sampling = (1.0, 1e6, 1.0) if slices else None  # slices: discs in each horizontal (y) plane
    d = ndimage.distance_transform_edt(solid, sampling=sampling)
    rho = np.zeros(solid.shape, np.float32)
    rho[solid] = 1.0  # a voxel is its own ball of radius 1
    for r in _levels(min(float(d.max()), r_max)):
        centres = d >= r
        if not centres.any():
            break
        # The balls lie within r + tol of their centres: the transform runs in the centres' box grown by
        # that much, which holds every centre (so its distances are exact there) and shrinks as r grows.
        grow = int(np.ceil(r + tol)) + 1
        reach = [0 if slices and axis == 1 else grow for axis in range(3)]
        crop = tuple(_span(centres.any(axis=tuple(a for a in range(3) if a != axis)), reach[axis])
                     for axis in range(3))
        inside = ndimage.distance_transform_edt(~centres[crop], sampling=sampling) < r + tol
        rho[crop][inside & solid[crop]] = r
    return rho


def _span(hit: np.ndarray, pad: int) -> slice:
    """The slice from the first to the last True of a 1D bool array, grown by ``pad`` within it."""
    idx = np.flatnonzero(hit)
    return slice(max(int(idx[0]) - pad, 0), min(int(idx[-1]) + 1 + pad, len(hit)))


def _levels(r_max: float) -> list[float]:
    out, r = [], 1.5
    while r <= r_max + 1e-9:
        out.append(r)
        r += 0.5 if r < 4 else max(0.5, round(r / 8 * 2) / 2)
    return out


def _silhouette_change(edited: Views, original_views: Views, masks: np.ndarray) -> float:
    """Pixels whose silhouette the edit changed inside the masks, as a share of the original's there."""
    inside = original_views.silhouette & masks
    return float(((edited.silhouette != original_views.silhouette) & masks).sum() / max(int(inside.sum()), 1))


def _union_sorted(spec: GridSpec, box: Box, flat: np.ndarray, zone: tuple[Box, np.ndarray]) -> np.ndarray:
    """Sorted flat grid indices of the voxels in ``flat`` or in ``zone``, both inside ``box`` (a bool
    array over the box: np.union1d sorts millions of indices on a large recolour)."""
    mark = np.zeros(tuple(sl.stop - sl.start for sl in box), bool)
    lo = np.array([sl.start for sl in box])
    mark[tuple(np.stack(np.unravel_index(flat, spec.shape), axis=1).T - lo[:, None])] = True
    zbox, zmask = zone
    mark[tuple(slice(z.start - b.start, z.stop - b.start) for z, b in zip(zbox, box))] |= zmask
    local = np.unravel_index(np.flatnonzero(mark), mark.shape)
    return np.ravel_multi_index(tuple(i + o for i, o in zip(local, lo)), spec.shape)


def _box_of(flat: np.ndarray, spec: GridSpec) -> Box:
    idx = np.unravel_index(flat, spec.shape)
    return tuple(slice(int(i.min()), int(i.max()) + 1) for i in idx)


def _union_box(spec: GridSpec, boxes: list[Box], pad: int = 0) -> Box:
    lo = np.maximum(np.min([[sl.start for sl in b] for b in boxes], axis=0) - pad, 0)
    hi = np.minimum(np.max([[sl.stop for sl in b] for b in boxes], axis=0) + pad, spec.resolution)
    return tuple(slice(int(a), int(b)) for a, b in zip(lo, hi))
