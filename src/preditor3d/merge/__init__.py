"""Stage 5: merge the edited field into the original (the paper's Alg. 1), with the ablation's switches.

Alg. 1, on the voxel grid, with V_i the original field, V_e the edited one, M_i / M_e the 3D masks of
what went away (on V_i) and what came (on V_e):

    1  V_i[M_i] ← ∅                      (remove what went away: empty space, sdf = +trunc)
    2  V_i[M_e] ← V_e[M_e]               (paste what came)
    3  N ← dilate(M_e, d)
    4  K ← M_e ⊕ N                       (the band around the pasted region, XOR)
    5  V[K] ← θ·V_i[K] + (1 − θ)·V_e[K]  (average in the band, θ = 0.5)

Line 5 averages the signed distances as written. Colour is averaged only where both fields are near a
surface (inside their truncation bands); elsewhere the colour of the field that is near its surface is
taken, since a colour far from every surface is undefined and would only wash out the seam.

Modes: ``none`` returns V_e (the reconstruction from the edited views alone), ``copy`` stops after
line 2 (copy-paste), ``average`` runs all five lines.
"""

from __future__ import annotations

from .config import MODES, MergeConfig, MergeMode

__all__ = ["MODES", "MergeConfig", "MergeMode", "Merged", "merge"]


def __getattr__(name: str):
    """:func:`merge` and :class:`Merged` (:mod:`.alg1`), imported when first used, so that the config can
    be read (the command line's options) without the merge's libraries."""
    if name in ("merge", "Merged"):
        from . import alg1

        return getattr(alg1, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
