"""Settings of the extraction stage (:class:`ExtractConfig`), importable without the stage's libraries: the
command line is built from them (:mod:`preditor3d.options`), so each default lives here once."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class ExtractConfig:
    """How the changed region is decoded and joined to the kept triangles. The defaults make the patch an
    artist can use as it is (stitched, light, textured); :data:`RAW` is the core's fast path."""

    patch_colors: Literal["vertex", "texture"] = "texture"
    """How the patch carries its colour: a texture baked on its own UV atlas in a PBR material like the
    nearest original one, or vertex colours (a fraction of a second less)."""
    seamless: bool = True
    """Cut the kept triangles and the patch along one line and stitch them there, so the edit opens no
    cracks (the faces the cut crosses are split); off: the raw patch beside the kept triangles."""
    simplify: bool = True
    """Decimate the patch towards the input's triangle density around the edit, never moving its surface
    further than half a voxel; off: raw marching cubes."""
    patch_faces: int | None = None
    """Decimate the patch to this many triangles, whatever the error (implies simplify)."""
    max_error_voxels: float = 0.5
    """Largest distance, in voxels, that simplifying the patch may move its surface."""
    texels_per_voxel: float = 2.0
    """Resolution of the patch's baked texture, in texels per voxel of the editing grid."""

    def __post_init__(self) -> None:
        if self.patch_faces is not None and self.patch_faces < 4:
            raise ValueError(f"patch_faces must be at least 4, got {self.patch_faces}")
        if self.patch_colors not in ("texture", "vertex"):
            raise ValueError(f"patch_colors must be 'texture' or 'vertex', got {self.patch_colors!r}")
        if not self.max_error_voxels > 0:
            raise ValueError(f"max_error_voxels must be positive, got {self.max_error_voxels}")
        if not self.texels_per_voxel > 0:
            raise ValueError(f"texels_per_voxel must be positive, got {self.texels_per_voxel}")


#: The raw patch: marching cubes beside the kept triangles, vertex colours (what the core's speed targets
#: measure, ``benchmarks/bench_core.py``; ``--no-seamless --no-simplify --patch-colors vertex``).
RAW = ExtractConfig(patch_colors="vertex", seamless=False, simplify=False)
