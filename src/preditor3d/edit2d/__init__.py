"""Stage 2: the synchronized multi-view edit. Views(original) + user masks + prompts → Views(edited).

Backends: ``provided`` (views edited in any image tool, loaded from disk by the caller) and ``mvdream``
(MVDream + edit-friendly DDPM inversion + Prompt-to-Prompt; ``preditor3d[diffusion]``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol


from ..registry import Registry
from ..types import UserMasks, Views


class Editor(Protocol):
    def edit(self, views: Views, masks: UserMasks, source: str, target: str) -> Views:
        """Return the 4 edited views (same rig) for user masks (N,H,W) bool and a prompt pair."""
        ...


@dataclass
class ProvidedEditor:
    """The edit already exists as images: return them, after checking they fit the original rig."""

    edited: Views

    def edit(self, views: Views, masks: UserMasks, source: str = "", target: str = "") -> Views:
        views.check_matches(self.edited)
        return Views(rgb=self.edited.rgb, alpha=self.edited.alpha, rig=views.rig)


def _mvdream(**options):
    from .mvdream import MVDreamEditor  # lazy: needs torch + diffusers

    return MVDreamEditor.from_options(**options)


EDITORS: Registry[Editor] = Registry("edit2d")
EDITORS.register("provided", ProvidedEditor)
EDITORS.register("mvdream", _mvdream)
