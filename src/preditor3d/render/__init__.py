"""Stage 1: render an :class:`~preditor3d.asset.Asset` into views of a rig (CPU, exact ray casting).

Rays through every pixel centre are cast with Embree (``embreex``); each hit gives the
face id, depth along the optical axis, the face normal and, from its barycentric coordinates, the unlit
albedo from the asset's UV textures, material colours or vertex colours. Background is white.
"""

from __future__ import annotations

import numpy as np
import trimesh

from .._parallel import for_chunks
from ..asset import Asset
from ..cameras import Rig
from ..types import Views

try:  # Embree is a hard dependency; keep a clear message if the wheel is missing.
    from embreex import rtcore_scene
    from embreex.mesh_construction import TriangleMesh
except Exception as exc:  # pragma: no cover - import-time environment problem
    rtcore_scene = None
    _EMBREE_ERROR = exc


class EmbreeIntersector:
    """First-hit ray queries on a mesh with Embree (embreex), built once.

    The same queries, bit for bit, as trimesh's ``RayMeshIntersector`` (``intersects_id`` with one hit per
    ray; the scene moved to the mesh's lowest corner and scaled to a diagonal of 100 for float32
    precision), without its array hashing and copies, which cost a few tenths of a second on
    multi-million-face meshes.
    """

    def __init__(self, mesh: trimesh.Trimesh) -> None:
        if rtcore_scene is None:  # pragma: no cover
            raise RuntimeError(f"Embree ray casting unavailable ({_EMBREE_ERROR}); pip install embreex")
        v = np.asarray(mesh.vertices, dtype=np.float64)
        self.origin = v.min(axis=0) if len(v) else np.zeros(3)
        diagonal = float(np.linalg.norm(v.max(axis=0) - self.origin)) if len(v) else 0.0
        self.scale = 100.0 / diagonal if diagonal > 0 else 1.0  # trimesh's: float32 rays near unit size
        self.scene = rtcore_scene.EmbreeScene()
        TriangleMesh(scene=self.scene, vertices=((v - self.origin) * self.scale).astype(np.float32),
                     indices=np.asarray(mesh.faces).astype(np.int32))

    def intersects_id(self, origins: np.ndarray, directions: np.ndarray, multiple_hits: bool = False,
                      return_locations: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(face id, ray index) of every ray that hits, its first hit only."""
        if multiple_hits or return_locations:
            raise ValueError("EmbreeIntersector answers first hits only (multiple_hits=False, return_locations=False)")
        o = ((np.asarray(origins, dtype=np.float64) - self.origin) * self.scale).astype(np.float32)
        d = np.asarray(directions).astype(np.float32)
        tri = np.empty(len(o), dtype=np.int64)

        def run(sl: slice) -> None:  # Embree releases the GIL: chunks of rays run on every core
            tri[sl] = self.scene.run(o[sl], d[sl])

        for_chunks(len(o), run, step=1 << 15)
        ray = np.flatnonzero(tri >= 0)
        return tri[ray], ray


def intersector(mesh: trimesh.Trimesh) -> EmbreeIntersector:
    """A ray intersector for ``mesh`` (Embree BVH)."""
    return EmbreeIntersector(mesh)


def cast(mesh: trimesh.Trimesh, origins: np.ndarray, directions: np.ndarray, ray_engine=None
         ) -> tuple[np.ndarray, np.ndarray]:
    """First hit per ray: (face id (R,) int64 with −1 for a miss, hit point (R,3) with NaN for a miss)."""
    engine = ray_engine or intersector(mesh)
    # Hit points from the hit faces' planes only: trimesh's return_locations would build the (F,3,3)
    # triangle array and every face normal, which dominates on multi-million-face meshes.
    tri, ray = engine.intersects_id(origins, directions, multiple_hits=False, return_locations=False)
    v, f = np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces)[tri]
    a = v[f[:, 0]]
    n = np.cross(v[f[:, 1]] - a, v[f[:, 2]] - a)
    o, d = np.asarray(origins, dtype=np.float64)[ray], np.asarray(directions, dtype=np.float64)[ray]
    denom = np.einsum("ij,ij->i", d, n)
    ok = denom != 0  # Embree hit it, so it is not parallel; guard degenerate faces anyway
    t = np.einsum("ij,ij->i", a[ok] - o[ok], n[ok]) / denom[ok]
    face = np.full(len(origins), -1, dtype=np.int64)
    points = np.full((len(origins), 3), np.nan)
    face[ray[ok]] = tri[ok]
    points[ray[ok]] = o[ok] + t[:, None] * d[ok]
    return face, points


def render(asset: Asset, rig: Rig, ray_engine=None) -> Views:
    """Render every camera of ``rig``: RGB albedo on white, alpha, depth, world normals, face ids."""
    mesh = asset.unit_mesh()
    engine = ray_engine or intersector(mesh)
    h, w = rig.size
    rays = [cam.rays() for cam in rig]
    origins = np.concatenate([o for o, _ in rays])
    dirs = np.concatenate([d for _, d in rays])
    face, points = cast(mesh, origins, dirs, engine)
    n = len(rig)
    hit = face >= 0
    rgb = np.ones((n * h * w, 3), dtype=np.float32)
    depth = np.full(n * h * w, np.inf, dtype=np.float32)
    normal = np.zeros((n * h * w, 3), dtype=np.float32)
    if hit.any():
        f = face[hit]
        tri = mesh.vertices[mesh.faces[f]]
        bary = trimesh.triangles.points_to_barycentric(tri, points[hit])
        bary = np.clip(bary, 0.0, 1.0)
        bary /= bary.sum(axis=1, keepdims=True)
        rgb[hit] = asset.sample_color(f, bary)
        forward = np.concatenate([np.broadcast_to(-cam.c2w[:3, 2], (h * w, 3)) for cam in rig])
        cam_pos = np.concatenate([np.broadcast_to(cam.c2w[:3, 3], (h * w, 3)) for cam in rig])
        depth[hit] = np.einsum("ij,ij->i", points[hit] - cam_pos[hit], forward[hit])
        # Normals of the hit faces only (trimesh's face_normals would compute all F of them).
        fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-30)
        # Face the viewer: normals of back-facing triangles are flipped, as a two-sided renderer shows them.
        flip = np.einsum("ij,ij->i", fn, dirs[hit]) > 0
        fn[flip] *= -1
        normal[hit] = fn
    return Views(rgb=rgb.reshape(n, h, w, 3), alpha=hit.reshape(n, h, w).astype(np.float32), rig=rig,
                 depth=depth.reshape(n, h, w), normal=normal.reshape(n, h, w, 3),
                 face_id=face.reshape(n, h, w))
