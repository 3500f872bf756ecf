"""Ground-truth *add* edits of curved shapes — sphere, upright cylinder, cone, flat-lying torus — resting
on top of a mesh: the cases where a visual hull is furthest from the truth (four near-horizontal views
make a sphere's hull a rounded box and a cylinder's a square prism; a torus's hole is seen only at a
slant).

These are extra cases beside the standard set (:func:`.cases.make_cases` is unchanged):
:func:`make_shape_cases` writes ``<mesh>-add-<shape>`` folders with the layout of every case.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from ..asset import Asset, Part
from .edits import (
    ADD_BOX_MARGIN,
    ADD_FIT,
    ADD_MIN_SIZE,
    ADD_SIZE,
    Edit,
    _add_candidates,
    _unique,
    flat_mesh,
    pick_colour,
    stored_colour,
)
from .region import lattice_samples

#: The curved shapes, each with its (x, y, z) extent relative to its size.
CURVED: dict[str, tuple[float, float, float]] = {
    "sphere": (1.0, 1.0, 1.0),
    "cylinder": (0.7, 1.0, 0.7),
    "cone": (0.8, 1.0, 0.8),
    "torus": (1.0, 0.3, 1.0),
}
#: Shape cases are seeded apart from the standard set's (seed + 100·m + i there).
SHAPE_SEED = 5000


def curved_mesh(shape: str) -> trimesh.Trimesh:
    """A closed ``shape`` filling the cube [-0.5, 0.5]³ (axis along +Y; a torus lies in the XZ plane)."""
    if shape == "sphere":
        m = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    elif shape == "cylinder":
        m = trimesh.creation.cylinder(radius=0.5, height=1.0, sections=64)
        m.vertices = m.vertices[:, [0, 2, 1]] * [1, 1, -1]  # (x, y, z) → (x, z, −y): a rotation, z axis → y
    elif shape == "cone":
        m = trimesh.creation.cone(radius=0.5, height=1.0, sections=64)
        m.vertices = m.vertices[:, [0, 2, 1]] * [1, 1, -1]
    elif shape == "torus":
        m = trimesh.creation.torus(major_radius=0.35, minor_radius=0.15, major_sections=64, minor_sections=24)
        m.vertices = m.vertices[:, [0, 2, 1]] * [1, 1, -1]
    else:
        raise ValueError(f"shape must be one of {', '.join(CURVED)}, got {shape!r}")
    v = np.asarray(m.vertices, dtype=np.float64)
    lo, hi = v.min(0), v.max(0)
    return trimesh.Trimesh((v - (lo + hi) / 2) / (hi - lo), m.faces, process=False, validate=False)


def add_shape(asset: Asset, shape: str, rng: np.random.Generator, views_rgb: np.ndarray,
              silhouette: np.ndarray) -> Edit:
    """Rest ``shape`` (flat colour, 15–30 % of the object's extent) on the highest place of the mesh's top
    where it fits inside the rig's framing sphere and the unit cube and stays clear of the mesh except at
    the contact."""
    if shape not in CURVED:
        raise ValueError(f"shape must be one of {', '.join(CURVED)}, got {shape!r}")
    cname, rgb, gap = pick_colour(views_rgb[silhouette], rng)
    mesh = asset.unit_mesh()
    base = curved_mesh(shape)
    rel = np.asarray(CURVED[shape])
    pts = np.concatenate([p for w, p, _ in _add_candidates(asset) if w == "top"])
    spacing = 0.005
    tree = cKDTree(lattice_samples(mesh.vertices, mesh.faces, spacing))
    fit = ADD_FIT * asset.radius
    size0 = float(rng.uniform(*ADD_SIZE))
    order = np.argsort(-(pts[:, 1] - 1e-3 * np.linalg.norm(pts[:, [0, 2]], axis=1)))  # highest first
    for size in [size0 * 0.9 ** k for k in range(40) if size0 * 0.9 ** k >= ADD_MIN_SIZE - 1e-9]:
        dims = rel * size
        sink = 0.06 * dims[1]
        centre = pts[order] + np.array([0.0, dims[1] / 2 - sink, 0.0])
        verts = base.vertices[None] * dims + centre[:, None, :]
        ok = (np.linalg.norm(verts, axis=-1).max(1) <= fit) & (np.abs(verts).max((1, 2)) <= 0.5 - ADD_BOX_MARGIN)
        # Clear of the rest: the mesh comes near only the bottom slice of the shape.
        upper = verts[:, base.vertices[:, 1] > -0.5 + 0.25, :]
        for k in np.flatnonzero(ok):
            if tree.query(upper[k])[0].min() + spacing >= 0.1 * dims[1]:
                return _edit(asset, shape, base, dims, centre[k], pts[order][k], cname, rgb, gap)
    raise ValueError(f"found no place on top of {asset.path.name if asset.path else 'the mesh'} for a {shape} of "
                     f"at least {ADD_MIN_SIZE:.0%} of its extent inside the views")


def _edit(asset: Asset, shape: str, base: trimesh.Trimesh, dims: np.ndarray, centre: np.ndarray,
          contact: np.ndarray, cname: str, rgb, gap: float) -> Edit:
    new = flat_mesh(asset.frame.from_unit(base.vertices * dims + centre), base.faces, rgb)
    name = _unique(f"added-{shape}", set(asset.part_names))
    details = dict(shape=shape, where="top", curved=True, colour=cname, rgb=stored_colour(rgb),
                   colour_gap=round(gap, 4), size_unit=round(float(dims.max()), 4),
                   centre_unit=[round(float(c), 5) for c in centre],
                   contact_unit=[round(float(c), 5) for c in contact])
    return Edit("add", None, tuple(asset.parts) + (Part(name, new),), (), (name,), (Part(f"new:{name}", new),),
                details)


def make_shape_cases(out_root: str | Path, meshes: list[str | Path] | tuple[str | Path, ...] = ("truck", "cow"),
                     shapes: tuple[str, ...] = tuple(CURVED), seed: int = SHAPE_SEED, size: int = 256) -> list:
    """Write ``out_root/<mesh>-add-<shape>/`` for every mesh × shape (case i of mesh m: seed
    ``seed + 100·m + i``); returns their :class:`~.cases.CaseInfo`."""
    from .cases import BUNDLED, bundled_mesh, make_case

    bad = [s for s in shapes if s not in CURVED]
    if bad or not shapes:
        raise ValueError(f"shapes must be a non-empty subset of {', '.join(CURVED)}, got {list(shapes)!r}")
    infos = []
    for m, mesh in enumerate(meshes):
        path = bundled_mesh(str(mesh)) if str(mesh) in BUNDLED else Path(mesh)
        name = str(mesh) if str(mesh) in BUNDLED else path.stem
        for i, shape in enumerate(shapes):
            infos.append(make_case(path, "add", Path(out_root) / f"{name}-add-{shape}", seed=seed + 100 * m + i,
                                   size=size, shape=shape))
    return infos
