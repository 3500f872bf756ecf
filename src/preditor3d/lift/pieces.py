"""Whole pieces of the original mesh for the lifted masks: a part that goes away goes whole.

Visibility lifting (:func:`~preditor3d.lift.lift_region`) takes what the views see of a region and, of
what no view sees, only what lies in the region in every view. The hidden half of a replaced wheel
(behind the wheel in the side view, behind the body in the others) is in neither, so it stays: from any
other side it shows as a black remnant inside and beside the new cone. Taking every hidden voxel that
some views place in the region instead would also take the body behind a head (it is hidden behind the
head in three views).

Meshes are made of pieces, sets of triangles joined by shared corners (a wheel, an eye, an antenna): a
piece of which nearly all that the views see lies in the region (:data:`PIECE_SHARE` of its pixels) is
taken whole, its hidden voxels too: the voxels its surface crosses and those it encloses. A piece the
region covers only in part (a head modelled with its body as one surface) is left to visibility lifting.
Corners are joined by position, so vertices split at UV seams or normal creases still join their faces.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage, sparse

from ..asset import Asset
from ..fields.queries import lattice_samples
from ..types import GridSpec, Mask3D, Views

#: A piece is taken whole when at least this share of its pixels (over all views) lies in the region.
PIECE_SHARE = 0.9
#: A taken piece goes away (for the reconstruction) when the edited views show background on this share
#: of its pixels.
GONE_SHARE = 0.05


@dataclass(frozen=True)
class MeshPieces:
    """The pieces of a mesh and what of each the views see: ``labels`` (F,) the piece of each face,
    ``pixels`` (N,H,W) the piece each pixel shows (−1 on background)."""

    vertices: np.ndarray
    faces: np.ndarray
    labels: np.ndarray
    count: int
    pixels: np.ndarray

    @classmethod
    def of(cls, asset: Asset, views: Views) -> "MeshPieces | None":
        """The pieces of ``asset`` as rendered in ``views`` (None when the views carry no face ids of it:
        images read from disk)."""
        if views.face_id is None or len(asset.faces) == 0 or int(np.max(views.face_id)) >= len(asset.faces):
            return None  # no face ids, or not this asset's
        labels, count = face_pieces(asset.vertices, asset.faces)
        fid = np.asarray(views.face_id)
        pixels = np.where(fid >= 0, labels[np.clip(fid, 0, None)], -1)
        return cls(np.asarray(asset.vertices), np.asarray(asset.faces), labels, count, pixels)

    def taken(self, regions: np.ndarray, share: float = PIECE_SHARE) -> np.ndarray:
        """Indices of the pieces seen in ``regions`` (N,H,W bool) for at least ``share`` of their pixels."""
        regions = np.asarray(regions, dtype=bool)
        if regions.shape != self.pixels.shape:
            raise ValueError(f"regions must be {self.pixels.shape}, got {regions.shape}")
        seen = self.pixels >= 0
        total = np.bincount(self.pixels[seen], minlength=self.count)
        inside = np.bincount(self.pixels[seen & regions], minlength=self.count)
        return np.flatnonzero((inside > 0) & (inside >= share * total))

    def gone(self, pieces: np.ndarray, silhouette: np.ndarray, share: float = GONE_SHARE) -> np.ndarray:
        """Those of ``pieces`` that the edit takes away, at least in part: where they showed, the edited
        views' ``silhouette`` (N,H,W bool) is off for at least ``share`` of their pixels (a recoloured
        piece keeps every pixel)."""
        pieces = np.asarray(pieces, dtype=np.int64)
        seen = self.pixels >= 0
        total = np.bincount(self.pixels[seen], minlength=self.count)
        off = np.bincount(self.pixels[seen & ~np.asarray(silhouette, dtype=bool)], minlength=self.count)
        return pieces[off[pieces] >= share * np.maximum(total[pieces], 1)]

    def voxels(self, pieces: np.ndarray, spec: GridSpec) -> np.ndarray:
        """(A,A,A) bool: the voxels that the ``pieces``' surfaces cross or enclose, less those inside a piece
        that stays (one seen and not among ``pieces``): an antenna's foot buried in the head goes, the head
        around it stays whole."""
        pieces = np.asarray(pieces, dtype=np.int64)
        out, box = self._solid(pieces, spec)
        if box is None:
            return out
        seen = np.zeros(self.count, dtype=bool)
        seen[np.unique(self.pixels[self.pixels >= 0])] = True
        seen[pieces] = False
        lo, hi = np.array([sl.start for sl in box]), np.array([sl.stop for sl in box])
        for p in np.flatnonzero(seen):  # the staying pieces whose box meets the taken voxels' box
            v = self.vertices[np.unique(self.faces[self.labels == p])]
            a = np.floor((v.min(axis=0) - spec.lo) / spec.voxel_size) - 1
            b = np.floor((v.max(axis=0) - spec.lo) / spec.voxel_size) + 2
            if np.all(a < hi) and np.all(b > lo):
                stays, _ = self._solid(np.array([p]), spec)
                out &= ~stays
        return out

    def _solid(self, pieces: np.ndarray, spec: GridSpec) -> tuple[np.ndarray, tuple[slice, slice, slice] | None]:
        """(A,A,A) bool of the voxels each piece's surface crosses or encloses, and their bounding box."""
        out = np.zeros(spec.shape, dtype=bool)
        h = spec.voxel_size
        lo_all, hi_all = np.full(3, spec.resolution), np.zeros(3, dtype=np.int64)
        for p in pieces:  # a few pieces, each in its own small box
            pts, _ = lattice_samples(self.vertices, self.faces[self.labels == p], 0.25 * h)
            ijk = np.floor((pts - spec.lo) / h).astype(np.int64)
            ijk = ijk[np.all((ijk >= 0) & (ijk < spec.resolution), axis=1)]
            if len(ijk) == 0:
                continue
            lo = np.maximum(ijk.min(axis=0) - 1, 0)
            hi = np.minimum(ijk.max(axis=0) + 2, spec.resolution)
            shell = np.zeros(tuple(hi - lo), dtype=bool)
            shell[tuple((ijk - lo).T)] = True
            out[tuple(slice(int(a), int(b)) for a, b in zip(lo, hi))] |= ndimage.binary_fill_holes(shell)
            lo_all, hi_all = np.minimum(lo_all, lo), np.maximum(hi_all, hi)
        if np.any(lo_all >= hi_all):
            return out, None
        return out, tuple(slice(int(a), int(b)) for a, b in zip(lo_all, hi_all))


def face_pieces(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, int]:
    """(F,) piece label of every face and the number of pieces: faces joined by corners at the same
    position, transitively."""
    faces = np.asarray(faces, dtype=np.int64)
    _, weld = np.unique(np.asarray(vertices), axis=0, return_inverse=True)
    f = weld.reshape(-1)[faces]
    n = int(f.max()) + 1
    edges = sparse.coo_array((np.ones(2 * len(f), dtype=np.int8),
                              (np.concatenate([f[:, 0], f[:, 1]]), np.concatenate([f[:, 1], f[:, 2]]))),
                             shape=(n, n))
    count, corner = sparse.csgraph.connected_components(edges, directed=False)
    return corner[f[:, 0]].astype(np.int64), int(count)


def with_pieces(mask: Mask3D, pieces: MeshPieces | None, regions: np.ndarray, share: float = PIECE_SHARE,
                gone_from: np.ndarray | None = None) -> Mask3D:
    """``mask`` with the voxels of every piece that ``regions`` covers (see the module docstring).
    ``gone_from``: the edited views' silhouettes; only the pieces the edit takes away are added
    (:meth:`MeshPieces.gone`)."""
    if pieces is None or not np.asarray(regions).any():
        return mask
    taken = pieces.taken(regions, share)
    if gone_from is not None:
        taken = pieces.gone(taken, gone_from)
    if len(taken) == 0:
        return mask
    return Mask3D(mask.spec, mask.data | pieces.voxels(taken, mask.spec))
