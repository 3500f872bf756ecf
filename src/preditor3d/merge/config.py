"""Alg. 1's settings, importable without the merge's libraries (the command line is built from them,
:mod:`preditor3d.options`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

MergeMode = Literal["none", "copy", "average"]
MODES: tuple[str, ...] = ("none", "copy", "average")


@dataclass(frozen=True)
class MergeConfig:
    mode: MergeMode = "average"
    """none: the edited reconstruction alone; copy: copy-paste (Alg. 1 lines 1–2); average: all of Alg. 1."""
    dilation: int = 2
    """d of Alg. 1: voxels of the band around the pasted region that are averaged."""
    theta: float = 0.5
    """θ of Alg. 1: weight of the original field in the band."""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"merge mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if isinstance(self.dilation, bool) or not (isinstance(self.dilation, (int, np.integer)) and self.dilation >= 0):
            raise ValueError(f"dilation must be a whole number ≥ 0, got {self.dilation!r}")
        if not 0.0 <= self.theta <= 1.0:
            raise ValueError(f"theta must be in [0, 1], got {self.theta!r}")
