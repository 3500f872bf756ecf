"""Alg. 1 of the paper on voxel fields (see the package docstring)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..fields import bounding_box, dilate_local
from ..types import Field, Mask3D, PatchedField, owned
from .config import MergeConfig


class Merged(NamedTuple):
    """What :func:`merge` returns: the merged field and every voxel it wrote (M_i ∪ M_e, plus the band N of
    line 3 when averaging; the whole grid for ``none``). Outside ``written`` the field is the original's,
    bit for bit."""

    field: Field
    written: Mask3D


def merge(original: Field, edited: Field, m_i: Mask3D, m_e: Mask3D, config: MergeConfig = MergeConfig()) -> Merged:
    """Alg. 1. Inputs are left untouched; the result is a :class:`Field` on the same grid — the original
    plus the box of the voxels it wrote (a :class:`PatchedField`; no A³ copy), the original itself when
    nothing is written — with the voxels it wrote."""
    if original.spec != edited.spec or m_i.spec != original.spec or m_e.spec != original.spec:
        raise ValueError("fields and masks must share one grid (GridSpec)")
    if config.mode == "none":
        return Merged(edited, Mask3D(original.spec, np.ones(original.spec.shape, dtype=bool)))
    grow = config.dilation if config.mode == "average" else 0
    n_full = dilate_local(m_e.data, grow) if grow > 0 and m_e.data.any() else m_e.data  # N of line 3, once
    written = m_i.data | n_full
    box = bounding_box(written)
    if box is None:  # nothing to merge: the original itself (fields are never mutated)
        return Merged(original, Mask3D(original.spec, written))
    # Every line of Alg. 1 touches only voxels in the masks' bounding box (grown by d): work there. The
    # result is the original plus that box (no A³ copies).
    mi, me = m_i.data[box], m_e.data[box]
    s, c = owned(original.sdf_in(box)), owned(original.color_in(box))
    es, ec = edited.sdf_in(box), edited.color_in(box)
    # 1: V_i[M_i] ← ∅ (empty space; colour is irrelevant there)
    s[mi] = original.trunc
    # 2: V_i[M_e] ← V_e[M_e]
    np.copyto(s, es, where=me)
    np.copyto(c, ec, where=me[..., None])
    if grow > 0 and me.any():
        # 3–4: N ← dilate(M_e, d); K ← M_e ⊕ N
        k = me ^ n_full[box]
        # 5: V[K] ← θ·V_i[K] + (1−θ)·V_e[K]   (V_i here is the field after lines 1–2)
        t = np.float32(config.theta)
        sdf_k, esk, eck = s[k], es[k], ec[k]
        s[k] = t * sdf_k + (1 - t) * esk
        # Colour only means something near a surface: blend where both fields are in their truncation
        # band, otherwise take the one that is (away from every surface the colour is never used).
        near_i = (np.abs(sdf_k) < original.trunc)[:, None]
        near_e = (np.abs(esk) < edited.trunc)[:, None]
        ck = c[k]
        c[k] = np.where(near_i & near_e, t * ck + (1 - t) * eck, np.where(near_e, eck, ck))
    return Merged(PatchedField(original, box, s, c), Mask3D(original.spec, written))
