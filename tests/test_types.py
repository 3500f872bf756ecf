"""The typed values between stages: user masks validated once, views that must match."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from preditor3d.asset import Part, asset_from_parts
from preditor3d.cameras import four_view_rig
from preditor3d.render import render
from preditor3d.types import UserMasks


@pytest.fixture(scope="module")
def views():
    return render(asset_from_parts([Part("b", trimesh.creation.box())]), four_view_rig(0.8, 48))


def test_user_masks_are_validated_once(views):
    raw = np.zeros((4, 48, 48), np.uint8)
    raw[:, 10:20, 10:20] = 255
    m = UserMasks.of(raw, views)
    assert m.data.dtype == bool and m.data.sum() == 4 * 100 and not m.data.flags.writeable
    assert UserMasks.of(m, views) is m  # a validated value passes through untouched
    np.testing.assert_array_equal(np.asarray(m), m.data)
    assert np.asarray(m, dtype=np.uint8).max() == 1


@pytest.mark.parametrize("shape", [(48, 48), (3, 48, 48), (4, 32, 48), (4, 48, 48, 1)])
def test_user_masks_of_the_wrong_shape(views, shape):
    with pytest.raises(ValueError, match=r"user masks must be 4 masks of 48×48 \(one per view\)"):
        UserMasks.of(np.ones(shape, bool), views)


def test_empty_masks(views):
    with pytest.raises(ValueError, match="all user masks are empty"):
        UserMasks.of(np.zeros((4, 48, 48), bool), views)
    assert not UserMasks.of(np.zeros((4, 48, 48), bool), views, "region masks", allow_empty=True).data.any()


def test_views_must_match(views):
    views.check_matches(views)
    small = render(asset_from_parts([Part("b", trimesh.creation.box())]), four_view_rig(0.8, 32))
    with pytest.raises(ValueError, match="edited views are 4 views of 32×32 pixels; the original views are 4 of 48×48"):
        views.check_matches(small)
