"""The ``gtr`` reconstructor: posed views → GTR's triplanes → a :class:`GTRField` on our grid.

The triplanes T (3 × 40 × 256²) are decoded on the voxel centres of a :class:`~preditor3d.types.GridSpec`
(unit frame, mapped to GTR's world by ``scale``, :mod:`.cameras`). The feature grid V of the paper is T
sampled at those centres: 3 planes × 40 channels = 120 features per voxel, in the order GTR's decoders
read them. It is big (A = 256: 8 GB in float32), so V is computed per box, on demand
(:meth:`GTRField.features_in`); ``Field.features`` (the whole grid) is built only if read.

Geometry: GTR's density ρ (a NeRF density; its meshes are the level set ρ = 10) becomes a signed
distance estimate ``sdf = (10 − ρ) / |∇ρ|`` (central differences on the grid, unit-frame units), clipped
to ±trunc: negative inside, and its zero level set is GTR's ρ = 10 surface. Colour: GTR's colour MLP at
the voxel centres within the truncation band (white elsewhere, where it is never read). Points outside
GTR's scene box decode as empty space.
"""

from __future__ import annotations

from dataclasses import dataclass, field as dc_field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ...fields.mesh import DEFAULT_TRUNC_VOXELS
from ...types import Field, GridSpec, Mask3D, Views
from .cameras import GTRCameras, gtr_inputs

if TYPE_CHECKING:
    import torch

    from .model import TriplaneField, TriplaneGenerator

Box = tuple[slice, slice, slice]


@dataclass(frozen=True)
class GTRReconstructConfig:
    """Settings of the ``gtr`` reconstructor."""

    level: float = 10.0
    """Density of the surface (GTR's marching-cubes level)."""
    scale: float | None = None
    """GTR world units per unit-frame unit; None puts the cameras at GTR's example distance (4)."""
    trunc_voxels: float = DEFAULT_TRUNC_VOXELS
    """Truncation of the signed distance, in voxels (the house's 2)."""
    chunk: int = 1 << 18
    """Points decoded at once (bounds the memory of the decoders)."""
    device: str = "cpu"
    """Torch device of the generator (the grids are decoded on it too)."""
    dtype: str = "float32"
    """Generator dtype: float32, float16 or bfloat16 (the decoders stay float32)."""
    refine_texture: bool = False
    """Refine the colour per object (GTR's inference does, 50 steps): see :mod:`.refine`."""
    refine_steps: int = 50
    """Steps of the texture refinement."""

    def __post_init__(self) -> None:
        if self.dtype not in ("float32", "float16", "bfloat16"):
            raise ValueError(f"GTR dtype must be float32, float16 or bfloat16, got {self.dtype!r}")
        if not np.isfinite(self.level) or self.level <= 0:
            raise ValueError(f"GTR surface level must be a positive density, got {self.level!r}")
        if self.chunk < 1:
            raise ValueError(f"chunk must be at least 1 point, got {self.chunk!r}")
        if self.refine_steps < 0:
            raise ValueError(f"texture refinement steps must be ≥ 0, got {self.refine_steps!r}")
        if self.scale is not None and not (np.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"GTR world scale must be a positive number, got {self.scale!r}")


@dataclass(eq=False)
class TriplaneVolume:
    """One object's triplanes with GTR's decoders and the map from our unit frame to GTR's world."""

    planes: "torch.Tensor"
    """(3, C, S, S) float32: xy, xz, yz."""
    field: "TriplaneField"
    scale: float
    level: float = 10.0
    chunk: int = 1 << 18

    @property
    def feature_dim(self) -> int:
        return 3 * int(self.planes.shape[1])

    def points(self, spec: GridSpec, box: Box) -> np.ndarray:
        """Voxel centres of ``box`` (C order, (n, 3)) in GTR's world."""
        axes = [spec.lo + (np.arange(sl.start, sl.stop) + 0.5) * spec.voxel_size for sl in box]
        g = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        return g * self.scale

    def features_at(self, points: np.ndarray) -> np.ndarray:
        """(n, 3·C) float32 features of GTR-world points (T sampled as GTR's decoder samples it)."""
        import torch

        out = np.empty((len(points), self.feature_dim), dtype=np.float32)
        with torch.no_grad():
            for a in range(0, len(points), self.chunk):
                p = torch.from_numpy(np.ascontiguousarray(points[a:a + self.chunk], dtype=np.float32))
                out[a:a + self.chunk] = self.field.sample(self.planes, p).numpy()
        return out

    def features(self, spec: GridSpec, box: Box) -> np.ndarray:
        """V over ``box``: (bx, by, bz, 3·C) float32."""
        shape = tuple(sl.stop - sl.start for sl in box)
        return self.features_at(self.points(spec, box)).reshape(*shape, self.feature_dim)

    def decode(self, features: np.ndarray, points: np.ndarray | None, what: str = "density") -> np.ndarray:
        """GTR's decoders on (n, 3·C) features at GTR-world ``points``: ``"density"`` (n,) (0 outside the
        scene box; ``points`` None: the features' own density, wherever they are) or ``"color"`` (n, 3)
        sRGB clipped to [0, 1]."""
        import torch

        n = len(features)
        out = np.empty((n,) if what == "density" else (n, 3), dtype=np.float32)
        f = self.field.field
        with torch.no_grad():
            for a in range(0, n, self.chunk):
                x = torch.from_numpy(np.ascontiguousarray(features[a:a + self.chunk], dtype=np.float32))
                if what == "density" and points is None:
                    out[a:a + self.chunk] = f.density(x).numpy()
                elif what == "density":
                    inside = self.field.inside(torch.from_numpy(np.asarray(points[a:a + self.chunk], np.float32)))
                    out[a:a + self.chunk] = torch.where(inside, f.density(x), 0.0).numpy()
                else:
                    out[a:a + self.chunk] = f.color(x).clamp(0.0, 1.0).numpy()
        return out

    def decode_box(self, spec: GridSpec, box: Box, trunc: float, features: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
        """Signed distance (bx,by,bz) and colour (bx,by,bz,3) over ``box`` from GTR's decoders.

        ``features``: V over ``box`` grown by one voxel on every side (clipped to the grid), as
        :func:`grown` gives it (so the gradient at the box's faces uses the same neighbours as on the
        whole grid); None samples the triplanes there."""
        big = grown(box, spec.resolution)
        pts = self.points(spec, big)
        feats = (self.features(spec, big) if features is None else features).reshape(len(pts), -1)
        shape = tuple(sl.stop - sl.start for sl in big)
        rho = self.decode(feats, pts, "density").reshape(shape)
        sdf_big = density_to_sdf(rho, self.level, spec.voxel_size, trunc)
        inner = tuple(slice(b.start - g.start, b.stop - g.start) for b, g in zip(box, big))
        sdf = np.ascontiguousarray(sdf_big[inner])
        color = np.ones(sdf.shape + (3,), dtype=np.float32)
        band = np.abs(sdf) < trunc
        if band.any():
            sel = np.flatnonzero(np.pad(band, [(i.start, s - i.stop) for i, s in zip(inner, shape)]).ravel())
            color[band] = self.decode(feats[sel], pts[sel], "color")
        return sdf, color


def grown(box: Box, resolution: int, pad: int = 1) -> Box:
    """``box`` grown by ``pad`` voxels on every side, clipped to the grid."""
    out = tuple(slice(max(sl.start - pad, 0), min(sl.stop + pad, resolution)) for sl in box)
    return out  # type: ignore[return-value]


def density_to_sdf(rho: np.ndarray, level: float, h: float, trunc: float) -> np.ndarray:
    """``(level − ρ)/|∇ρ|`` clipped to ±trunc (float32): a first-order distance to the level set ρ = level
    (negative inside, where ρ > level), from central differences with spacing ``h``."""
    grads = np.gradient(rho.astype(np.float32), h) if min(rho.shape) > 1 else [np.zeros_like(rho)] * 3
    norm = np.sqrt(sum(g * g for g in grads))
    with np.errstate(divide="ignore", invalid="ignore"):
        d = (np.float32(level) - rho) / np.maximum(norm, np.float32(1e-12))
    return np.clip(d, -trunc, trunc).astype(np.float32)


class GTRField(Field):
    """A :class:`Field` decoded from GTR's triplanes, which also gives the feature grid V.

    ``features`` is the whole V, (A,A,A,3·C) float32, built on first read (A = 256: 8 GB; prefer
    :meth:`features_in`); ``volume`` holds the triplanes and decoders, ``cameras`` the GTR cameras of
    the views it came from."""

    def __init__(self, spec: GridSpec, sdf: np.ndarray, color: np.ndarray, trunc: float, volume: TriplaneVolume,
                 cameras: GTRCameras | None = None) -> None:
        for name, value in (("spec", spec), ("sdf", sdf), ("color", color), ("trunc", float(trunc)),
                            ("volume", volume), ("cameras", cameras)):
            object.__setattr__(self, name, value)
        Field.__post_init__(self)

    def __repr__(self) -> str:
        return f"GTRField(spec={self.spec!r}, trunc={self.trunc!r})"

    def features_in(self, box: Box) -> np.ndarray:
        """V over ``box``: (bx, by, bz, 3·C) float32, sampled from the triplanes."""
        if "features" in self.__dict__:
            return self.__dict__["features"][box]
        return self.volume.features(self.spec, box)

    @cached_property
    def features(self) -> np.ndarray:  # type: ignore[override]
        full = tuple(slice(0, self.spec.resolution) for _ in range(3))
        return self.volume.features(self.spec, full)  # type: ignore[arg-type]


def field_from_volume(volume: TriplaneVolume, spec: GridSpec, trunc: float,
                      cameras: GTRCameras | None = None) -> GTRField:
    """Decode ``volume`` on the whole of ``spec``: the density slab by slab along x (bounded memory), the
    signed distance from it, the colour only in the truncation band."""
    a = spec.resolution
    rho = np.empty(spec.shape, dtype=np.float32)
    step = max(1, volume.chunk // (a * a))
    for x0 in range(0, a, step):
        box = (slice(x0, min(x0 + step, a)), slice(0, a), slice(0, a))
        pts = volume.points(spec, box)
        rho[box] = volume.decode(volume.features_at(pts), pts, "density").reshape(rho[box].shape)
    sdf = density_to_sdf(rho, volume.level, spec.voxel_size, trunc)
    del rho
    color = np.ones(spec.shape + (3,), dtype=np.float32)
    band = np.flatnonzero(np.abs(sdf) < trunc)
    flat = color.reshape(-1, 3)
    for k in range(0, len(band), volume.chunk):
        sel = band[k:k + volume.chunk]
        pts = spec.flat_centers(sel) * volume.scale
        flat[sel] = volume.decode(volume.features_at(pts), pts, "color")
    return GTRField(spec, sdf, color, trunc, volume, cameras)


@dataclass
class GTRReconstructor:
    """``gtr`` backend: GTR (weights under the Snap Inc. Non-Commercial License) on the edited views.

    ``weights``: the ``ckpt.pth`` file or its folder (else ``$PREDITOR3D_WEIGHTS`` or the Hugging Face
    cache, ``snap-research/gtr``); loaded on first use. Tests pass ``generator`` and ``field`` (tiny,
    random-initialised, :func:`.loading.build`) instead."""

    weights: str | Path | None = None
    config: GTRReconstructConfig = dc_field(default_factory=GTRReconstructConfig)
    generator: Any = None
    field: Any = None

    @classmethod
    def from_options(cls, weights: str | Path | None = None, device: str = "cpu", dtype: str = "float32",
                     refine_texture: bool = False, refine_steps: int = 50, scale: float | None = None
                     ) -> "GTRReconstructor":
        """The reconstructor from command-line values (the weights are checked, torch-free, at once)."""
        from .loading import preflight

        preflight(weights)
        return cls(weights, GTRReconstructConfig(scale=scale, device=device, dtype=dtype,
                                                 refine_texture=refine_texture, refine_steps=refine_steps))

    def _models(self) -> tuple["TriplaneGenerator", "TriplaneField"]:
        if self.generator is None or self.field is None:
            import torch

            from .loading import load_gtr

            self.generator, self.field = load_gtr(self.weights, device=self.config.device,
                                                  dtype=getattr(torch, self.config.dtype))
        return self.generator, self.field

    def triplanes(self, views: Views) -> tuple["torch.Tensor", GTRCameras]:
        """GTR's triplanes (3, C, S, S) float32 on the CPU for ``views``, and the GTR cameras used."""
        import torch

        generator, _ = self._models()
        param = next(generator.parameters())
        x, cams = gtr_inputs(views, self.config.scale, generator.config.image_size)
        with torch.no_grad():
            planes = generator(torch.from_numpy(x)[None].to(device=param.device, dtype=param.dtype))[0]
        return planes.float().cpu(), cams

    def volume(self, views: Views) -> tuple[TriplaneVolume, GTRCameras]:
        """The triplane volume of ``views`` (GTR's decoders, our frame's map to its world) and its cameras."""
        planes, cams = self.triplanes(views)
        _, fld = self._models()
        return TriplaneVolume(planes, fld.float().cpu(), cams.scale, self.config.level, self.config.chunk), cams

    def reconstruct_views(self, views: Views, spec: GridSpec) -> GTRField:
        """GTR's reconstruction of any posed views (e.g. the original ones, for V_i) on ``spec``."""
        vol, cams = self.volume(views)
        trunc = self.config.trunc_voxels * spec.voxel_size
        out = field_from_volume(vol, spec, trunc, cams)
        if self.config.refine_texture:
            from .refine import refine_texture

            out = refine_texture(out, views, steps=self.config.refine_steps)
        return out

    def reconstruct(self, edited: Views, original_views: Views, original: Field, user_masks: np.ndarray,
                    removed: Mask3D | None = None) -> GTRField:
        """The protocol's call: GTR on the edited views, on the original field's grid (a feed-forward model
        of the whole object: ``removed`` is not used)."""
        original_views.check_matches(edited)
        return self.reconstruct_views(edited, original.spec)
