"""The few typed values that flow between stages (see the README's pipeline picture).

All geometry between load and save lives in the *unit frame*: the input mesh translated and scaled
so that its bounding box is centred at the origin with largest extent 1, i.e. inside [-0.5, 0.5]³.
Arrays are numpy; torch appears only inside learned backends.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from .cameras import Rig


@dataclass(frozen=True)
class Frame:
    """Similarity that maps the input's own frame into the unit frame: ``unit = (x − center)·scale``."""

    center: np.ndarray
    scale: float

    @staticmethod
    def fit(vertices: np.ndarray) -> "Frame":
        """The frame that puts ``vertices``' bounding box at the origin with largest extent 1."""
        lo, hi = vertices.min(axis=0), vertices.max(axis=0)
        extent = float((hi - lo).max())
        if not np.isfinite(extent) or extent <= 0:
            raise ValueError("mesh has zero extent: all vertices coincide")
        return Frame(center=((lo + hi) / 2.0).astype(np.float64), scale=1.0 / extent)

    def to_unit(self, points: np.ndarray) -> np.ndarray:
        return (np.asarray(points, dtype=np.float64) - self.center) * self.scale

    def from_unit(self, points: np.ndarray) -> np.ndarray:
        return np.asarray(points, dtype=np.float64) / self.scale + self.center

    @property
    def matrix(self) -> np.ndarray:
        """4×4 input-frame → unit-frame transform."""
        m = np.eye(4)
        m[:3, :3] *= self.scale
        m[:3, 3] = -self.center * self.scale
        return m

    def to_json(self) -> dict[str, Any]:
        return {"center": [float(c) for c in self.center], "scale": float(self.scale)}

    @staticmethod
    def from_json(data: dict[str, Any]) -> "Frame":
        return Frame(center=np.asarray(data["center"], dtype=np.float64), scale=float(data["scale"]))


@dataclass(frozen=True)
class Views:
    """N rendered or edited views of one rig.

    rgb (N,H,W,3) float32 in [0,1], white where alpha is 0; alpha (N,H,W) float32 in [0,1].
    Rendered views also carry depth (N,H,W) float32 along the optical axis (inf on background),
    normal (N,H,W,3) float32 unit world-space normals (0 on background), and face_id (N,H,W) int64
    (−1 on background). Views edited outside the renderer carry None for those.
    """

    rgb: np.ndarray
    alpha: np.ndarray
    rig: Rig
    depth: np.ndarray | None = None
    normal: np.ndarray | None = None
    face_id: np.ndarray | None = None

    def __post_init__(self) -> None:
        n, h, w = self.alpha.shape
        if self.rgb.shape != (n, h, w, 3):
            raise ValueError(f"rgb must be {(n, h, w, 3)} to match alpha, got {self.rgb.shape}")
        if len(self.rig) != n:
            raise ValueError(f"{n} views but the rig has {len(self.rig)} cameras")
        if self.rig.size != (h, w):
            raise ValueError(f"views are {h}×{w} but the rig's cameras are {self.rig.size[0]}×{self.rig.size[1]}")

    @property
    def count(self) -> int:
        return self.alpha.shape[0]

    @property
    def size(self) -> tuple[int, int]:
        return self.alpha.shape[1], self.alpha.shape[2]

    @property
    def silhouette(self) -> np.ndarray:
        """(N,H,W) bool: where the object covers the pixel."""
        return self.alpha > 0.5

    def check_matches(self, other: "Views", what: str = "edited views") -> None:
        """Refuse ``other`` unless it holds as many views of the same size (the one place this is
        checked; the cameras themselves are compared where views are read, :func:`viewsio.read_views`)."""
        if other.alpha.shape != self.alpha.shape:
            raise ValueError(f"{what} are {other.count} views of {other.size[1]}×{other.size[0]} pixels; the "
                             f"original views are {self.count} of {self.size[1]}×{self.size[0]}")


@dataclass(frozen=True)
class UserMasks:
    """Masks over N views, validated once, where a run starts (:meth:`of`): ``data`` (N,H,W) bool, one
    per view of the views they were painted on. Stages take this value and check nothing again;
    ``np.asarray`` of it is its data."""

    data: np.ndarray

    @staticmethod
    def of(masks: "np.ndarray | UserMasks", views: Views, what: str = "user masks", allow_empty: bool = False
           ) -> "UserMasks":
        """Validate ``masks`` against ``views`` (one (H,W) mask per view, something painted unless
        ``allow_empty``); a value that already is :class:`UserMasks` is returned as it is."""
        if isinstance(masks, UserMasks):
            return masks
        m = np.asarray(masks)
        if m.ndim != 3 or m.shape != views.alpha.shape:
            raise ValueError(f"{what} must be {views.count} masks of {views.size[0]}×{views.size[1]} "
                             f"(one per view), got an array of shape {m.shape}")
        m = m.astype(bool)
        if not allow_empty and not m.any():
            raise ValueError(f"all {what} are empty: paint the region to edit")
        m.setflags(write=False)
        return UserMasks(m)

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        return self.data if dtype is None else self.data.astype(dtype)


@dataclass(frozen=True)
class Regions2D:
    """The 2D edit regions per view: what went away (on the original views) and what came (on the
    edited views). Both (N,H,W) bool."""

    original: np.ndarray
    edited: np.ndarray

    def __post_init__(self) -> None:
        if self.original.shape != self.edited.shape or self.original.ndim != 3:
            raise ValueError(f"region masks must both be (N,H,W), got {self.original.shape} and {self.edited.shape}")


@dataclass(frozen=True)
class GridSpec:
    """A cubic voxel grid of ``resolution``³ cells over [lo, hi]³ in the unit frame.

    Voxel (i, j, k) has its centre at ``lo + (index + 0.5)·voxel_size`` along x, y, z (axis 0 is x).
    """

    resolution: int
    lo: float
    hi: float

    @staticmethod
    def unit(resolution: int, pad_voxels: int = 2) -> "GridSpec":
        """A grid over the unit cube with ``pad_voxels`` empty cells on each side, so surfaces that touch
        the cube's faces still close under marching cubes."""
        if resolution < 8 + 2 * pad_voxels:
            raise ValueError(f"grid resolution must be at least {8 + 2 * pad_voxels}, got {resolution}")
        h = 1.0 / (resolution - 2 * pad_voxels)
        return GridSpec(int(resolution), -0.5 - pad_voxels * h, 0.5 + pad_voxels * h)

    @property
    def voxel_size(self) -> float:
        return (self.hi - self.lo) / self.resolution

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.resolution,) * 3

    @property
    def index_to_world(self) -> np.ndarray:
        """4×4 matrix taking (i, j, k, 1) voxel indices to the voxel centre in the unit frame."""
        h = self.voxel_size
        m = np.eye(4) * h
        m[3, 3] = 1.0
        m[:3, 3] = self.lo + 0.5 * h
        return m

    def centers(self, index: np.ndarray) -> np.ndarray:
        """Voxel centres (N,3) for integer indices (N,3)."""
        return self.lo + (np.asarray(index, dtype=np.float64) + 0.5) * self.voxel_size

    def flat_centers(self, flat: np.ndarray) -> np.ndarray:
        """Voxel centres for flat (raveled, C-order) indices."""
        return self.centers(np.stack(np.unravel_index(flat, self.shape), axis=1))

    def to_index(self, points: np.ndarray) -> np.ndarray:
        """Integer voxel index (N,3) containing each point (may fall outside the grid)."""
        return np.floor((np.asarray(points) - self.lo) / self.voxel_size).astype(np.int64)


@dataclass(frozen=True)
class Field:
    """A voxel field in the unit frame: truncated signed distance and colour.

    sdf (A,A,A) float32: signed distance in unit-frame units, negative inside, clipped to ±trunc.
    color (A,A,A,3) float32 in [0,1]: surface colour, meaningful where |sdf| < trunc.
    features: optional (A,A,A,F) float32 channels for learned backends (GTR's F=40).
    Stages that only need a sub-box read it with :meth:`sdf_in` / :meth:`color_in`, which subclasses that
    hold their arrays lazily (:class:`PatchedField`, the original's sparse colour) answer without A³ work.
    """

    spec: GridSpec
    sdf: np.ndarray
    color: np.ndarray
    trunc: float
    features: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.sdf.shape != self.spec.shape:
            raise ValueError(f"sdf must be {self.spec.shape}, got {self.sdf.shape}")
        if self.color.shape != self.spec.shape + (3,):
            raise ValueError(f"color must be {self.spec.shape + (3,)}, got {self.color.shape}")

    @cached_property
    def occupancy(self) -> np.ndarray:
        """(A,A,A) bool: voxel centres inside the surface (computed once; fields are not mutated after
        construction)."""
        return self.sdf < 0

    @cached_property
    def cache(self) -> dict:
        """Per-field memo for derived arrays (e.g. depth maps per rig); fields are never mutated."""
        return {}

    @cached_property
    def band(self) -> np.ndarray:
        """(A,A,A) bool: voxels inside the truncation band, where distances are exact."""
        return np.abs(self.sdf) < self.trunc

    def sdf_in(self, box: tuple[slice, slice, slice]) -> np.ndarray:
        """The signed distance over a sub-box (read only: may be a view into the field's arrays)."""
        return self.sdf[box]

    def color_in(self, box: tuple[slice, slice, slice]) -> np.ndarray:
        """The colour over a sub-box (read only: may be a view into the field's arrays)."""
        return self.color[box]

    def color_at(self, flat: np.ndarray) -> np.ndarray:
        """The colour (K,3) at flat (C-order) voxel indices, without reading whole boxes."""
        return self.color.reshape(-1, 3)[flat]

    def sdf_at(self, flat: np.ndarray) -> np.ndarray:
        """The signed distance (K,) at flat (C-order) voxel indices."""
        return self.sdf.reshape(-1)[flat]


def owned(array: np.ndarray) -> np.ndarray:
    """``array`` itself when it is a fresh array that nothing else holds (what a box read builds), else a
    copy: a writable private array from a read, without copying twice."""
    return array if array.base is None and array.flags.writeable and array.flags.owndata else array.copy()


def _overlap(outer: tuple[slice, ...], inner: tuple[slice, ...]
             ) -> tuple[tuple[slice, ...], tuple[slice, ...]] | None:
    """Where box ``inner`` meets box ``outer``: that part as slices relative to each (None if apart)."""
    lo = [max(a.start, b.start) for a, b in zip(outer, inner)]
    hi = [min(a.stop, b.stop) for a, b in zip(outer, inner)]
    if any(x >= y for x, y in zip(lo, hi)):
        return None
    return (tuple(slice(x - a.start, y - a.start) for x, y, a in zip(lo, hi, outer)),
            tuple(slice(x - b.start, y - b.start) for x, y, b in zip(lo, hi, inner)))


class PatchedField(Field):
    """A :class:`Field` equal to ``base`` outside the voxel box ``box`` and to ``patch_sdf`` /
    ``patch_color`` inside it: an edit stored without A³ copies. Reads of sub-boxes (:meth:`sdf_in`,
    :meth:`color_in`) never build dense arrays; ``sdf`` and ``color`` are built (once) on first use."""

    def __init__(self, base: Field, box: tuple[slice, slice, slice], patch_sdf: np.ndarray,
                 patch_color: np.ndarray) -> None:
        box = tuple(slice(int(sl.start), int(sl.stop)) for sl in box)
        shape = tuple(sl.stop - sl.start for sl in box)
        if patch_sdf.shape != shape or patch_color.shape != shape + (3,):
            raise ValueError(f"patch must be {shape} (+3 for colour), got {patch_sdf.shape} and {patch_color.shape}")
        for name, value in (("spec", base.spec), ("trunc", base.trunc), ("features", None), ("base", base),
                            ("box", box), ("patch_sdf", patch_sdf), ("patch_color", patch_color)):
            object.__setattr__(self, name, value)

    def __repr__(self) -> str:
        return f"PatchedField(spec={self.spec!r}, trunc={self.trunc!r}, box={self.box!r})"

    @cached_property
    def sdf(self) -> np.ndarray:  # type: ignore[override]
        out = np.array(self.base.sdf, copy=True)
        out[self.box] = self.patch_sdf
        return out

    @cached_property
    def color(self) -> np.ndarray:  # type: ignore[override]
        out = np.array(self.base.color, copy=True)
        out[self.box] = self.patch_color
        return out

    def _read(self, box: tuple[slice, slice, slice], patch: np.ndarray, base_read) -> np.ndarray:
        inner = _overlap(self.box, box)
        if inner is None:
            return base_read(box)
        in_patch, in_box = inner
        if all(sl.start == 0 and sl.stop == b.stop - b.start for sl, b in zip(in_box, box)):
            return patch[in_patch]  # the box lies inside the patch
        out = np.array(base_read(box), copy=True)
        out[in_box] = patch[in_patch]
        return out

    def sdf_in(self, box: tuple[slice, slice, slice]) -> np.ndarray:
        if "sdf" in self.__dict__:
            return self.sdf[box]
        return self._read(box, self.patch_sdf, self.base.sdf_in)

    def color_in(self, box: tuple[slice, slice, slice]) -> np.ndarray:
        if "color" in self.__dict__:
            return self.color[box]
        return self._read(box, self.patch_color, self.base.color_in)

    def color_at(self, flat: np.ndarray) -> np.ndarray:
        if "color" in self.__dict__:
            return self.color.reshape(-1, 3)[flat]
        return self._at(flat, self.patch_color, self.base.color_at)

    def sdf_at(self, flat: np.ndarray) -> np.ndarray:
        if "sdf" in self.__dict__:
            return self.sdf.reshape(-1)[flat]
        return self._at(flat, self.patch_sdf, self.base.sdf_at)

    def _at(self, flat: np.ndarray, patch: np.ndarray, base_at) -> np.ndarray:
        flat = np.asarray(flat)
        local = [i - sl.start for i, sl in zip(np.unravel_index(flat, self.spec.shape), self.box)]
        inside = np.ones(len(flat), dtype=bool)
        for i, sl in zip(local, self.box):
            inside &= (i >= 0) & (i < sl.stop - sl.start)
        out = np.empty((len(flat),) + patch.shape[3:], dtype=patch.dtype)
        out[inside] = patch[tuple(i[inside] for i in local)]
        if not inside.all():
            out[~inside] = base_at(flat[~inside])
        return out


@dataclass(frozen=True)
class Mask3D:
    """A boolean region on a grid: (A,A,A) bool ``data`` on ``spec``."""

    spec: GridSpec
    data: np.ndarray

    def __post_init__(self) -> None:
        if self.data.shape != self.spec.shape or self.data.dtype != bool:
            raise ValueError(f"a Mask3D must be a bool array of shape {self.spec.shape}, got "
                             f"{self.data.dtype} {self.data.shape}")

    @property
    def count(self) -> int:
        return int(self.data.sum())
