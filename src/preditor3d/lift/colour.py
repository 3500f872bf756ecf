"""Colour-coded lifting, the paper's Sec. 3.3: the 2D regions are painted in a preset colour on the views,
the painted views are reconstructed with the run's own reconstructor, and the 3D masks are the voxels
whose reconstructed colour lies within a threshold of that preset colour.

M_i comes from the original views with ``regions.original`` painted (reconstructed over Field_i), M_e
from the edited views with ``regions.edited`` painted. Colour lives on the surface band only, so a voxel
inside the object (or in the band) belongs to a mask when its nearest band voxel is painted: a removed
part's volume follows its painted surface. The paper paints green; a preset that the object itself
shows would mark the object's own pixels, so by default the preset is the one of :data:`PRESETS`
farthest from every colour in the views (green unless the object is green).

The alternative, :func:`preditor3d.lift.lift`, lifts by visibility; both return (M_i, M_e).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
from scipy import ndimage

from ..types import Field, Mask3D, Regions2D, Views
from ..voxels import edited_box

#: Preset colours (sRGB), in order of preference: the paper's green first.
PRESETS: tuple[tuple[float, float, float], ...] = (
    (0.0, 1.0, 0.0), (1.0, 0.0, 1.0), (0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.0, 1.0, 1.0))
#: A voxel is painted when its colour is within this (sRGB, Euclidean) of the preset.
DEFAULT_THRESHOLD = 0.35
#: Region masks are grown by this many pixels before painting (the reconstruction's colour at the
#: region's rim blends views; a slightly larger paint keeps the rim's voxels inside the mask).
GROW_PX = 1


class _Reconstructor(Protocol):
    def reconstruct(self, edited: Views, original_views: Views, original: Field, user_masks: np.ndarray) -> Field:
        ...


def lift_colour(field_i: Field, field_e: Field, regions: Regions2D, views_i: Views, views_e: Views,
                reconstructor: _Reconstructor, user_masks: np.ndarray,
                colour: tuple[float, float, float] | None = None, threshold: float = DEFAULT_THRESHOLD
                ) -> tuple[Mask3D, Mask3D]:
    """(M_i on ``field_i``, M_e on ``field_e``) by colour coding (module docstring). ``user_masks`` are
    the run's (they bound what the reconstructor may change); ``colour`` None picks the preset
    (:func:`pick_preset`). ``field_e`` gives the grid only: M_e is read on the painted reconstruction."""
    if not 0 < threshold < np.sqrt(3):
        raise ValueError(f"threshold must be a colour distance in (0, √3), got {threshold!r}")
    shape = views_i.alpha.shape
    if regions.original.shape != shape or regions.edited.shape != shape:
        raise ValueError(f"regions must be {shape} to match the views, got {regions.original.shape}")
    views_i.check_matches(views_e)
    if field_e.spec != field_i.spec:
        raise ValueError("field_e must be on field_i's grid")
    preset = np.asarray(pick_preset(views_i, views_e) if colour is None else colour, dtype=np.float32)
    masks = np.asarray(user_masks, dtype=bool) | _grow(regions.original | regions.edited)
    out = []
    for views, region in ((views_i, regions.original), (views_e, regions.edited)):
        if not region.any():
            out.append(Mask3D(field_i.spec, np.zeros(field_i.spec.shape, bool)))
            continue
        painted = paint_views(views, _grow(region) & views.silhouette, preset)
        recon = reconstructor.reconstruct(painted, views_i, field_i, masks)
        out.append(painted_mask(recon, field_i, preset, threshold))
    return out[0], out[1]


def paint_views(views: Views, region: np.ndarray, colour: np.ndarray) -> Views:
    """The views with ``region`` (N,H,W bool) painted in ``colour`` (alpha and cameras unchanged)."""
    rgb = views.rgb.copy()
    rgb[region] = colour
    return Views(rgb=rgb, alpha=views.alpha, rig=views.rig)


def painted_mask(field: Field, base: Field, colour: np.ndarray, threshold: float) -> Mask3D:
    """Voxels of ``field`` (in or near the object, sdf < trunc) whose nearest surface-band voxel has a
    colour within ``threshold`` of ``colour``; only where ``field`` differs from ``base`` can it be
    painted (elsewhere its colour is the base's)."""
    spec = field.spec
    data = np.zeros(spec.shape, bool)
    box = edited_box(field, base)
    if box is None:
        return Mask3D(spec, data)
    sdf = field.sdf_in(box)
    band = np.abs(sdf) < field.trunc
    if not band.any():
        return Mask3D(spec, data)
    close = band & (np.linalg.norm(field.color_in(box) - colour, axis=-1) < threshold)
    if not close.any():
        return Mask3D(spec, data)
    _, nearest = ndimage.distance_transform_edt(~band, return_indices=True)
    member = (sdf < field.trunc) & close[tuple(nearest)]
    data[box] = member
    return Mask3D(spec, data)


def pick_preset(*views: Views, presets: tuple[tuple[float, float, float], ...] = PRESETS
                ) -> tuple[float, float, float]:
    """The first preset whose distance to the views' object pixels (1st percentile) is at least 0.5,
    else the farthest one."""
    pix = np.concatenate([v.rgb[v.silhouette] for v in views])
    if len(pix) > 50000:
        pix = pix[:: len(pix) // 50000 + 1]
    if len(pix) == 0:
        return presets[0]
    gaps = [float(np.percentile(np.linalg.norm(pix - np.asarray(p, np.float32), axis=1), 1)) for p in presets]
    for p, g in zip(presets, gaps):
        if g >= 0.5:
            return p
    return presets[int(np.argmax(gaps))]


def _grow(regions: np.ndarray, px: int = GROW_PX) -> np.ndarray:
    regions = np.asarray(regions, dtype=bool)
    if px <= 0 or not regions.any():
        return regions
    return ndimage.binary_dilation(regions, structure=np.ones((1, 3, 3), bool), iterations=px)
