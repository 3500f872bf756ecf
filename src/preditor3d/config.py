"""The pipeline's settings (:class:`EditConfig`), importable without the stages' libraries: the command
line is built from them (:mod:`preditor3d.options`), so each default lives here once."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from .extract.config import ExtractConfig
from .merge.config import MergeConfig

DEFAULT_RESOLUTION = 128


@dataclass(frozen=True)
class EditConfig:
    """Options of the core pipeline (the CLI's ``edit`` flags map onto these)."""

    resolution: int = DEFAULT_RESOLUTION
    """A: voxels per side of the editing grid, 64 (fast), 128 or 256 (finest)."""
    merge: MergeConfig = field(default_factory=MergeConfig)
    """Alg. 1's mode, dilation d and θ."""
    reconstruct: Literal["carve", "fit", "gtr"] = "fit"
    """How the edited object is reconstructed from the edited views: fit (the default: silhouette carving
    made as round as the silhouettes allow, each horizontal slice the ellipse inscribed in its bounding
    rectangle; offline), carve (the visual hull of the edited views; offline) or gtr (the paper's
    feed-forward GTR; torch and its weights, --weights-gtr)."""
    lift: Literal["visibility", "colour"] = "visibility"
    """How the 2D regions become 3D masks: visibility (each voxel by the views that see it) or colour (the
    paper's Sec. 3.3: the regions painted in a preset colour, reconstructed, and read back by colour)."""
    merge_space: Literal["fields", "features"] = "fields"
    """fields: merge the decoded fields (your original stays exact); features: Alg. 1 on GTR's feature
    grids of the original and the edited views, decoded after the merge (the paper's setting; needs
    --reconstruct gtr)."""
    extract: ExtractConfig = field(default_factory=ExtractConfig)
    """How the patch is made and joined: its colours, the seam, its triangle count."""
    keep_original: bool = True
    """Keep your own triangles, exactly, wherever the merged field equals the original (else the whole
    object is decoded from the grid)."""
    size: int = 256
    """Pixels per side of the 4 views."""
    progress: bool = True
    """Show a progress bar over the stages."""
    cache: bool = True
    """Reuse the original's field from the on-disk cache ($PREDITOR3D_CACHE, else
    $XDG_CACHE_HOME/preditor3d) and store it there; off, it is computed afresh and nothing is written."""
