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


def _random_field(a: int = 16, seed: int = 0):
    from preditor3d.types import Field, GridSpec

    rng = np.random.default_rng(seed)
    spec = GridSpec.unit(a)
    return Field(spec, rng.normal(size=spec.shape).astype(np.float32),
                 rng.random(spec.shape + (3,)).astype(np.float32), 0.5)


def test_reads_at_voxels_equal_the_dense_arrays():
    """``sdf_at`` / ``color_at`` of a field and of a patched field (voxels in and out of the patch) equal
    the dense arrays at those voxels, and do not build the patched field's dense arrays."""
    from preditor3d.types import PatchedField

    base = _random_field()
    box = (slice(3, 9), slice(0, 16), slice(5, 12))
    rng = np.random.default_rng(1)
    shape = tuple(sl.stop - sl.start for sl in box)
    patched = PatchedField(base, box, rng.normal(size=shape).astype(np.float32),
                           rng.random(shape + (3,)).astype(np.float32))
    flat = rng.integers(0, base.sdf.size, 500)
    for f in (base, patched):
        got_sdf, got_col = f.sdf_at(flat), f.color_at(flat)
        assert "sdf" not in f.__dict__ or f is base
        np.testing.assert_array_equal(got_sdf, f.sdf.reshape(-1)[flat])
        np.testing.assert_array_equal(got_col, f.color.reshape(-1, 3)[flat])


def test_owned_copies_views_and_keeps_fresh_arrays():
    from preditor3d.types import owned

    base = _random_field()
    box = (slice(2, 5), slice(2, 5), slice(2, 5))
    view = base.sdf_in(box)
    mine = owned(view)
    assert mine is not view and not np.shares_memory(mine, base.sdf)
    mine[:] = 7  # the field is untouched
    assert not (base.sdf[box] == 7).any()
    fresh = np.ones((3, 3))
    assert owned(fresh) is fresh
    ro = np.ones(3)
    ro.setflags(write=False)
    assert owned(ro) is not ro and owned(ro).flags.writeable
