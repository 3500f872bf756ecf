"""The field of a mesh, Field_i: exact narrow-band signed distance + colour, computed and stored sparsely.

Only voxels within ``trunc_voxels`` of the surface get exact distances (a narrow band, as design.md
asks); everything else gets ±trunc, with inside/outside from a flood fill of the voxelised surface.
:func:`band_field` computes the band only and returns a :class:`BandField` (band voxels, their values,
one bit per voxel of the surface's box for the sign elsewhere); :meth:`BandField.to_field` expands it to
the :class:`~preditor3d.types.Field` that the later stages read (dense distance, colour kept sparse until
asked for), and :mod:`.cache` stores it.

1. Lattice samples (every surface point within a voxel of a sample of its own triangle) mark the
   surface voxels; the band is their dilation. All grid work runs in the surface's padded bounding box.
   Each vertex is one sample carrying all its triangles (:func:`~.queries.surface_samples`): on meshes
   much finer than the grid the samples are just the vertex list, not three copies per triangle.
2. For each band voxel centre, the exact closest point on the mesh (:class:`~.queries.MeshQuery`,
   libigl's AABB tree in double precision) gives the unsigned distance, and its face and barycentrics
   give the colour through :meth:`Asset.sample_color`.
3. Sign: space connected to the box's border is outside, and so is an enclosed region whose winding
   number is 0 (a sealed cavity; exact, watertight ray-crossing counts, :func:`~.queries.crossing_counts`);
   the rest is inside. Next to the surface the closest triangle's normal decides, except that a face with
   solid on both sides (buried inside overlapping parts) is inside. Open surfaces leak the flood fill;
   then the normal's sign decides in the band (thin shells).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy import ndimage

from ..asset import Asset
from ..types import Field, GridSpec
from .grid import _free_components, dilate_cube
from .queries import MeshQuery, face_normals, surface_samples, winding_numbers

DEFAULT_TRUNC_VOXELS = 2.0


@dataclass(frozen=True)
class BandField:
    """A narrow-band field stored sparsely (unit frame, on ``spec``).

    index (B,) int64: sorted flat (C-order) indices of the band voxels; sdf (B,) float32 their signed
    distances (clipped to ±trunc) and color (B,3) float32 their sRGB colours. Off the band the distance is
    −trunc where the bit of ``inside`` is set and +trunc elsewhere, the colour is white: ``inside`` holds
    one bit per voxel (C-order, :func:`numpy.packbits`) of the box ``box_lo`` + ``box_shape``; everything
    outside that box is outside.
    """

    spec: GridSpec
    trunc: float
    index: np.ndarray
    sdf: np.ndarray
    color: np.ndarray
    box_lo: tuple[int, int, int]
    box_shape: tuple[int, int, int]
    inside: np.ndarray

    @property
    def box(self) -> tuple[slice, slice, slice]:
        return tuple(slice(lo, lo + n) for lo, n in zip(self.box_lo, self.box_shape))

    def to_field(self) -> Field:
        """The :class:`Field` that the later stages read: dense signed distance; the colour stays sparse
        (:class:`SparseColorField`) until something asks for the whole A³×3 array."""
        sdf = np.full(self.spec.shape, self.trunc, dtype=np.float32)
        n = int(np.prod(self.box_shape))
        if n:
            inside = np.unpackbits(self.inside, count=n).view(bool).reshape(self.box_shape)
            sdf[self.box][inside] = -np.float32(self.trunc)
        sdf.reshape(-1)[self.index] = self.sdf
        return SparseColorField(self.spec, sdf, float(self.trunc), self.index, self.color)


class SparseColorField(Field):
    """A :class:`Field` whose colour is held on the band only (white elsewhere): sub-box reads
    (:meth:`color_in`) never build the A³×3 array; ``color`` builds it (once) on first use."""

    def __init__(self, spec: GridSpec, sdf: np.ndarray, trunc: float, index: np.ndarray, values: np.ndarray) -> None:
        for name, value in (("spec", spec), ("sdf", sdf), ("trunc", trunc), ("features", None),
                            ("band_index", index), ("band_color", values)):
            object.__setattr__(self, name, value)
        if sdf.shape != spec.shape:
            raise ValueError(f"sdf must be {spec.shape}, got {sdf.shape}")

    @cached_property
    def color(self) -> np.ndarray:  # type: ignore[override]
        color = np.ones(self.spec.shape + (3,), dtype=np.float32)
        color.reshape(-1, 3)[self.band_index] = self.band_color
        return color

    def color_at(self, flat: np.ndarray) -> np.ndarray:
        if "color" in self.__dict__:
            return self.color.reshape(-1, 3)[flat]
        flat = np.asarray(flat)
        out = np.ones((len(flat), 3), dtype=np.float32)
        if len(self.band_index):
            pos = np.minimum(np.searchsorted(self.band_index, flat), len(self.band_index) - 1)
            hit = self.band_index[pos] == flat
            out[hit] = self.band_color[pos[hit]]
        return out

    def color_in(self, box: tuple[slice, slice, slice]) -> np.ndarray:
        if "color" in self.__dict__:
            return self.color[box]
        shape = tuple(sl.stop - sl.start for sl in box)
        out = np.ones(shape + (3,), dtype=np.float32)
        if not all(shape):
            return out
        # The band's indices are sorted (C order): only those between the box's first and last voxel.
        first = np.ravel_multi_index(tuple(sl.start for sl in box), self.spec.shape)
        last = np.ravel_multi_index(tuple(sl.stop - 1 for sl in box), self.spec.shape)
        a, b = np.searchsorted(self.band_index, [first, last + 1])
        idx = np.unravel_index(self.band_index[a:b], self.spec.shape)
        local = tuple(i - sl.start for i, sl in zip(idx, box))
        ok = np.ones(b - a, dtype=bool)
        for i, n in zip(local, shape):
            ok &= (i >= 0) & (i < n)
        out[tuple(i[ok] for i in local)] = self.band_color[a:b][ok]
        return out


def enclosed_outside(solid: np.ndarray, spec: GridSpec, vertices: np.ndarray, faces: np.ndarray,
                     normals: np.ndarray | None = None, origin: np.ndarray | None = None) -> np.ndarray:
    """Voxels outside the object among those off the voxelised surface ``solid``: the ones connected to
    the border of ``solid``'s box, plus every enclosed region whose winding number is 0 (a sealed
    cavity). ``solid`` may be a sub-box of ``spec``'s grid starting at voxel index ``origin``."""
    labels, lut = _free_components(solid)
    enclosed = np.flatnonzero(~lut[1:]) + 1
    if len(enclosed):
        # One representative voxel per enclosed region: its first voxel inside its bounding box.
        boxes = ndimage.find_objects(labels)
        first = []
        for k in enclosed:  # one per enclosed region (a handful), not per voxel
            box = boxes[k - 1]
            local = np.unravel_index(int(np.argmax(labels[box] == k)), labels[box].shape)
            first.append([sl.start + i for sl, i in zip(box, local)])
        origin = np.zeros(3, dtype=np.int64) if origin is None else np.asarray(origin)
        w = winding_numbers(spec.centers(np.asarray(first, dtype=np.int64) + origin), vertices, faces)
        lut[enclosed[np.abs(w) < 0.5]] = True
    return lut[labels]


def band_field(asset: Asset, spec: GridSpec, trunc_voxels: float = DEFAULT_TRUNC_VOXELS) -> BandField:
    """The exact narrow-band signed distance and surface colour of ``asset`` on ``spec``, sparsely."""
    h = spec.voxel_size
    trunc = float(trunc_voxels * h)
    verts, faces = asset.vertices.astype(np.float32), asset.faces
    normals = face_normals(asset.vertices, faces)
    spacing = h  # every surface point has a sample of its own triangle within one voxel
    samples = surface_samples(verts, faces, spacing)
    a = spec.resolution
    r = int(np.ceil(trunc_voxels))
    idx = spec.to_index(samples.points)
    in_grid = np.all((idx >= 0) & (idx < a), axis=1)
    if not in_grid.any():
        return BandField(spec, trunc, np.zeros(0, np.int64), np.zeros(0, np.float32), np.zeros((0, 3), np.float32),
                         (0, 0, 0), (0, 0, 0), np.zeros(0, np.uint8))
    # All grid work happens in the surface's bounding box, padded so that its border is free space
    # (everything beyond it is outside and at +trunc).
    pad = r + 4
    gidx = idx[in_grid]
    lo = np.maximum(gidx.min(axis=0) - pad, 0)
    hi = np.minimum(gidx.max(axis=0) + pad + 1, a)
    shape = tuple(int(y - x) for x, y in zip(lo, hi))
    flat_idx = np.ravel_multi_index(tuple((gidx - lo).T), shape)
    surface = np.zeros(shape, dtype=bool)
    surface.ravel()[flat_idx] = True
    band = dilate_cube(surface, r)
    near = dilate_cube(surface, 1)
    outside = enclosed_outside(near, spec, verts, faces, origin=lo)

    local = np.flatnonzero(band)
    del band
    lidx = np.stack(np.unravel_index(local, shape), axis=1)
    centers = spec.centers(lidx + lo)
    # Exact distances for every band voxel (libigl's AABB tree). Voxels at or beyond the truncation whose
    # sign the flood fill gives hold exactly the off-band value (±trunc, by the inside bit): they leave
    # the band, and only the rest get faces, colours and normal signs.
    query = MeshQuery(asset.vertices, faces, normals)
    dist, face, closest = query.nearest(centers)
    near_flat = near.ravel()[local]
    keep = (dist < trunc) | near_flat
    local, lidx, centers, dist, face, closest, near_flat = (x[keep] for x in (local, lidx, centers, dist, face,
                                                                              closest, near_flat))
    face, bary, nsign = query.resolve(centers, dist, face, closest)
    del samples, centers, closest

    out_flat = outside.ravel()[local]
    # Next to the surface the closest face's normal decides, unless no outside space is around: a face
    # buried inside the union of overlapping parts has solid on both sides, so its "outside" is inside.
    # (Open surfaces keep their normal's sign on both sides: their walls stay thin shells.)
    has_in = dilate_cube(~outside & ~near, 2).ravel()[local]
    has_out = dilate_cube(outside & ~near, 2).ravel()[local]
    nsign = np.where(has_in & ~has_out, -1.0, nsign)
    sign = np.where(near_flat, nsign, np.where(out_flat, 1.0, -1.0))
    values = np.clip(sign * dist, -trunc, trunc).astype(np.float32)
    index = np.ravel_multi_index(tuple((lidx + lo).T), spec.shape)  # sorted: the box is C-ordered too
    return BandField(spec, trunc, index, values, asset.sample_color(face, bary).astype(np.float32),
                     tuple(int(x) for x in lo), shape, np.packbits(~outside.ravel()))


def from_mesh(asset: Asset, spec: GridSpec, trunc_voxels: float = DEFAULT_TRUNC_VOXELS) -> Field:
    """Field_i: the exact narrow-band signed distance and surface colour of ``asset`` on ``spec``
    (dense; :func:`band_field` is the sparse form)."""
    return band_field(asset, spec, trunc_voxels).to_field()
