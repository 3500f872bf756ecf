"""The ``gtr`` reconstructor: GTR (Zhuang et al., ICLR 2025; ``snap-research/snap_gtr``), the paper's
feed-forward reconstruction, written from the official inference code; needs torch.

Weights: ``snap-research/gtr`` (``ckpt.pth``), under the Snap Inc. Non-Commercial License (non-commercial
research use only); never downloaded here (``--weights-gtr PATH``, ``$PREDITOR3D_WEIGHTS`` or the Hugging
Face cache).

Modules: ``model`` (generator and field decoders, official state-dict names), ``cameras`` (our rig → GTR's
10-channel input, numpy only), ``loading`` (torch-free ``preflight``, strict loading), ``reconstructor``
(:class:`GTRReconstructor`, :class:`GTRField` with the feature grid V), ``refine`` (per-object texture
refinement). Names are imported lazily: importing this package does not import torch.
"""

from __future__ import annotations

from typing import Any

_EXPORTS = {
    "GTRReconstructor": "reconstructor", "GTRReconstructConfig": "reconstructor", "GTRField": "reconstructor",
    "TriplaneVolume": "reconstructor", "GTRConfig": "model", "TriplaneGenerator": "model",
    "TriplaneField": "model", "GTR_WEIGHTS": "loading", "preflight": "loading", "load_gtr": "loading",
    "build": "loading", "gtr_inputs": "cameras", "gtr_cameras": "cameras",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    from importlib import import_module

    return getattr(import_module(f".{module}", __name__), name)
