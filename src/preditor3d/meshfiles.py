"""Mesh files before and after trimesh: what a file refers to, whether it can be read as meant, and
exporting results to bytes that hold exactly what was computed.

trimesh reads almost anything and says little when it cannot: a Draco-compressed glTF without a decoder
becomes placeholder zeros, a missing material library a grey mesh, a damaged file an ``IndexError``.
:func:`check_readable` looks at the container first and turns each of those into one line that says what
is wrong with the file; :func:`companions` names the files a mesh file pulls in (so they are treated as
inputs, never overwritten); :func:`export_files` renders a scene to named byte strings (an OBJ's material
library and textures named after the output's stem) after checking that the format can hold the
coordinates.
"""

from __future__ import annotations

import json
import re
import struct
from pathlib import Path
from urllib.parse import unquote

import numpy as np

#: glTF extensions whose data trimesh cannot decode, with what decodes them.
UNDECODABLE_EXTENSIONS: dict[str, str] = {
    "KHR_draco_mesh_compression": "Draco geometry compression (decoders: the Python package DracoPy, or "
                                  "Blender's glTF importer; re-export without compression)",
    "EXT_meshopt_compression": "meshoptimizer compression (decoder: the npm package meshoptimizer, e.g. "
                               "through gltf-transform; re-export without compression)",
    "KHR_meshopt_compression": "meshoptimizer compression (decoder: the npm package meshoptimizer, e.g. "
                               "through gltf-transform; re-export without compression)",
    "KHR_texture_basisu": "KTX2/Basis Universal textures (decoder: KTX-Software's toktx/ktx tools; "
                          "re-export with PNG or JPEG textures)",
}
#: Largest magnitude a 32-bit float holds (GLB accessors, binary PLY).
FLOAT32_MAX = float(np.finfo(np.float32).max)


class MeshFileError(ValueError):
    """A mesh file that cannot be read as meant (one-line reason)."""


def _fmt(path: Path) -> str:
    return path.suffix.lower().lstrip(".").upper() or "mesh"


def _local_uri(uri: str) -> str | None:
    """A relative file name from a glTF uri, or None for embedded data."""
    if not uri or uri.startswith("data:"):
        return None
    return unquote(uri)


def gltf_json(path: Path) -> dict | None:
    """The glTF JSON of a .glb or .gltf file, with the container checked; None for other formats."""
    return gltf_container(path)[0]


def gltf_container(path: Path) -> tuple[dict | None, bytes | None]:
    """The glTF JSON and the GLB's binary chunk (None in a .gltf, or a GLB without one) of a file, read
    once, with the container checked; (None, None) for other formats."""
    suffix = path.suffix.lower()
    name = path.name
    if suffix == ".glb":
        data = path.read_bytes()
        if len(data) < 20 or data[:4] != b"glTF":
            raise MeshFileError(f"{name} is not a GLB file (it does not start with the 'glTF' header); "
                                "is it another format with a .glb name?")
        version, length = struct.unpack_from("<II", data, 4)
        if version != 2:
            raise MeshFileError(f"{name} is a glTF {version} file; only glTF 2.0 is supported")
        if length > len(data):
            raise MeshFileError(f"{name} is truncated: its header says {length} bytes, the file has "
                                f"{len(data)}; get a complete copy")
        chunk_len, chunk_type = struct.unpack_from("<II", data, 12)
        if chunk_type != 0x4E4F534A or 20 + chunk_len > len(data):
            raise MeshFileError(f"{name} is damaged: its first chunk is not a complete JSON chunk")
        text = data[20:20 + chunk_len]
        binary = _glb_binary_chunk(data, length)
    elif suffix == ".gltf":
        text, binary = path.read_bytes(), None
    else:
        return None, None
    try:
        doc = json.loads(text.decode("utf-8").rstrip(" \x00"))
    except UnicodeDecodeError:
        raise MeshFileError(f"{name} is damaged: its glTF JSON is not UTF-8 text") from None
    except json.JSONDecodeError as exc:
        raise MeshFileError(f"{name} is damaged: its glTF JSON does not parse (line {exc.lineno}, column "
                            f"{exc.colno}: {exc.msg})") from None
    if not isinstance(doc, dict):
        raise MeshFileError(f"{name} is damaged: its glTF JSON is not an object")
    return doc, binary


def _glb_binary_chunk(data: bytes, length: int) -> bytes | None:
    """The BIN chunk of a GLB's bytes (the last one, as pygltflib keeps it), or None."""
    index, found = 12, None
    while index + 8 <= length:
        size, kind = struct.unpack_from("<II", data, index)
        if kind == 0x004E4942:
            found = data[index + 8:index + 8 + size]
        index += 8 + size
    return found


def _mtl_libraries(obj: Path) -> list[str]:
    libs = []
    with obj.open("rb") as fh:
        for raw in fh:
            line = raw.strip()
            if line.startswith(b"mtllib"):
                rest = unquote(line[6:].decode("utf-8", "replace")).strip()
                # trimesh reads the whole rest of the line as one name (names with spaces): so do we, when
                # that file is there; otherwise it is a list of names (the OBJ spec)
                libs += [rest] if rest and (obj.parent / rest).is_file() else rest.split()
    return libs


_MTL_MAP = re.compile(r"^\s*(map_\w+|bump|disp|decal|refl|norm)\s+(.*)$", re.IGNORECASE)


def _mtl_maps(mtl: Path) -> list[str]:
    """Texture file names in an MTL file (the last token of each map line; options come first)."""
    out = []
    for line in mtl.read_text(errors="replace").splitlines():
        m = _MTL_MAP.match(line)
        if m and m.group(2).split():
            rest = m.group(2).strip()  # a name with spaces (as trimesh reads map_Kd), or options then a name
            out.append(rest if (mtl.parent / rest).is_file() else rest.split()[-1])
    return out


def companions(path: Path) -> list[Path]:
    """Files a mesh file reads besides itself: an OBJ's material libraries and their textures, a glTF's
    buffers and images. Missing ones are listed too."""
    path = Path(path)
    base = path.parent
    suffix = path.suffix.lower()
    out: list[Path] = []
    try:
        if suffix == ".obj":
            for lib in _mtl_libraries(path):
                mtl = base / lib
                out.append(mtl)
                if mtl.is_file():
                    out += [mtl.parent / t for t in _mtl_maps(mtl)]
        elif suffix in (".gltf", ".glb"):
            doc = gltf_json(path) or {}
            for item in list(doc.get("buffers", [])) + list(doc.get("images", [])):
                rel = _local_uri(item.get("uri", "")) if isinstance(item, dict) else None
                if rel:
                    out.append(base / rel)
    except (OSError, MeshFileError):
        pass
    return out


def check_readable(path: Path) -> None:
    """Refuse what trimesh would read wrongly: compressed glTF, missing buffers, images or materials,
    damaged containers. Raises :class:`MeshFileError`."""
    path = Path(path)
    name = path.name
    if path.stat().st_size == 0:
        raise MeshFileError(f"{name} is empty (0 bytes)")
    doc = gltf_json(path)
    if doc is not None:
        used = set(doc.get("extensionsRequired", []) or []) | set(doc.get("extensionsUsed", []) or [])
        for ext in sorted(used & set(UNDECODABLE_EXTENSIONS)):
            raise MeshFileError(f"{name} uses {ext}, {UNDECODABLE_EXTENSIONS[ext]}; preditor3d does not "
                                "decode it")
        asset = doc.get("asset")
        if not isinstance(asset, dict) or not str(asset.get("version", "")).startswith("2"):
            raise MeshFileError(f"{name} is not a glTF 2.0 document (asset.version is "
                                f"{asset.get('version') if isinstance(asset, dict) else None!r})")
        for kind in ("buffers", "images"):
            for item in doc.get(kind, []) or []:
                rel = _local_uri(item.get("uri", "")) if isinstance(item, dict) else None
                if rel and not (path.parent / rel).is_file():
                    raise MeshFileError(f"{name} refers to {kind[:-1]} {rel!r}, which is not next to it; "
                                        "keep the glTF's files together (or use the .glb)")
    elif path.suffix.lower() == ".obj":
        for lib in _mtl_libraries(path):
            mtl = path.parent / lib
            if not mtl.is_file():
                raise MeshFileError(f"{name} names the material library {lib!r}, which is not next to it; "
                                    "put it there, or remove the mtllib line to edit the mesh without materials")
            for tex in _mtl_maps(mtl):
                if not (mtl.parent / tex).is_file():
                    raise MeshFileError(f"{lib} (of {name}) names the texture {tex!r}, which is not next to it")
    elif path.suffix.lower() == ".ply":
        with path.open("rb") as fh:
            if fh.read(3) != b"ply":
                raise MeshFileError(f"{name} is not a PLY file (it does not start with 'ply')")


# ---------------------------------------------------------------------------------------------- export
def check_representable(vertices: np.ndarray, suffix: str, what: str = "the result") -> None:
    """Refuse coordinates the output format cannot hold: non-finite ones anywhere; beyond float32 (or
    too fine for it) in GLB and binary PLY; too fine for the OBJ's 8 decimals."""
    v = np.asarray(vertices, dtype=np.float64)
    if v.size == 0:
        return
    if not np.isfinite(v).all():
        raise MeshFileError(f"{what} has NaN or infinite coordinates; nothing was written")
    extent = float((v.max(0) - v.min(0)).max())
    big = float(np.abs(v).max())
    suffix = suffix.lower()
    if suffix in (".glb", ".ply"):
        if big > FLOAT32_MAX:
            raise MeshFileError(f"{what} has coordinates up to {big:.3g}, beyond the 32-bit floats of "
                                f"{suffix[1:].upper()} (±{FLOAT32_MAX:.3g}); write .obj instead, or rescale "
                                "the input")
        err = float(np.abs(v.astype(np.float32).astype(np.float64) - v).max())
    else:  # OBJ: text with 8 decimals
        err = float(np.abs(np.round(v, 8) - v).max())
    if extent > 0 and err > 1e-3 * extent:
        raise MeshFileError(f"{what} spans {extent:.3g} units at coordinates up to {big:.3g}: "
                            f"{suffix[1:].upper()} cannot store it without collapsing it; rescale the input")


def export_files(scene, out: Path) -> dict[str, bytes]:
    """The files that make up ``scene`` written as ``out`` (.glb, .obj or .ply): ``{file name: bytes}``.
    An OBJ's material library is ``<stem>.mtl`` and its textures ``<stem>_<material>.png``, so nothing
    is named after anything but the output."""
    import trimesh

    suffix = out.suffix.lower()
    stem = out.stem
    if suffix == ".glb":
        return {out.name: trimesh.exchange.gltf.export_glb(scene)}
    if suffix == ".ply":
        return {out.name: trimesh.exchange.ply.export_ply(scene.to_mesh())}
    if suffix != ".obj":
        raise MeshFileError(f"unsupported output format {suffix!r}; use .glb, .obj or .ply")
    flat = trimesh.Scene()
    for name, mesh in scene.geometry.items():
        flat.add_geometry(as_textured(mesh, name) if _vertex_coloured(mesh) else mesh, geom_name=name, node_name=name)
    text, extra = trimesh.exchange.obj.export_obj(flat, return_texture=True, write_texture=False,
                                                  mtl_name=f"{stem}.mtl", header=None, include_color=False)
    files: dict[str, bytes] = {out.name: text.encode("utf-8")}
    renamed: dict[str, str] = {}
    for k in extra:  # textures are named by material: keep the names plain files beside the output
        if k != f"{stem}.mtl":
            plain = re.sub(r"[^\w.-]+", "_", k, flags=re.ASCII).lstrip(".") or "texture"
            name, n = f"{stem}_{plain}", 1
            while name in renamed.values():
                name, n = f"{stem}_{Path(plain).stem}-{n}{Path(plain).suffix}", n + 1
            renamed[k] = name
    for k, data in extra.items():
        if k == f"{stem}.mtl":
            mtl = data.decode("utf-8")
            for old, new in sorted(renamed.items(), key=lambda kv: -len(kv[0])):
                mtl = re.sub(rf"(?m)(\s){re.escape(old)}\s*$", lambda m: f"{m.group(1)}{new}", mtl)
            mtl = _white_under_maps(mtl)
            files[k] = mtl.encode("utf-8")
        else:
            files[renamed[k]] = data
    return files


def _vertex_coloured(mesh) -> bool:
    import trimesh

    return isinstance(mesh.visual, trimesh.visual.ColorVisuals) and mesh.visual.kind in ("vertex", "face")


def as_textured(mesh, name: str = "patch"):
    """A vertex- or face-coloured mesh as a textured one that OBJ can carry (OBJ has no standard vertex
    colours, and trimesh's "v x y z r g b" lines would turn the whole file's texture off on reading):
    every face gets its own texel holding its mean colour, its corners that texel's centre."""
    import trimesh
    from PIL import Image

    faces = np.asarray(mesh.faces)
    colours = np.asarray(mesh.visual.face_colors, dtype=np.float32)[:, :3]
    if mesh.visual.kind == "vertex":
        colours = np.asarray(mesh.visual.vertex_colors, dtype=np.float32)[faces, :3].mean(axis=1)
    n = len(faces)
    w = max(1, int(np.ceil(np.sqrt(n))))
    h = max(1, int(np.ceil(n / w)))
    image = np.zeros((h * w, 3), dtype=np.uint8)
    image[:n] = np.round(colours).astype(np.uint8)
    k = np.arange(n)
    uv_face = np.stack([(k % w + 0.5) / w, 1.0 - (k // w + 0.5) / h], axis=1)  # OpenGL v points up
    vertices = np.asarray(mesh.vertices)[faces.reshape(-1)]
    material = trimesh.visual.material.SimpleMaterial(image=Image.fromarray(image.reshape(h, w, 3), "RGB"),
                                                      diffuse=[255, 255, 255, 255], name=f"{name}_colours")
    visual = trimesh.visual.TextureVisuals(uv=np.repeat(uv_face, 3, axis=0), material=material)
    return trimesh.Trimesh(vertices, np.arange(3 * n).reshape(n, 3), visual=visual, process=False)


def _white_under_maps(mtl: str) -> str:
    """A material with a diffuse map gets diffuse colour 1: the map is the colour (as preditor3d reads
    it), instead of trimesh's default 0.4 that most viewers multiply in."""
    blocks = re.split(r"(?m)^(?=newmtl\s)", mtl)
    out = []
    for b in blocks:
        if re.search(r"(?m)^\s*map_Kd\s", b):
            b = re.sub(r"(?m)^(\s*)(Kd|Ka)\s+.*$", lambda m: f"{m.group(1)}{m.group(2)} 1.00000000 1.00000000 1.00000000", b)
        out.append(b)
    return "".join(out)
