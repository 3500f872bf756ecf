"""Alg. 1 (merge): exactness with empty masks, the fast merge vs the voxel-by-voxel reference, modes,
and configuration checks."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from preditor3d.merge import MODES, MergeConfig, merge
from preditor3d.types import Field, GridSpec, Mask3D


def random_field(spec: GridSpec, rng, trunc: float = 0.2) -> Field:
    sdf = np.clip(rng.normal(0, trunc, spec.shape), -trunc, trunc).astype(np.float32)
    color = rng.random(spec.shape + (3,)).astype(np.float32)
    return Field(spec, sdf, color, trunc)


def blob(spec: GridSpec, rng, p: float = 0.02) -> Mask3D:
    seeds = rng.random(spec.shape) < p
    return Mask3D(spec, ndimage.binary_dilation(seeds, iterations=int(rng.integers(0, 2))))


def merge_reference(original: Field, edited: Field, m_i: Mask3D, m_e: Mask3D, config: MergeConfig) -> Field:
    """Slow, obviously-correct Alg. 1, voxel by voxel over the masks (the oracle of the fast merge)."""
    if config.mode == "none":
        return edited
    sdf, color = original.sdf.copy(), original.color.copy()
    me = m_e.data
    n = ndimage.binary_dilation(me, iterations=config.dilation) if config.dilation else me.copy()
    for idx in zip(*np.nonzero(m_i.data | n)):
        if m_i.data[idx]:
            sdf[idx] = original.trunc
        if me[idx]:
            sdf[idx], color[idx] = edited.sdf[idx], edited.color[idx]
    if config.mode == "average":
        for idx in zip(*np.nonzero(n & ~me)):
            near_i, near_e = abs(sdf[idx]) < original.trunc, abs(edited.sdf[idx]) < edited.trunc
            sdf[idx] = config.theta * sdf[idx] + (1 - config.theta) * edited.sdf[idx]
            if near_i and near_e:
                color[idx] = config.theta * color[idx] + (1 - config.theta) * edited.color[idx]
            elif near_e:
                color[idx] = edited.color[idx]
    return Field(spec=original.spec, sdf=sdf, color=color, trunc=original.trunc)


@pytest.fixture
def fields():
    rng = np.random.default_rng(0)
    spec = GridSpec.unit(16)
    return spec, random_field(spec, rng), random_field(spec, rng), rng


@pytest.mark.parametrize("mode", ["copy", "average"])
@pytest.mark.parametrize("dilation", [0, 2])
def test_empty_masks_return_the_original_exactly(fields, mode, dilation):
    spec, orig, edit, _ = fields
    empty = Mask3D(spec, np.zeros(spec.shape, dtype=bool))
    out, written = merge(orig, edit, empty, empty, MergeConfig(mode=mode, dilation=dilation))
    assert written.count == 0
    assert out.spec == orig.spec and out.trunc == orig.trunc
    assert out.sdf.dtype == orig.sdf.dtype and out.color.dtype == orig.color.dtype
    np.testing.assert_array_equal(out.sdf, orig.sdf)  # bit for bit
    np.testing.assert_array_equal(out.color, orig.color)
    assert out.sdf.tobytes() == orig.sdf.tobytes() and out.color.tobytes() == orig.color.tobytes()


def test_none_returns_the_edited_field(fields):
    spec, orig, edit, rng = fields
    m = blob(spec, rng)
    assert merge(orig, edit, m, m, MergeConfig(mode="none")).field is edit
    assert merge_reference(orig, edit, m, m, MergeConfig(mode="none")) is edit


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("mode", ["copy", "average"])
def test_fast_merge_equals_the_reference(seed, mode):
    rng = np.random.default_rng(seed)
    spec = GridSpec.unit(int(rng.choice([12, 16, 20])))
    orig, edit = random_field(spec, rng), random_field(spec, rng)
    m_i, m_e = blob(spec, rng), blob(spec, rng)
    cfg = MergeConfig(mode=mode, dilation=int(rng.integers(0, 4)), theta=float(rng.choice([0.0, 0.3, 0.5, 1.0])))
    fast, written = merge(orig, edit, m_i, m_e, cfg)
    ref = merge_reference(orig, edit, m_i, m_e, cfg)
    np.testing.assert_allclose(fast.sdf, ref.sdf, rtol=0, atol=1e-7)
    np.testing.assert_allclose(fast.color, ref.color, rtol=0, atol=1e-7)
    # outside what merge says it wrote, the field is the original's, bit for bit
    assert np.array_equal(fast.sdf[~written.data], orig.sdf[~written.data])
    assert np.array_equal(fast.color[~written.data], orig.color[~written.data])
    expect = m_i.data | (ndimage.binary_dilation(m_e.data, iterations=cfg.dilation)
                         if mode == "average" and cfg.dilation else m_e.data)
    np.testing.assert_array_equal(written.data, expect)
    if mode == "copy":
        np.testing.assert_array_equal(fast.sdf, ref.sdf)
        np.testing.assert_array_equal(fast.color, ref.color)


def test_algorithm_one_by_hand():
    """Lines 1–5 on a 1-voxel M_i and a 1-voxel M_e, d = 1, θ = 0.25."""
    spec = GridSpec.unit(12)
    orig = Field(spec, np.full(spec.shape, -0.1, np.float32), np.full(spec.shape + (3,), 0.2, np.float32), 0.3)
    edit = Field(spec, np.full(spec.shape, 0.1, np.float32), np.full(spec.shape + (3,), 0.6, np.float32), 0.3)
    mi = np.zeros(spec.shape, bool)
    mi[2, 2, 2] = True
    me = np.zeros(spec.shape, bool)
    me[6, 6, 6] = True
    out = merge(orig, edit, Mask3D(spec, mi), Mask3D(spec, me), MergeConfig("average", dilation=1, theta=0.25)).field
    assert out.sdf[2, 2, 2] == np.float32(0.3)  # line 1: emptied (+trunc)
    assert out.sdf[6, 6, 6] == np.float32(0.1) and (out.color[6, 6, 6] == np.float32(0.6)).all()  # line 2
    band = [(5, 6, 6), (7, 6, 6), (6, 5, 6), (6, 7, 6), (6, 6, 5), (6, 6, 7)]  # line 3–4: the 6-neighbours
    for idx in band:
        assert out.sdf[idx] == pytest.approx(0.25 * -0.1 + 0.75 * 0.1)  # line 5
        np.testing.assert_allclose(out.color[idx], 0.25 * 0.2 + 0.75 * 0.6, rtol=1e-6)
    assert out.sdf[5, 5, 6] == np.float32(-0.1)  # a diagonal neighbour is outside N for d = 1
    changed = out.sdf != orig.sdf
    assert changed.sum() == 1 + 1 + 6
    copy = merge(orig, edit, Mask3D(spec, mi), Mask3D(spec, me), MergeConfig("copy")).field
    assert (copy.sdf != orig.sdf).sum() == 2


def test_theta_extremes(fields):
    spec, orig, edit, rng = fields
    m_i, m_e = blob(spec, rng), blob(spec, rng)
    copy = merge(orig, edit, m_i, m_e, MergeConfig("copy")).field
    keep = merge(orig, edit, m_i, m_e, MergeConfig("average", dilation=2, theta=1.0)).field  # θ=1: band = V_i
    np.testing.assert_array_equal(keep.sdf, copy.sdf)
    take = merge(orig, edit, m_i, m_e, MergeConfig("average", dilation=2, theta=0.0)).field  # θ=0: band = V_e
    band = ndimage.binary_dilation(m_e.data, iterations=2) & ~m_e.data
    np.testing.assert_array_equal(take.sdf[band], edit.sdf[band])
    np.testing.assert_array_equal(take.sdf[~band], copy.sdf[~band])


def test_inputs_are_left_untouched(fields):
    spec, orig, edit, rng = fields
    m_i, m_e = blob(spec, rng), blob(spec, rng)
    copies = [a.copy() for a in (orig.sdf, orig.color, edit.sdf, edit.color, m_i.data, m_e.data)]
    out = merge(orig, edit, m_i, m_e, MergeConfig()).field
    for a, b in zip((orig.sdf, orig.color, edit.sdf, edit.color, m_i.data, m_e.data), copies):
        np.testing.assert_array_equal(a, b)
    assert not np.shares_memory(out.sdf, orig.sdf) and not np.shares_memory(out.color, orig.color)


def test_default_config_is_the_papers():
    cfg = MergeConfig()
    assert (cfg.mode, cfg.dilation, cfg.theta) == ("average", 2, 0.5)
    assert MODES == ("none", "copy", "average")


@pytest.mark.parametrize("kwargs, match", [
    (dict(mode="blend"), "merge mode must be one of none, copy, average"),
    (dict(dilation=-1), "dilation must be a whole number"),
    (dict(dilation=1.5), "dilation must be a whole number"),
    (dict(dilation="2"), "dilation must be a whole number"),
    (dict(theta=-0.1), r"theta must be in \[0, 1\]"),
    (dict(theta=1.5), r"theta must be in \[0, 1\]"),
    (dict(theta=float("nan")), r"theta must be in \[0, 1\]"),
])
def test_config_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        MergeConfig(**kwargs)


def test_grids_must_match(fields):
    spec, orig, edit, rng = fields
    other = GridSpec.unit(20)
    with pytest.raises(ValueError, match="share one grid"):
        merge(orig, random_field(other, rng), blob(spec, rng), blob(spec, rng))
    with pytest.raises(ValueError, match="share one grid"):
        merge(orig, edit, blob(other, rng), blob(spec, rng))
