"""Colour of a reconstructed surface from the edited views, shared by every model-free reconstructor.

Each surface voxel (|sdf| < trunc) is moved to its closest surface point p (one step back along the
normal) and looked up in every view that **really sees** p on the reconstructed field:

* p lies on that view's depth map of the field (bilinear over the 2×2 pixels around p's projection,
  within ``tol_voxels`` of the depth map's own accuracy, :func:`~preditor3d.voxels.depth_voxel`), and
  those 2×2 depths are continuous (no depth edge between them);
* no pixel within ``edge_px`` of p's projection shows something in front of p (p does not sit just
  behind an occluding contour, where a 2D edit's colours bleed and pixels show the occluder), and all
  of them show the edited object;
* the view faces the surface (cos of the angle between normal and view ray above ``min_facing``).

The colour is the mean of the views' bilinear colours weighted by cos² of the viewing angle times a
ramp that fades a view out over its last ``fade_px`` pixels before a depth or silhouette edge: the
weights go to zero continuously, so no seam appears where the best view changes. Surface voxels that no
view sees take the inverse-distance mean of their nearest seen neighbours when their surface may have
changed, and keep the original's colour otherwise.

Why carve spilled colour: its test accepted a view when p was within 2 depth voxels of the depth map at
the single pixel p falls in (nearest pixel, no edge test), so the surface of a thin leg just behind an
added cylinder, or beside its contour, read the cylinder's pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from .._parallel import threads
from ..types import Field, GridSpec, PatchedField, Views
from ..voxels import depth_voxel, field_depth, project

Zone = tuple[tuple[slice, slice, slice], np.ndarray]


@dataclass(frozen=True)
class ColorConfig:
    """How a reconstructed surface takes its colour from the views."""

    tol_voxels: float = 1.0
    """A view sees p when p is within this many depth voxels of its depth map (bilinear)."""
    edge_px: int = 2
    """p must be at least this many pixels from any pixel that shows something in front of it."""
    fade_px: float = 3.0
    """A view's weight ramps from 0 to 1 over this many pixels from its depth and silhouette edges."""
    min_facing: float = 0.15
    """Views seeing the surface at a more grazing angle (cosine) than this are not used."""
    neighbours: int = 4
    """Unseen voxels average this many nearest seen ones (inverse distance)."""
    changed: float = 0.15
    """A pixel whose colour differs from the original view's by more than this (any channel) changed."""
    gone_margin: float = 2.0
    """Unseen voxels of the part that goes away take their neighbours' colour when further than this many
    voxels from the surface of what stays (M_i's edge, as imprecise as the 2D masks, may hold some of it)."""

    def __post_init__(self) -> None:
        if self.tol_voxels <= 0 or self.edge_px < 0 or self.fade_px < 0 or not 0 <= self.min_facing < 1 \
                or self.neighbours < 1 or self.gone_margin < 0:
            raise ValueError(f"invalid colour settings: {self}")


def paint_surface(field: PatchedField, original: Field, views: Views, voxels: np.ndarray,
                  config: ColorConfig = ColorConfig(), changed: np.ndarray | Zone | None = None,
                  original_views: Views | None = None, gone: np.ndarray | None = None) -> np.ndarray:
    """Colour the surface voxels among ``voxels`` (flat indices; any outside ``field.box`` are skipped)
    from ``views``, writing into ``field.patch_color``. ``changed``: voxels whose surface may be new (flat
    indices, or carving's (box, bool array) zone): unseen ones there whose distance moved by more than a
    voxel take their seen neighbours' colour, and so do unseen ones that every view shows changed (pixel
    colour differs from ``original_views``' by more than ``config.changed``, when given: what the
    original showed there is gone); unseen ones in ``gone`` (an A³ bool grid: M_i, the part that goes
    away) more than ``config.gone_margin`` voxels from the surface of what stays (a new box's top, seen
    by no view, kept the purple of the antenna ball it replaced; M_i's edge is only as precise as the
    2D masks, so the head's top beside the box keeps its own colour); other unseen ones keep the
    original's. Returns the flat indices of the voxels coloured from a view."""
    spec = field.spec
    voxels = np.asarray(voxels, dtype=np.int64)
    idx = np.stack(np.unravel_index(voxels, spec.shape), axis=1)
    voxels = voxels[np.all((idx >= [sl.start for sl in field.box]) & (idx < [sl.stop for sl in field.box]), axis=1)]
    if len(voxels) == 0:
        return voxels
    vox = voxels[np.abs(field.sdf_in(field.box).reshape(-1)[_local(spec, field.box, voxels)]) < field.trunc]
    if len(vox) == 0:
        return vox
    pts, normal = surface_points(field, vox)
    rgb, weight = view_colors(field, views, pts, normal, config)
    total = weight.sum(axis=0)
    seen = total > 0
    patch = field.patch_color.reshape(-1, 3)
    out = np.einsum("np,npc->pc", weight[:, seen], rgb[:, seen]) / total[seen, None]
    patch[_local(spec, field.box, vox[seen])] = out
    unseen = vox[~seen]
    if len(unseen) and seen.any():
        loc = _local(spec, field.box, unseen)
        before = original.sdf_in(field.box).reshape(-1)[loc]
        after = field.sdf_in(field.box).reshape(-1)[loc]
        # New surface: the original had none here, or the edit moved it (in the changed zone). An unseen
        # voxel of the original surface keeps its colour (a neighbour may be another object's).
        fresh = (np.abs(before) >= original.trunc) | (
            _in_changed(spec, unseen, changed) & (np.abs(after - before) > spec.voxel_size))
        if original_views is not None:
            diff = np.abs(views.rgb - original_views.rgb).max(axis=-1) > config.changed
            diff |= views.silhouette != original_views.silhouette
            proj = project(spec.flat_centers(unseen), views.rig)
            fresh |= proj.lookup(diff, fill=True).all(axis=0) & proj.inside.any(axis=0)
        if gone is not None:
            fresh |= _gone_from_what_stays(field, original, unseen, gone, config.gone_margin)
        unseen = unseen[fresh]
        if len(unseen):
            src = vox[seen]
            k = min(config.neighbours, len(src))
            d, nn = cKDTree(spec.flat_centers(src)).query(spec.flat_centers(unseen), k=k, workers=threads())
            d, nn = d.reshape(len(unseen), k), nn.reshape(len(unseen), k)
            w = 1.0 / np.maximum(d, 1e-9)
            col = np.einsum("pk,pkc->pc", w, out[nn]) / w.sum(axis=1, keepdims=True)
            patch[_local(spec, field.box, unseen)] = col
    return vox[seen]


def _gone_from_what_stays(field: PatchedField, original: Field, flat: np.ndarray, gone: np.ndarray,
                          margin: float) -> np.ndarray:
    """Which voxels (flat grid indices inside ``field.box``) are in ``gone`` and further than ``margin``
    voxels from the original's inner surface voxels outside ``gone`` (exact distance transform over the box)."""
    gone = np.asarray(gone, dtype=bool)
    inside = gone.ravel()[flat]
    if not inside.any():
        return inside
    box = field.box
    sdf = original.sdf_in(box)
    stays = (sdf < 0) & (sdf > -original.trunc) & ~gone[box]  # its surface voxels, inside (outside lies
    # the surface band of the part that goes, which M_i need not hold)
    if stays.any():
        far = ndimage.distance_transform_edt(~stays) > margin
        inside &= far.reshape(-1)[_local(original.spec, box, flat)]
    return inside


def surface_points(field: Field, vox: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest surface points (P,3) of surface voxels (one step back along the normal) and unit normals."""
    spec = field.spec
    box = field.box if isinstance(field, PatchedField) else tuple(slice(0, n) for n in spec.shape)
    sdf = field.sdf_in(box)
    idx = np.stack(np.unravel_index(vox, spec.shape), axis=1) - np.array([sl.start for sl in box])
    grad = np.empty((len(vox), 3), np.float32)
    for axis in range(3):
        up, dn = idx.copy(), idx.copy()
        up[:, axis] = np.minimum(up[:, axis] + 1, sdf.shape[axis] - 1)
        dn[:, axis] = np.maximum(dn[:, axis] - 1, 0)
        grad[:, axis] = sdf[tuple(up.T)] - sdf[tuple(dn.T)]
    normal = grad / np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-12)
    pts = spec.flat_centers(vox) - sdf[tuple(idx.T)][:, None] * normal
    return pts, normal


def view_colors(field: Field, views: Views, pts: np.ndarray, normal: np.ndarray,
                config: ColorConfig = ColorConfig()) -> tuple[np.ndarray, np.ndarray]:
    """Per view the bilinear colour (N,P,3) at each surface point and its weight (N,P) (0: the view does
    not see the point; see the module docstring)."""
    rig = views.rig
    n, (h, w) = len(rig), rig.size
    depth = field_depth(field, rig)
    tol = config.tol_voxels * depth_voxel(field.spec)
    sil = views.silhouette
    rgb = np.zeros((n, len(pts), 3), np.float32)
    weight = np.zeros((n, len(pts)), np.float32)
    for k, cam in enumerate(rig):
        uv, d = cam.project(pts)
        x, y = uv[:, 0] - 0.5, uv[:, 1] - 0.5  # pixel-centre coordinates
        x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
        ok = (d > 0) & (x0 >= 0) & (y0 >= 0) & (x0 + 1 < w) & (y0 + 1 < h)
        x0, y0 = np.clip(x0, 0, w - 2), np.clip(y0, 0, h - 2)
        fx, fy = np.clip(x - x0, 0, 1), np.clip(y - y0, 0, 1)
        dk = depth[k]
        quad = np.stack([dk[y0, x0], dk[y0, x0 + 1], dk[y0 + 1, x0], dk[y0 + 1, x0 + 1]])
        finite = np.isfinite(quad).all(axis=0)
        q = np.where(np.isfinite(quad), quad, 0.0)
        d_bil = (q[0] * (1 - fx) + q[1] * fx) * (1 - fy) + (q[2] * (1 - fx) + q[3] * fx) * fy
        continuous = finite & (q.max(axis=0) - q.min(axis=0) <= 2 * tol + _slope_allowance(cam, d))
        on = ok & continuous & (np.abs(d - d_bil) <= tol + 0.5 * _slope_allowance(cam, d))
        # No occluder within edge_px of p: the window's nearest depth is not in front of p.
        near = _min_filter(dk, config.edge_px)
        row, col = np.clip(np.round(y).astype(np.int64), 0, h - 1), np.clip(np.round(x).astype(np.int64), 0, w - 1)
        on &= near[row, col] >= d - tol - _slope_allowance(cam, d) * (config.edge_px + 1)
        on &= _erode(sil[k], 1)[row, col]
        to_cam = cam.position[None, :] - pts
        to_cam /= np.linalg.norm(to_cam, axis=1, keepdims=True)
        facing = np.einsum("pc,pc->p", to_cam, normal)
        on &= facing > config.min_facing
        if not on.any():
            continue
        fade = _edge_distance(dk, sil[k], tol, cam, config.fade_px)
        img = views.rgb[k]
        c = ((img[y0, x0] * (1 - fx)[:, None] + img[y0, x0 + 1] * fx[:, None]) * (1 - fy)[:, None]
             + (img[y0 + 1, x0] * (1 - fx)[:, None] + img[y0 + 1, x0 + 1] * fx[:, None]) * fy[:, None])
        rgb[k] = c
        weight[k] = np.where(on, facing ** 2 * fade[row, col], 0.0)
    return rgb, weight


def _slope_allowance(cam, d: np.ndarray) -> np.ndarray:
    """How far the depth of a surface seen at 70° can change across one pixel at depth ``d``."""
    return d / cam.focal * 2.75


def _min_filter(depth: np.ndarray, r: int) -> np.ndarray:
    if r <= 0:
        return depth
    return ndimage.minimum_filter(depth, size=2 * r + 1, mode="nearest")


def _erode(mask: np.ndarray, r: int) -> np.ndarray:
    return ndimage.binary_erosion(mask, np.ones((3, 3), bool), iterations=r, border_value=0) if r > 0 else mask


def _edge_distance(depth: np.ndarray, sil: np.ndarray, tol: float, cam, fade_px: float) -> np.ndarray:
    """(H,W) ramp in [0,1]: 0 at a silhouette or depth edge of the view, 1 from ``fade_px`` pixels on."""
    if fade_px <= 0:
        return np.ones(depth.shape, np.float32)
    finite = np.where(np.isfinite(depth), depth, np.inf)
    jump = np.zeros(depth.shape, bool)
    allowance = 2 * tol + float(np.nanmedian(np.where(np.isfinite(depth), depth, np.nan))) / cam.focal * 2.75 \
        if np.isfinite(depth).any() else 0.0
    for axis in (0, 1):
        with np.errstate(invalid="ignore"):
            a = np.diff(finite, axis=axis)
        big = ~(np.abs(a) <= allowance)  # inf − inf (nan) and jumps both count
        sl0 = [slice(None)] * 2
        sl1 = [slice(None)] * 2
        sl0[axis], sl1[axis] = slice(0, -1), slice(1, None)
        jump[tuple(sl0)] |= big
        jump[tuple(sl1)] |= big
    edge = jump | ~sil
    dist = ndimage.distance_transform_edt(~edge)
    return np.clip(dist / fade_px, 0.0, 1.0).astype(np.float32)


def _local(spec: GridSpec, box: tuple[slice, slice, slice], flat: np.ndarray) -> np.ndarray:
    """Flat grid indices → flat indices into the box's C-order sub-array."""
    idx = np.unravel_index(flat, spec.shape)
    shape = tuple(sl.stop - sl.start for sl in box)
    return np.ravel_multi_index(tuple(i - sl.start for i, sl in zip(idx, box)), shape)


def _in_changed(spec: GridSpec, flat: np.ndarray, changed: np.ndarray | Zone | None) -> np.ndarray:
    """Which voxels (flat grid indices) are among ``changed`` (flat indices, or a (box, bool array) zone,
    looked up in place: a large zone is millions of voxels)."""
    if changed is None or len(flat) == 0:
        return np.zeros(len(flat), dtype=bool)
    if isinstance(changed, tuple):
        box, mask = changed
        idx = np.stack(np.unravel_index(flat, spec.shape), axis=1) - np.array([sl.start for sl in box])
        ok = np.all((idx >= 0) & (idx < np.array(mask.shape)), axis=1)
        out = np.zeros(len(flat), dtype=bool)
        out[ok] = mask[tuple(idx[ok].T)]
        return out
    return np.isin(flat, np.asarray(changed, dtype=np.int64))
