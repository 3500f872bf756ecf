"""Model-free region detection: what changed between the original and edited views inside the user masks.

A pixel is *changed* where the edited colour or coverage differs from the original by more than
``threshold`` (after a light blur that ignores single-pixel noise); small specks are removed and small
holes closed. What went away lies on the original object (changed ∧ original silhouette), what came on
the edited one (changed ∧ edited silhouette).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from ..types import Regions2D, UserMasks, Views


@dataclass
class ChangeDetector:
    """``change`` backend. Options are in the units of the views (colour in [0,1], pixels)."""

    threshold: float = 0.15
    """Smallest per-channel colour change (0–1) that counts as an edit; diffusion models shift colours
    slightly everywhere, real edits change them a lot."""
    blur: float = 1.0
    """Gaussian sigma (pixels) applied to the difference before thresholding."""
    min_area: int = 24
    """Connected changed areas smaller than this many pixels are dropped as noise."""

    def changed(self, original: Views, edited: Views, user_masks: UserMasks) -> np.ndarray:
        """(N,H,W) bool: pixels inside the user masks whose colour or coverage changed."""
        m = UserMasks.of(user_masks, original).data
        diff = np.abs(edited.rgb - original.rgb).max(axis=-1)
        diff = np.maximum(diff, np.abs(edited.alpha - original.alpha))
        if self.blur > 0:
            diff = ndimage.gaussian_filter(diff, sigma=(0, self.blur, self.blur))
        ch = (diff > self.threshold) & m
        ch = ndimage.binary_opening(ch, structure=np.ones((1, 3, 3), bool))
        ch = ndimage.binary_closing(ch, structure=np.ones((1, 5, 5), bool)) & m
        labels, count = ndimage.label(ch, structure=_plane8())
        if count:
            sizes = np.bincount(labels.ravel(), minlength=count + 1)
            keep = sizes >= self.min_area
            keep[0] = False
            ch = keep[labels]
        return ch

    def detect(self, original: Views, edited: Views, user_masks: UserMasks,
               source: str | None = None, target: str | None = None) -> Regions2D:
        ch = self.changed(original, edited, user_masks)
        return Regions2D(original=ch & original.silhouette, edited=ch & edited.silhouette)


def _plane8() -> np.ndarray:
    """3×3×3 structure connecting the 8 neighbours within each view, never across views."""
    s = np.zeros((3, 3, 3), bool)
    s[1] = True
    return s


@dataclass
class GivenRegions:
    """``given`` backend: region masks supplied by the user (one set, or separate original/edited sets)."""

    original: np.ndarray
    edited: np.ndarray | None = None

    def detect(self, original: Views, edited: Views, user_masks: np.ndarray | None = None,
               source: str | None = None, target: str | None = None) -> Regions2D:
        o = UserMasks.of(self.original, original, "region masks", allow_empty=True).data
        e = o if self.edited is None else UserMasks.of(self.edited, original, "edited region masks", allow_empty=True).data
        return Regions2D(original=o & original.silhouette, edited=e & edited.silhouette)
