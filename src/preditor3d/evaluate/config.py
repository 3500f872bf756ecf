"""The evaluation's settings and conventions, importable without the metrics' libraries (the command line
is built from :class:`EvalConfig`, :mod:`preditor3d.options`)."""

from __future__ import annotations

from dataclasses import dataclass

from ..cameras import DEFAULT_ELEVATION, DEFAULT_SIZE

#: Views on the 360° orbit for the CLIP metrics (the paper's N = 70).
CLIP_VIEWS = 70
#: Surface samples per mesh for Chamfer / F-score (Edit3D-Bench: 20,480).
EDIT3D_POINTS = 20480
#: Factor on reported Chamfer distances (the paper reports ×10³).
CHAMFER_SCALE = 1e3


@dataclass(frozen=True)
class EvalConfig:
    """Options of :func:`score_pair`."""

    views: int = CLIP_VIEWS
    """Views on the 360° orbit rendered of each mesh (the paper's N = 70)."""
    size: int = DEFAULT_SIZE
    """Render size in pixels (square); CLIP resizes to its 224."""
    elevation: float = DEFAULT_ELEVATION
    """Orbit elevation in degrees."""
    points: int = EDIT3D_POINTS
    """Surface samples per mesh for Chamfer / F-score (Edit3D-Bench: 20,480)."""
    seed: int = 0
    """Seed of the surface sampling (the same for both meshes)."""
    squared: bool = False
    """Chamfer on squared distances instead of distances (Edit3D-Bench: unsquared)."""
    voxel_size: float | None = None
    """Down-sample region-restricted samples on this voxel size first (Edit3D-Bench: 0.01); None: off."""
    tau: float = 0.01
    """F-score threshold in unit-frame units (1% of the original's largest extent)."""
    chamfer_scale: float = CHAMFER_SCALE
    """Factor on reported Chamfer distances (the paper's ×10³)."""

    def __post_init__(self) -> None:
        if self.views < 1:
            raise ValueError(f"views must be at least 1, got {self.views}")
        if self.size < 8:
            raise ValueError(f"size must be at least 8 pixels, got {self.size}")
        if self.points < 1:
            raise ValueError(f"points must be at least 1, got {self.points}")
        if not self.tau > 0:
            raise ValueError(f"tau must be positive, got {self.tau}")
