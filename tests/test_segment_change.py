"""Model-free region detection (``change``) and supplied regions (``given``)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from preditor3d.cameras import four_view_rig
from preditor3d.render import render
from preditor3d.segment import DETECTORS, ChangeDetector, GivenRegions
from preditor3d.types import Regions2D, Views


@pytest.fixture(scope="module")
def original(hat_assets):
    asset, _ = hat_assets
    return render(asset, four_view_rig(asset.radius, 96))


def edited_copy(views: Views, rgb=None, alpha=None) -> Views:
    return Views(rgb=views.rgb.copy() if rgb is None else rgb, alpha=views.alpha.copy() if alpha is None else alpha,
                 rig=views.rig)


def centre_masks(views: Views, half: int = 20) -> np.ndarray:
    n, h, w = views.alpha.shape
    m = np.zeros((n, h, w), dtype=bool)
    m[:, h // 2 - half:h // 2 + half, w // 2 - half:w // 2 + half] = True
    return m


def test_identical_views_give_empty_regions(original):
    masks = np.ones(original.alpha.shape, dtype=bool)
    r = ChangeDetector().detect(original, edited_copy(original), masks)
    assert isinstance(r, Regions2D)
    assert r.original.shape == r.edited.shape == original.alpha.shape
    assert r.original.dtype == bool and not r.original.any() and not r.edited.any()


def test_a_painted_patch_inside_the_mask_is_detected(original):
    masks = centre_masks(original)
    rgb = original.rgb.copy()
    rgb[1, 40:52, 42:54] = [0.1, 0.9, 0.1]  # a 12×12 green patch on the object, inside view 1's mask
    assert original.silhouette[1, 40:52, 42:54].all()
    r = ChangeDetector().detect(original, edited_copy(original, rgb=rgb), masks)
    patch = np.zeros_like(masks)
    patch[1, 40:52, 42:54] = True
    assert not r.original[[0, 2, 3]].any()
    got = r.original[1]
    assert (got & patch[1]).sum() / patch[1].sum() > 0.9  # recall
    ring = ndimage.binary_dilation(patch[1], iterations=1)
    assert not (got & ~ring).any()  # at most one pixel beyond the patch (the blur spreads its edge)
    assert not (got & ~masks[1]).any()
    np.testing.assert_array_equal(r.edited, r.original)  # silhouettes unchanged: came = went


def test_a_patch_outside_the_mask_is_not_detected(original):
    masks = centre_masks(original, half=10)
    rgb = original.rgb.copy()
    rgb[:, 10:22, 40:52] = [0.1, 0.9, 0.1]  # above the mask in every view
    r = ChangeDetector().detect(original, edited_copy(original, rgb=rgb), masks)
    assert not r.original.any() and not r.edited.any()


def test_mild_noise_below_the_threshold_is_not_detected(original):
    rng = np.random.default_rng(0)
    noise = rng.uniform(-0.1, 0.1, original.rgb.shape).astype(np.float32)  # every channel < 0.15
    rgb = np.clip(original.rgb + noise, 0, 1)
    r = ChangeDetector().detect(original, edited_copy(original, rgb=rgb), np.ones(original.alpha.shape, bool))
    assert not r.original.any() and not r.edited.any()
    # a uniform colour shift just below the threshold, as diffusion models make
    shifted = np.clip(original.rgb - 0.12, 0, 1)
    r = ChangeDetector().detect(original, edited_copy(original, rgb=shifted), np.ones(original.alpha.shape, bool))
    assert not r.original.any()


def test_specks_smaller_than_min_area_are_dropped(original):
    masks = np.ones(original.alpha.shape, dtype=bool)
    rgb = original.rgb.copy()
    rgb[0, 48:51, 48:51] = 0.0  # a 3×3 speck on the object
    r = ChangeDetector().detect(original, edited_copy(original, rgb=rgb), masks)
    assert not r.original.any()
    big = ChangeDetector(min_area=1).detect(original, edited_copy(original, rgb=rgb), masks)
    assert big.original[0, 48:51, 48:51].any()


def test_removed_part_went_away_on_the_original_came_on_the_edited(original, hat_assets):
    """Removing the hat: the change lies on the original's silhouette (what went) and, since the background
    shows through, not on the edited one."""
    asset, body = hat_assets
    edited = render(body, original.rig)
    hat_px = np.isin(original.face_id, np.flatnonzero(asset.face_part == 1))
    masks = np.ones(original.alpha.shape, dtype=bool)
    r = ChangeDetector().detect(original, edited, masks)
    recall = (r.original & hat_px).sum() / hat_px.sum()
    assert recall > 0.9
    assert (r.original & ~hat_px).sum() < 0.15 * hat_px.sum()
    assert (r.edited & hat_px).sum() < 0.1 * hat_px.sum()  # the edited views show background there
    assert not (r.original & ~original.silhouette).any() and not (r.edited & ~edited.silhouette).any()


def test_changed_checks_shapes(original):
    with pytest.raises(ValueError, match="user masks must be 4 masks of 96×96"):
        ChangeDetector().detect(original, edited_copy(original), np.ones((3, 96, 96), bool))
    with pytest.raises(ValueError, match="user masks must be"):
        ChangeDetector().detect(original, edited_copy(original), np.ones((4, 64, 64), bool))


def test_given_regions(original):
    region = centre_masks(original, half=8)
    r = GivenRegions(region).detect(original, edited_copy(original))
    np.testing.assert_array_equal(r.original, region & original.silhouette)
    np.testing.assert_array_equal(r.edited, region & original.silhouette)
    other = np.zeros_like(region)
    other[:, :10] = True
    r2 = GivenRegions(region, other).detect(original, edited_copy(original))
    np.testing.assert_array_equal(r2.edited, other & original.silhouette)
    with pytest.raises(ValueError, match="region masks must be"):
        GivenRegions(region[:2]).detect(original, edited_copy(original))


def test_registry():
    assert isinstance(DETECTORS.create("change", threshold=0.2), ChangeDetector)
    assert {"change", "given", "grounded"} <= set(DETECTORS.names)
    with pytest.raises(ValueError, match="known: change"):
        DETECTORS.create("magic")
