"""Whole pieces of the original mesh for the lifted masks: a part that goes away goes whole.

Visibility lifting (:func:`~preditor3d.lift.lift_region`) takes what the views see of a region and, of
what no view sees, only what lies in the region in every view. The hidden half of a replaced wheel
(behind the wheel in the side view, behind the body in the others) is in neither, so it stays: from any
other side it shows as a black remnant inside and beside the new cone. Taking every hidden voxel that
some views place in the region instead would also take the body behind a head (it is hidden behind the
head in three views).

Meshes are made of pieces, sets of triangles joined by shared corners (a wheel, an eye, an antenna): a
piece of which nearly all that the views see lies in the region (:data:`PIECE_SHARE` of its pixels) is
taken whole, its hidden voxels too: the voxel centres it encloses (:func:`enclosed`, exact winding
numbers along grid columns), less those inside a piece that stays. A piece the region covers only in
part (a head modelled with its body as one surface) is left to visibility lifting. Corners are joined by
position, so vertices split at UV seams or normal creases still join their faces.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh
from scipy import sparse

from ..asset import Asset
from ..types import GridSpec, Mask3D, Views

#: A piece is taken whole when at least this share of its pixels (over all views) lies in the region.
PIECE_SHARE = 0.9
#: A taken piece goes away (for the reconstruction) when the edited views show background on this share
#: of its pixels.
GONE_SHARE = 0.05
#: A column of :func:`enclosed` stops after this many crossings of the surface.
MAX_CROSSINGS = 256


@dataclass(frozen=True)
class MeshPieces:
    """The pieces of a mesh and what of each the views see: ``labels`` (F,) the piece of each face,
    ``pixels`` (N,H,W) the piece each pixel shows (−1 on background)."""

    vertices: np.ndarray
    faces: np.ndarray
    labels: np.ndarray
    count: int
    pixels: np.ndarray
    _voxels: dict = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def of(cls, asset: Asset, views: Views) -> MeshPieces | None:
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
        """(A,A,A) bool: the voxels whose centres the ``pieces`` enclose, less those inside a piece that
        stays (one seen and not among ``pieces``): an antenna's foot buried in the head goes, the head
        around it stays whole. Kept per (pieces, grid): the pipeline asks twice."""
        pieces = np.unique(np.asarray(pieces, dtype=np.int64))
        key = (pieces.tobytes(), spec)
        hit = self._voxels.get(key)
        if hit is not None:
            return hit
        out = np.zeros(spec.shape, dtype=bool)
        faces = self.faces[np.isin(self.labels, pieces)]
        box = _voxel_box(self.vertices[faces.reshape(-1)], spec)
        if box is not None:
            inside = enclosed(self.vertices, faces, spec, box)
            stays = np.zeros(self.count, dtype=bool)
            stays[np.unique(self.pixels[self.pixels >= 0])] = True
            stays[pieces] = False
            if stays.any():  # only the staying faces whose pieces' boxes meet this box matter
                lo, hi = _piece_boxes(self.vertices, self.faces, self.labels, self.count, spec)
                meet = stays & np.all(lo < [sl.stop for sl in box], axis=1) & np.all(hi > [sl.start for sl in box], axis=1)
                near = self.faces[meet[self.labels]]
                if len(near):
                    inside &= ~enclosed(self.vertices, near, spec, box)
            out[box] = inside
        self._voxels[key] = out
        return out


def _voxel_box(points: np.ndarray, spec: GridSpec) -> tuple[slice, slice, slice] | None:
    """The box of voxels whose centres may lie within the points' bounding box (None when off the grid)."""
    if len(points) == 0:
        return None
    lo = np.maximum(np.floor((points.min(axis=0) - spec.lo) / spec.voxel_size - 0.5).astype(np.int64), 0)
    hi = np.minimum(np.ceil((points.max(axis=0) - spec.lo) / spec.voxel_size - 0.5).astype(np.int64) + 1,
                    spec.resolution)
    if np.any(hi <= lo):
        return None
    return tuple(slice(int(a), int(b)) for a, b in zip(lo, hi))


def _piece_boxes(vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray, count: int, spec: GridSpec
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(count,3) voxel-index bounds [lo, hi) of each piece's bounding box (over its vertices: no (F,3,3)
    corner array, which is 288 MB on 4 M faces)."""
    piece = np.full(len(vertices), -1, dtype=np.int64)
    piece[faces] = labels[:, None]  # a vertex belongs to the one piece of its faces
    used = piece >= 0
    coords = (vertices[used] - spec.lo) / spec.voxel_size
    lo = np.full((count, 3), np.inf)
    hi = np.full((count, 3), -np.inf)
    np.minimum.at(lo, piece[used], coords)
    np.maximum.at(hi, piece[used], coords)
    return np.floor(lo - 0.5), np.ceil(hi - 0.5) + 1


def enclosed(vertices: np.ndarray, faces: np.ndarray, spec: GridSpec, box: tuple[slice, slice, slice]) -> np.ndarray:
    """Bool over ``box``: voxel centres that the surface ``faces`` encloses (winding number ≥ 1 along +z,
    so overlapping closed pieces give their union). Each column of the box casts one ray upward from
    below the surface, again from each hit until it leaves (Embree), and counts the faces it leaves
    through (−1) and enters through (+1) below each centre."""
    from ..render import cast, intersector  # the renderer is a leaf module

    shape = tuple(sl.stop - sl.start for sl in box)
    out = np.zeros(shape, dtype=bool)
    if len(faces) == 0:
        return out
    used, local = np.unique(faces, return_inverse=True)
    mesh = trimesh.Trimesh(vertices[used], local.reshape(-1, 3), process=False, validate=False)
    engine = intersector(mesh)
    h = spec.voxel_size
    centre = [spec.lo + (np.arange(sl.start, sl.stop) + 0.5) * h for sl in box]
    # a hair off the voxel centres, so that no column runs exactly along an edge of the surface
    x, y = np.meshgrid(centre[0] + 1e-6 * h * np.pi, centre[1] + 1e-6 * h * np.e, indexing="ij")
    z0 = float(mesh.vertices[:, 2].min()) - h
    origins = np.stack([x.ravel(), y.ravel(), np.full(x.size, z0)], axis=1)
    up = np.tile([0.0, 0.0, 1.0], (len(origins), 1))
    normal_z = np.cross(mesh.vertices[mesh.faces[:, 1]] - mesh.vertices[mesh.faces[:, 0]],
                        mesh.vertices[mesh.faces[:, 2]] - mesh.vertices[mesh.faces[:, 0]])[:, 2]
    cols, zs, steps = [], [], []
    alive = np.arange(len(origins))
    for _ in range(MAX_CROSSINGS):
        face, pts = cast(mesh, origins[alive], up[alive], engine)
        ok = face >= 0
        if not ok.any():
            break
        alive = alive[ok]
        cols.append(alive)
        zs.append(pts[ok, 2])
        steps.append(-np.sign(normal_z[face[ok]]))  # entering (normal against the ray) counts +1
        origins[alive, 2] = pts[ok, 2] + 1e-3 * h  # (past the face: coincident copies count once)
    if not cols:
        return out
    col, z, step = np.concatenate(cols), np.concatenate(zs), np.concatenate(steps)
    order = np.lexsort((z, col))
    col, z, step = col[order], z[order], step[order]
    winding = np.concatenate([[0.0], np.cumsum(step)])
    first = np.searchsorted(col, np.arange(len(origins)))  # each column's first hit
    # per (column, centre): the hits of that column below the centre
    zc = centre[2]
    key_hits = col * 4.0 + (z - z0) / (zc[-1] - z0 + 2 * h)  # column, then height in [0, 1)
    key_vox = np.arange(len(origins))[:, None] * 4.0 + ((zc - z0) / (zc[-1] - z0 + 2 * h))[None, :]
    below = np.searchsorted(key_hits, key_vox.ravel()).reshape(key_vox.shape)
    inside = np.abs(winding[below] - winding[first][:, None]) >= 1  # (inward-facing surfaces count too)
    return inside.reshape(shape)


def face_pieces(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, int]:
    """(F,) piece label of every face and the number of pieces: faces joined by corners at the same
    position, transitively."""
    faces = np.asarray(faces, dtype=np.int64)
    # Weld by a 64-bit key of the coordinates' bits (np.unique(axis=0) on the rows takes 6 s on 2 M
    # vertices, this 0.6 s); two positions sharing a key would only join two pieces into one.
    bits = np.ascontiguousarray(vertices, dtype=np.float64).view(np.uint64).reshape(-1, 3)
    with np.errstate(over="ignore"):
        key = (bits[:, 0] * np.uint64(0x9E3779B97F4A7C15)) ^ (bits[:, 1] * np.uint64(0xC2B2AE3D27D4EB4F)) ^ bits[:, 2]
    _, weld = np.unique(key, return_inverse=True)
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
