"""The true 3D edit region of a case as a :class:`~preditor3d.types.Mask3D`.

A voxel belongs to the region when its centre lies inside the region's geometry or within
``margin_voxels`` voxels of its surface. Ray parity is unreliable on the parts of real meshes (open
primitives, overlapping shells), so inside/outside comes from the surface itself:

1. the surface is sampled on a barycentric lattice per triangle, fine enough (spacing ≤ h/2 for voxel
   size h) that every surface point is within h/2 of a sample;
2. a voxel is on the *shell* when its centre is within (margin + √3/2)·h + h/2 of a sample (cKDTree,
   only for voxels in the region's padded bounding box). With margin 0 that is every voxel the surface
   passes through (a voxel's points are within √3/2·h of its centre), so a closed surface gives a
   6-connected-tight shell;
3. the enclosed voxels are the holes of that shell (``binary_fill_holes``, a flood fill of the outside
   with 6-connectivity). Open surfaces enclose nothing and keep only their shell.

Cost: O(samples + box voxels); a 256³ grid around a part takes about a second.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from scipy import ndimage
from scipy.spatial import cKDTree

from ..asset import flatten_parts
from ..fields import lattice_samples as _lattice
from ..types import Frame, GridSpec, Mask3D


def lattice_samples(vertices: np.ndarray, faces: np.ndarray, spacing: float) -> np.ndarray:
    """Points (M,3) on every triangle such that each surface point is within ``spacing`` of one
    (:func:`preditor3d.fields.lattice_samples` without the face ids)."""
    return _lattice(np.asarray(vertices, dtype=np.float64), faces, spacing)[0]


def mesh_region_mask(mesh: trimesh.Trimesh, spec: GridSpec, margin_voxels: int = 1) -> Mask3D:
    """Voxels of ``spec`` inside ``mesh`` (already in the unit frame) or within ``margin_voxels`` of it."""
    if margin_voxels < 0:
        raise ValueError(f"margin_voxels must be ≥ 0, got {margin_voxels}")
    data = np.zeros(spec.shape, dtype=bool)
    if len(mesh.faces) == 0:
        return Mask3D(spec, data)
    h = spec.voxel_size
    spacing = 0.5 * h
    reach = (margin_voxels + np.sqrt(3) / 2) * h + spacing
    pts = lattice_samples(mesh.vertices, mesh.faces, spacing)
    # Index box around the samples, padded by the reach and one free voxel for the flood fill.
    pad = int(np.ceil(reach / h)) + 1
    lo_i = np.clip(spec.to_index(pts.min(0)) - pad, 0, spec.resolution)
    hi_i = np.clip(spec.to_index(pts.max(0)) + pad + 1, 0, spec.resolution)
    if np.any(hi_i <= lo_i):
        return Mask3D(spec, data)
    shell = _near_samples(pts, spec, lo_i, hi_i, reach)
    # Pad with one free layer so shells touching the box's border still enclose their inside.
    filled = ndimage.binary_fill_holes(np.pad(shell, 1))[1:-1, 1:-1, 1:-1]
    data[lo_i[0]:hi_i[0], lo_i[1]:hi_i[1], lo_i[2]:hi_i[2]] = filled
    return Mask3D(spec, data)


def _near_samples(pts: np.ndarray, spec: GridSpec, lo_i: np.ndarray, hi_i: np.ndarray, reach: float) -> np.ndarray:
    """Voxels of the index box [lo_i, hi_i) whose centre lies within ``reach`` of a sample, exactly.

    A sample lies within √3/2·h of its own voxel's centre, so a centre at distance d (in voxels) from the
    nearest sample-holding voxel's centre is between d − √3/2 and d + √3/2 voxels from the nearest
    sample: the distance transform of the sample-holding voxels settles every voxel but a band √3 voxels
    wide, and only that band is asked of the KD-tree (a whole box of queries took seconds on a body)."""
    h = spec.voxel_size
    shape = tuple(int(n) for n in hi_i - lo_i)
    idx = spec.to_index(pts) - lo_i
    if np.all((idx >= 0) & (idx < shape)):
        held = np.ones(shape, dtype=bool)
        held[idx[:, 0], idx[:, 1], idx[:, 2]] = False
        d = ndimage.distance_transform_edt(held) * h  # centre to the nearest sample-holding voxel's centre
        half = np.sqrt(3) / 2 * h
        near = d + half <= reach
        ask = ~near & (d - half <= reach)
    else:  # samples beyond the grid (the box was clipped to it): the bound holds only for held voxels
        near, ask = np.zeros(shape, dtype=bool), np.ones(shape, dtype=bool)
    where = np.argwhere(ask)
    if len(where):
        dist, _ = cKDTree(pts).query(spec.centers(where + lo_i), k=1, distance_upper_bound=reach)
        near[tuple(where.T)] = dist <= reach
    return near


def _concatenated(path: Path) -> trimesh.Trimesh:
    """All triangles of a mesh file with node transforms applied, as one mesh (no visuals)."""
    parts = flatten_parts(trimesh.load(str(path), force="scene", process=False))
    if not parts:
        raise ValueError(f"region mesh {path} holds no triangles")
    verts, faces, off = [], [], 0
    for p in parts:
        verts.append(np.asarray(p.mesh.vertices, dtype=np.float64))
        faces.append(np.asarray(p.mesh.faces, dtype=np.int64) + off)
        off += len(p.mesh.vertices)
    return trimesh.Trimesh(np.concatenate(verts), np.concatenate(faces), process=False, validate=False)


def region_mask(source: "str | Path | trimesh.Trimesh", spec: GridSpec, frame: Frame | None = None,
                margin_voxels: int = 1) -> Mask3D:
    """A true region on ``spec`` (unit frame of the original): ``source`` is a region mesh file or a
    Trimesh in the original's own frame, ``frame`` the original's. (A case's region:
    :func:`preditor3d.gtedit.cases.region_mask`.)"""
    if isinstance(source, trimesh.Trimesh):
        mesh = source
    else:
        path = Path(source)
        if not path.is_file():
            raise ValueError(f"source must be a case folder, a region mesh file or a Trimesh; {path} does not exist")
        mesh = _concatenated(path)
    if frame is None:
        raise ValueError("frame is required for a region mesh (the original's Frame, e.g. from case.json)")
    unit = trimesh.Trimesh(frame.to_unit(mesh.vertices), mesh.faces, process=False, validate=False)
    return mesh_region_mask(unit, spec, margin_voxels)
