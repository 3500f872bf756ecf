"""The MVDream edit's settings, torch-free, so the command line is built from them without importing torch
(:mod:`preditor3d.options`): every default lives here, once."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

#: Prompt-to-Prompt modes (``p2p.py``).
P2PMode = Literal["auto", "replace", "refine", "none"]
KeepOutside = Literal["input", "reconstruction", "none"]
DEFAULT_LATENT_SCALE = 0.18215  # MVDream / SD 2.1 VAE scale factor


@dataclass(frozen=True)
class MVDreamEditConfig:
    """Settings of the MVDream edit; the defaults are the paper's (256², 41 steps, CFG 10)."""

    steps: int = 41
    """Denoising steps of the edit; inversion and sampling share this DDPM sub-schedule (DDIMScheduler's)."""
    skip: int = 0
    """Noisiest steps to leave out: inversion and edit start at step ``skip`` (fewer changes when larger).
    The paper does not say; default 0 (all 41 steps). DDPM_inversion uses 36 of 100 (12 for its P2P variant)."""
    guidance: float = 10.0
    """Classifier-free guidance scale of the target branches (paper: 10)."""
    guidance_source: float | None = 10.0
    """Guidance of the source branch, i.e. of the inversion. The paper states one CFG scale, 10, so the
    default is 10 for both; DDPM_inversion uses 3.5 for the source (and 15 for the target). None follows
    ``guidance``."""
    zero_last_noise: bool = False
    """Zero the last step's noise map z_{t_K} as DDPM_inversion does (its reconstruction then ends at μ
    instead of x₀). Off by default: the source branch lands exactly on the input's latents."""
    resolution: int = 256
    """Image size the model runs at (views of another size are resized in and out)."""
    num_views: int = 4
    """Views per sample (MVDream's 4-view model)."""
    p2p: P2PMode = "auto"
    """Prompt-to-Prompt: "replace" (word swap), "refine" (added words), "auto" (replace when both prompts
    have the same number of words) or "none" (no attention control)."""
    cross_replace: float = 0.6
    """Fraction of the steps (from the start) in which targets take the source's cross-attention maps."""
    self_replace: float = 0.2
    """Fraction of the steps in which targets take the source's (4-view) self-attention maps."""
    self_max_tokens: int = 256
    """Self-attention is injected only in layers with at most this many tokens per view (16×16 at 256²)."""
    feature_blend: bool = True
    """Blend every UNet block's features with the source's outside the mask (eq. 1); latents always are."""
    keep_outside: KeepOutside = "input"
    """What the output shows outside the mask: the input pixels, the source reconstruction, or the raw decode."""
    seed: int = 0
    """Seed of the inversion noise: the same seed gives the same edit (``run`` may be given several)."""
    background_threshold: float = 0.03
    """A pixel inside the mask is background (alpha 0) when all its channels exceed 1 − this."""

    def __post_init__(self) -> None:
        for name in ("guidance", "guidance_source"):
            v = getattr(self, name)
            if v is not None and not (np.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name} must be a finite number ≥ 0, got {v}")
        if self.steps < 1:
            raise ValueError(f"steps must be at least 1, got {self.steps}")
        if not 0 <= self.skip < self.steps:
            raise ValueError(f"skip must be in [0, steps), got skip={self.skip} with steps={self.steps}")
        if self.resolution % 8 or self.resolution < 8:
            raise ValueError(f"resolution must be a positive multiple of 8, got {self.resolution}")
        if self.num_views < 1:
            raise ValueError(f"num_views must be at least 1, got {self.num_views}")
        if self.p2p not in ("auto", "replace", "refine", "none"):
            raise ValueError(f"p2p must be auto, replace, refine or none, got {self.p2p!r}")
        if self.keep_outside not in ("input", "reconstruction", "none"):
            raise ValueError(f"keep_outside must be input, reconstruction or none, got {self.keep_outside!r}")
        for name in ("cross_replace", "self_replace"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {v}")
        if not 0.0 <= self.background_threshold < 1.0:
            raise ValueError(f"background_threshold must be in [0, 1), got {self.background_threshold}")

    @property
    def edit_steps(self) -> int:
        """UNet calls of one edit."""
        return self.steps - self.skip


