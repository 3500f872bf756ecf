"""Stage 4b: reconstruction of the edited shape. Views(edit), Field_i, user masks → Field_e.

Backends: ``carve`` (model-free silhouette carving with visibility, colour from the best view), ``fit``
(the carving made as round as its silhouettes allow, :mod:`.fit`) and
``gtr`` (the paper's feed-forward GTR model, :mod:`.gtr`; needs torch and its weights).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from ..registry import Registry
from ..types import Field, Mask3D, Views
from .carve import CarveReconstructor
from .fit import FitReconstructor


class Reconstructor(Protocol):
    def reconstruct(self, edited: Views, original_views: Views, original: Field, user_masks: np.ndarray,
                    removed: Mask3D | None = None) -> Field:
        """The edited object's field on ``original.spec``. ``removed``, where the caller knows it: the
        original's part that goes away (M_i, lifted before the reconstruction); a backend may ignore it."""
        ...


RECONSTRUCTORS: Registry[Reconstructor] = Registry("reconstruct")
RECONSTRUCTORS.register("carve", CarveReconstructor)
RECONSTRUCTORS.register("fit", FitReconstructor)


def _gtr(**options) -> Reconstructor:
    from .gtr import GTRReconstructor  # torch only when chosen

    return GTRReconstructor.from_options(**options)


RECONSTRUCTORS.register("gtr", _gtr)

__all__ = ["Reconstructor", "CarveReconstructor", "FitReconstructor", "RECONSTRUCTORS"]
