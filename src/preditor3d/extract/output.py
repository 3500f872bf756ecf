"""The output's assembly: the kept triangles, the cut, the decoded patch (see :mod:`preditor3d.extract`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh
from PIL import Image
from scipy import ndimage
from scipy.spatial import cKDTree

from .._parallel import threads
from ..asset import Asset, Part, vertex_colors_for_gltf
from ..fields import bounding_box
from ..fields.grid import dilate_local, trilinear
from ..types import Field, Mask3D, PatchedField
from .config import ExtractConfig
from .cut import Cut, chains, cut_function, cut_mesh, zip_lines, zip_plan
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
        # Colour changes count on the band only: compare colours there, not over the whole box.
        local = np.flatnonzero(band)
        flat = np.ravel_multi_index(tuple(i + sl.start for i, sl in zip(np.unravel_index(local, band.shape), box)),
                                    spec.shape)
        sub.ravel()[local[np.abs(merged.color_at(flat) - original.color_at(flat)).max(axis=-1) > 1.0 / 255.0]] = True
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


@dataclass(frozen=True)
class PartCut:
    """How the cut changed one input part. ``whole`` (F,) bool: faces kept untouched; ``faces`` (T,3): the
    kept pieces of the faces the cut splits (``face_origin``: the face each piece comes from), indexing
    the part's vertices, then new vertices ``j`` = ``sum_k weights[j,k] * vertex[vids[j,k]]``."""

    part: int
    whole: np.ndarray
    faces: np.ndarray
    face_origin: np.ndarray
    vids: np.ndarray
    weights: np.ndarray
    split: int
    dropped: int

    def values(self, per_vertex: np.ndarray) -> np.ndarray:
        """A per-vertex array (positions, UVs, normals, colours…) for the original then the new vertices."""
        v = np.asarray(per_vertex)
        if not len(self.vids):
            return v
        new = np.einsum("nk,nk...->n...", self.weights, v[self.vids].astype(np.float64))
        if np.issubdtype(v.dtype, np.integer):
            new = np.round(new)
        return np.concatenate([v, new.astype(v.dtype)])

    def dominant(self) -> np.ndarray:
        """Each new vertex's heaviest original vertex (for joints and skin weights, which do not blend)."""
        if not len(self.vids):
            return np.zeros(0, np.int64)
        return self.vids[np.arange(len(self.vids)), np.argmax(self.weights, axis=1)]


@dataclass(frozen=True)
class Patch:
    """The decoded surface in the input's frame: ``uv`` + ``texture`` (sRGB uint8) or ``colors`` (sRGB
    float). ``source`` (V,): the input's vertex (index into the asset's concatenated vertices) whose skin a
    vertex takes, the kept vertex itself for the copies along the seam (``seam``); ``material_part``:
    the part whose material the patch's metallic/roughness come from."""

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None
    texture: np.ndarray | None
    colors: np.ndarray | None
    source: np.ndarray
    seam: np.ndarray
    material_part: int
    error_voxels: float
    decoded_faces: int
    simplified_faces: int = 0
    lines: dict = field(default_factory=dict)
    """Cut lines of the kept triangles and of the patch, and how many were zipped together or capped."""
    seam_part: np.ndarray | None = None
    """(V,) for a copy of a kept vertex, the part it belongs to (-1 for the patch's own vertices)."""
    seam_local: np.ndarray | None = None
    """(V,) that kept vertex's index in its part (original vertices, then the cut's new ones)."""


class Assembled(dict):
    """The output meshes (name → mesh in the input's frame), and how they were made: the re-decoded
    ``region``, the ``cuts`` of the input parts the edit touched (part index → :class:`PartCut`), the
    ``patch`` and counts in ``stats`` (a plain dict, so every caller of the old mapping still works)."""

    def __init__(self, meshes=(), region: Mask3D | None = None, cuts: dict[int, PartCut] | None = None,
                 patch: Patch | None = None, stats: dict | None = None) -> None:
        super().__init__(meshes)
        self.region = region
        self.cuts = cuts or {}
        self.patch = patch
        self.stats = stats or {}


PATCH_NAME = "edited_region"
#: The cut refines the faces it crosses (kept and decoded alike) to edges of at most this many voxels
#: (one voxel within 3 of the input's own open boundary, where cut lines end): the zip strip takes about
#: one triangle per cut-line edge, so a finer cut line only weighs the patch down.
CUT_EDGE_VOXELS = 2.0


def assemble(asset: Asset, merged: Field, original: Field, keep_original: bool = True, gltf: bool = True,
             where: np.ndarray | None = None, config: ExtractConfig = ExtractConfig()
             ) -> tuple[Assembled, Mask3D]:
    """The output meshes (name → mesh in the input's frame) and the region that was re-decoded.

    With ``keep_original`` the input's own triangles are kept, exactly, outside the changed region; the
    faces the cut crosses are split along it, and the decoded surface fills the region, joined to them
    (``config.seamless``). Otherwise the whole merged field is decoded.
    """
    if not keep_original:
        full = Mask3D(merged.spec, np.ones(merged.spec.shape, dtype=bool))
        return Assembled({"decoded": decode_unit_mesh(marching_cubes(merged), asset, gltf)}, full), full
    region = changed_region(merged, original, where=where)
    if not region.data.any():
        return Assembled({p.name: p.mesh for p in asset.parts}, region, stats=_stats(asset, {}, None)), region
    h = merged.spec.voxel_size
    g = cut_function(region)
    v_counts = np.array([len(p.mesh.vertices) for p in asset.parts])
    f_counts = np.array([len(p.mesh.faces) for p in asset.parts])
    v_off = np.concatenate([[0], np.cumsum(v_counts)])
    f_off = np.concatenate([[0], np.cumsum(f_counts)])
    input_vertices = np.concatenate([np.asarray(p.mesh.vertices, np.float64) for p in asset.parts])
    fine = np.zeros((0, 3))
    if config.seamless:
        fine = _open_boundary_points(asset.vertices, asset.faces, g, h)
        kept = cut_mesh(asset.vertices, asset.faces, g, h, max_edge=CUT_EDGE_VOXELS * h, fine_near=fine)
    else:  # the old cut: faces whose centroid lies in the region go, nothing is split
        whole = ~faces_in(region, face_centroids(asset.vertices, asset.faces))
        kept = Cut(len(asset.vertices), whole, np.zeros((0, 3), np.int64), np.zeros(0, np.int64),
                   np.zeros((0, 3), np.int64), np.zeros((0, 3)), np.zeros((0, 2), np.int64), 0, int((~whole).sum()))
    nv = len(asset.vertices)
    new_part = np.searchsorted(v_off, kept.vids[:, 0], side="right") - 1 if len(kept.vids) else np.zeros(0, int)
    local_new = np.zeros(len(kept.vids), np.int64)  # local index (after the part's own vertices) of each new vertex
    out = Assembled(region=region)
    for k, part in enumerate(asset.parts):
        fs, fe = f_off[k], f_off[k + 1]
        whole_k = kept.whole[fs:fe]
        sel = (kept.face_origin >= fs) & (kept.face_origin < fe)
        if whole_k.all() and not sel.any():
            out[part.name] = part.mesh
            continue
        mine = np.flatnonzero(new_part == k)
        local_new[mine] = v_counts[k] + np.arange(len(mine))
        faces = kept.faces[sel]
        is_new = faces >= nv
        local = np.where(is_new, 0, faces - v_off[k])
        local[is_new] = local_new[faces[is_new] - nv]
        origins = kept.face_origin[sel] - fs
        split = int(len(np.unique(origins)))
        cut = PartCut(k, whole_k, local, origins, kept.vids[mine] - v_off[k], kept.weights[mine], split,
                      int((~whole_k).sum()) - split)
        out.cuts[k] = cut
        mesh = _cut_part_mesh(part, cut)
        if len(mesh.faces):
            out[part.name] = mesh
    gid = np.arange(nv)
    kept_part = np.concatenate([np.searchsorted(v_off, gid, side="right") - 1, new_part]).astype(np.int64)
    kept_local = np.concatenate([gid - v_off[kept_part[:nv]], local_new]).astype(np.int64)
    patch = _patch(asset, merged, region, g, kept, input_vertices, config, kept_part, kept_local, fine)
    if patch is not None and len(patch.faces):
        out.patch = patch
        out[PATCH_NAME] = _patch_mesh(asset, patch, gltf)
    out.stats = _stats(asset, out.cuts, patch)
    return out, region


def _stats(asset: Asset, cuts: dict[int, PartCut], patch: Patch | None) -> dict:
    """Counts for reports: input faces kept bit-identical, split by the cut, dropped; the patch's size."""
    total = len(asset.faces)
    split = sum(c.split for c in cuts.values())
    dropped = sum(c.dropped for c in cuts.values())
    return {"input_faces": total, "kept_identical": total - split - dropped, "split": split, "dropped": dropped,
            "patch_faces": 0 if patch is None else int(len(patch.faces)),
            "decoded_faces": 0 if patch is None else patch.decoded_faces,
            "simplified_faces": 0 if patch is None else patch.simplified_faces,
            "simplification_error_voxels": 0.0 if patch is None else round(patch.error_voxels, 3),
            **({} if patch is None else patch.lines)}


def _patch(asset: Asset, merged: Field, region: Mask3D, g, kept: Cut, input_vertices: np.ndarray,
           config: ExtractConfig, kept_part: np.ndarray, kept_local: np.ndarray, fine: np.ndarray
           ) -> Patch | None:
    """Decode, simplify, clip to the cut, zip to the kept cut line, and colour the patch. With the
    seamless cut and no face count, the patch is simplified last, once zipped (the faces the cut adds
    and the strip coarsen too; the kept side's copies stay as they are). ``fine``: points of the input's
    open boundary, where the patch's cut is refined to a voxel like the kept one."""
    from .bake import bake, uv_atlas
    from .simplify import simplify, surface_density

    spec, h = merged.spec, merged.spec.voxel_size
    mc_region = dilate_local(region.data, 3)
    mc = marching_cubes(merged, mc_region, colors=False)  # coloured below, once the patch is final
    if not len(mc.faces):
        return None
    inside = faces_in(Mask3D(spec, mc_region), face_centroids(mc.vertices, mc.faces))
    used = np.unique(mc.faces[inside])
    v, f = mc.vertices[used], np.searchsorted(used, mc.faces[inside])
    gone = ~kept.whole
    density = surface_density(asset.vertices, asset.faces[gone]) if gone.any() else 0.0
    sdf_box = bounding_box(mc_region, pad=3)
    sdf_origin, sdf_grid = np.array([sl.start for sl in sdf_box]), merged.sdf_in(sdf_box)
    # the artist path decimates once, after the zip (:func:`_simplify_zipped`): the cut line and the
    # strip then coarsen as well, with the kept side's copies fixed as the open border
    after = config.seamless and config.simplify and config.patch_faces is None
    if (config.simplify or config.patch_faces is not None) and not after:
        v, f, err = simplify(v, f, config.patch_faces, config.max_error_voxels * h, density,
                             where=(lambda p: g(p) >= 0.5) if config.seamless else (lambda p: faces_in(region, p)))
    else:
        err = 0.0
    simplified = len(f)
    if config.seamless:
        pc = cut_mesh(v, f, g, h, keep_inside=True, max_edge=CUT_EDGE_VOXELS * h,
                      fine_near=fine)
        pv = pc.positions(v)
        pf = np.concatenate([f[pc.whole], pc.faces])
        segs = pc.segments
    else:
        keep = faces_in(region, face_centroids(v, f))
        pv, pf, segs = v, f[keep], np.zeros((0, 2), np.int64)
    used = np.unique(pf)
    remap = np.full(len(pv), -1, np.int64)
    remap[used] = np.arange(len(used))
    pv, pf, segs = pv[used], remap[pf], remap[segs] if len(segs) else segs
    segs = segs[(segs >= 0).all(axis=1)] if len(segs) else segs
    if not len(pf):
        return None
    # zip the patch's cut line to the kept one: the strip's kept side is made of copies of kept vertices
    kept_unit = kept.positions(asset.vertices)
    kept_input = kept.positions(input_vertices)
    tol = 1e-9
    k_lines = chains(kept.segments, kept_unit, tol)
    p_lines = chains(segs, pv, tol)
    # lines within a voxel and a half, plus half the longest cut-line edge beyond one voxel (the points
    # of one line may fall midway between those of the other)
    plan = zip_plan(k_lines, kept_unit, p_lines, pv, (1.5 + 0.5 * (CUT_EDGE_VOXELS - 1)) * h, cap_size=2 * h)
    strip, copies = [], {}
    for a, q, closed in plan:
        for tri in zip_lines(kept_unit[a], pv[q], closed):
            strip.append([-1 - copies.setdefault(int(a[i]), len(copies)) if side == 0 else int(q[i])
                          for side, i in tri])
    zipped = len(plan)
    # cut loops that nothing decoded meets: inside the edited solid (parts of the input that cross each
    # other, hidden in the union), or tiny (where the cut only grazes a surface, one side of the cut has
    # a speck of a hole the other side lacks): they are capped, with a fan from their centre
    sdf_at = lambda p: trilinear(sdf_grid, spec, p, origin=sdf_origin)  # noqa: E731
    zipped_ids = {id(a) for a, _, _ in plan} | {id(q) for _, q, _ in plan}
    zipped_patch = {int(q[0]) for _, q, _ in plan}
    centres, capped = [], 0
    for a, closed in k_lines:
        if not closed or id(a) in zipped_ids or len(a) < 3:
            continue
        pts = kept_unit[a]
        if np.median(sdf_at(pts)) > -0.2 * h and np.ptp(pts, axis=0).max() > 2 * h:
            continue
        c = len(pv) + len(centres)
        centres.append(pts.mean(axis=0))
        for i in range(len(a)):
            strip.append([c, -1 - copies.setdefault(int(a[(i + 1) % len(a)]), len(copies)),
                          -1 - copies.setdefault(int(a[i]), len(copies))])
        capped += 1
    for q, closed in p_lines:
        if not closed or len(q) < 3 or any(int(x) in zipped_patch for x in q) or np.ptp(pv[q], axis=0).max() > 2 * h:
            continue
        c = len(pv) + len(centres)
        centres.append(pv[q].mean(axis=0))
        strip += [[c, int(q[(i + 1) % len(q)]), int(q[i])] for i in range(len(q))]
        capped += 1
    if centres:
        pv = np.concatenate([pv, np.array(centres)])
    n_own = len(pv)
    copy_ids = np.array(list(copies), dtype=np.int64)
    faces = pf
    if strip:
        s = np.array(strip, dtype=np.int64)
        s = np.where(s < 0, n_own + (-1 - s), s)
        s = s[(s[:, 0] != s[:, 1]) & (s[:, 1] != s[:, 2]) & (s[:, 2] != s[:, 0])]
        faces = np.concatenate([pf, s])
    if after:
        pv, faces, copy_ids, err, decimated = _simplify_zipped(pv, faces, kept_unit, copy_ids,
                                                               config.max_error_voxels * h, density)
        simplified = len(faces)
        n_own = len(pv)
    unit = np.concatenate([pv, kept_unit[copy_ids]]) if len(copy_ids) else pv
    in_frame = np.concatenate([asset.frame.from_unit(pv), kept_input[copy_ids]]) if len(copy_ids) else \
        asset.frame.from_unit(pv)
    dominant = np.concatenate([np.arange(len(asset.vertices)), kept.dominant()])
    source = np.concatenate([cKDTree(asset.vertices).query(pv, workers=threads())[1],
                             dominant[copy_ids]]).astype(np.int64)
    seam = np.concatenate([np.zeros(n_own, bool), np.ones(len(copy_ids), bool)])
    seam_part = np.concatenate([np.full(n_own, -1), kept_part[copy_ids]]) if len(copy_ids) else np.full(n_own, -1)
    seam_local = np.concatenate([np.full(n_own, -1), kept_local[copy_ids]]) if len(copy_ids) else np.full(n_own, -1)
    area = trimesh.triangles.area(asset.vertices[asset.faces[gone]]) if gone.any() else np.ones(1)
    material_part = int(np.bincount(asset.face_part[gone], weights=area).argmax()) if gone.any() else \
        int(asset.face_part[np.flatnonzero(asset.faces.ravel() == source[0])[0] // 3])
    box = bounding_box(mc_region, pad=3)
    origin = np.array([sl.start for sl in box])
    colour_grid = merged.color_in(box)

    def color_at(points: np.ndarray) -> np.ndarray:
        return np.clip(trilinear(colour_grid, spec, points, origin=origin), 0, 1).astype(np.float32)

    uv = texture = colors = None
    if config.patch_colors == "texture":
        vmap, faces, uv, size = uv_atlas(unit, faces, config.texels_per_voxel / h)
        texture = bake(unit[vmap], faces, uv, size, color_at)
        unit, in_frame, source, seam = unit[vmap], in_frame[vmap], source[vmap], seam[vmap]
        seam_part, seam_local = seam_part[vmap], seam_local[vmap]
    else:
        colors = color_at(unit)
    lines = {"cut_lines": len(k_lines), "cut_loops": sum(c for _, c in k_lines), "patch_lines": len(p_lines),
             "stretches_zipped": zipped,
             "cut_loops_zipped": sum(1 for a, c in k_lines if c and id(a) in zipped_ids), "hidden_loops_capped": capped,
             **({"decimated_after_zip": decimated} if after else {})}
    return Patch(in_frame, faces, uv, texture, colors, source, seam, material_part, err / h, int(inside.sum()),
                 simplified, lines, seam_part.astype(np.int64), seam_local.astype(np.int64))


def _open_boundary_points(vertices: np.ndarray, faces: np.ndarray, g, h: float, weld: float = 1e-9
                          ) -> np.ndarray:
    """Points every ≤ h/2 along the input's own open boundary edges near the cut (unit frame; vertices
    within ``weld`` are one, so UV seams are not boundary): there the cut is refined to a voxel."""
    lo, hi = g.bounds
    near = np.all((vertices[faces].max(axis=1) > lo - 4 * h) & (vertices[faces].min(axis=1) < hi + 4 * h), axis=1)
    f = faces[near]
    if not len(f):
        return np.zeros((0, 3))
    ids, local = np.unique(f, return_inverse=True)
    _, pid = np.unique(np.round(vertices[ids] / weld).astype(np.int64), axis=0, return_inverse=True)
    pid = pid.ravel()[local.reshape(f.shape)]
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    key = np.sort(np.concatenate([pid[:, [0, 1]], pid[:, [1, 2]], pid[:, [2, 0]]]), axis=1)
    _, first, count = np.unique(key, axis=0, return_index=True, return_counts=True)
    e = e[first[count == 1]]
    if not len(e):
        return np.zeros((0, 3))
    a, b = vertices[e[:, 0]], vertices[e[:, 1]]
    n = np.ceil(np.linalg.norm(b - a, axis=1) / (0.5 * h)).astype(np.int64) + 1
    row = np.repeat(np.arange(len(e)), n)
    t = (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)) / np.repeat(np.maximum(n - 1, 1), n)
    return a[row] + t[:, None] * (b[row] - a[row])


def _simplify_zipped(own: np.ndarray, faces: np.ndarray, kept_unit: np.ndarray, copy_ids: np.ndarray,
                     max_error: float, density: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, bool]:
    """The zipped patch (``own`` vertices, then copies of the kept vertices ``copy_ids``) decimated within
    ``max_error`` of itself as zipped (the decoded surface clipped to the cut, the strip and the caps;
    :func:`~.simplify.simplify`, thin parts looked for among the decoded faces only). The copies lie on
    its open border, which the decimation keeps bit-exact, so they are found again by their exact
    positions: the seam stays the kept cut line. Returns own vertices, faces (own, then copies), the
    copies' kept indices, the measured error and whether it was decimated.

    Where a copy did not come back bit-exact (a kept vertex that the fill left inside the patch), the
    faces round it are set aside, the rest decimated again (their ring now open border, kept bit-exact)
    and the faces put back (:func:`_put_back`); where even that fails, the zipped patch is returned as
    it is (error 0): a heavier patch rather than a crack."""
    from .simplify import exact_keys
    from .simplify import simplify

    copies = kept_unit[copy_ids]
    every = np.concatenate([own, copies])
    thin = (faces < len(own)).all(axis=1)
    v, f, err = simplify(every, faces, None, max_error, density, thin_faces=thin)
    ck, vk = exact_keys(copies), exact_keys(v)
    lost = ~np.isin(ck, vk)
    if lost.any():  # again with the faces round those copies set aside (their ring becomes open border)
        ring = np.isin(faces, len(own) + np.flatnonzero(lost)).any(axis=1)
        v, f, err = simplify(every, faces[~ring], None, max_error, density, thin_faces=thin[~ring])
        v, f = _put_back(v, f, every, faces[ring])
        if v is None:
            return own, faces, copy_ids, 0.0, False
        vk = exact_keys(v)
    if len(f) >= len(faces) or not np.isin(ck, vk).all():
        return own, faces, copy_ids, 0.0, False
    order = np.argsort(ck, kind="stable")
    pos = np.clip(np.searchsorted(ck[order], vk), 0, max(len(ck) - 1, 0))  # leftmost copy with that key
    is_copy = (ck[order][pos] == vk) if len(ck) else np.zeros(len(v), bool)
    # copies at one position (the two sides of a UV seam of the kept mesh, or two parts meeting): the
    # decimation keeps the order of the vertices it keeps (within a level), so the k-th output vertex there
    # stands for the k-th copy (where it merged them, the last ones for the last copy)
    start = pos[is_copy]
    size = np.searchsorted(ck[order], ck[order], side="right") - np.arange(len(ck))
    by = np.argsort(start, kind="stable")
    first = np.searchsorted(start[by], start[by])
    rank = np.empty(len(start), np.int64)
    rank[by] = np.arange(len(start)) - first
    kept_of = order[start + np.minimum(rank, size[start] - 1)]
    n_own = int((~is_copy).sum())
    index = np.empty(len(v), np.int64)
    index[~is_copy] = np.arange(n_own)
    index[is_copy] = n_own + np.arange(len(start))
    return v[~is_copy], index[f], copy_ids[kept_of], float(err), True


def _put_back(v: np.ndarray, f: np.ndarray, every: np.ndarray, faces: np.ndarray
              ) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Faces (indexing ``every``) added back to a decimated mesh ``v``, ``f``: their corners found in ``v``
    by exact position (the decimation kept them, on its open border), those it dropped appended. (None,
    None) where a corner is not found once and only once."""
    from .simplify import exact_keys

    ids = np.unique(faces)
    vk, want = exact_keys(v), exact_keys(every[ids])
    order = np.argsort(vk, kind="stable")
    lo = np.searchsorted(vk[order], want, side="left")
    hi = np.searchsorted(vk[order], want, side="right")
    if (hi - lo > 1).any() or len(np.unique(want)) < len(want):
        return None, None
    found = hi > lo
    where = np.empty(len(ids), np.int64)
    where[found] = order[lo[found]]
    where[~found] = len(v) + np.arange(int((~found).sum()))
    return np.concatenate([v, every[ids[~found]]]), np.concatenate([f, where[np.searchsorted(ids, faces)]])


def _patch_mesh(asset: Asset, patch: Patch, gltf: bool) -> trimesh.Trimesh:
    """The patch as a trimesh mesh: textured (PBR, metallic/roughness of the nearest input material) or
    vertex-coloured (linear COLOR_0 for glTF, sRGB otherwise)."""
    mesh = trimesh.Trimesh(patch.vertices, patch.faces, process=False)
    if patch.texture is not None:
        metallic, roughness = 0.0, 1.0
        mat = getattr(asset.parts[patch.material_part].mesh.visual, "material", None)
        if isinstance(mat, trimesh.visual.material.PBRMaterial):
            metallic = 1.0 if mat.metallicFactor is None else float(mat.metallicFactor)
            roughness = 1.0 if mat.roughnessFactor is None else float(mat.roughnessFactor)
        material = trimesh.visual.material.PBRMaterial(
            name="edited_region", baseColorTexture=Image.fromarray(patch.texture, "RGB"),
            baseColorFactor=[255, 255, 255, 255], metallicFactor=metallic, roughnessFactor=roughness)
        mesh.visual = trimesh.visual.TextureVisuals(uv=patch.uv, material=material)
    else:
        srgb = patch.colors
        cols = vertex_colors_for_gltf(srgb) if gltf else np.concatenate(
            [np.round(srgb * 255), np.full((len(srgb), 1), 255)], axis=1).astype(np.uint8)
        mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=cols)
    return mesh


def _cut_part_mesh(part: Part, cut: PartCut) -> trimesh.Trimesh:
    """The part with its untouched faces and the kept pieces of the split ones; visuals (UVs, colours)
    carried to the new vertices, the original vertices' values as they were."""
    src = part.mesh
    vertices = cut.values(np.asarray(src.vertices, np.float64))
    faces = np.concatenate([np.asarray(src.faces)[cut.whole], cut.faces])
    visual = src.visual
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    if isinstance(visual, trimesh.visual.TextureVisuals):
        uv = visual.uv
        mesh.visual = trimesh.visual.TextureVisuals(
            uv=None if uv is None or len(uv) != len(src.vertices) else cut.values(np.asarray(uv, np.float64)),
            material=visual.material)
    elif isinstance(visual, trimesh.visual.ColorVisuals) and visual.kind == "vertex":
        mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=cut.values(np.asarray(visual.vertex_colors)))
    elif isinstance(visual, trimesh.visual.ColorVisuals) and visual.kind == "face":
        fc = np.asarray(visual.face_colors)
        mesh.visual = trimesh.visual.ColorVisuals(mesh, face_colors=np.concatenate([fc[cut.whole], fc[cut.face_origin]]))
    mesh.remove_unreferenced_vertices()
    return mesh
