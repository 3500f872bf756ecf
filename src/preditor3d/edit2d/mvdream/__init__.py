"""The ``mvdream`` backend of ``edit2d`` (needs ``preditor3d[diffusion]``: torch, diffusers, transformers).

MVDream's multi-view UNet (``unet``), its camera conditioning derived from the project's rig (``camera``,
pure numpy), edit-friendly DDPM inversion (``inversion``), Prompt-to-Prompt (``p2p``), masked blending
(``blend``), the editor (``pipeline``), weight loading (``loading``) and random-initialised components of
the real architecture for tests and benchmarks (``testing``).

Names are imported lazily, so ``preditor3d.edit2d.mvdream.camera`` works without torch.
"""

from __future__ import annotations

from typing import Any

_EXPORTS = {
    "MVDreamEditor": "pipeline", "MVDreamEditConfig": "config", "EditResult": "pipeline", "EditState": "pipeline",
    "MultiViewUNet": "unet", "UNetConfig": "unet",
    "camera_embedding": "camera", "rig_camera_embedding": "camera",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    from importlib import import_module

    return getattr(import_module(f".{module}", __name__), name)
