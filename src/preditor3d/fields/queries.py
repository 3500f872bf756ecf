"""Exact queries on a triangle mesh: closest points and ray crossing counts.

Nothing here knows about grids: points in, distances, faces, barycentrics or crossing counts out.

* :class:`MeshQuery` / :func:`closest_on_mesh` — the exact closest point on a mesh (libigl's AABB tree),
  with a face choice at edges and vertices that gives the right side of the surface.
* :func:`closest_point_on_triangles` — the closest point on each of many triangles (Voronoi regions).
* :func:`surface_samples` / :func:`lattice_samples` — samples on every triangle within a spacing (the
  field marks its surface voxels with them).
* :func:`crossing_counts` / :func:`winding_numbers` — exact, watertight signed ray-crossing counts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse

def closest_point_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray
                               ) -> tuple[np.ndarray, np.ndarray]:
    """Closest point on triangle (a,b,c) to p, row by row (all (M,3)); returns points and barycentrics.

    Region tests on the triangle's Voronoi regions (vertices, edges, face), vectorised.
    """
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    # The first region that holds the point wins (vertices, then edges, then the face), as np.select does.
    regions = [(d1 <= 0) & (d2 <= 0),  # vertex a
               (d3 >= 0) & (d4 <= d3),  # vertex b
               (d6 >= 0) & (d5 <= d6),  # vertex c
               (vc <= 0) & (d1 >= 0) & (d3 <= 0),  # edge ab
               (vb <= 0) & (d2 >= 0) & (d6 <= 0),  # edge ac
               (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)]  # edge bc
    one, zero = p.dtype.type(1), p.dtype.type(0)
    with np.errstate(divide="ignore", invalid="ignore"):  # degenerate branches are never selected
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        denom = va + vb + vc
        v, w = vb / denom, vc / denom
        bary = np.stack([np.select(regions, [one, zero, zero, 1 - t_ab, 1 - t_ac, zero], 1 - v - w),
                         np.select(regions, [zero, one, zero, t_ab, zero, 1 - t_bc], v),
                         np.select(regions, [zero, zero, one, zero, t_ac, t_bc], w)], axis=1).astype(p.dtype)
    bary = np.nan_to_num(bary, nan=1.0 / 3.0)
    q = bary[:, :1] * a + bary[:, 1:2] * b + bary[:, 2:] * c
    return q, bary


def lattice_samples(vertices: np.ndarray, faces: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Points on every triangle such that each point of a triangle is within ``spacing`` of a sample *of
    that triangle*: triangle t is cut into k_t² sub-triangles (k_t = ⌈longest edge / spacing⌉) and their
    corners kept. Returns points (S,3) and the face of each (S,). This covering is what makes
    :func:`nearest_on_mesh` exact."""
    if spacing <= 0:
        raise ValueError(f"spacing must be positive, got {spacing}")
    tri = np.asarray(vertices)[np.asarray(faces, dtype=np.int64)]
    if len(tri) == 0:
        return np.zeros((0, 3), tri.dtype), np.zeros(0, dtype=np.int64)
    edges = np.linalg.norm(tri - tri[:, [1, 2, 0]], axis=2).max(axis=1)
    ks = np.maximum(np.ceil(edges / spacing).astype(np.int64), 1)
    pts, fid = [], []
    for k in np.unique(ks):
        i, j = np.meshgrid(np.arange(k + 1), np.arange(k + 1), indexing="ij")
        keep = i + j <= k
        w = (np.stack([i[keep], j[keep], k - i[keep] - j[keep]], axis=1) / k).astype(tri.dtype)  # (P,3)
        sel = np.flatnonzero(ks == k)
        pts.append(np.einsum("pc,tcd->tpd", w, tri[sel]).reshape(-1, 3))
        fid.append(np.repeat(sel, len(w)))
    return np.concatenate(pts), np.concatenate(fid)


def face_normals(vertices: np.ndarray, faces: np.ndarray, chunk: int = 1 << 20) -> np.ndarray:
    """Unit face normals (F,3) in the vertices' dtype (zero for degenerate faces), in chunks so that no
    (F,3,3) triangle array is ever made."""
    out = np.empty((len(faces), 3), dtype=vertices.dtype)
    for s in range(0, len(faces), chunk):
        f = faces[s:s + chunk]
        a = vertices[f[:, 0]]
        n = np.cross(vertices[f[:, 1]] - a, vertices[f[:, 2]] - a)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)
        out[s:s + chunk] = n
    return out


@dataclass(frozen=True)
class SurfaceSamples:
    """Samples that cover a mesh for exact closest-triangle queries (see :func:`surface_samples`).

    points (S,3); the faces of sample s are ``faces[offsets[s]:offsets[s+1]]`` (CSR); cover (S,) is, for
    each sample, the largest covering radius of its faces: every point q of a face T lies within
    ``cover_T`` of a sample of T, along T's plane.
    """

    points: np.ndarray
    offsets: np.ndarray
    faces: np.ndarray
    cover: np.ndarray


def surface_samples(vertices: np.ndarray, faces: np.ndarray, spacing: float) -> SurfaceSamples:
    """The lattice of :func:`lattice_samples` without duplicates: every used vertex once (carrying all its
    faces), plus the non-corner lattice points of triangles longer than ``spacing`` (carrying their face).

    The point set is the same as :func:`lattice_samples`'; on meshes much finer than ``spacing`` (every
    triangle is its own lattice) it is the vertex list instead of three copies of each vertex per face,
    which is what keeps multi-million-face meshes practical. A face's covering radius is its longest
    edge over its lattice count k (the longest edge of its sub-triangles), at most ``spacing``.
    """
    if spacing <= 0:
        raise ValueError(f"spacing must be positive, got {spacing}")
    vertices = np.asarray(vertices)
    faces = np.asarray(faces, dtype=np.int64)
    nf = len(faces)
    longest = np.zeros(nf, dtype=vertices.dtype)
    for s in range(0, nf, 1 << 20):
        f = faces[s:s + (1 << 20)]
        a, b, c = vertices[f[:, 0]], vertices[f[:, 1]], vertices[f[:, 2]]
        longest[s:s + len(f)] = np.sqrt(np.maximum(np.maximum(((b - a) ** 2).sum(1), ((c - b) ** 2).sum(1)),
                                                   ((a - c) ** 2).sum(1)))
    ks = np.maximum(np.ceil(longest / spacing).astype(np.int64), 1)
    cover = (longest / ks).astype(vertices.dtype)
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.ravel()] = True
    vid = np.flatnonzero(used)
    sample_of = np.full(len(vertices), -1, dtype=np.int64)
    sample_of[vid] = np.arange(len(vid))
    nv = len(vid)
    # Vertex → faces (CSR) by a linear-time counting sort (sparse COO → CSR).
    inc = sparse.csr_array((np.ones(3 * nf, dtype=np.int8),
                            (sample_of[faces.ravel()], np.repeat(np.arange(nf), 3))), shape=(nv, nf))
    offsets, vfaces = inc.indptr.astype(np.int64), inc.indices.astype(np.int64)
    vcover = np.maximum.reduceat(cover[vfaces], offsets[:-1]) if nv else np.zeros(0, vertices.dtype)
    pts, fid = [vertices[vid]], [vfaces]
    extra_cover = []
    for k in np.unique(ks[ks > 1]):
        i, j = np.meshgrid(np.arange(k + 1), np.arange(k + 1), indexing="ij")
        keep = (i + j <= k) & ~(((i == k) | (j == k) | (i + j == 0)))  # lattice points, corners dropped
        w = (np.stack([i[keep], j[keep], k - i[keep] - j[keep]], axis=1) / k).astype(vertices.dtype)
        sel = np.flatnonzero(ks == k)
        tri = vertices[faces[sel]]
        pts.append(np.einsum("pc,tcd->tpd", w, tri).reshape(-1, 3))
        fid.append(np.repeat(sel, len(w)))
        extra_cover.append(np.repeat(cover[sel], len(w)))
    n_extra = sum(len(x) for x in fid[1:])
    offsets = np.concatenate([offsets, offsets[-1] + np.arange(1, n_extra + 1)])
    return SurfaceSamples(points=np.concatenate(pts), offsets=offsets, faces=np.concatenate(fid),
                          cover=np.concatenate([vcover] + extra_cover).astype(vertices.dtype))


def _ragged(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Concatenation of ``arange(s, s + l)`` for every (s, l), vectorised."""
    total = int(lengths.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    shift = np.repeat(starts - np.cumsum(lengths) + lengths, lengths)
    return shift + np.arange(total)


class MeshQuery:
    """Exact closest points on a triangle mesh: libigl's AABB tree (double precision), built once.

    Distances and closest points are the tree's; the face reported for a point whose closest point lies
    on an edge or a vertex is, among the faces that meet there (vertices welded by position, so UV seams
    do not split them), the one whose plane sees the point most squarely: its normal then gives the
    right side of the surface at convex and concave edges alike (a thin wedge's two faces both reach
    the same edge point; the one whose normal points at the query is the one it lies in front of)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray | None = None) -> None:
        import igl

        self.vertices = np.ascontiguousarray(vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(faces, dtype=np.int64)
        self.normals = face_normals(self.vertices, self.faces) if normals is None else np.asarray(normals)
        self._tree = igl.AABB()
        if len(self.faces):
            self._tree.init(self.vertices, self.faces)
        self._incidence: sparse.csr_array | None = None

    def _faces_at_vertices(self) -> sparse.csr_array:
        """Welded vertex → faces (CSR) and each vertex's welded id, made on first need."""
        if self._incidence is None:
            _, weld = np.unique(self.vertices, axis=0, return_inverse=True)
            self._weld = weld.ravel()
            nf = len(self.faces)
            self._incidence = sparse.csr_array(
                (np.ones(3 * nf, dtype=np.int8), (self._weld[self.faces.ravel()], np.repeat(np.arange(nf), 3))),
                shape=(int(self._weld.max()) + 1 if nf else 0, nf))
        return self._incidence

    def query(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Distance (M,), closest face (M,), barycentrics (M,3) on it and the normal's side (+1 in front,
        −1 behind) for each point (M,3)."""
        p = np.ascontiguousarray(points, dtype=np.float64)
        dist, face, closest = self.nearest(p)
        face, bary, side = self.resolve(p, dist, face, closest)
        return dist, face, bary, side

    def nearest(self, points: np.ndarray, chunk: int = 1 << 20) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The tree's answer alone: distance (M,), a closest face (M,) and the closest point (M,3)."""
        p = np.ascontiguousarray(points, dtype=np.float64)
        m = len(p)
        if m and len(self.faces) == 0:
            raise ValueError("closest points on a mesh without faces")
        face = np.empty(m, dtype=np.int64)
        dist = np.empty(m)
        closest = np.empty((m, 3))
        for s in range(0, m, chunk):
            sl = slice(s, s + chunk)
            d2, face[sl], closest[sl] = self._tree.squared_distance(self.vertices, self.faces, p[sl])
            dist[sl] = np.sqrt(d2)
        return dist, face, closest

    def resolve(self, points: np.ndarray, dist: np.ndarray, face: np.ndarray, closest: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Face (the squarest at edges and vertices), barycentrics and side for :meth:`nearest`'s answer
        (``dist`` is updated in place where another face reaches the point within rounding)."""
        p = np.ascontiguousarray(points, dtype=np.float64)
        face = face.copy()
        bary = _barycentric(closest, self.vertices, self.faces[face])
        side = np.einsum("ij,ij->i", p - closest, self.normals[face])
        # Closest point on (or within rounding of) an edge or a vertex: test every face that meets there.
        on_feature = np.flatnonzero(bary.min(axis=1) <= 1e-6)
        if len(on_feature):
            self._tie_break(p, on_feature, face, dist, bary, side)
        return face, bary, np.where(side >= 0, 1.0, -1.0)

    def _pairs(self, p: np.ndarray, face: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Distance, barycentrics and signed normal offset of points to one face each."""
        f3 = self.faces[face]
        q, bary = closest_point_on_triangles(p, self.vertices[f3[:, 0]], self.vertices[f3[:, 1]],
                                             self.vertices[f3[:, 2]])
        diff = p - q
        return (np.sqrt(np.einsum("ij,ij->i", diff, diff)), bary,
                np.einsum("ij,ij->i", diff, self.normals[face]))

    def _tie_break(self, p: np.ndarray, rows: np.ndarray, face: np.ndarray, dist: np.ndarray, bary: np.ndarray,
                   side: np.ndarray) -> None:
        """For the points ``rows``, replace the face by the most squarely facing one among the faces that
        share the closest edge or vertex and reach it within rounding (in place)."""
        inc = self._faces_at_vertices()
        # The closest feature's vertices: those of the face with a non-zero weight (1 or 2 of them).
        corner = self._weld[self.faces[face[rows]]]  # (r,3) welded ids
        use = bary[rows] > 1e-6
        r_idx, c_idx = np.nonzero(use)
        verts = corner[r_idx, c_idx]
        starts, stops = inc.indptr[verts], inc.indptr[verts + 1]
        pair_row = np.repeat(r_idx, stops - starts)
        pair_face = inc.indices[_ragged(starts, stops - starts)].astype(np.int64)
        key = np.unique(pair_row * len(self.faces) + pair_face)
        pair_row, pair_face = key // len(self.faces), key % len(self.faces)
        d, b, sd = self._pairs(p[rows[pair_row]], pair_face)
        # Among ties (within rounding) prefer the face whose normal sees the point most squarely.
        tie = d <= dist[rows[pair_row]] * (1 + 1e-9) + 1e-12
        score = np.where(tie, -np.abs(sd) / np.maximum(d, 1e-300), np.inf)
        first = np.flatnonzero(np.r_[True, pair_row[1:] != pair_row[:-1]])
        best = np.minimum.reduceat(score, first)
        at = np.where(score == np.repeat(best, np.diff(np.r_[first, len(score)])), np.arange(len(score)), len(score))
        pick = np.minimum.reduceat(at, first)
        ok = np.isfinite(best)
        out = rows[pair_row[first[ok]]]
        pick = pick[ok]
        face[out], dist[out], bary[out], side[out] = pair_face[pick], d[pick], b[pick], sd[pick]


def _barycentric(q: np.ndarray, vertices: np.ndarray, f3: np.ndarray) -> np.ndarray:
    """Barycentric coordinates (M,3) of points ``q`` on their triangles (vertex ids ``f3`` (M,3)), clipped
    to the triangle; degenerate triangles get the weights of their closest point's Voronoi region."""
    import igl

    a, b, c = vertices[f3[:, 0]], vertices[f3[:, 1]], vertices[f3[:, 2]]
    bary = igl.barycentric_coordinates(q, a, b, c)
    bad = np.flatnonzero(~np.isfinite(bary).all(axis=1))
    if len(bad):  # a segment (or a point): the weights along its longest edge
        corners = np.stack([a[bad], b[bad], c[bad]], axis=1)  # (m,3,3)
        ends = np.array([[0, 1], [1, 2], [2, 0]])
        vec = corners[:, ends[:, 1]] - corners[:, ends[:, 0]]  # (m,3 edges,3)
        e = np.argmax((vec ** 2).sum(axis=2), axis=1)
        rows = np.arange(len(bad))
        edge = vec[rows, e]
        length2 = (edge ** 2).sum(axis=1)
        t = np.clip(((q[bad] - corners[rows, ends[e, 0]]) * edge).sum(axis=1) / np.where(length2 > 0, length2, 1.0),
                    0.0, 1.0)
        w = np.zeros((len(bad), 3))
        w[rows, ends[e, 0]] = 1.0 - t
        w[rows, ends[e, 1]] += t
        bary[bad] = w
    np.clip(bary, 0.0, 1.0, out=bary)
    bary /= bary.sum(axis=1, keepdims=True)
    return bary


def closest_on_mesh(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Exact distance, closest face, barycentrics and normal side (+1 outside) of each point: one
    :class:`MeshQuery` used once."""
    return MeshQuery(vertices, faces, normals).query(points)


def _resolved_edge_signs(q0: np.ndarray, q1: np.ndarray, pt: np.ndarray) -> np.ndarray:
    """Sign (±1) of the 2D edge functions of edges q0→q1 (M,2) at points pt (M,2), watertight: the function
    is evaluated from the edge's lexicographically smaller end, so two faces sharing an edge get exactly
    opposite values, and a point exactly on the edge takes the sign of the edge's direction (+1 when it
    runs from the smaller end), which the face on one side of the edge has and the other has not."""
    swap = (q0[:, 0] > q1[:, 0]) | ((q0[:, 0] == q1[:, 0]) & (q0[:, 1] > q1[:, 1]))
    lo = np.where(swap[:, None], q1, q0)
    hi = np.where(swap[:, None], q0, q1)
    e = (hi[:, 0] - lo[:, 0]) * (pt[:, 1] - lo[:, 1]) - (hi[:, 1] - lo[:, 1]) * (pt[:, 0] - lo[:, 0])
    flip = np.where(swap, -1.0, 1.0)
    return np.where(e == 0, flip, np.sign(e) * flip)


def crossing_counts(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, axis: int) -> np.ndarray:
    """Signed crossings of the rays from ``points`` (M,3) along +``axis`` with the mesh: +1 for each face
    the ray leaves through (its normal along the ray), −1 for each it enters through.

    Exact 2D point-in-triangle tests on the projection along the axis, watertight on shared edges (see
    :func:`_resolved_edge_signs`). One pass over the faces for all points: the points sorted by their
    first projected coordinate give each face the run of points inside its extent there
    (``searchsorted``); only those (face, point) pairs are tested further."""
    u, w = (axis + 1) % 3, (axis + 2) % 3  # (u, w, axis) is right-handed: projected area sign = normal's sign
    faces = np.asarray(faces, dtype=np.int64)
    points = np.asarray(points, dtype=np.float64)
    out = np.zeros(len(points))
    if len(faces) == 0 or len(points) == 0:
        return out
    order = np.argsort(points[:, u], kind="stable")
    pu = points[order, u]
    col = np.ascontiguousarray(vertices[:, u])
    c0, c1, c2 = col[faces[:, 0]], col[faces[:, 1]], col[faces[:, 2]]
    first = np.searchsorted(pu, np.minimum(np.minimum(c0, c1), c2), side="left")
    last = np.searchsorted(pu, np.maximum(np.maximum(c0, c1), c2), side="right")
    del c0, c1, c2
    cand = np.flatnonzero(last > first)
    count = (last - first)[cand]
    face = np.repeat(cand, count)
    point = order[_ragged(first[cand], count)]
    cw = vertices[faces[face], w]
    inw = (cw.min(axis=1) <= points[point, w]) & (cw.max(axis=1) >= points[point, w])
    face, point = face[inw], point[inw]
    if len(face) == 0:
        return out
    tri = np.asarray(vertices[faces[face]], dtype=np.float64)  # (m,3,3)
    q = tri[:, :, [u, w]]
    pt = points[point][:, [u, w]]
    s = np.stack([_resolved_edge_signs(q[:, j], q[:, (j + 1) % 3], pt) for j in range(3)], axis=1)
    e1, e2 = q[:, 1] - q[:, 0], q[:, 2] - q[:, 0]
    orient = np.sign(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    inside = (orient != 0) & np.all(s == orient[:, None], axis=1)
    tri, q, pt, orient, point = tri[inside], q[inside], pt[inside], orient[inside], point[inside]
    # Barycentric weights from the edge functions at the point give the hit's coordinate along the axis.
    lam = np.stack([(q[:, (j + 2) % 3, 0] - q[:, (j + 1) % 3, 0]) * (pt[:, 1] - q[:, (j + 1) % 3, 1])
                    - (q[:, (j + 2) % 3, 1] - q[:, (j + 1) % 3, 1]) * (pt[:, 0] - q[:, (j + 1) % 3, 0])
                    for j in range(3)], axis=1)
    hit = (lam * tri[:, :, axis]).sum(axis=1) / lam.sum(axis=1) > points[point, axis]
    return np.bincount(point[hit], weights=orient[hit], minlength=len(points))


def winding_numbers(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray | None = None
                    ) -> np.ndarray:
    """Signed crossing counts of rays from ``points`` (M,3) along +x, +y and +z (median of the three):
    each exit through a face (ray along its outward normal) counts +1, each entry −1. Inside a closed,
    outward-oriented surface this is 1; in a sealed cavity of a hollow shell 0; inside two overlapping
    parts 2. Few points only (one per enclosed region): each costs one pass over the faces per axis.
    (``normals`` is not needed: the orientation comes from the faces' winding.)"""
    counts = [crossing_counts(points, vertices, faces, axis) for axis in range(3)]
    return np.median(np.stack(counts), axis=0)


