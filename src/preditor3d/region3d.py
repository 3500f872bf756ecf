"""Say where in 3D: a region mesh or a face selection → the voxels an edit may change, and the 4 views' masks.

A 3D region comes as

* a **region mesh** (``--region-mesh``): a closed mesh in the input's own frame (Edit3D-Bench's
  ``3d_edit_region.glb``, VoxHammer's ``mask.glb``); its inside is the region;
* a **face selection** (``--faces``): indices of the input's faces (the asset's concatenated faces, parts in
  file order), one per line or JSON (a list, or ``{"faces": [...]}``), or ``{"points": [[x, y, z], ...]}``:
  face centroids in the input's own frame, for editors whose export reorders faces (the Blender add-on).
  Its region is the part of space nearer to a selected face than to any other face, within ``reach``.

:class:`Region3D` holds the region on the field's grid and its **core**: the region's voxels far enough
from its boundary (or from every unselected face) that the extract stage's margins (the changed region
is grown by 2 voxels, then cut on a smoothed indicator) stay inside the region. The pipeline clips
M_i and M_e to the core (:meth:`Region3D.clip_masks`) and the merged field to the original outside it
(:meth:`Region3D.clip_merged`), so the assembled output keeps the input's own triangles, bit for bit,
everywhere outside the region. :func:`project_region` gives the user masks of the views: the region's
silhouette per view, grown by ``dilation`` pixels.
"""

from __future__ import annotations

import inspect
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy import ndimage
from scipy.spatial import cKDTree

from .asset import Asset, flatten_parts
from .cameras import Rig
from .fields import bounding_box, lattice_samples
from .types import Field, GridSpec, Mask3D, PatchedField

#: Voxels between the core and the region's boundary: the extract stage grows the changed region by 2
#: voxels and cuts at g = 1/2 of its Gaussian-smoothed (σ = 1 voxel) indicator, about one voxel further.
CORE_MARGIN_VOXELS = 4
#: Default reach of a face selection's region away from the selected faces, in unit-frame units.
DEFAULT_REACH = 0.05
#: Relative tolerance (of the region's extent) for welding a region mesh's vertices before the closed check.
WELD_TOL = 1e-6


class RegionError(ValueError):
    """A region mesh or face selection that cannot be used (one line: what is wrong and what to do)."""


@dataclass(frozen=True)
class Region3D:
    """A 3D edit region on a grid. ``mask``: voxels of the region; ``core``: the voxels an edit may write
    (``mask`` less its margin); ``mesh``: the region's surface in the unit frame (for projection);
    ``faces``: the selected face indices (a face selection) or None (a region mesh)."""

    mask: Mask3D
    core: Mask3D
    mesh: trimesh.Trimesh
    faces: np.ndarray | None = None

    @property
    def spec(self) -> GridSpec:
        return self.mask.spec

    def _check(self, spec: GridSpec) -> None:
        if spec != self.spec:
            raise ValueError(f"the region is on {self.spec} but the field is on {spec}; build it on the edit's grid")

    def check_run(self, config) -> None:
        """Refuse an :class:`~preditor3d.config.EditConfig` under which the region cannot hold: the merge
        must keep the original outside it (no ``--merge none``, ``--keep-original``), on decoded fields,
        on this region's grid."""
        check_config(config.keep_original, config.merge.mode)
        if config.merge_space != "fields":
            raise RegionError("a 3D region needs --merge-space fields (the merged field is clipped to it)")
        if config.resolution != self.spec.resolution:
            raise RegionError(f"the region was built on a {self.spec.resolution}³ grid but the edit runs at "
                              f"--resolution {config.resolution}")

    def clip_masks(self, m_i: Mask3D, m_e: Mask3D) -> tuple[Mask3D, Mask3D]:
        """M_i and M_e restricted to the core."""
        self._check(m_i.spec)
        return Mask3D(m_i.spec, m_i.data & self.core.data), Mask3D(m_e.spec, m_e.data & self.core.data)

    def clip_merged(self, merged: Field, written: Mask3D, original: Field) -> tuple[Field, Mask3D]:
        """The merged field with the original's values outside the core (bit for bit) and the voxels
        written there; a merged field that already is the original is returned as it is."""
        self._check(merged.spec)
        keep = written.data & self.core.data
        box = bounding_box(keep)
        if box is None or merged is original:
            return original, Mask3D(written.spec, keep)
        inside = self.core.data[box]
        sdf = np.where(inside, merged.sdf_in(box), original.sdf_in(box)).astype(np.float32)
        color = np.where(inside[..., None], merged.color_in(box), original.color_in(box)).astype(np.float32)
        return PatchedField(original, box, sdf, color), Mask3D(written.spec, keep)

    def contains(self, points_unit: np.ndarray) -> np.ndarray:
        """(N,) bool: unit-frame points in a voxel of the region."""
        idx = self.spec.to_index(points_unit)
        ok = np.all((idx >= 0) & (idx < self.spec.resolution), axis=1)
        out = np.zeros(len(idx), dtype=bool)
        out[ok] = self.mask.data[tuple(idx[ok].T)]
        return out


# ------------------------------------------------------------------------------------------ region mesh
def read_region_mesh(path: str | Path) -> trimesh.Trimesh:
    """All triangles of a region mesh file (node transforms applied), in its own frame, welded by position.
    Raises :class:`RegionError` for a missing, unreadable, empty or open mesh."""
    p = Path(path)
    if not p.is_file():
        raise RegionError(f"region mesh not found: {p}")
    try:
        scene = trimesh.load(str(p), force="scene", process=False)
    except Exception as exc:  # noqa: BLE001 - any loader failure is one line
        raise RegionError(f"region mesh {p.name} cannot be read: {exc}") from None
    parts = flatten_parts(scene)
    if not parts or sum(len(q.mesh.faces) for q in parts) == 0:
        raise RegionError(f"region mesh {p.name} is empty: it holds no triangles")
    v = np.concatenate([np.asarray(q.mesh.vertices, np.float64) for q in parts])
    offs = np.cumsum([0] + [len(q.mesh.vertices) for q in parts[:-1]])
    f = np.concatenate([np.asarray(q.mesh.faces, np.int64) + o for q, o in zip(parts, offs)])
    return weld_closed(v, f, f"region mesh {p.name}")


def weld_closed(vertices: np.ndarray, faces: np.ndarray, name: str = "region mesh") -> trimesh.Trimesh:
    """The mesh with vertices welded by position; raises :class:`RegionError` unless it is closed
    (every edge shared by exactly two triangles) and encloses a volume."""
    v = np.asarray(vertices, np.float64)
    if not np.isfinite(v).all():
        raise RegionError(f"{name} has NaN or infinite vertex coordinates")
    extent = float(np.ptp(v, axis=0).max()) if len(v) else 0.0
    if not extent > 0:
        raise RegionError(f"{name} is empty: its vertices all coincide")
    key = np.round(v / (extent * WELD_TOL)).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    f = inverse.reshape(-1)[np.asarray(faces, np.int64)]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
    if len(f) == 0:
        raise RegionError(f"{name} is empty: all its triangles are degenerate")
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    if (counts != 2).any():
        raise RegionError(f"{name} is not closed: {int((counts == 1).sum())} edges bound a hole and "
                          f"{int((counts > 2).sum())} are shared by more than two triangles; give a closed "
                          "(watertight) mesh whose inside is the region")
    mesh = trimesh.Trimesh(v[first], f, process=False, validate=False)
    if not abs(mesh.volume) > 0:
        raise RegionError(f"{name} encloses no volume")
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def region_from_mesh(asset: Asset, region_mesh: trimesh.Trimesh, spec: GridSpec, name: str = "region mesh",
                     margin_voxels: int = CORE_MARGIN_VOXELS) -> Region3D:
    """The region inside ``region_mesh`` (closed, in the input's own frame) on ``spec`` (the asset's unit
    frame). Raises :class:`RegionError` if no part of the object's surface lies inside it."""
    unit = trimesh.Trimesh(asset.frame.to_unit(region_mesh.vertices), region_mesh.faces, process=False,
                           validate=False)
    h = spec.voxel_size
    lo_i = np.clip(spec.to_index(unit.vertices.min(0)) - 1, 0, spec.resolution)
    hi_i = np.clip(spec.to_index(unit.vertices.max(0)) + 2, 0, spec.resolution)
    data = np.zeros(spec.shape, bool)
    core = np.zeros(spec.shape, bool)
    if np.all(hi_i > lo_i):
        box = tuple(slice(int(a), int(b)) for a, b in zip(lo_i, hi_i))
        ii, jj, kk = np.meshgrid(*[np.arange(s.start, s.stop) for s in box], indexing="ij")
        centres = spec.centers(np.stack([ii.ravel(), jj.ravel(), kk.ravel()], 1))
        inside = _contains(unit, centres)
        samples = lattice_samples(unit.vertices, unit.faces, 0.5 * h)[0]
        reach = (margin_voxels + 0.5) * h  # samples are within h/2 of every surface point
        dist, _ = cKDTree(samples).query(centres[inside], k=1, distance_upper_bound=reach)
        data[box] = inside.reshape(ii.shape)
        deep = np.zeros(len(centres), bool)
        deep[np.flatnonzero(inside)] = ~np.isfinite(dist)
        core[box] = deep.reshape(ii.shape)
    surface = lattice_samples(asset.vertices, asset.faces, 0.5 * h)[0]
    idx = spec.to_index(surface)
    ok = np.all((idx >= 0) & (idx < spec.resolution), axis=1)
    if not data[tuple(idx[ok].T)].any():
        raise RegionError(f"{name} lies outside the object: no part of the object's surface is inside it "
                          "(is it in the input's own frame?)")
    if not core.any():
        raise RegionError(f"{name} is too thin for the grid: no voxel lies {margin_voxels} voxels inside it; "
                          "use a larger region or a finer --resolution")
    return Region3D(Mask3D(spec, data), Mask3D(spec, core), unit)


def _contains(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Inside a closed mesh by ray parity along +x and +y (a point counts when both rays agree it is
    inside, so a ray grazing an edge cannot add a stray voxel)."""
    from .render import intersector

    engine = intersector(mesh)
    votes = []
    for d in (np.array([1.0, 1e-7, 2e-7]), np.array([3e-7, 1.0, 1e-7])):
        d = d / np.linalg.norm(d)
        votes.append(_crossings(mesh, engine, points, d) % 2 == 1)
    return votes[0] & votes[1]


def _crossings(mesh: trimesh.Trimesh, engine, points: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """How many times the ray from each point along ``direction`` crosses the mesh (repeated first hits)."""
    from .render import cast

    count = np.zeros(len(points), np.int64)
    origin = np.array(points, dtype=np.float64)
    alive = np.arange(len(points))
    step = 1e-7 * max(float(np.ptp(mesh.vertices, axis=0).max()), 1e-12)
    for _ in range(64):
        if not len(alive):
            break
        face, hit = cast(mesh, origin[alive], np.broadcast_to(direction, (len(alive), 3)), engine)
        ok = face >= 0
        count[alive[ok]] += 1
        origin[alive[ok]] = hit[ok] + step * direction
        alive = alive[ok]
    return count


# ------------------------------------------------------------------------------------------ faces
def read_faces(path: str | Path, asset: Asset) -> np.ndarray:
    """Face indices from a file: one integer per line, a JSON list, ``{"faces": [...]}``, or
    ``{"points": [[x, y, z], ...]}`` (face centroids in the input's own frame). Raises
    :class:`RegionError` for an empty selection, non-integers, or indices out of range."""
    p = Path(path)
    if not p.is_file():
        raise RegionError(f"--faces file not found: {p}")
    text = p.read_text(encoding="utf-8", errors="replace").strip()
    values: object
    if text[:1] in "[{":
        try:
            values = json.loads(text)
        except json.JSONDecodeError as exc:
            raise RegionError(f"--faces file {p.name} is not valid JSON: {exc.msg} (line {exc.lineno})") from None
        if isinstance(values, dict) and "points" in values:
            return faces_at_points(asset, values["points"], p.name)
        if isinstance(values, dict):
            values = values.get("faces")
    else:
        values = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    return check_faces(values, len(asset.faces), p.name)


def check_faces(values: object, n_faces: int, name: str = "face selection") -> np.ndarray:
    """Sorted unique face indices (int64) from ``values``; one-line :class:`RegionError` when unusable."""
    if not isinstance(values, (list, tuple, np.ndarray)):
        raise RegionError(f"{name}: expected face indices (one per line, a JSON list or {{\"faces\": [...]}})")
    out = []
    for v in values:
        try:
            if isinstance(v, bool) or (isinstance(v, float) and not float(v).is_integer()):
                raise ValueError
            out.append(int(v))
        except (TypeError, ValueError):
            raise RegionError(f"{name}: {v!r} is not a face index (a whole number)") from None
    if not out:
        raise RegionError(f"{name} selects no faces")
    idx = np.unique(np.asarray(out, dtype=np.int64))
    bad = idx[(idx < 0) | (idx >= n_faces)]
    if len(bad):
        raise RegionError(f"{name}: face index {int(bad[0])} is out of range: the mesh has {n_faces} faces "
                          f"(indices 0 to {n_faces - 1})")
    return idx


def faces_at_points(asset: Asset, points: object, name: str = "face selection") -> np.ndarray:
    """Indices of the faces whose centroids are ``points`` (input frame), matched within 1e-5 of the
    object's size; raises :class:`RegionError` for a point that is no face's centroid."""
    try:
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    except (TypeError, ValueError):
        raise RegionError(f"{name}: \"points\" must be a list of [x, y, z] face centroids") from None
    if not len(pts) or not np.isfinite(pts).all():
        raise RegionError(f"{name} selects no faces (no finite points)")
    centroids = asset.vertices[asset.faces].mean(axis=1)
    d, idx = cKDTree(centroids).query(asset.frame.to_unit(pts), k=1)
    far = np.flatnonzero(d > 1e-5)
    if len(far):
        raise RegionError(f"{name}: point {pts[far[0]].tolist()} is not the centroid of any face of the mesh")
    return np.unique(idx.astype(np.int64))


def region_from_faces(asset: Asset, faces: np.ndarray, spec: GridSpec, reach: float = DEFAULT_REACH,
                      margin_voxels: int = CORE_MARGIN_VOXELS) -> Region3D:
    """The region of a face selection: voxel centres nearer to a selected face than to any other and
    within ``max(reach, half the selection's diagonal)`` of it. Its core also keeps ``margin_voxels`` from
    every unselected face, so the cut never reaches one."""
    faces = check_faces(faces, len(asset.faces))
    h = spec.voxel_size
    sel = np.zeros(len(asset.faces), bool)
    sel[faces] = True
    s_pts = lattice_samples(asset.vertices, asset.faces[sel], 0.5 * h)[0]
    u_pts = lattice_samples(asset.vertices, asset.faces[~sel], 0.5 * h)[0] if (~sel).any() else np.zeros((0, 3))
    lo, hi = s_pts.min(0), s_pts.max(0)
    limit = max(float(reach), 0.5 * float(np.linalg.norm(hi - lo)))
    pad = int(np.ceil(limit / h)) + 3  # faces outside the box are farther than the core's margin + slack
    lo_i = np.clip(spec.to_index(lo) - pad, 0, spec.resolution)
    hi_i = np.clip(spec.to_index(hi) + pad + 1, 0, spec.resolution)
    box = tuple(slice(int(a), int(b)) for a, b in zip(lo_i, hi_i))
    # Distances on the voxel grid (exact Euclidean distance transforms to the voxels holding samples):
    # each is within √3/2·h (sample to its voxel centre) + h/2 (surface to its sample) of the truth.
    d_s = _distance_to(s_pts, box, spec)
    d_u = _distance_to(u_pts, box, spec)
    slack = (np.sqrt(3) / 2 + 0.5) * h
    member = (d_s <= limit) & (d_s < d_u)
    deep = member & (d_u > margin_voxels * h + slack) & (d_s <= limit - margin_voxels * h)
    data = np.zeros(spec.shape, bool)
    core = np.zeros(spec.shape, bool)
    data[box] = member
    core[box] = deep
    if not core.any():
        raise RegionError(f"the {len(faces)} selected faces are too few for the grid: no voxel lies "
                          f"{margin_voxels} voxels from every other face; select more faces or use a finer "
                          "--resolution")
    return Region3D(Mask3D(spec, data), Mask3D(spec, core), _voxel_surface(Mask3D(spec, data)), faces)


def _distance_to(points: np.ndarray, box: tuple[slice, slice, slice], spec: GridSpec) -> np.ndarray:
    """Distance (unit frame) from each voxel centre of ``box`` to the nearest centre of a voxel of ``box``
    holding one of ``points`` (+inf everywhere when none does)."""
    shape = tuple(sl.stop - sl.start for sl in box)
    idx = spec.to_index(points) - np.array([sl.start for sl in box])
    ok = np.all((idx >= 0) & (idx < np.array(shape)), axis=1)
    if not ok.any():
        return np.full(shape, np.inf)
    free = np.ones(shape, bool)
    free[tuple(idx[ok].T)] = False
    return ndimage.distance_transform_edt(free) * spec.voxel_size


def _voxel_surface(mask: Mask3D) -> trimesh.Trimesh:
    """The boundary of a voxel region as a closed unit-frame mesh (marching cubes on its indicator)."""
    from skimage.measure import marching_cubes

    box = bounding_box(mask.data, pad=1)
    sub = np.pad(mask.data[box].astype(np.float32), 1)
    v, f, _, _ = marching_cubes(sub, level=0.5)
    origin = np.array([s.start - 1 for s in box], dtype=np.float64)
    return trimesh.Trimesh(mask.spec.centers(v + origin), f[:, ::-1], process=False, validate=False)


# ------------------------------------------------------------------------------------------ projection
def project_region(region: Region3D | trimesh.Trimesh, rig: Rig, dilation: int = 0,
                   faces_px: np.ndarray | None = None) -> np.ndarray:
    """(N,H,W) bool: the region's silhouette in each view of ``rig`` (its unit-frame surface ray-cast),
    grown by ``dilation`` pixels (8-neighbourhood; negative shrinks). ``faces_px`` (N,H,W), e.g. the
    pixels showing selected faces, is added before growing."""
    from .render import cast, intersector

    mesh = region.mesh if isinstance(region, Region3D) else region
    h, w = rig.size
    rays = [cam.rays() for cam in rig]
    face, _ = cast(mesh, np.concatenate([o for o, _ in rays]), np.concatenate([d for _, d in rays]),
                   intersector(mesh))
    out = (face >= 0).reshape(len(rig), h, w)
    if faces_px is not None:
        out |= np.asarray(faces_px, bool)
    if dilation > 0:
        out = ndimage.binary_dilation(out, np.ones((1, 3, 3), bool), iterations=int(dilation))
    elif dilation < 0:
        out = ndimage.binary_erosion(out, np.ones((1, 3, 3), bool), iterations=int(-dilation))
    return out


def user_masks(region: Region3D, views, dilation: int = 0) -> np.ndarray:
    """The user masks of ``views`` from a region: its silhouette (plus, for a face selection, the pixels
    showing a selected face), grown by ``dilation`` pixels. Raises :class:`RegionError` if the region is
    seen in no view."""
    px = None
    if region.faces is not None and views.face_id is not None:
        px = np.isin(views.face_id, region.faces)
    out = project_region(region, views.rig, dilation, px)
    if not out.any():
        raise RegionError("the region is not seen in any of the 4 views")
    return out


def load_region(asset: Asset, spec: GridSpec, region_mesh: str | Path | None = None,
                faces: str | Path | None = None, reach: float = DEFAULT_REACH) -> Region3D:
    """The region from a ``--region-mesh`` file or a ``--faces`` file (exactly one of them)."""
    if (region_mesh is None) == (faces is None):
        raise RegionError("give exactly one 3D region: --region-mesh FILE or --faces FILE")
    if region_mesh is not None:
        return region_from_mesh(asset, read_region_mesh(region_mesh), spec, f"region mesh {Path(region_mesh).name}")
    return region_from_faces(asset, read_faces(faces, asset), spec, reach)


def check_config(keep_original: bool, merge_mode: str) -> None:
    """A region only holds with the original's triangles kept and a merge (not ``--merge none``)."""
    if not keep_original or merge_mode == "none":
        raise RegionError("a 3D region keeps everything outside it as it was: it needs --keep-original and a "
                          "merge (not --merge none)")


# ------------------------------------------------------------------------------------------ running an edit
def apply_region(result, asset: Asset, region: Region3D, merge_config=None, keep_original: bool = True):
    """Re-run merge and extract of a finished :class:`~preditor3d.pipeline.EditResult` with the region's
    clips (for a pipeline without the ``region`` argument): returns (meshes, M_i, M_e, decoded region)."""
    from .extract import assemble
    from .merge import MergeConfig, merge

    m_i, m_e = region.clip_masks(result.m_i, result.m_e)
    merged, written = merge(result.field_i, result.field_e, m_i, m_e, merge_config or MergeConfig())
    merged, written = region.clip_merged(merged, written, result.field_i)
    meshes, decoded = assemble(asset, merged, result.field_i, keep_original=keep_original, where=written.data)
    return meshes, m_i, m_e, decoded


def edit_in_region(asset: Asset, region: Region3D, editor, config, views=None, dilation: int = 2,
                   source: str = "", target: str = ""):
    """:func:`~preditor3d.pipeline.run_edit` with the user masks projected from ``region`` and the result
    clipped to it (through ``run_edit``'s ``region`` argument where the pipeline has it, else by
    :func:`apply_region`). Returns (meshes, EditResult)."""
    from .pipeline import render_views, run_edit

    region.check_run(config)
    views = views or render_views(asset, config.size)
    masks = user_masks(region, views, dilation)
    if "region" in inspect.signature(run_edit).parameters:
        result = run_edit(asset, masks, editor, config=config, source=source, target=target,
                          original_views=views, region=region)
        return result.meshes, result
    result = run_edit(asset, masks, editor, config=config, source=source, target=target, original_views=views)
    meshes, *_ = apply_region(result, asset, region, config.merge, config.keep_original)
    return meshes, result


__all__ = [
    "CORE_MARGIN_VOXELS",
    "Region3D",
    "RegionError",
    "apply_region",
    "check_config",
    "check_faces",
    "edit_in_region",
    "faces_at_points",
    "load_region",
    "project_region",
    "read_faces",
    "read_region_mesh",
    "region_from_faces",
    "region_from_mesh",
    "user_masks",
    "weld_closed",
]
