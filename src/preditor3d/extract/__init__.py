"""Stage 6: decode a textured mesh from a field, and assemble the output in the input's own frame.

Marching cubes (scikit-image) runs on the signed distance inside the truncation band only, so the ±trunc
plateaus never produce spurious sheets; vertex colours come from trilinear interpolation of the colour
grid. :func:`assemble` keeps the user's original triangles, visuals untouched, wherever the merged field
equals the original field, and uses the decoded surface only where the edit changed something.
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy import ndimage

from ..asset import Asset, Part, vertex_colors_for_gltf
from ..fields import bounding_box
from ..types import Field, Mask3D, PatchedField
from .marching import marching_cubes


def changed_region(merged: Field, original: Field, margin_voxels: int = 2, tol: float = 1e-6,
                   where: np.ndarray | None = None) -> Mask3D:
    """Voxels where the merged field differs from the original (distance or, near the surface, colour),
    dilated by ``margin_voxels`` so the decoded patch overlaps the kept original surface.

    Work happens in the bounding box of the voxels whose distance changed (colour-only edits are found
    in the bounding box of colour changes on the surface band). ``where``, a bool grid that holds every
    voxel the merge may have written, limits the comparison to its bounding box."""
    spec = merged.spec
    diff = np.zeros(spec.shape, dtype=bool)
    box = bounding_box(where) if where is not None else tuple(slice(0, spec.resolution) for _ in range(3))
    if box is not None and merged is original:
        box = None
    if box is not None and isinstance(merged, PatchedField) and merged.base is original:
        box = _intersect(box, merged.box)  # outside its box a patched field is the original, bit for bit
    if box is not None:
        m, o = merged.sdf_in(box), original.sdf_in(box)
        sub = np.abs(m - o) > tol
        band = (np.abs(m) < merged.trunc) | (np.abs(o) < original.trunc)
        sub |= band & (np.abs(merged.color_in(box) - original.color_in(box)).max(axis=-1) > 1.0 / 255.0)
        diff[box] = sub
    grown = bounding_box(diff, pad=margin_voxels) if margin_voxels > 0 else None
    if grown is not None:
        diff[grown] = ndimage.binary_dilation(diff[grown], iterations=margin_voxels)
    return Mask3D(spec, diff)


def _intersect(a: tuple[slice, ...], b: tuple[slice, ...]) -> tuple[slice, ...] | None:
    """The common part of two boxes (None if they do not meet)."""
    out = tuple(slice(max(x.start, y.start), min(x.stop, y.stop)) for x, y in zip(a, b))
    return None if any(sl.start >= sl.stop for sl in out) else out


def faces_in(mask: Mask3D, points: np.ndarray) -> np.ndarray:
    """(M,) bool: unit-frame points that fall in a voxel of ``mask`` (outside the grid: False)."""
    idx = mask.spec.to_index(points)
    a = mask.spec.resolution
    ok = np.all((idx >= 0) & (idx < a), axis=1)
    out = np.zeros(len(points), dtype=bool)
    out[ok] = mask.data[tuple(idx[ok].T)]
    return out


def face_centroids(vertices: np.ndarray, faces: np.ndarray, chunk: int = 1 << 20) -> np.ndarray:
    """(F,3) face centroids, in chunks (no (F,3,3) triangle array on multi-million-face meshes)."""
    out = np.empty((len(faces), 3), dtype=np.float64)
    for s in range(0, len(faces), chunk):
        f = faces[s:s + chunk]
        out[s:s + len(f)] = (vertices[f[:, 0]] + vertices[f[:, 1]] + vertices[f[:, 2]]) / 3.0
    return out


def decode_unit_mesh(mesh: trimesh.Trimesh, asset: Asset, gltf: bool = True) -> trimesh.Trimesh:
    """A decoded unit-frame mesh moved to the input's frame, colours stored for the output format."""
    srgb = np.asarray(mesh.visual.vertex_colors, dtype=np.float32)[:, :3] / 255.0 if len(mesh.vertices) else \
        np.zeros((0, 3), np.float32)
    out = trimesh.Trimesh(asset.frame.from_unit(mesh.vertices), mesh.faces, process=False)
    cols = vertex_colors_for_gltf(srgb) if gltf else np.concatenate(
        [np.round(srgb * 255), np.full((len(srgb), 1), 255)], axis=1).astype(np.uint8)
    out.visual = trimesh.visual.ColorVisuals(out, vertex_colors=cols)
    return out


def assemble(asset: Asset, merged: Field, original: Field, keep_original: bool = True, gltf: bool = True,
             where: np.ndarray | None = None) -> tuple[dict[str, trimesh.Trimesh], Mask3D]:
    """The output meshes (name → mesh in the input's frame) and the region that was re-decoded.

    With ``keep_original`` the input's own triangles are kept, exactly, outside the changed region, and
    the decoded surface fills the changed region; otherwise the whole merged field is decoded.
    """
    if not keep_original:
        full = Mask3D(merged.spec, np.ones(merged.spec.shape, dtype=bool))
        return {"decoded": decode_unit_mesh(marching_cubes(merged), asset, gltf)}, full
    region = changed_region(merged, original, where=where)
    drop = faces_in(region, face_centroids(asset.vertices, asset.faces))
    out: dict[str, trimesh.Trimesh] = {}
    for k, part in enumerate(asset.parts):
        sel = drop[asset.face_part == k]
        if not sel.any():
            out[part.name] = part.mesh
        elif not sel.all():
            out[part.name] = _keep_faces(part, ~sel)
    if region.data.any():
        patch = marching_cubes(merged, region.data)
        if len(patch.faces):
            keep = faces_in(region, patch.vertices[patch.faces].mean(axis=1))
            patch.update_faces(keep)
            patch.remove_unreferenced_vertices()
            out["edited_region"] = decode_unit_mesh(patch, asset, gltf)
    return out, region


def _keep_faces(part: Part, keep: np.ndarray) -> trimesh.Trimesh:
    """A copy of the part with only the kept faces; visuals (UVs, textures, colours) follow the faces."""
    mesh = part.mesh.copy()
    mesh.update_faces(keep)
    mesh.remove_unreferenced_vertices()
    return mesh
