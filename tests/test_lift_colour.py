"""Colour-coded lifting (preditor3d.lift.colour, the paper's Sec. 3.3): regions painted in a preset colour,
reconstructed, read back by a colour threshold. On a hat removed from a sphere, M_i is the hat."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import sphere_and_hat

from preditor3d.asset import asset_from_parts
from preditor3d.cameras import four_view_rig
from preditor3d.fields import from_mesh
from preditor3d.lift import lift
from preditor3d.lift.colour import PRESETS, lift_colour, paint_views, pick_preset
from preditor3d.reconstruct import CarveReconstructor
from preditor3d.render import render
from preditor3d.types import GridSpec, Regions2D, UserMasks


@pytest.fixture(scope="module")
def scene():
    both, body = sphere_and_hat()
    with_hat = asset_from_parts(both)
    no_hat = asset_from_parts(body, frame=with_hat.frame)
    hat_only = asset_from_parts([both[1]], frame=with_hat.frame)
    rig = four_view_rig(with_hat.radius, 128)
    spec = GridSpec.unit(64)
    views_hat, views_body = render(with_hat, rig), render(no_hat, rig)
    hat_px = np.isin(views_hat.face_id, np.flatnonzero(with_hat.face_part == 1))
    from scipy import ndimage

    masks = UserMasks.of(ndimage.binary_dilation(hat_px, np.ones((1, 3, 3), bool), iterations=3), views_hat)
    field_hat = from_mesh(with_hat, spec)
    field_e = CarveReconstructor().reconstruct(views_body, views_hat, field_hat, masks)
    return dict(views_hat=views_hat, views_body=views_body, masks=masks, field_hat=field_hat, field_e=field_e,
                hat=from_mesh(hat_only, spec), regions=Regions2D(hat_px, np.zeros_like(hat_px)), rig=rig)


def _iou(a, b) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_the_removed_hat_is_lifted_by_its_colour(scene):
    s = scene
    m_i, m_e = lift_colour(s["field_hat"], s["field_e"], s["regions"], s["views_hat"], s["views_body"],
                           CarveReconstructor(), s["masks"])
    hat = s["hat"].sdf < s["hat"].trunc  # the hat and its band, as lift's masks are
    assert _iou(m_i.data, hat) > 0.7
    assert m_e.count == 0  # nothing came: the edited region is empty
    # it agrees with visibility lifting about as well as either agrees with the truth
    v_i, _ = lift(s["field_hat"], s["field_e"], s["regions"], s["rig"], depth=s["views_hat"].depth)
    assert _iou(m_i.data, v_i.data) > 0.6


def test_empty_regions_give_empty_masks(scene):
    s = scene
    empty = Regions2D(np.zeros_like(s["regions"].original), np.zeros_like(s["regions"].original))
    m_i, m_e = lift_colour(s["field_hat"], s["field_e"], empty, s["views_hat"], s["views_body"],
                           CarveReconstructor(), s["masks"])
    assert m_i.count == 0 and m_e.count == 0


def test_preset_avoids_the_objects_own_colours(scene):
    s = scene
    assert pick_preset(s["views_hat"]) == PRESETS[0]  # red and blue object: the paper's green
    green = paint_views(s["views_hat"], s["views_hat"].silhouette, np.array(PRESETS[0], np.float32))
    assert pick_preset(green) != PRESETS[0]
    np.testing.assert_array_equal(green.alpha, s["views_hat"].alpha)


def test_bad_inputs_are_refused(scene):
    s = scene
    args = (s["field_hat"], s["field_e"], s["regions"], s["views_hat"], s["views_body"], CarveReconstructor(),
            s["masks"])
    with pytest.raises(ValueError, match="threshold"):
        lift_colour(*args, threshold=0.0)
    bad = Regions2D(s["regions"].original[:, :64], s["regions"].edited[:, :64])
    with pytest.raises(ValueError, match="regions must be"):
        lift_colour(s["field_hat"], s["field_e"], bad, *args[3:])
