"""Alg. 1 in feature space, the paper's own setting (``--merge-space features``, with GTR): the feature
grids V_i (GTR on the original views) and V_e (GTR on the edited views) are merged, then decoded by GTR's
density and colour decoders.

    1  V_i[M_i] ← ∅                      (the feature of empty space, see :func:`empty_feature`)
    2  V_i[M_e] ← V_e[M_e]
    3  N ← dilate(M_e, d)
    4  K ← M_e ⊕ N
    5  V[K] ← θ·V_i[K] + (1 − θ)·V_e[K]  (every feature channel)

A feature voxel holds the three planes' features at its centre (3 × 40 for GTR), so "empty" is the feature
of a voxel GTR decodes as empty: the lowest-density voxel of the grid's outer shell of V_i (the padding
around the unit cube, which no object reaches).

Memory: V for the whole grid is A³ × 120 float32 (8 GB at A = 256), so only the box of the voxels the
merge writes (grown by one voxel, for the density gradient of the signed distance) is computed, in float32;
V_e only on N. Outside that box the merged field is V_i decoded (``GTRField``'s own arrays), or, with
``original``, the given field (e.g. the exact Field_i) outside the voxels written.
"""

from __future__ import annotations

import numpy as np

from ..fields import bounding_box, dilate_local
from ..types import Field, Mask3D, PatchedField
from .alg1 import Merged
from .config import MergeConfig

Box = tuple[slice, slice, slice]


def merge_feature_grids(v_i: np.ndarray, v_e: np.ndarray, m_i: np.ndarray, m_e: np.ndarray,
                        config: MergeConfig, empty: np.ndarray) -> np.ndarray:
    """Alg. 1 on feature grids (X,Y,Z,F) that share one box: a new array (the inputs are left untouched).

    ``v_e`` may be an array on the whole box or a callable giving V_e's (n, F) features at flat indices of
    the box (so V_e is computed only where Alg. 1 reads it: on N)."""
    if v_i.shape[:3] != m_i.shape or m_i.shape != m_e.shape:
        raise ValueError(f"features {v_i.shape[:3]} and masks {m_i.shape}, {m_e.shape} must share one box")
    if config.mode == "none":
        raise ValueError("merge mode 'none' has no feature merge: the result is V_e itself")
    grow = config.dilation if config.mode == "average" else 0
    n = dilate_local(m_e, grow) if grow > 0 and m_e.any() else m_e  # 3: N ← dilate(M_e, d)
    read = np.flatnonzero(n.ravel())
    ve = v_e(read) if callable(v_e) else v_e.reshape(-1, v_e.shape[-1])[read]  # V_e on N, (|N|, F)
    out = np.array(v_i, dtype=np.float32, copy=True)
    flat = out.reshape(-1, out.shape[-1])
    flat[np.flatnonzero(m_i.ravel())] = empty  # 1: V_i[M_i] ← ∅
    in_e = m_e.ravel()[read]
    flat[read[in_e]] = ve[in_e]  # 2: V_i[M_e] ← V_e[M_e]
    if grow > 0:
        k = ~in_e  # 4: K ← M_e ⊕ N (N ⊇ M_e)
        t = np.float32(config.theta)
        flat[read[k]] = t * flat[read[k]] + (1 - t) * ve[k]  # 5
    return out


def empty_feature(v_i) -> np.ndarray:
    """The feature (F,) of empty space for ``v_i`` (a ``GTRField``): of the voxels on the grid's outer
    shell, the one whose feature GTR decodes with the lowest density."""
    spec, vol = v_i.spec, v_i.volume
    a = spec.resolution
    full = slice(0, a)
    faces = [tuple(slice(0, 1) if k == ax else full for k in range(3)) for ax in range(3)]
    faces += [tuple(slice(a - 1, a) if k == ax else full for k in range(3)) for ax in range(3)]
    feats = np.concatenate([v_i.features_in(f).reshape(-1, vol.feature_dim) for f in faces])
    # the feature's own density (not zeroed outside GTR's box): it must decode as empty wherever it is put
    return feats[int(np.argmin(vol.decode(feats, None, "density")))]


def merge_features(v_i, v_e, m_i: Mask3D, m_e: Mask3D, config: MergeConfig = MergeConfig(),
                   original: Field | None = None) -> Merged:
    """Alg. 1 on GTR's feature grids of ``v_i`` and ``v_e`` (``GTRField``\\ s of the original and edited
    views, on one grid), decoded after the merge. Returns the merged field and every voxel written (as
    :func:`~preditor3d.merge.merge`). Outside the written voxels' box the field is ``v_i`` (V_i decoded),
    or ``original`` outside the written voxels when given; with empty masks it is that field itself."""
    base = v_i if original is None else original
    for f, what in ((v_e, "V_e"), (base, "the original field")):
        if f.spec != v_i.spec:
            raise ValueError(f"{what} is on another grid than V_i")
    if m_i.spec != v_i.spec or m_e.spec != v_i.spec:
        raise ValueError("masks must be on the feature grids' grid (GridSpec)")
    if not hasattr(v_i, "features_in") or not hasattr(v_e, "features_in"):
        raise ValueError("feature-space merging needs fields with feature grids (the gtr reconstructor's)")
    spec = v_i.spec
    if config.mode == "none":
        return Merged(v_e, Mask3D(spec, np.ones(spec.shape, dtype=bool)))
    grow = config.dilation if config.mode == "average" else 0
    n_full = dilate_local(m_e.data, grow) if grow > 0 and m_e.data.any() else m_e.data
    written = m_i.data | n_full
    box = bounding_box(written)
    if box is None:  # nothing written: V = V_i, decoded (the field itself)
        return Merged(base, Mask3D(spec, written))
    big = tuple(slice(max(sl.start - 1, 0), min(sl.stop + 1, spec.resolution)) for sl in box)
    shape = tuple(sl.stop - sl.start for sl in big)
    vol_e = v_e.volume
    pts_big = vol_e.points(spec, big)

    def ve_at(flat: np.ndarray) -> np.ndarray:  # V_e only where Alg. 1 reads it
        return vol_e.features_at(pts_big[flat])

    v = merge_feature_grids(v_i.features_in(big), ve_at, m_i.data[big], m_e.data[big], config, empty_feature(v_i))
    sdf, color = v_i.volume.decode_box(spec, box, v_i.trunc, features=v.reshape(*shape, -1))
    if original is not None:  # the given field outside the written voxels
        keep = ~written[box]
        sdf[keep] = original.sdf_in(box)[keep]
        color[keep] = original.color_in(box)[keep]
    return Merged(PatchedField(base, box, sdf, color), Mask3D(spec, written))


__all__ = ["empty_feature", "merge_feature_grids", "merge_features"]
