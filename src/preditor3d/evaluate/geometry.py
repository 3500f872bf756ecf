"""Geometry metrics: Chamfer distance, F-score and their edit-region variants (no torch).

All points and meshes must already be in **one common frame** — for ``preditor3d eval`` the unit frame
of the *original* mesh (:class:`~preditor3d.types.Frame`: largest extent 1), with the edited mesh mapped
by the same frame. Distances are in that frame's units.

Conventions (the literature mixes them; every result says which one it holds):

* **Chamfer** ``CD(A, B) = ½ (mean_a min_b ‖a−b‖ + mean_b min_a ‖b−a‖)``: the *mean* of the two
  directed mean nearest-neighbour distances, unsquared unless ``squared=True`` (then ‖·‖²).
  This is Edit3D-Bench's convention (``(mean(d0) + mean(d1)) / 2``, unsquared, 20,480 surface samples
  per mesh, points inside the 3D edit region removed, then a 0.01 voxel down-sampling).
  The PrEditor3D paper reports Chamfer to the input ×10³ (Tab. 5) without stating squaring or sample
  count; :data:`CHAMFER_SCALE` is that factor, and the output of :func:`chamfer` names the convention.
* **F-score@τ** (Tatarchenko et al. 2019): precision = share of predicted points closer than τ to the
  reference, recall = share of reference points closer than τ to the prediction, F = 2PR/(P+R).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Union

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from ..fields import MeshQuery
from ..types import Mask3D
from .config import CHAMFER_SCALE, EDIT3D_POINTS  # noqa: F401 - the conventions, re-exported

if TYPE_CHECKING:
    from ..asset import Asset

#: Edit3D-Bench's voxel size for down-sampling the (masked) samples before the Chamfer distance.
EDIT3D_VOXEL = 0.01

#: A 3D edit region: a callable ``points (N,3) → bool (N,)``, a :class:`Mask3D` on a unit-frame grid, or a
#: watertight :class:`trimesh.Trimesh` whose inside is the region (Edit3D-Bench's ``3d_edit_region.glb``).
Region = Union[Callable[[np.ndarray], np.ndarray], Mask3D, trimesh.Trimesh]


@dataclass(frozen=True)
class ChamferResult:
    """Both directed Chamfer terms and their mean, with the convention they follow.

    a_to_b: mean over points a of min_b ‖a−b‖ (‖·‖² if ``squared``); b_to_a: the reverse.
    n_a, n_b: how many points entered each side (after any region filter and down-sampling).
    An empty side makes the distance +inf (the infimum over an empty set); both sides empty gives 0.
    """

    a_to_b: float
    b_to_a: float
    squared: bool
    n_a: int
    n_b: int

    @property
    def mean(self) -> float:
        """½ (a_to_b + b_to_a): Edit3D-Bench's Chamfer distance (unsquared) and this project's default."""
        return 0.5 * (self.a_to_b + self.b_to_a)

    @property
    def total(self) -> float:
        """a_to_b + b_to_a: the "sum of both directions" convention some papers use (= 2·mean)."""
        return self.a_to_b + self.b_to_a

    @property
    def convention(self) -> str:
        norm = "squared L2" if self.squared else "L2 (unsquared)"
        return f"mean of the two directed mean nearest-neighbour {norm} distances"

    def to_dict(self, scale: float = 1.0) -> dict[str, float | int | str | bool]:
        """Plain values for JSON; distances multiplied by ``scale`` (e.g. :data:`CHAMFER_SCALE`)."""
        return {"chamfer": self.mean * scale, "a_to_b": self.a_to_b * scale, "b_to_a": self.b_to_a * scale,
                "scale": scale, "squared": self.squared, "n_a": self.n_a, "n_b": self.n_b,
                "convention": self.convention}


@dataclass(frozen=True)
class FScore:
    """F-score at threshold ``tau`` of a prediction against a reference (all in [0, 1])."""

    precision: float
    recall: float
    fscore: float
    tau: float

    def to_dict(self) -> dict[str, float]:
        return {"precision": self.precision, "recall": self.recall, "fscore": self.fscore, "tau": self.tau}


def _points(name: str, points: np.ndarray, allow_empty: bool = False) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name} must be an (N,3) array of points, got shape {p.shape}")
    if not allow_empty and len(p) == 0:
        raise ValueError(f"{name} holds no points; a distance to an empty set is undefined")
    if not np.isfinite(p).all():
        raise ValueError(f"{name} holds NaN or infinite coordinates")
    return p


def _nearest(query: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Distance (N,) from each query point to its nearest reference point (exact, k-d tree)."""
    d, _ = cKDTree(ref).query(query, k=1)
    return d


def chamfer(a_points: np.ndarray, b_points: np.ndarray, squared: bool = False) -> ChamferResult:
    """Chamfer distance between point sets (N,3) and (M,3); see the module docstring for the convention.

    ``squared=False``: ‖a−b‖ (Edit3D-Bench); ``squared=True``: ‖a−b‖² (the "CD-L2" of point-cloud work).
    """
    a = _points("a_points", a_points)
    b = _points("b_points", b_points)
    da, db = _nearest(a, b), _nearest(b, a)
    if squared:
        da, db = da**2, db**2
    return ChamferResult(float(da.mean()), float(db.mean()), bool(squared), len(a), len(b))


def fscore(a: np.ndarray, b: np.ndarray, tau: float) -> FScore:
    """F-score@τ of prediction ``a`` (N,3) against reference ``b`` (M,3): distances strictly below τ count."""
    if not np.isfinite(tau) or tau <= 0:
        raise ValueError(f"tau must be a positive distance, got {tau!r}")
    pa = _points("a", a)
    pb = _points("b", b)
    precision = float((_nearest(pa, pb) < tau).mean())
    recall = float((_nearest(pb, pa) < tau).mean())
    f = 0.0 if precision + recall == 0 else 2.0 * precision * recall / (precision + recall)
    return FScore(precision, recall, f, float(tau))


def sample_surface(mesh: trimesh.Trimesh, n: int = EDIT3D_POINTS, seed: int = 0) -> np.ndarray:
    """``n`` points (n,3) sampled uniformly by area on ``mesh``'s surface, reproducibly for a ``seed``.

    The same seed on the same mesh gives the same points, so a mesh compared with itself scores exactly 0.
    """
    if not isinstance(mesh, trimesh.Trimesh):
        raise ValueError(f"mesh must be a trimesh.Trimesh, got {type(mesh).__name__}")
    if n < 1:
        raise ValueError(f"n must be at least 1 sample, got {n}")
    if len(mesh.faces) == 0 or not mesh.area > 0:
        raise ValueError("mesh has no surface to sample (no faces or zero area)")
    points, _ = trimesh.sample.sample_surface(mesh, int(n), seed=seed)
    return np.asarray(points, dtype=np.float64)


def region_contains(region: Region, points: np.ndarray) -> np.ndarray:
    """(N,) bool: which of ``points`` (N,3, unit frame) lie inside ``region``.

    A :class:`Mask3D` is looked up at the voxel holding each point (outside its grid counts as outside);
    a mesh must be watertight (inside by ray parity); a callable must return (N,) bools.
    """
    p = _points("points", points, allow_empty=True)
    if isinstance(region, Mask3D):
        idx = region.spec.to_index(p)
        ok = np.all((idx >= 0) & (idx < region.spec.resolution), axis=1)
        out = np.zeros(len(p), dtype=bool)
        i = idx[ok]
        out[ok] = region.data[i[:, 0], i[:, 1], i[:, 2]]
        return out
    if isinstance(region, trimesh.Trimesh):
        if not region.is_watertight:
            raise ValueError("region mesh must be watertight so that inside/outside is defined")
        return np.asarray(region.contains(p), dtype=bool) if len(p) else np.zeros(0, dtype=bool)
    if callable(region):
        out = np.asarray(region(p))
        if out.shape != (len(p),) or out.dtype != bool:
            raise ValueError(f"region callable must return a ({len(p)},) bool array, got {out.dtype} {out.shape}")
        return out
    raise ValueError(f"region must be a callable, a Mask3D or a watertight trimesh.Trimesh, got "
                     f"{type(region).__name__}")


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """One point per occupied voxel, the mean of its points (Open3D's ``voxel_down_sample``, which
    Edit3D-Bench applies with 0.01): voxels of ``voxel_size`` anchored half a voxel below the minimum."""
    if not np.isfinite(voxel_size) or voxel_size <= 0:
        raise ValueError(f"voxel_size must be a positive length, got {voxel_size!r}")
    p = _points("points", points, allow_empty=True)
    if len(p) == 0:
        return p
    lo = p.min(axis=0) - 0.5 * voxel_size
    key = np.floor((p - lo) / voxel_size).astype(np.int64)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.stack([np.bincount(inverse, weights=p[:, k], minlength=len(counts)) for k in range(3)], axis=1)
    return sums / counts[:, None]


def _chamfer_allow_empty(a: np.ndarray, b: np.ndarray, squared: bool) -> ChamferResult:
    if len(a) and len(b):
        return chamfer(a, b, squared=squared)
    if not len(a) and not len(b):
        return ChamferResult(0.0, 0.0, bool(squared), 0, 0)
    return ChamferResult(float("inf"), float("inf"), bool(squared), len(a), len(b))


def region_chamfer(output_mesh: trimesh.Trimesh, reference_mesh: trimesh.Trimesh, region_mask: Region,
                   inside: bool, n: int = EDIT3D_POINTS, seed: int = 0, squared: bool = False,
                   voxel_size: float | None = None) -> ChamferResult:
    """Chamfer distance between two meshes restricted to one side of an edit region.

    ``inside=False`` — the *unedited-region* variant (Edit3D-Bench): ``n`` surface samples of each mesh,
    the points inside the region removed from both sets. ``inside=True`` — the *edited-region* variant:
    only the points inside the region kept. ``voxel_size`` (Edit3D-Bench: :data:`EDIT3D_VOXEL`) down-samples
    both filtered sets first. Use an input mesh as reference for preservation, a ground truth for accuracy.
    Both meshes are sampled with the same ``seed``. ``a`` is the output, ``b`` the reference.
    """
    a = sample_surface(output_mesh, n, seed)
    b = sample_surface(reference_mesh, n, seed)
    in_a, in_b = region_contains(region_mask, a), region_contains(region_mask, b)
    a = a[in_a] if inside else a[~in_a]
    b = b[in_b] if inside else b[~in_b]
    if voxel_size is not None:
        a, b = voxel_downsample(a, voxel_size), voxel_downsample(b, voxel_size)
    return _chamfer_allow_empty(a, b, squared)


# ------------------------------------------- exact point-to-surface distances (the bench's scores)
@dataclass
class SurfaceRef:
    """A reference surface with what exact point-to-surface queries need (its AABB tree, built once)."""

    asset: "Asset"
    mesh_query: MeshQuery

    @staticmethod
    def of(asset: "Asset") -> "SurfaceRef":
        return SurfaceRef(asset, MeshQuery(asset.vertices, asset.faces))

    def query(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Exact distance to the surface and the sRGB colour at the closest surface point."""
        if len(points) == 0:
            return np.zeros(0), np.zeros((0, 3), np.float32)
        d, f, b, _ = self.mesh_query.query(points)
        return d, self.asset.sample_color(f, b)


def surface_samples(asset: "Asset", n: int = EDIT3D_POINTS, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` area-uniform points on the asset (unit frame) and their sRGB colours."""
    mesh = asset.unit_mesh()
    if len(mesh.faces) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.float32)
    pts, face = trimesh.sample.sample_surface(mesh, n, seed=seed)
    bary = trimesh.triangles.points_to_barycentric(mesh.triangles[face], pts)
    return pts, asset.sample_color(face, np.clip(bary, 0, 1))


def _inside(mask: Mask3D, points: np.ndarray) -> np.ndarray:
    idx = mask.spec.to_index(points)
    ok = np.all((idx >= 0) & (idx < mask.spec.resolution), axis=1)
    out = np.zeros(len(points), dtype=bool)
    out[ok] = mask.data[tuple(idx[ok].T)]
    return out


def restricted_chamfer(a: tuple[SurfaceRef, np.ndarray], b: tuple[SurfaceRef, np.ndarray], region: Mask3D,
                       inside: bool) -> float:
    """Mean of the two directed mean point-to-surface distances, over samples inside/outside ``region``.

    ``a`` and ``b`` are (surface, samples) pairs. A direction with no samples is left out; none at all → 0.
    """
    terms = []
    for (src_pts, dst) in ((a[1], b[0]), (b[1], a[0])):
        keep = _inside(region, src_pts) == inside
        if keep.any():
            terms.append(float(dst.query(src_pts[keep])[0].mean()))
    return float(np.mean(terms)) if terms else 0.0


def colour_error(out_pts: np.ndarray, out_rgb: np.ndarray, ref: SurfaceRef, region: Mask3D) -> float:
    """Mean absolute sRGB difference (0–1) between output surface points outside ``region`` and the
    reference colour at their nearest reference surface point."""
    keep = ~_inside(region, out_pts)
    if not keep.any():
        return 0.0
    _, rgb = ref.query(out_pts[keep])
    return float(np.abs(out_rgb[keep] - rgb).mean())
