"""A light patch: quadric decimation (fast-simplification) of the marching-cubes surface down to the
density of the input around the edit, never further than a given distance from the decoded surface.

The decimation is bounded by a tolerance (:func:`bounded_decimate`), not by a count alone. The distance
to the decoded surface is then measured both ways (decimated → decoded and decoded → decimated) from
surface samples, exactly to the other surface, only where ``where`` holds (the part of the patch that is
kept: its open rim is cut off afterwards). Where it broke the bound, and only there, the decoded faces are
decimated again with a finer tolerance, each level on its own with the borders between levels kept, at
last not at all (:data:`LEVELS`); a global count would have to grow everywhere for one bad spot. Specks,
thin parts and the faces the cut crosses start finer (they are where a collapse goes wrong or costs most).
"""

from __future__ import annotations

import itertools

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
        self.pts, self.pts_face = _samples(self.v, self.f, spacing, seed)
        self.sel = np.ones(len(self.pts), bool) if where is None else where(self.pts)
        self.query = MeshQuery(self.v, self.f)

    def __call__(self, mesh: tuple[np.ndarray, np.ndarray], seed: int = 0) -> float:
        return self.far(mesh, np.inf, seed)[0]

    def far(self, mesh: tuple[np.ndarray, np.ndarray], bound: float, seed: int = 0
            ) -> tuple[float, np.ndarray, np.ndarray]:
        """The distance, and where on the fixed mesh the samples further than ``bound`` lie or come
        closest (points (K,3) and faces (K,) of the fixed mesh), both ways."""
        from ..fields.queries import MeshQuery

        v, f = mesh
        p, _ = _samples(v, f, self.spacing, seed)
        sel = np.ones(len(p), bool) if self.where is None else self.where(p)
        d1, face1, near1 = self.query.nearest(p[sel]) if sel.any() else (np.zeros(0), np.zeros(0, np.int64),
                                                                          np.zeros((0, 3)))
        ref, ref_face = self.pts[self.sel], self.pts_face[self.sel]
        d2 = MeshQuery(v, f).nearest(ref)[0] if len(ref) else np.zeros(0)
        b1, b2 = d1 > bound, d2 > bound
        err = float(max(d1.max(initial=0.0), d2.max(initial=0.0)))
        return err, np.concatenate([near1[b1], ref[b2]]), np.concatenate([face1[b1], ref_face[b2]])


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


def bounded_decimate(vertices: np.ndarray, faces: np.ndarray, tolerance: float, target: int = 4
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Quadric decimation that stops where collapsing would cost more than ``tolerance`` (a distance):
    fast-simplification raises its error threshold each pass up to ``1e-9 · 102^agg`` (squared
    distances summed over the planes a vertex gathered), so the mesh is scaled (by a power of two: the
    open border it keeps stays bit-exact) for that last threshold to be ``tolerance²``; ``target``
    faces, if reached first, stop it too. The open border is kept as it is."""
    import fast_simplification

    if tolerance <= 0 or len(faces) <= max(target, 1):
        return vertices, faces
    scale = 2.0 ** np.round(np.log2(np.sqrt(1e-9 * 102.0 ** AGGRESSIVENESS) / tolerance))
    agg = np.log((tolerance * scale) ** 2 / 1e-9) / np.log(102.0)  # the power of two's rounding, undone
    v, f = fast_simplification.simplify(np.asarray(vertices, np.float64) * scale, np.asarray(faces, np.int64),
                                        target_count=max(int(target), 1), agg=float(agg), preserve_border=True)
    return np.asarray(v, np.float64) / scale, np.asarray(f, np.int64)


#: tolerances of the refinement levels, in units of the error bound (the quadric error sums squared
#: distances to many planes, so it overstates the distance: the first level allows more than the bound)
LEVELS = (3.0, 1.0, 0.5)
#: faces within this many error bounds of a sample that broke the bound move a level up
REFINE_RADIUS = 3.0


def exact_keys(points: np.ndarray) -> np.ndarray:
    """Each point's exact float64 coordinates as one sortable key (borders that a decimation keeps
    bit-exact are found again by them)."""
    return np.ascontiguousarray(points, dtype=np.float64).view(np.dtype((np.void, 24))).ravel()


def _weld(parts: list[tuple[np.ndarray, np.ndarray]], shared: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Meshes that meet along kept borders, made one: vertices exactly at one of ``shared`` (M,3) become
    one vertex (each decimation keeps its open border bit-exact)."""
    key = exact_keys(shared)
    out_v, out_f, offset = [shared], [], len(shared)
    order = np.argsort(key)
    for v, f in parts:
        k = exact_keys(v)
        pos = np.clip(np.searchsorted(key[order], k), 0, max(len(key) - 1, 0))
        hit = (key[order][pos] == k) if len(key) else np.zeros(len(k), bool)
        idx = np.where(hit, order[pos] if len(key) else 0, 0)
        own = np.flatnonzero(~hit)
        idx[own] = offset + np.arange(len(own))
        out_v.append(v[own])
        out_f.append(idx[f])
        offset += len(own)
    v, f = np.concatenate(out_v), np.concatenate(out_f) if out_f else np.zeros((0, 3), np.int64)
    used = np.unique(f)
    remap = np.zeros(len(v), np.int64)
    remap[used] = np.arange(len(used))
    return v[used], remap[f]


def _by_level(vertices: np.ndarray, faces: np.ndarray, level: np.ndarray, max_error: float, density: float,
              area: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Faces of each level decimated on their own at that level's tolerance (towards ``density``), the
    last level kept as decoded; the borders between levels kept and welded."""
    parts = []
    for lv in np.unique(level):
        sel = level == lv
        used = np.unique(faces[sel])
        v, f = vertices[used], np.searchsorted(used, faces[sel])
        if lv < len(LEVELS):
            v, f = bounded_decimate(v, f, LEVELS[lv] * max_error, int(max(density * area[sel].sum(), 4)))
        parts.append((v, f))
    if len(parts) == 1:
        return parts[0]
    # vertices shared by faces of two levels: the borders between them
    lo = np.full(len(vertices), len(LEVELS) + 1)
    hi = np.full(len(vertices), -1)
    np.minimum.at(lo, faces.ravel(), np.repeat(level, 3))
    np.maximum.at(hi, faces.ravel(), np.repeat(level, 3))
    border = np.flatnonzero((hi >= 0) & (lo != hi))
    return _weld(parts, vertices[border])


#: rings of faces either side of where ``where`` changes (the cut) kept as decoded: the seamless cut
#: refines every face it crosses to voxel-sized edges, so a large face there would come back as many
CUT_BAND = 0


#: faces with a face facing the other way this many error bounds away (thin sheets, tips, slits) start
#: at this level: collapsing across a part thinner than a voxel costs little quadric error but can lose
#: its tip or its edge, which the distance check then finds, a round later
THIN_RADIUS = 2.0
THIN_LEVEL = 2


def _thin(vertices: np.ndarray, faces: np.ndarray, radius: float) -> np.ndarray:
    """(F,) bool: faces with the centre of a face facing (more than 60°) the other way within ``radius``."""
    from scipy.spatial import cKDTree

    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    pairs = cKDTree(tri.mean(axis=1)).query_pairs(radius, output_type="ndarray")
    out = np.zeros(len(faces), bool)
    out[pairs[np.einsum("ij,ij->i", n[pairs[:, 0]], n[pairs[:, 1]]) < -0.5].ravel()] = True
    return out


def _band(vertices: np.ndarray, faces: np.ndarray, where, rings: int) -> np.ndarray:
    """(F,) bool: faces whose corners ``where`` tells apart, and ``rings`` rings of faces round them."""
    inside = np.asarray(where(vertices), bool)
    band = inside[faces].any(axis=1) & ~inside[faces].all(axis=1)
    for _ in range(rings):
        touched = np.zeros(len(vertices), bool)
        touched[faces[band].ravel()] = True
        band = touched[faces].any(axis=1)
    return band


def simplify(vertices: np.ndarray, faces: np.ndarray, target: int | None, max_error: float,
             density: float = 0.0, spacing: float | None = None, where=None, rounds: int = 8,
             thin_faces: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """Decimate to ``target`` faces (what was asked, whatever the error), or, with ``target`` None, to
    ``density`` triangles per unit area as far as an error-bounded decimation goes, refined where the
    measured distance to the input surface broke ``max_error``: the decoded faces near such samples are
    decimated again on their own with a finer tolerance (:data:`LEVELS`), at last not at all.
    ``thin_faces`` (F,) bool: the faces where thin parts are looked for (default all; a zipped patch's
    strip, skinny and folded where the two cut lines cross, would make the whole seam "thin").
    Returns vertices, faces and the measured distance to the input surface (where ``where`` holds)."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    n = len(faces)
    spacing = spacing or max_error / 2
    if n < 8:
        return vertices, faces, 0.0
    distance = _Distance((vertices, faces), spacing, 1, where)
    if target is not None:
        label = components(vertices, faces)
        per = np.bincount(label, weights=trimesh.triangles.area(vertices[faces]))
        share = per / per.sum() if per.sum() > 0 else np.full(len(per), 1.0 / len(per))
        v, f = _decimate(vertices, faces, label, share, target, exact=True)
        return v, f, distance((v, f))
    from scipy.spatial import cKDTree

    area = trimesh.triangles.area(vertices[faces])
    # specks (a few faces round a voxel or two) lose their shape whatever the tolerance: kept as decoded
    label = components(vertices, faces)
    level = np.where(np.bincount(label)[label] <= SMALL_PIECE, len(LEVELS), 0).astype(np.int64)
    if THIN_LEVEL:
        cand = np.flatnonzero((level == 0) if thin_faces is None else (level == 0) & thin_faces)
        level[cand[_thin(vertices, faces[cand], THIN_RADIUS * max_error)]] = THIN_LEVEL
    if where is not None and CUT_BAND >= 0:
        level[_band(vertices, faces, where, CUT_BAND)] = len(LEVELS)
    centres: cKDTree | None = None
    for r in range(rounds):
        v, f = _by_level(vertices, faces, level, max_error, density, area)
        err, bad, bad_face = distance.far((v, f), max_error)
        if err <= max_error:
            return v, f, err
        if centres is None:
            centres = cKDTree(vertices[faces].mean(axis=1))
        # the neighbourhood grows each round: a spot that stays bad needs more room to be kept right
        balls = centres.query_ball_point(bad, REFINE_RADIUS * max_error * 2 ** r, return_sorted=False)
        near = np.unique(np.concatenate([bad_face, np.fromiter(itertools.chain.from_iterable(balls), np.int64)]))
        near = near[level[near] < len(LEVELS)]
        if not len(near):
            break
        # one level finer each of the first rounds, then not decimated at all: the faces of the last
        # level are the decoded ones, so each round takes some faces there and it ends
        level[near] = np.minimum(level[near] + (1 if r < len(LEVELS) - 1 else len(LEVELS)), len(LEVELS))
    return vertices, faces, 0.0
