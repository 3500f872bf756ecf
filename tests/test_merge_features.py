"""Alg. 1 in feature space: the grid merge itself (empty masks give V_i exactly; the averaged seam band is
M_e ⊕ dilate(M_e, d); M_i becomes empty space), and views → triplanes → grid → merge → mesh on a tiny
random GTR."""

import numpy as np
import pytest
from scipy import ndimage

torch = pytest.importorskip("torch")

from preditor3d.cameras import four_view_rig  # noqa: E402
from preditor3d.extract.marching import marching_cubes  # noqa: E402
from preditor3d.merge import MergeConfig  # noqa: E402
from preditor3d.merge.features import empty_feature, merge_feature_grids, merge_features  # noqa: E402
from preditor3d.reconstruct.gtr import GTRReconstructor  # noqa: E402
from preditor3d.reconstruct.gtr.loading import build  # noqa: E402
from preditor3d.reconstruct.gtr.model import GTRConfig  # noqa: E402
from preditor3d.reconstruct.gtr.reconstructor import GTRReconstructConfig  # noqa: E402
from preditor3d.types import Field, GridSpec, Mask3D, PatchedField, Views  # noqa: E402

torch.set_num_threads(1)
TINY = GTRConfig(plane_resolution=4, out_channels=8, model_channels=32, num_layers=2, num_heads=2, head_channels=16,
                 upsample_factor=4, field_width=16, image_size=64)
A = 20


def cube(lo, hi, a=A):
    m = np.zeros((a,) * 3, bool)
    m[lo:hi, lo:hi, lo:hi] = True
    return m


# ----------------------------------------------------------------------------------------- the grid merge
def test_empty_masks_give_v_i_exactly():
    rng = np.random.default_rng(0)
    v_i, v_e = rng.normal(size=(2, 8, 8, 8, 6)).astype(np.float32)
    none = np.zeros((8, 8, 8), bool)
    for mode in ("copy", "average"):
        out = merge_feature_grids(v_i, v_e, none, none, MergeConfig(mode=mode), empty=np.zeros(6, np.float32))
        np.testing.assert_array_equal(out, v_i)
        assert out is not v_i


@pytest.mark.parametrize("d", [1, 2, 3])
def test_seam_band_is_m_e_xor_its_dilation(d):
    v_i = np.zeros((A, A, A, 4), np.float32)
    v_e = np.ones((A, A, A, 4), np.float32)
    m_e = cube(6, 11)
    m_e[8, 11, 8] = True  # not a box: the band follows the 6-connected dilation
    out = merge_feature_grids(v_i, v_e, np.zeros_like(m_e), m_e, MergeConfig(dilation=d, theta=0.25),
                              empty=np.zeros(4, np.float32))
    band = m_e ^ ndimage.binary_dilation(m_e, iterations=d)
    np.testing.assert_array_equal(np.all(out == 0.75, axis=-1), band)  # θ·V_i + (1−θ)·V_e = 0.75
    np.testing.assert_array_equal(np.all(out == 1.0, axis=-1), m_e)
    np.testing.assert_array_equal(np.all(out == 0.0, axis=-1), ~(band | m_e))


def test_removed_region_gets_the_empty_feature_and_copy_has_no_band():
    rng = np.random.default_rng(1)
    v_i, v_e = rng.normal(size=(2, A, A, A, 3)).astype(np.float32)
    m_i, m_e = cube(2, 6), cube(10, 14)
    empty = np.array([7.0, 8.0, 9.0], np.float32)
    out = merge_feature_grids(v_i, v_e, m_i, m_e, MergeConfig(mode="copy"), empty)
    assert np.all(out[m_i] == empty)
    np.testing.assert_array_equal(out[m_e], v_e[m_e])
    rest = ~(m_i | m_e)
    np.testing.assert_array_equal(out[rest], v_i[rest])
    # V_e may be given lazily: only the voxels of N are asked for
    asked = []

    def lazy(flat):
        asked.append(flat)
        return v_e.reshape(-1, 3)[flat]

    out2 = merge_feature_grids(v_i, lazy, m_i, m_e, MergeConfig(dilation=1), empty)
    n = ndimage.binary_dilation(m_e, iterations=1)
    np.testing.assert_array_equal(np.sort(asked[0]), np.flatnonzero(n))
    np.testing.assert_array_equal(out2[m_e], v_e[m_e])


# ------------------------------------------------------------------------------ with a tiny random GTR
@pytest.fixture(scope="module")
def gtr_pair():
    torch.manual_seed(0)
    generator, field = build(TINY)
    rig = four_view_rig(size=32)
    rng = np.random.default_rng(2)
    yy, xx = np.mgrid[:32, :32]
    disc = ((yy - 16) ** 2 + (xx - 16) ** 2 < 100).astype(np.float32)
    box = ((np.abs(yy - 12) < 6) & (np.abs(xx - 16) < 9)).astype(np.float32)

    def views(sil):
        rgb = np.where(sil[None, ..., None] > 0, rng.random((4, 32, 32, 3), dtype=np.float32), 1.0)
        return Views(rgb=rgb.astype(np.float32), alpha=np.repeat(sil[None], 4, axis=0), rig=rig)

    v_orig, v_edit = views(disc), views(np.maximum(disc, box))
    spec = GridSpec.unit(A)
    probe = GTRReconstructor(generator=generator, field=field)
    vol, _ = probe.volume(v_orig)
    full = tuple(slice(0, A) for _ in range(3))
    pts = vol.points(spec, full)
    level = float(np.median(vol.decode(vol.features_at(pts), pts, "density")))
    rec = GTRReconstructor(generator=generator, field=field, config=GTRReconstructConfig(level=level))
    return rec.reconstruct_views(v_orig, spec), rec.reconstruct_views(v_edit, spec), spec


def test_empty_masks_give_the_decoded_v_i_itself(gtr_pair):
    v_i, v_e, spec = gtr_pair
    none = Mask3D(spec, np.zeros(spec.shape, bool))
    merged, written = merge_features(v_i, v_e, none, none)
    assert merged is v_i and not written.data.any()


def test_views_to_triplanes_to_grid_to_merge_to_mesh(gtr_pair):
    v_i, v_e, spec = gtr_pair
    m_e, m_i = Mask3D(spec, cube(7, 13)), Mask3D(spec, cube(3, 6))
    merged, written = merge_features(v_i, v_e, m_i, m_e, MergeConfig(dilation=2))
    assert isinstance(merged, PatchedField) and merged.base is v_i
    np.testing.assert_array_equal(written.data, m_i.data | ndimage.binary_dilation(m_e.data, iterations=2))
    # outside the written voxels' box the field is V_i decoded, bit for bit
    outside = np.ones(spec.shape, bool)
    outside[merged.box] = False
    np.testing.assert_array_equal(merged.sdf[outside], v_i.sdf[outside])
    # deep inside M_e the features are V_e's, so the decoded field is V_e's
    core = ndimage.binary_erosion(m_e.data, iterations=1)
    np.testing.assert_allclose(merged.sdf[core], v_e.sdf[core], atol=1e-5)
    # M_i is empty space now
    assert np.all(merged.sdf[m_i.data] > 0)
    assert v_i.volume.decode(empty_feature(v_i)[None], None, "density")[0] < v_i.volume.level
    mesh = marching_cubes(merged)
    assert len(mesh.faces) > 0


def test_original_field_is_kept_outside_the_written_voxels(gtr_pair):
    v_i, v_e, spec = gtr_pair
    exact = Field(spec, np.full(spec.shape, 0.05, np.float32), np.zeros(spec.shape + (3,), np.float32), 0.1)
    m_e = Mask3D(spec, cube(8, 12))
    merged, written = merge_features(v_i, v_e, Mask3D(spec, np.zeros(spec.shape, bool)), m_e, original=exact)
    assert merged.base is exact
    np.testing.assert_array_equal(merged.sdf[~written.data], exact.sdf[~written.data])
    assert not np.array_equal(merged.sdf[m_e.data], exact.sdf[m_e.data])


def test_mode_none_is_v_e_and_bad_inputs_are_refused(gtr_pair):
    v_i, v_e, spec = gtr_pair
    m = Mask3D(spec, cube(8, 12))
    merged, written = merge_features(v_i, v_e, m, m, MergeConfig(mode="none"))
    assert merged is v_e and written.data.all()
    with pytest.raises(ValueError, match="feature grids"):
        plain = Field(spec, v_i.sdf, v_i.color, v_i.trunc)
        merge_features(plain, v_e, m, m)
    with pytest.raises(ValueError, match="grid"):
        merge_features(v_i, v_e, Mask3D(GridSpec.unit(16), np.zeros((16,) * 3, bool)), m)
