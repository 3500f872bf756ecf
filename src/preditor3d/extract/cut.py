"""The seamless cut: the kept triangles and the decoded patch are both clipped to one shared boundary,
the level set g = 1/2 of a smoothed indicator g of the changed region, and the two cut lines are then
zipped together with a strip of triangles.

Triangles that cross the cut are refined first, splitting only edges that the cut crosses (so a
neighbour that the cut does not reach is never split, and no T-junction appears) or, where the cut
pierces a large triangle without crossing its edges, inserting one vertex inside it. Every split point
is computed from its edge's two end points in an order that does not depend on the triangle, so the two
triangles sharing an edge always split it at bit-identical points. New vertices are weighted sums of at
most three original vertices (``vids``, ``weights``), so any vertex attribute (UVs, normals, skin
weights, morph targets) can be carried over exactly as the input stores it.

Where the decoded surface joins separate input parts (interpenetrating closed meshes: a character's head
and body), the patch's cut line runs along several kept lines and is zipped stretch by stretch; what that
leaves open (the gap at each junction, the stretches of each part's cut line hidden inside the other) is
then closed by a fill: the edges of the cut lines and strips used an odd number of times are walked into
loops, each triangulated against the way its edges are used (:func:`zip_plan`). Only where the input's own
boundary crosses the cut do edges stay open.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from ..fields.grid import bounding_box, trilinear
from ..types import GridSpec, Mask3D

LEVEL = 0.5
#: Split patterns of a triangle (corners 0, 1, 2; edge midpoints 3 = 0-1, 4 = 1-2, 5 = 2-0) by the bit
#: mask of its split edges (bit k: edge k); slot 6 is an inserted inner vertex.
_TEMPLATES = {
    0: [(0, 1, 2)],
    1: [(0, 3, 2), (3, 1, 2)],
    2: [(1, 4, 0), (4, 2, 0)],
    4: [(2, 5, 1), (5, 0, 1)],
    3: [(3, 1, 4), (0, 3, 4), (0, 4, 2)],
    6: [(4, 2, 5), (1, 4, 5), (1, 5, 0)],
    5: [(5, 0, 3), (2, 5, 3), (2, 3, 1)],
    7: [(0, 3, 5), (3, 1, 4), (5, 4, 2), (3, 4, 5)],
    8: [(0, 1, 6), (1, 2, 6), (2, 0, 6)],
}


@dataclass(frozen=True)
class CutFunction:
    """g: a Gaussian-smoothed indicator of a voxel region, trilinear between voxel centres; the cut is
    g = 1/2. Zero (exactly) outside the box it is stored on."""

    values: np.ndarray
    origin: np.ndarray
    spec: GridSpec

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Unit-frame box outside which g is 0."""
        h = self.spec.voxel_size
        lo = self.spec.lo + self.origin * h
        return lo, lo + np.array(self.values.shape) * h

    def range_over(self, lo: np.ndarray, hi: np.ndarray, width: int = 4) -> tuple[np.ndarray, np.ndarray]:
        """Bounds (min, max) of g over each box ``lo``–``hi`` (M,3): trilinear, g stays between the
        values at the voxel centres round the box. Boxes spanning more than ``width`` centres on an axis
        get (-inf, inf) (they are sampled instead)."""
        v = self.values.astype(np.float64)
        # min / max over the next ``width`` centres along each axis (edge-padded): the window of each
        # voxel starts at it
        mn = ndimage.minimum_filter(v, size=width, mode="nearest", origin=-(width // 2))
        mx = ndimage.maximum_filter(v, size=width, mode="nearest", origin=-(width // 2))
        shape = np.array(v.shape)
        c_lo = np.floor((lo - self.spec.lo) / self.spec.voxel_size - 0.5 - self.origin).astype(np.int64)
        c_hi = np.floor((hi - self.spec.lo) / self.spec.voxel_size - 0.5 - self.origin).astype(np.int64) + 1
        c_lo, c_hi = np.clip(c_lo, 0, shape - 1), np.clip(c_hi, 0, shape - 1)
        small = np.all(c_hi - c_lo < width, axis=1)
        out_lo, out_hi = np.full(len(lo), -np.inf), np.full(len(lo), np.inf)
        idx = tuple(c_lo[small].T)
        # outside the box g is 0, which the clamped window holds (the box's border is 0)
        out_lo[small], out_hi[small] = mn[idx], mx[idx]
        return out_lo, out_hi

    def __call__(self, points: np.ndarray) -> np.ndarray:
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        out = np.zeros(len(points))
        lo, hi = self.bounds
        ok = np.all((points > lo) & (points < hi), axis=1)
        if ok.any():
            out[ok] = trilinear(self.values, self.spec, points[ok], origin=self.origin)
        return out


def cut_function(region: Mask3D, sigma: float = 1.0) -> CutFunction | None:
    """The cut function of a region (None for an empty region)."""
    pad = int(np.ceil(3 * sigma)) + 2
    box = bounding_box(region.data, pad=pad)
    if box is None:
        return None
    vals = ndimage.gaussian_filter(region.data[box].astype(np.float32), sigma=sigma, mode="constant")
    vals[[0, -1]] = 0  # the box's border is 0 exactly, so g is continuous at the box
    vals[:, [0, -1]] = 0
    vals[:, :, [0, -1]] = 0
    return CutFunction(vals, np.array([s.start for s in box], dtype=np.int64), region.spec)


@dataclass(frozen=True)
class Cut:
    """A mesh clipped to one side of the cut.

    ``whole`` (F,) bool: original faces kept untouched. ``faces`` (T,3): the pieces of faces that the cut
    crosses, indexing the original vertices (``< n_vertices``) then the new ones; new vertex ``j`` is
    ``sum_k weights[j,k] * vertex[vids[j,k]]``. ``segments`` (S,2): the cut line, as new-vertex pairs
    (indices like ``faces``) oriented as the kept piece's boundary (the kept surface on the left).
    ``split``: how many original faces the cut split (part kept); ``dropped``: how many went whole.
    """

    n_vertices: int
    whole: np.ndarray
    faces: np.ndarray
    face_origin: np.ndarray
    vids: np.ndarray
    weights: np.ndarray
    segments: np.ndarray
    split: int
    dropped: int

    def positions(self, vertices: np.ndarray) -> np.ndarray:
        """All vertices (original then new) for an array of per-vertex values (positions, or any
        attribute that is linear in them)."""
        v = np.asarray(vertices)
        new = np.einsum("nk,nk...->n...", self.weights, v[self.vids]) if len(self.vids) else v[:0]
        return np.concatenate([v, new.astype(v.dtype, copy=False)])

    def dominant(self) -> np.ndarray:
        """For each new vertex the original vertex that weighs most (for attributes that cannot be
        interpolated: joints, and the skin weights that go with them)."""
        return self.vids[np.arange(len(self.vids)), np.argmax(self.weights, axis=1)] if len(self.vids) else \
            np.zeros(0, np.int64)


def _canon(pa: np.ndarray, pb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The end points of each segment in lexicographic order (so both triangles of an edge agree)."""
    d = pa - pb
    first = np.argmax(d != 0, axis=1)
    swap = d[np.arange(len(d)), first] > 0
    a, b = pa.copy(), pb.copy()
    a[swap], b[swap] = pb[swap], pa[swap]
    return a, b


def _edge_span(g: CutFunction, pa: np.ndarray, pb: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Min and max of g (minus the level) along each segment, sampled every ≤ h/2 (long segments: 129
    samples)."""
    a, b = _canon(pa, pb)
    length = np.linalg.norm(b - a, axis=1)
    lo = np.full(len(a), np.inf)
    hi = np.full(len(a), -np.inf)
    for sel, n in ((length <= h, 2), ((length > h) & (length <= 32 * h), 65), (length > 32 * h, 129)):
        if not sel.any():
            continue
        s = np.linspace(0.0, 1.0, n)
        q = a[sel, None, :] + s[None, :, None] * (b[sel] - a[sel])[:, None, :]
        v = g(q.reshape(-1, 3)).reshape(-1, n) - LEVEL
        lo[sel], hi[sel] = v.min(axis=1), v.max(axis=1)
    return lo, hi


def _inner_bary(n: int = 10) -> np.ndarray:
    """Barycentric points strictly inside a triangle, on a regular grid."""
    i, j = np.meshgrid(np.arange(1, n), np.arange(1, n), indexing="ij")
    keep = i + j < n
    b1, b2 = i[keep] / n, j[keep] / n
    return np.stack([1 - b1 - b2, b1, b2], axis=1)


def cut_mesh(vertices: np.ndarray, faces: np.ndarray, g: CutFunction, h: float, keep_inside: bool = False,
             max_rounds: int = 14, max_edge: float | None = None, fine_near: np.ndarray | None = None,
             fine_radius: float | None = None) -> Cut:
    """Clip a mesh (unit-frame ``vertices``) to g < 1/2 (``keep_inside``: g > 1/2), refining the faces
    that the cut crosses to edges of at most ``max_edge`` (default ``h``) near it; g is sampled every
    ≤ h/2 whatever ``max_edge`` is. Within ``fine_radius`` (default 3 h) of the points ``fine_near``
    (P,3) (the input's own open boundary, where the cut lines end and the zip needs them as fine as
    the patch's) edges are refined to ``h`` all the same. Whether an edge is split depends on the
    edge alone (its end points, and its midpoint for ``fine_near``), so neighbours always agree."""
    max_edge = h if max_edge is None else max(float(max_edge), h)
    fine_tree = cKDTree(fine_near) if fine_near is not None and len(fine_near) and max_edge > h else None
    radius = 3.0 * h if fine_radius is None else float(fine_radius)

    def limit_at(points: np.ndarray) -> np.ndarray:  # the longest edge left unsplit, by position
        out = np.full(len(points), max_edge)
        if fine_tree is not None and len(points):
            out[np.isfinite(fine_tree.query(points, distance_upper_bound=radius)[0])] = h
        return out
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    sign = -1.0 if keep_inside else 1.0

    def s_of(p: np.ndarray) -> np.ndarray:  # ≥ 0: dropped side
        return sign * (g(p) - LEVEL)

    nf = len(faces)
    lo, hi = g.bounds
    tri = vertices[faces]
    near = np.all(tri.max(axis=1) > lo, axis=1) & np.all(tri.min(axis=1) < hi, axis=1)
    if keep_inside:
        near[:] = True  # the far side is what is dropped: every face is decided
    cand = np.flatnonzero(near)
    # faces that g cannot bring to the level (its slope times their size is less than the distance from
    # their first corner's value to it) are decided by that corner alone, without sampling their edges
    g_lo, g_hi = g.range_over(tri[cand].min(axis=1), tri[cand].max(axis=1))
    s_lo, s_hi = (g_lo - LEVEL, g_hi - LEVEL) if not keep_inside else (LEVEL - g_hi, LEVEL - g_lo)
    sure = (s_hi < -1e-9) | (s_lo > 1e-9)
    far_gone = cand[sure & (s_lo > 1e-9)]
    cand = cand[~sure]
    ct = tri[cand]
    crosses = np.zeros(len(cand), dtype=bool)
    for k in range(3):
        elo, ehi = _edge_span(g, ct[:, k], ct[:, (k + 1) % 3], h)
        if keep_inside:
            elo, ehi = -ehi, -elo
        crosses |= (elo < 0) & (ehi >= 0)
    corner_s = s_of(ct.reshape(-1, 3)).reshape(-1, 3)
    inner = _inner_bary()
    face_limit = limit_at(ct.reshape(-1, 3)).reshape(-1, 3).min(axis=1) if len(ct) else np.zeros(0)
    big = np.flatnonzero(~crosses & (np.linalg.norm(ct - np.roll(ct, 1, axis=1), axis=2).max(axis=1) > face_limit))
    if len(big):
        s_in = s_of(np.einsum("pk,tkd->tpd", inner, ct[big]).reshape(-1, 3)).reshape(len(big), -1)
        spans = (np.minimum(s_in.min(axis=1), corner_s[big].min(axis=1)) < 0) & \
                (np.maximum(s_in.max(axis=1), corner_s[big].max(axis=1)) >= 0)
        crosses[big[spans]] = True
    soup = cand[crosses]
    gone = np.concatenate([far_gone, cand[~crosses & (corner_s[:, 0] >= 0)]])
    whole = np.ones(nf, dtype=bool)
    whole[soup] = False
    whole[gone] = False
    # refine the crossing faces: corner positions p (T,3,3), barycentric coordinates b (T,3,3) in face f
    f = soup.copy()
    p = vertices[faces[f]]
    b = np.broadcast_to(np.eye(3), (len(f), 3, 3)).copy()
    for _ in range(max_rounds):
        if not len(f):
            break
        split = np.zeros((len(f), 3), dtype=bool)
        length = np.linalg.norm(p - np.roll(p, -1, axis=1), axis=2)  # edge k: corner k → k+1
        a, c = _canon(p.reshape(-1, 3), np.roll(p, -1, axis=1).reshape(-1, 3))
        mid_p = (0.5 * (a + c)).reshape(-1, 3, 3)  # order-free: a + c is exact under swapping
        limit = limit_at(mid_p.reshape(-1, 3)).reshape(-1, 3)
        for k in range(3):
            elo, ehi = _edge_span(g, p[:, k], p[:, (k + 1) % 3], h)
            if keep_inside:
                elo, ehi = -ehi, -elo
            split[:, k] = (elo < 0) & (ehi >= 0) & (length[:, k] > limit[:, k])
        code = split[:, 0] * 1 + split[:, 1] * 2 + split[:, 2] * 4
        insert_at = np.full(len(f), -1)
        cand_in = np.flatnonzero((code == 0) & (length > limit).any(axis=1))
        if len(cand_in):
            s_in = s_of(np.einsum("pk,tkd->tpd", inner, p[cand_in]).reshape(-1, 3)).reshape(len(cand_in), -1)
            s_c = s_of(p[cand_in].reshape(-1, 3)).reshape(-1, 3)
            lo_all = np.minimum(s_in.min(axis=1), s_c.min(axis=1))
            hi_all = np.maximum(s_in.max(axis=1), s_c.max(axis=1))
            # pierced inside without a crossed edge: insert the inner sample on the far side of the cut
            pierce = (lo_all < 0) & (hi_all >= 0) & (s_c.max(axis=1) < 0) | (s_c.min(axis=1) >= 0) & (lo_all < 0)
            insert_at[cand_in[pierce]] = np.where(s_c[pierce].max(axis=1) < 0, np.argmax(s_in[pierce], axis=1),
                                                  np.argmin(s_in[pierce], axis=1))
        code[insert_at >= 0] = 8
        if not (code != 0).any():
            break
        mid_b = 0.5 * (b + np.roll(b, -1, axis=1))
        ins = np.clip(insert_at, 0, None)
        in_p = np.einsum("tk,tkd->td", inner[ins], p)
        in_b = np.einsum("tk,tkd->td", inner[ins], b)
        slots_p = np.concatenate([p, mid_p, in_p[:, None]], axis=1)
        slots_b = np.concatenate([b, mid_b, in_b[:, None]], axis=1)
        nf_list, np_list, nb_list = [], [], []
        for key, tris in _TEMPLATES.items():
            sel = np.flatnonzero(code == key)
            if not len(sel):
                continue
            t = np.array(tris)
            nf_list.append(np.repeat(f[sel], len(t)))
            np_list.append(slots_p[sel][:, t].reshape(-1, 3, 3))
            nb_list.append(slots_b[sel][:, t].reshape(-1, 3, 3))
        f, p, b = np.concatenate(nf_list), np.concatenate(np_list), np.concatenate(nb_list)
    # clip each refined triangle at the level (marching triangles)
    s = s_of(p.reshape(-1, 3)).reshape(-1, 3) if len(f) else np.zeros((0, 3))
    inside = s >= 0
    n_in = inside.sum(axis=1)
    out_f, out_b, seg_f, seg_b = [f[n_in == 0]], [b[n_in == 0]], [], []
    for count in (1, 2):
        sel = np.flatnonzero(n_in == count)
        if not len(sel):
            continue
        odd = np.argmax(inside[sel] if count == 1 else ~inside[sel], axis=1)
        order = (odd[:, None] + np.arange(3)[None]) % 3
        bb = np.take_along_axis(b[sel], order[..., None], axis=1)
        ss = np.take_along_axis(s[sel], order, axis=1)

        c1, c2 = (_iso(ss, bb, k, count) for k in (1, 2))
        if count == 1:  # corner 0 dropped: quad (q1, 1, 2, q2)
            out_f += [f[sel], f[sel]]
            out_b += [np.stack([c1, bb[:, 1], bb[:, 2]], 1), np.stack([c1, bb[:, 2], c2], 1)]
            seg_f.append(f[sel])
            seg_b.append(np.stack([c2, c1], 1))
        else:  # corner 0 kept: triangle (0, q1, q2)
            out_f.append(f[sel])
            out_b.append(np.stack([bb[:, 0], c1, c2], 1))
            seg_f.append(f[sel])
            seg_b.append(np.stack([c1, c2], 1))
    kf = np.concatenate(out_f)
    kb = np.concatenate(out_b) if len(kf) else np.zeros((0, 3, 3))
    seg_f = np.concatenate(seg_f) if seg_f else np.zeros(0, np.int64)
    sb = np.concatenate(seg_b) if seg_b else np.zeros((0, 2, 3))
    # corners → vertices: an original vertex where the weight is exactly one, else a keyed new vertex
    corner_f = np.concatenate([np.repeat(kf, 3), np.repeat(seg_f, 2)])
    corner_b = np.concatenate([kb.reshape(-1, 3), sb.reshape(-1, 3)])
    ids = _vertex_ids(faces, corner_f, corner_b, len(vertices))
    tri_ids, seg_ids = ids[0][: 3 * len(kf)].reshape(-1, 3), ids[0][3 * len(kf):].reshape(-1, 2)
    kept_soup = np.unique(kf)
    split_n = len(kept_soup)
    dropped = int(nf - whole.sum() - split_n)
    ok = (tri_ids[:, 0] != tri_ids[:, 1]) & (tri_ids[:, 1] != tri_ids[:, 2]) & (tri_ids[:, 2] != tri_ids[:, 0])
    return Cut(len(vertices), whole, tri_ids[ok], kf[ok], ids[1], ids[2], seg_ids[seg_ids[:, 0] != seg_ids[:, 1]],
               split_n, dropped)


def _iso(s: np.ndarray, b: np.ndarray, k: int, count: int) -> np.ndarray:
    """Barycentric coordinates of the cut on edge 0-k, from its kept corner to its dropped one (an order
    that does not depend on the triangle, so both triangles of an edge find the same point)."""
    o, i = (k, 0) if count == 1 else (0, k)
    t = (0.0 - s[:, o]) / (s[:, i] - s[:, o])
    return b[:, o] + t[:, None] * (b[:, i] - b[:, o])


def _vertex_ids(faces: np.ndarray, corner_f: np.ndarray, corner_b: np.ndarray, n: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Index of each corner: its original vertex when one barycentric weight is exactly 1, else a new
    vertex keyed by its (vertex, weight) pairs (so the two faces of an edge share its split points)."""
    vid = faces[corner_f] if len(corner_f) else np.zeros((0, 3), np.int64)
    w = corner_b
    one = (w == 1.0).any(axis=1)
    out = np.empty(len(corner_f), dtype=np.int64)
    out[one] = vid[one, np.argmax(w[one], axis=1)]
    rest = np.flatnonzero(~one)
    if not len(rest):
        return out, np.zeros((0, 3), np.int64), np.zeros((0, 3))
    v, ww = vid[rest].copy(), w[rest].copy()
    v[ww == 0] = -1
    ww[ww == 0] = 0.0  # no negative zeros in keys
    order = np.argsort(-v, axis=1, kind="stable")  # vertices in decreasing order, unused (-1) last
    v = np.take_along_axis(v, order, axis=1)
    ww = np.take_along_axis(ww, order, axis=1)
    key = np.concatenate([v, ww.view(np.int64)], axis=1)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    out[rest] = n + inv.ravel()
    vids, weights = v[first], ww[first]
    vids = np.where(vids < 0, vids[:, :1], vids)  # unused slots: any valid vertex, weight 0
    return out, vids, weights


# ---------------------------------------------------------------------------------------------- zipping
def chains(segments: np.ndarray, positions: np.ndarray, tol: float) -> list[tuple[np.ndarray, bool]]:
    """The cut line as chains of vertex indices (closed loops flagged True), following the segments'
    orientation; vertices within ``tol`` of each other count as one point (the two sides of a UV seam)."""
    if not len(segments):
        return []
    pts = positions[segments.ravel()]
    key = np.round(pts / tol).astype(np.int64)
    _, pid = np.unique(key, axis=0, return_inverse=True)
    pid = pid.reshape(-1, 2)
    nxt: dict[int, int] = {}
    for k, (a, _b) in enumerate(pid):
        nxt.setdefault(int(a), k)
    has_prev = {int(x) for x in pid[:, 1]}
    used = np.zeros(len(pid), dtype=bool)
    out = []
    starts = [k for k, (a, _b) in enumerate(pid) if int(a) not in has_prev] + list(range(len(pid)))
    for k0 in starts:
        if used[k0]:
            continue
        seq, k = [], k0
        closed = False
        while k is not None and not used[k]:
            used[k] = True
            seq.append(k)
            k = nxt.get(int(pid[k, 1]))
            if k == k0:
                closed = True
        idx = [int(segments[j, 0]) for j in seq]
        if not closed:
            idx.append(int(segments[seq[-1], 1]))
        if len(idx) >= 2:
            out.append((np.array(idx), closed))
    return out


def zip_lines(a: np.ndarray, q: np.ndarray, closed: bool | np.ndarray) -> list[tuple[tuple[int, int], ...]]:
    """Triangles joining two nearly parallel lines of points ``a`` (n,3) and ``q`` (m,3) that run the same
    way: each triangle as three (side, index) pairs (side 0: ``a``, 1: ``q``), wound so that an edge
    a_i → a_i+1 of ``a`` and q_j+1 → q_j of ``q`` are used backwards (the strip lies to their right).

    ``closed`` may instead be a (T,3,2) int array of triangles already made of (side, index) pairs (the
    gap fill of :func:`zip_plan`): they are returned as they are."""
    if isinstance(closed, np.ndarray):
        return [tuple((int(s), int(i)) for s, i in t) for t in closed]
    n, m = len(a), len(q)
    if closed:
        j0 = int(np.argmin(np.linalg.norm(q - a[0], axis=1)))
        q = np.roll(q, -j0, axis=0)
        a = np.concatenate([a, a[:1]])
        q = np.concatenate([q, q[:1]])
        qi = lambda j: (j + j0) % m
        ai = lambda i: i % n
    else:
        qi = lambda j: j
        ai = lambda i: i
    i = j = 0
    na, nq = len(a) - 1, len(q) - 1
    out = []
    while i < na or j < nq:
        step_a = j >= nq or (i < na and np.linalg.norm(a[i + 1] - q[j]) <= np.linalg.norm(a[i] - q[j + 1]))
        if step_a:
            out.append(((0, ai(i + 1)), (0, ai(i)), (1, qi(j))))
            i += 1
        else:
            out.append(((1, qi(j)), (1, qi(j + 1)), (0, ai(i))))
            j += 1
    return out


def zip_plan(kept: list[tuple[np.ndarray, bool]], kept_pos: np.ndarray, patch: list[tuple[np.ndarray, bool]],
             patch_pos: np.ndarray, max_distance: float, share: float = 0.9, fill: bool = True,
             cap_size: float | None = None) -> list[tuple[np.ndarray, np.ndarray, bool | np.ndarray]]:
    """Which kept cut line to zip to which patch cut line: (kept indices, patch indices running the same
    way, closed). A patch line and a kept line that lie on each other (within ``max_distance``, at least
    ``share`` of the points of each) are zipped whole, when both are loops or both are open, each kept
    line once. Where the decoded surface joins separate input parts, a patch line runs along several
    kept lines: it is zipped stretch by stretch (:func:`_runs`).

    With ``fill``, the holes the zips leave (the gaps at the junctions between stretches, the stretches
    of kept lines hidden inside another part, cut lines that nothing else meets) are closed too
    (:func:`_fill`): one last entry whose third item holds its triangles. Closed lines that meet nothing
    and that the caller caps (kept loops; patch loops no wider than ``cap_size``, by default
    ``2 * max_distance / 1.5``) are left to it; every kept loop the fill closes is named in the plan."""
    if not kept or not patch:
        return []
    kpts = np.concatenate([kept_pos[a] for a, _ in kept])
    klab = np.concatenate([np.full(len(a), k) for k, (a, _) in enumerate(kept)])
    tree = cKDTree(kpts)
    offers = []
    for p, (q, q_closed) in enumerate(patch):
        d, j = tree.query(patch_pos[q])
        lab = np.where(d <= max_distance, klab[j], -1)
        counts = np.bincount(lab[lab >= 0], minlength=len(kept))
        if not counts.any():
            continue
        k = int(counts.argmax())
        if counts[k] >= share * len(q) and kept[k][1] == q_closed:
            back = cKDTree(patch_pos[q]).query(kept_pos[kept[k][0]])[0] <= max_distance
            if back.mean() >= share:  # and the kept line lies on the patch line as well
                offers.append((-counts[k], p, k))
    out, used_k, used_p = [], set(), set()
    for _, p, k in sorted(offers):
        if k in used_k:
            continue
        line, closed = kept[k]
        q = patch[p][0][::-1]  # the patch's boundary runs against the kept one's
        if not closed and np.linalg.norm(kept_pos[line[0]] - patch_pos[q[0]]) > \
                np.linalg.norm(kept_pos[line[0]] - patch_pos[q[-1]]):
            continue
        used_k.add(k)
        used_p.add(p)
        out.append((line, q, closed))
    out += _runs(kept, kept_pos, patch, patch_pos, max_distance, used_k, used_p, tree, klab)
    if fill and out:
        out += _fill(out, kept, kept_pos, patch, patch_pos,
                     2 * max_distance / 1.5 if cap_size is None else cap_size, max_distance)
    return out


def _runs(kept, kept_pos, patch, patch_pos, max_distance, used_k, used_p, tree, klab
          ) -> list[tuple[np.ndarray, np.ndarray, bool]]:
    """A patch line that runs along several kept lines (separate input parts the decoded surface joins),
    zipped stretch by stretch: each run of its points nearest one kept line to the stretch of that line
    between the run's ends (each kept edge zipped once, two stretches may meet at a kept point: on a
    kept line coarser than the patch's, the ends of neighbouring runs often have the same nearest kept
    point; the junctions between parts are left to :func:`_fill`)."""
    kidx = np.concatenate([np.arange(len(a)) for a, _ in kept])
    taken = [np.zeros(len(a), bool) for a, _ in kept]
    out = []
    for p, (q, q_closed) in enumerate(patch):
        if p in used_p or len(q) < 3:
            continue
        q = q[::-1]
        d, j = tree.query(patch_pos[q])
        lab = np.where(d <= max_distance, klab[j], -1)
        lab = np.where(np.isin(lab, list(used_k)), -1, lab)
        n = len(q)
        if q_closed:
            change = np.flatnonzero(lab != np.roll(lab, 1))
            if not len(change):
                continue
            starts, ends = change, np.roll(change, -1)
        else:
            change = np.flatnonzero(np.diff(lab) != 0) + 1
            starts, ends = np.concatenate([[0], change]), np.concatenate([change, [n]])
        for s0, e0 in zip(starts, ends):
            run = np.arange(s0, e0 if e0 > s0 else e0 + n) % n
            if len(run) < 3 or lab[run[0]] < 0:
                continue
            k = int(lab[run[0]])
            line, closed = kept[k]
            m = len(line)
            i0, i1 = int(kidx[j[run[0]]]), int(kidx[j[run[-1]]])
            if closed:
                span = np.arange(i0, i0 + ((i1 - i0) % m) + 1) % m
            elif i1 >= i0:
                span = np.arange(i0, i1 + 1)
            else:
                continue
            if len(span) < 2 or len(span) > 3 * len(run) + 4 or 3 * len(span) + 4 < len(run) or \
                    taken[k][span[:-1]].any():
                continue
            taken[k][span[:-1]] = True  # its edges (span[i] → span[i+1]): two stretches may share an end point
            used_k_line = line[span]
            out.append((used_k_line, q[run], False))
    return out


def _fill(plan, kept, kept_pos, patch, patch_pos, cap_size: float, max_chord: float, tol: float = 1e-7
          ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Close what the zips leave open. The cut lines (each running the way its own triangles use it) and
    the zip strips are counted edge by edge, points within ``tol`` taken as one; an edge used an odd
    number of times is open (once, or three times where the input folds over itself). The open edges
    are walked into loops (the gap at a junction between two stretches, a stretch of a kept line hidden
    inside another part together with the other part's hidden stretch, bits of line that nothing met)
    and each loop is triangulated against the way its edges are used, by zipping its two halves between
    its two farthest points. A path between two ends of the input's own boundary is closed by its chord
    where that is no longer than ``max_chord``; longer ones stay open (the input was open there).

    Lines the caller caps are left to it: closed kept lines that nothing zips and no wider than
    ``cap_size``, and such patch lines. Returns the entries to add to the plan: each kept loop the fill
    closes that no entry zips whole (so the caller does not cap it too), then one entry (kept indices,
    patch indices, (T,3,2) triangles) holding the fill."""
    first_q = plan[0][1][:1]
    zk = np.unique(np.concatenate([np.asarray(a, np.int64) for a, _, _ in plan]))
    zq = np.unique(np.concatenate([np.asarray(q, np.int64) for _, q, _ in plan]))
    wide = lambda x, pts: len(x) >= 3 and np.ptp(pts[x], axis=0).max() > cap_size
    k_use = [(a, c) for a, c in kept if not c or np.isin(a, zk).any() or wide(a, kept_pos)]
    p_use = [(q, c) for q, c in patch if not c or len(q) < 3 or np.isin(q, zq).any() or wide(q, patch_pos)]
    whole = {id(a) for a, _, _ in plan}
    extra = [(a, first_q, np.zeros((0, 3, 2), np.int64)) for a, c in k_use if c and id(a) not in whole]
    k_idx = np.unique(np.concatenate([a for a, _ in k_use])) if k_use else np.zeros(0, np.int64)
    p_idx = np.unique(np.concatenate([q for q, _ in p_use])) if p_use else np.zeros(0, np.int64)
    nk = len(k_idx)
    pos = np.concatenate([kept_pos[k_idx], patch_pos[p_idx]])
    if len(pos) < 3:
        return extra

    def node(side: int, x) -> np.ndarray:
        x = np.asarray(x, np.int64)
        return np.searchsorted(k_idx, x) if side == 0 else nk + np.searchsorted(p_idx, x)

    edges = []
    for side, lines in ((0, k_use), (1, p_use)):
        for a, c in lines:
            v = node(side, a)
            edges.append(np.stack([v, np.roll(v, -1)], 1) if c else np.stack([v[:-1], v[1:]], 1))
    tris = []
    for a, q, c in plan:
        t = np.array(zip_lines(kept_pos[a], patch_pos[q], c), np.int64).reshape(-1, 3, 2)
        if len(t):
            side, i = t[..., 0], t[..., 1]
            tris.append(np.where(side == 0, node(0, np.asarray(a)[np.where(side == 0, i, 0)]),
                                 node(1, np.asarray(q)[np.where(side == 1, i, 0)])))
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    pairs = cKDTree(pos).query_pairs(tol, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(pos), len(pos)))
    _, lab = connected_components(graph, directed=False)
    rep = np.zeros(lab.max() + 1, np.int64)  # each cluster of points stands for its first
    rep[lab[::-1]] = np.arange(len(pos))[::-1]
    edges = [lab[x] for x in edges]
    if tris:
        t = lab[np.concatenate(tris)]
        t = t[(t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2]) & (t[:, 2] != t[:, 0])]
        edges.append(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]))
    e = np.concatenate(edges)
    e = e[e[:, 0] != e[:, 1]]
    if not len(e):
        return extra
    key, inv, count = np.unique(np.sort(e, axis=1), axis=0, return_inverse=True, return_counts=True)
    net = np.bincount(inv.ravel(), weights=np.where(e[:, 0] < e[:, 1], 1.0, -1.0), minlength=len(key))
    odd = count % 2 == 1
    d = np.where((net[odd] > 0)[:, None], key[odd], key[odd][:, ::-1])  # the way the surface uses them
    cycles, paths = _cycles(d)
    cycles += [x for x in paths if len(x) >= 3 and np.linalg.norm(pos[rep[x[0]]] - pos[rep[x[-1]]]) <= max_chord]
    out_t = []
    for c in cycles:
        p = pos[rep[c]]
        if len(c) == 3:
            out_t.append(np.array([[c[0], c[2], c[1]]]))
            continue
        i0 = int(np.argmax(np.linalg.norm(p - p[0], axis=1)))
        c, p = np.roll(c, -i0), np.roll(p, -i0, axis=0)
        k = int(np.clip(np.argmax(np.linalg.norm(p - p[0], axis=1)), 1, len(c) - 2))
        a_side, b_side = c[:k + 1], c[k + 1:][::-1]
        t = np.array(zip_lines(p[:k + 1], p[k + 1:][::-1], False), np.int64).reshape(-1, 3, 2)
        out_t.append(np.where(t[..., 0] == 0, a_side[t[..., 1].clip(0, len(a_side) - 1)],
                              b_side[t[..., 1].clip(0, len(b_side) - 1)]))
    if not out_t:
        return extra
    t = rep[np.concatenate(out_t)]
    is_k = t < nk
    ks, k_inv = np.unique(k_idx[t[is_k]], return_inverse=True)
    qs, q_inv = np.unique(p_idx[t[~is_k] - nk], return_inverse=True)
    tri = np.zeros(t.shape + (2,), np.int64)
    tri[..., 0] = np.where(is_k, 0, 1)
    tri[is_k, 1] = k_inv.ravel()
    tri[~is_k, 1] = q_inv.ravel()
    return extra + [(ks, qs if len(qs) else first_q, tri)]


def _cycles(d: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Walks along the edges ``d`` (E,2), each edge used once, following an edge's own direction where the
    point has one left (else against it: where the input folds over itself, three triangles may share an
    edge and the open edges do not all run one way): the simple cycles of 3 or more points, turned to run
    with most of their edges, and the paths between points of odd degree (the input's own boundary)."""
    if not len(d):
        return [], []
    n = int(d.max()) + 1
    ends = np.concatenate([d[:, 0], d[:, 1]])  # incidence k: edge k % E, leaving its point when k < E
    order = np.argsort(ends, kind="stable")
    starts = np.searchsorted(ends[order], np.arange(n + 1))
    ptr_f, ptr_b = starts[:-1].copy(), starts[:-1].copy()
    used = np.zeros(len(d), bool)
    m = len(d)
    degree = np.diff(starts)

    def next_edge(v: int) -> tuple[int, bool]:
        for forward, ptr in ((True, ptr_f), (False, ptr_b)):
            while ptr[v] < starts[v + 1]:
                k = int(order[ptr[v]])
                if (k < m) == forward and not used[k % m]:
                    return k % m, forward
                ptr[v] += 1
        return -1, True

    cycles, paths = [], []
    odd = np.flatnonzero(degree % 2 == 1)
    for v0 in np.concatenate([odd, ends[:m]]):
        v0 = int(v0)
        e, fwd = next_edge(v0)
        if e < 0:
            continue
        path, dirs, where = [v0], [], {v0: 0}
        while e >= 0:
            used[e] = True
            v = int(d[e, 1] if fwd else d[e, 0])
            dirs.append(fwd)
            if v in where:
                p = where[v]
                if len(path) - p >= 3:
                    c = np.array(path[p:], np.int64)
                    cycles.append(c if 2 * sum(dirs[p:]) >= len(c) else c[::-1])
                for x in path[p + 1:]:
                    del where[x]
                del path[p + 1:]
                del dirs[p:]
            else:
                where[v] = len(path)
                path.append(v)
            e, fwd = next_edge(v)
        if len(path) >= 2:
            paths.append(np.array(path, np.int64) if 2 * sum(dirs) >= len(dirs) else np.array(path[::-1], np.int64))
    return cycles, paths


# ---------------------------------------------------------------------------------------------- checking
def open_edges(meshes, tol: float = 1e-6) -> set[tuple[tuple[int, ...], tuple[int, ...]]]:
    """Edges used by one triangle only, over several meshes taken as one surface: vertices closer than
    ``tol`` are one point (a seam between two meshes, or between two UV islands, is not open). Each edge
    is a pair of end points rounded to ``tol``, so the sets of two meshes can be compared."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    meshes = [m for m in meshes if len(m.faces)]
    if not meshes:
        return set()
    v = np.concatenate([np.asarray(m.vertices, np.float64) for m in meshes])
    off = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    f = np.concatenate([np.asarray(m.faces, np.int64) + o for m, o in zip(meshes, off)])
    pairs = cKDTree(v).query_pairs(tol, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(v), len(v)))
    _, label = connected_components(graph, directed=False)
    first = np.zeros(label.max() + 1, np.int64)
    first[label[::-1]] = np.arange(len(v))[::-1]  # each cluster's lowest vertex stands for it
    uniq = np.round(v[first] / tol).astype(np.int64)
    f = label[f]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    e, count = np.unique(e, axis=0, return_counts=True)
    return {(tuple(uniq[a]), tuple(uniq[b])) for a, b in e[count == 1]}


def added_open_edges(before, after, tol: float = 1e-6) -> int:
    """Open edges of ``after`` (meshes) that ``before`` did not have: the cracks an edit opened."""
    return len(open_edges(after, tol) - open_edges(before, tol))
