"""A light patch: quadric decimation (fast-simplification) of the marching-cubes surface down to the
density of the input around the edit, never further than a given distance from the decoded surface.

Each connected piece of the surface is decimated on its own, with a share of the target by its area: a
global decimation would collapse small pieces away entirely. The distance is measured both ways
(decimated → decoded and decoded → decimated) from surface samples, exactly to the other surface, only
where ``where`` holds (the part of the patch that is kept: its open rim is cut off afterwards)."""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

MAX_SAMPLES = 100_000
#: fast-simplification's aggressiveness: lower keeps the shape better (7, its default, leaves spikes)
AGGRESSIVENESS = 3.0
#: pieces up to this many triangles are kept as they are (decimating them loses their shape)
SMALL_PIECE = 64


def surface_density(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Triangles per unit area of a set of triangles (0 for none)."""
    if not len(faces):
        return 0.0
    area = trimesh.triangles.area(vertices[faces]).sum()
    return float(len(faces) / area) if area > 0 else 0.0


def _samples(vertices: np.ndarray, faces: np.ndarray, spacing: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Surface samples about ``spacing`` apart (at most MAX_SAMPLES) and the face each lies on."""
    mesh = trimesh.Trimesh(vertices, faces, process=False, validate=False)
    n = int(np.clip(mesh.area / spacing ** 2, 2000, MAX_SAMPLES))
    return trimesh.sample.sample_surface(mesh, n, seed=seed)


def sampled_distance(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray], spacing: float,
                     seed: int = 0, where=None) -> float:
    """Symmetric Hausdorff distance between two triangle meshes (vertices, faces): exact point-to-surface
    distances from surface samples about ``spacing`` apart on each to the other. ``where(points) ->
    bool``: only points there are measured (each against all of the other mesh)."""
    return _Distance(b, spacing, seed + 1, where)(a, seed)


class _Distance:
    """Symmetric distance to one fixed mesh (its samples and its AABB tree made once); point-to-surface
    distances are exact (:class:`~preditor3d.fields.MeshQuery`)."""

    def __init__(self, ref: tuple[np.ndarray, np.ndarray], spacing: float, seed: int, where) -> None:
        from ..fields.queries import MeshQuery

        self.v, self.f = ref
        self.spacing, self.where = spacing, where
        self.pts, _ = _samples(self.v, self.f, spacing, seed)
        self.sel = np.ones(len(self.pts), bool) if where is None else where(self.pts)
        self.query = MeshQuery(self.v, self.f)

    def __call__(self, mesh: tuple[np.ndarray, np.ndarray], seed: int = 0) -> float:
        from ..fields.queries import MeshQuery

        v, f = mesh
        p, _ = _samples(v, f, self.spacing, seed)
        sel = np.ones(len(p), bool) if self.where is None else self.where(p)
        d1 = self.query.nearest(p[sel])[0] if sel.any() else np.zeros(1)
        d2 = MeshQuery(v, f).nearest(self.pts[self.sel])[0] if self.sel.any() else np.zeros(1)
        return float(max(d1.max(initial=0.0), d2.max(initial=0.0)))


def components(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """The connected piece (by shared vertices) of each face."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]]])
    graph = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(len(vertices), len(vertices)))
    _, label = connected_components(graph, directed=False)
    return label[faces[:, 0]]


def _decimate(vertices: np.ndarray, faces: np.ndarray, label: np.ndarray, share: np.ndarray, count: int,
              exact: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Each piece decimated to its share of ``count`` faces (small pieces kept as they are, rims kept;
    ``exact``: neither, to come as close to ``count`` as the decimation can)."""
    import fast_simplification

    out_v, out_f, offset = [], [], 0
    for c in range(len(share)):
        f = faces[label == c]
        used = np.unique(f)
        v, f = vertices[used], np.searchsorted(used, f)
        want = max(int(np.floor(share[c] * count)) if exact else int(np.ceil(share[c] * count)),
                   min(len(f), 4 if exact else SMALL_PIECE))
        if want < len(f):
            v, f = fast_simplification.simplify(v.astype(np.float32), f.astype(np.int32), target_count=want,
                                                agg=AGGRESSIVENESS, preserve_border=not exact)
            v, f = np.asarray(v, np.float64), np.asarray(f, np.int64)
        out_v.append(v)
        out_f.append(f + offset)
        offset += len(v)
    return np.concatenate(out_v), np.concatenate(out_f)


def simplify(vertices: np.ndarray, faces: np.ndarray, target: int | None, max_error: float,
             density: float = 0.0, spacing: float | None = None, where=None
             ) -> tuple[np.ndarray, np.ndarray, float]:
    """Decimate to ``target`` faces (what was asked, whatever the error), or, with ``target`` None, to
    ``density`` triangles per unit area, made finer until the surface moved at most ``max_error``.
    Returns vertices, faces and the measured distance to the input surface (where ``where`` holds)."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    n = len(faces)
    spacing = spacing or max_error / 2
    if n < 8:
        return vertices, faces, 0.0
    label = components(vertices, faces)
    area = trimesh.triangles.area(vertices[faces])
    per = np.bincount(label, weights=area)
    share = per / per.sum() if per.sum() > 0 else np.full(len(per), 1.0 / len(per))
    distance = _Distance((vertices, faces), spacing, 1, where)
    if target is not None:
        v, f = _decimate(vertices, faces, label, share, target, exact=True)
        return v, f, distance((v, f))
    count = int(max(density * area.sum(), 8))
    while count < 0.9 * n:
        v, f = _decimate(vertices, faces, label, share, count)
        err = distance((v, f))
        if err <= max_error:
            return v, f, err
        count = int(count * 2) + 1
    return vertices, faces, 0.0
