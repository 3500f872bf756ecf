"""Mesh input and output: load any GLB/glTF/OBJ(+MTL)/PLY into an :class:`Asset`, write results back.

A scene of many nodes is flattened with its transforms into *parts* (one per node that holds geometry),
each keeping its own visual (UV texture, material base colour or vertex colours), so that the unedited
part of the input can be written back exactly. For processing, the parts are also concatenated into one
triangle soup in the unit frame, with per-corner colour factors and UVs so one vectorised lookup colours
any surface point (:meth:`Asset.sample_color`).

Colour is handled in linear light inside (glTF factors and vertex colours are linear by the glTF spec;
textures and OBJ/PLY colours are sRGB) and returned as sRGB albedo, which is what the views hold.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from ._signals import check_interrupted
from .types import Frame

check_interrupted()  # trimesh's optional imports catch everything, a Ctrl-C during them too: stop here

SUPPORTED_SUFFIXES = (".glb", ".gltf", ".obj", ".ply", ".off", ".stl")
#: sRGB albedo given to surfaces that carry no colour at all.
DEFAULT_ALBEDO = 0.75


class MeshError(ValueError):
    """A mesh file that cannot be used, with a one-line reason."""


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    c = np.asarray(c, dtype=np.float32)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    c = np.clip(np.asarray(c, dtype=np.float32), 0.0, 1.0)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * np.power(c, 1 / 2.4) - 0.055).astype(np.float32)


@dataclass(frozen=True)
class Part:
    """One flattened node: its name and its mesh in the input's own frame, visuals untouched."""

    name: str
    mesh: trimesh.Trimesh


@dataclass(frozen=True)
class Asset:
    """A loaded mesh: parts in the input frame, and the concatenated surface in the unit frame.

    vertices (V,3) float64 and faces (F,3) int64 are in the unit frame; face_part (F,) maps each face to
    its part; corner_color (F,3,3) float32 linear colour factors and corner_uv (F,3,2) float32 UVs per face
    corner; face_texture (F,) int32 indexes ``textures`` (linear float32 (h,w,3) images) or −1.
    """

    path: Path | None
    frame: Frame
    parts: tuple[Part, ...]
    vertices: np.ndarray
    faces: np.ndarray
    face_part: np.ndarray
    corner_color: np.ndarray = field(repr=False)
    corner_uv: np.ndarray = field(repr=False)
    face_texture: np.ndarray = field(repr=False)
    textures: tuple[np.ndarray, ...] = field(repr=False)

    @property
    def radius(self) -> float:
        """Largest distance of a vertex from the origin in the unit frame (≤ √3/2)."""
        return float(np.linalg.norm(self.vertices, axis=1).max())

    @property
    def part_names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parts)

    def unit_mesh(self) -> trimesh.Trimesh:
        """The concatenated surface in the unit frame (no visuals), for ray casting and sampling."""
        return trimesh.Trimesh(self.vertices, self.faces, process=False, validate=False)

    def sample_color(self, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """sRGB albedo (M,3) at points given by face index (M,) and barycentric coordinates (M,3)."""
        face = np.asarray(face, dtype=np.int64)
        bary = np.asarray(bary, dtype=np.float32)
        lin = np.einsum("mk,mkc->mc", bary, self.corner_color[face])
        tex = self.face_texture[face]
        for t in np.unique(tex[tex >= 0]):
            sel = np.nonzero(tex == t)[0]
            uv = np.einsum("mk,mkc->mc", bary[sel], self.corner_uv[face[sel]])
            lin[sel] *= bilinear(self.textures[t], uv)
        return linear_to_srgb(lin)


def bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Sample an (h,w,C) image at UVs (M,2) with OpenGL's origin (v up), wrapping like glTF's REPEAT."""
    h, w = image.shape[:2]
    x = np.mod(uv[:, 0], 1.0) * w - 0.5
    y = (1.0 - np.mod(uv[:, 1], 1.0)) * h - 0.5
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = (x - x0)[:, None].astype(np.float32), (y - y0)[:, None].astype(np.float32)
    x0, x1 = np.mod(x0, w), np.mod(x0 + 1, w)
    y0, y1 = np.mod(y0, h), np.mod(y0 + 1, h)
    top = image[y0, x0] * (1 - fx) + image[y0, x1] * fx
    bottom = image[y1, x0] * (1 - fx) + image[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


def _image_linear(img) -> np.ndarray:
    arr = np.asarray(img.convert("RGB"), dtype=np.float32) / 255.0
    return srgb_to_linear(arr)


def _part_colors(mesh: trimesh.Trimesh, gltf: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Per-corner linear colour factor (F,3,3), per-corner UV (F,3,2) and a linear texture or None."""
    faces = mesh.faces
    nf = len(faces)
    # Constant colours and missing UVs are read-only broadcast views (no memory per face): on a
    # multi-million-face part these would otherwise be hundreds of MB of identical values.
    no_uv = np.broadcast_to(np.float32(0.0), (nf, 3, 2))
    visual = mesh.visual
    vertex_linear = None
    attrs = getattr(visual, "vertex_attributes", None)
    if attrs is not None and "color" in attrs and len(attrs["color"]) == len(mesh.vertices):
        c = np.asarray(attrs["color"], dtype=np.float32)[:, :3]
        c = c / 255.0 if c.max() > 1.0 else c
        vertex_linear = c if gltf else srgb_to_linear(c)
    if isinstance(visual, trimesh.visual.TextureVisuals):
        mat = visual.material
        image, factor = None, np.ones(3, dtype=np.float32)
        if isinstance(mat, trimesh.visual.material.PBRMaterial):
            image = mat.baseColorTexture
            if mat.baseColorFactor is not None:
                factor = np.asarray(mat.baseColorFactor, dtype=np.float32)[:3] / 255.0  # glTF: linear
        elif isinstance(mat, trimesh.visual.material.SimpleMaterial):
            image = getattr(mat, "image", None)
            if image is None and getattr(mat, "diffuse", None) is not None:
                factor = srgb_to_linear(np.asarray(mat.diffuse, dtype=np.float32)[:3] / 255.0)
        corner = np.broadcast_to(factor.astype(np.float32), (nf, 3, 3))
        if vertex_linear is not None:
            corner = corner * vertex_linear[faces]
        uv = visual.uv
        if image is not None and uv is not None and len(uv) == len(mesh.vertices):
            return corner, np.asarray(uv, dtype=np.float32)[faces], _image_linear(image)
        return corner, no_uv, None
    if isinstance(visual, trimesh.visual.ColorVisuals) and visual.kind in ("vertex", "face"):
        if visual.kind == "vertex":
            c = np.asarray(visual.vertex_colors, dtype=np.float32)[:, :3] / 255.0
            c = c if gltf else srgb_to_linear(c)
            return c[faces], no_uv, None
        c = np.asarray(visual.face_colors, dtype=np.float32)[:, :3] / 255.0
        c = c if gltf else srgb_to_linear(c)
        return np.repeat(c[:, None, :], 3, axis=1), no_uv, None
    if vertex_linear is not None:
        return vertex_linear[faces], no_uv, None
    return np.broadcast_to(srgb_to_linear(np.float32(DEFAULT_ALBEDO)), (nf, 3, 3)), no_uv, None


def copy_mesh(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """``mesh.copy()`` that keeps the visual's per-vertex attributes: trimesh's copy of a textured visual
    drops them, and a glTF primitive's COLOR_0 next to a material lives there (so a patch written with
    vertex colours and a PBR material would read back white)."""
    out = mesh.copy()
    attrs = getattr(mesh.visual, "vertex_attributes", None)
    if attrs is not None and hasattr(out.visual, "vertex_attributes"):
        for key in attrs.keys():
            if key not in out.visual.vertex_attributes:
                out.visual.vertex_attributes[key] = np.array(attrs[key], copy=True)
    return out


def flatten_parts(scene: trimesh.Scene) -> list[Part]:
    """One :class:`Part` per node holding geometry, with the node's world transform applied."""
    parts = []
    for node in scene.graph.nodes_geometry:
        transform, geom_name = scene.graph[node]
        geom = scene.geometry.get(geom_name)
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            continue
        mesh = copy_mesh(geom)
        mesh.apply_transform(transform)
        parts.append(Part(str(node), mesh))
    return parts


def load_asset(path: str | Path, frame: Frame | None = None) -> Asset:
    """Load a mesh file into an :class:`Asset`. ``frame`` overrides the normalisation (to process an
    edited mesh in another mesh's unit frame). Raises :class:`MeshError` with a one-line reason: the
    container is checked first (:func:`~preditor3d.meshfiles.check_readable`), so a compressed glTF or a
    missing material is refused instead of read as something else."""
    from .meshfiles import MeshFileError, check_readable

    path = Path(path)
    if not path.is_file():
        raise MeshError(f"mesh file not found: {path}" if not path.is_dir() else f"{path} is a folder, not a mesh file")
    if path.suffix.lower() not in SUPPORTED_SUFFIXES:
        raise MeshError(f"unsupported mesh format {path.suffix!r} ({path.name}); use one of "
                        f"{', '.join(SUPPORTED_SUFFIXES)}")
    try:
        check_readable(path)
    except MeshFileError as exc:
        raise MeshError(str(exc)) from None
    try:
        # an OBJ's objects and groups stay parts with their names (trimesh merges them by default), so an
        # edit writes them back as they were
        split = {"split_objects": True, "split_groups": True} if path.suffix.lower() == ".obj" else {}
        scene = trimesh.load(str(path), process=False, force="scene", **split)
    except (MemoryError, KeyboardInterrupt):
        raise
    except Exception as exc:  # trimesh raises many kinds on corrupt input
        raise MeshError(f"cannot read {path.name}: it is damaged or not a valid {path.suffix[1:].upper()} file "
                        f"({type(exc).__name__}: {exc})".splitlines()[0]) from None
    parts = flatten_parts(scene)
    gltf = path.suffix.lower() in (".glb", ".gltf")
    if gltf:  # skinned meshes where a viewer shows them at rest, not where trimesh puts them
        from .document import rest_pose_parts

        parts = rest_pose_parts(path, parts)
    return asset_from_parts(parts, frame=frame, path=path, gltf=gltf)


def asset_from_parts(parts: list[Part], frame: Frame | None = None, path: Path | None = None,
                     gltf: bool = True) -> Asset:
    """Build an :class:`Asset` from flattened parts (meshes in their own frame)."""
    name = path.name if path is not None else "mesh"
    if not parts:
        raise MeshError(f"{name} holds no triangles")
    verts, faces, face_part, corner_c, corner_uv, face_tex, textures = [], [], [], [], [], [], []
    offset = 0
    for k, part in enumerate(parts):
        v = np.asarray(part.mesh.vertices, dtype=np.float64)
        f = np.asarray(part.mesh.faces, dtype=np.int64)
        if not np.isfinite(v).all():
            raise MeshError(f"{name}: part {part.name!r} has NaN or infinite vertex coordinates")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise MeshError(f"{name}: part {part.name!r} has face indices outside its vertex list")
        c, uv, tex = _part_colors(part.mesh, gltf)
        verts.append(v)
        faces.append(f + offset)
        offset += len(v)
        face_part.append(np.full(len(f), k, dtype=np.int32))
        corner_c.append(np.asarray(c, dtype=np.float32))  # no copy when already float32
        corner_uv.append(np.asarray(uv, dtype=np.float32))
        if tex is not None:
            face_tex.append(np.full(len(f), len(textures), dtype=np.int32))
            textures.append(tex)
        else:
            face_tex.append(np.full(len(f), -1, dtype=np.int32))
    # One part: its arrays as they are (views stay views); several: concatenated.
    join = (lambda xs: xs[0]) if len(parts) == 1 else np.concatenate  # noqa: E731
    all_v = join(verts)
    all_f = join(faces)
    used = np.zeros(len(all_v), dtype=bool)  # referenced vertices, without sorting the face list
    used[all_f.ravel()] = True
    if frame is None:
        try:
            frame = Frame.fit(all_v[used])
        except ValueError as exc:
            raise MeshError(f"{name}: {exc}") from None
    return Asset(path=path, frame=frame, parts=tuple(parts), vertices=frame.to_unit(all_v), faces=all_f,
                 face_part=join(face_part), corner_color=join(corner_c),
                 corner_uv=join(corner_uv), face_texture=join(face_tex),
                 textures=tuple(textures))


def vertex_colors_for_gltf(srgb: np.ndarray) -> np.ndarray:
    """sRGB albedo (V,3) → RGBA uint8 for a glTF COLOR_0 attribute (which is linear by the spec)."""
    lin = np.clip(srgb_to_linear(srgb), 0, 1)
    rgba = np.concatenate([lin, np.ones((len(lin), 1), np.float32)], axis=1)
    return np.round(rgba * 255).astype(np.uint8)


def scene_of(meshes: dict[str, trimesh.Trimesh]) -> trimesh.Scene:
    """A scene of named meshes (empty ones left out), refusing a result with no triangles."""
    scene = trimesh.Scene()
    for name, mesh in meshes.items():
        if len(mesh.faces):
            scene.add_geometry(mesh, geom_name=name, node_name=name)
    if not scene.geometry:
        raise MeshError("the result holds no triangles; nothing written")
    return scene


def write_scene(meshes: dict[str, trimesh.Trimesh], out: str | Path) -> list[Path]:
    """Write named meshes to ``out`` (.glb, .obj + ``<stem>.mtl`` + ``<stem>_*.png``, or .ply); returns
    the files written. Each file is written atomically (a temp file renamed on success), and only after
    the coordinates are checked to fit the format (no NaN, no Infinity, nothing float32 cannot hold).
    Commands write into a :class:`~preditor3d.safeio.StagedOutput`, which also keeps them off existing
    files."""
    from .meshfiles import MeshFileError, check_representable, export_files

    out = Path(out)
    if out.suffix.lower() not in (".glb", ".obj", ".ply"):
        raise MeshError(f"unsupported output format {out.suffix!r}; use .glb, .obj or .ply")
    scene = scene_of(meshes)
    try:
        for name, mesh in scene.geometry.items():
            check_representable(mesh.vertices, out.suffix, what=f"the result's part {name!r}")
        files = export_files(scene, out)
    except MeshFileError as exc:
        raise MeshError(str(exc)) from None
    return write_files(files, out.parent)


def write_files(files: dict[str, bytes], folder: Path) -> list[Path]:
    """Write named byte strings into ``folder``, each atomically (a temp file renamed on success); returns
    the paths written."""
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for name, data in files.items():
        target = folder / name
        tmp = target.with_name(f".{target.name}.partial")
        try:
            tmp.write_bytes(data)
            tmp.replace(target)
        finally:
            tmp.unlink(missing_ok=True)
        written.append(target)
    return written
