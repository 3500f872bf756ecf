"""Stage 6: decode a textured mesh from a field, and assemble the output in the input's own frame.

Marching cubes (scikit-image) runs on the signed distance inside the truncation band only, so the ±trunc
plateaus never produce spurious sheets; vertex colours come from trilinear interpolation of the colour
grid. :func:`assemble` keeps the user's original triangles, visuals untouched, wherever the merged field
equals the original field, and uses the decoded surface only where the edit changed something: both are
clipped to one cut line and zipped together there (:mod:`.cut`), the patch simplified to the input's
density (:mod:`.simplify`) and textured on its own atlas (:mod:`.bake`).
"""

from __future__ import annotations

from .config import ExtractConfig

#: Names served from the submodules, imported when first used (the config alone stays light: the command
#: line reads it without the stage's libraries).
_LAZY = {**{name: "output" for name in ['Assembled', 'PATCH_NAME', 'PartCut', 'Patch', 'assemble', 'changed_region', 'decode_unit_mesh', 'face_centroids', 'faces_in']}, "marching_cubes": "marching"}
__all__ = ["ExtractConfig", *_LAZY]


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    from importlib import import_module

    return getattr(import_module(f".{module}", __name__), name)
