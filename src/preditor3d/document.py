"""The user's glTF document kept whole: writing an edit back into the input's own document.

trimesh flattens a glTF into meshes and drops what it does not model (skins, animations, morph targets,
most extensions), so the output is written here with pygltflib instead: the input document is read as it
is, only the primitives that the edit touched are replaced (their kept triangles keep the input's own
vertex values, bit for bit; vertices that the cut makes are interpolated from the original ones, every
attribute and morph target included), and the patch is added as a new mesh on a new node. Everything
else (nodes, hierarchy, names, transforms, materials, textures, samplers, skins, animations, extras,
extensions) is left as it was.

A patch next to moving parts moves with them: when the parts it replaces are skinned or hang under
animated nodes, the patch is a skinned mesh whose joints and weights come from the nearest original
vertex (its skin's joints and weights, or, for a rigid part, the animated node that carries it); when a
single animated node that is no skin's joint carries them all, the patch is simply its child. It keeps
the shape keys too: where the parts it replaces have morph targets, the patch has the same targets (names
and default weights), each vertex with its source vertex's delta.

:func:`write_result` is the one entry point: glTF/GLB inputs written as glTF/GLB go through the document;
any other combination is written through trimesh (:func:`~preditor3d.asset.write_scene`).
"""

from __future__ import annotations

import copy
import io
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .asset import Asset, MeshError, copy_mesh, linear_to_srgb, srgb_to_linear  # noqa: F401 - linear_to_srgb for users

GLTF_SUFFIXES = (".glb", ".gltf")
_DTYPE = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_CTYPE = {np.dtype(v): k for k, v in _DTYPE.items()}
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_TYPE_OF = {1: "SCALAR", 2: "VEC2", 3: "VEC3", 4: "VEC4", 16: "MAT4"}
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963
PATCH_NODE = "preditor3d_edited_region"


class DocumentError(MeshError):
    """A glTF document that cannot be edited in place, with a one-line reason."""


def default_suffix(path: Path) -> str:
    """The output format for an input: its own (.glb, .gltf, .obj, .ply), else .glb."""
    s = Path(path).suffix.lower()
    return s if s in (".glb", ".gltf", ".obj", ".ply") else ".glb"


# ---------------------------------------------------------------------------------------------- reading
@dataclass
class Document:
    """A glTF document with its data in one binary blob (external buffers and images pulled in)."""

    gltf: object
    blob: bytearray
    source_json: dict | None = None
    """The input's JSON as read, to give back what pygltflib drops on writing (empty extras values)."""
    node_weights: dict[int, list[float]] = field(default_factory=dict)
    """Nodes' own morph weights (``node.weights``, which pygltflib's Node has no field for), by node."""

    # -- accessors ------------------------------------------------------------------------------------
    def read(self, index: int) -> np.ndarray:
        """Accessor ``index`` as an array (count, components) of its own component type (sparse applied)."""
        acc = self.gltf.accessors[index]
        dtype = np.dtype(_DTYPE[acc.componentType])
        ncomp = _NCOMP[acc.type]
        if acc.bufferView is None:
            out = np.zeros((acc.count, ncomp), dtype)
        else:
            view = self.gltf.bufferViews[acc.bufferView]
            start = (view.byteOffset or 0) + (acc.byteOffset or 0)
            stride = view.byteStride or dtype.itemsize * ncomp
            raw = np.frombuffer(self.blob, dtype=np.uint8, count=stride * (acc.count - 1) + dtype.itemsize * ncomp,
                                offset=start)
            out = np.lib.stride_tricks.as_strided(raw, shape=(acc.count, ncomp * dtype.itemsize),
                                                  strides=(stride, 1)).copy().view(dtype)
        if acc.sparse is not None and acc.sparse.count:
            sp = acc.sparse
            iv = self.gltf.bufferViews[sp.indices.bufferView]
            idx = np.frombuffer(self.blob, dtype=_DTYPE[sp.indices.componentType], count=sp.count,
                                offset=(iv.byteOffset or 0) + (sp.indices.byteOffset or 0))
            vv = self.gltf.bufferViews[sp.values.bufferView]
            vals = np.frombuffer(self.blob, dtype=dtype, count=sp.count * ncomp,
                                 offset=(vv.byteOffset or 0) + (sp.values.byteOffset or 0)).reshape(-1, ncomp)
            out = out.copy()
            out[idx.astype(np.int64)] = vals
        return out

    def add_view(self, data: bytes, target: int | None = None) -> int:
        """Append bytes (4-byte aligned) as a new buffer view; returns its index."""
        import pygltflib

        pad = (-len(self.blob)) % 4
        self.blob.extend(b"\0" * pad)
        offset = len(self.blob)
        self.blob.extend(data)
        self.gltf.bufferViews.append(pygltflib.BufferView(buffer=0, byteOffset=offset, byteLength=len(data),
                                                          target=target))
        return len(self.gltf.bufferViews) - 1

    def add_accessor(self, values: np.ndarray, target: int | None = ARRAY_BUFFER, normalized: bool = False,
                     bounds: bool = False, type_: str | None = None) -> int:
        """Append an accessor holding ``values`` (count, components), as they are (no conversion)."""
        import pygltflib

        values = np.ascontiguousarray(values)
        if values.ndim == 1:
            values = values[:, None]
        ncomp = values.shape[1]
        if values.dtype.itemsize * ncomp % 4 and target == ARRAY_BUFFER:  # vertex attributes: 4-byte strides
            pad = (-values.dtype.itemsize * ncomp) % 4 // values.dtype.itemsize
            padded = np.zeros((len(values), ncomp + pad), values.dtype)
            padded[:, :ncomp] = values
            view = self.add_view(padded.tobytes(), target)
            self.gltf.bufferViews[view].byteStride = padded.dtype.itemsize * padded.shape[1]
        else:
            view = self.add_view(values.tobytes(), target)
        acc = pygltflib.Accessor(bufferView=view, byteOffset=0, componentType=_CTYPE[values.dtype],
                                 count=len(values), type=type_ or _TYPE_OF[ncomp], normalized=normalized or None)
        if bounds:
            acc.min = [float(x) for x in values.min(axis=0)]
            acc.max = [float(x) for x in values.max(axis=0)]
        self.gltf.accessors.append(acc)
        return len(self.gltf.accessors) - 1


def read_document(path: Path) -> Document:
    """Read a .glb or .gltf into one-blob form: external and data-URI buffers and images go into it."""
    import pygltflib

    from .gltfjson import gltf_from_dict
    from .meshfiles import MeshFileError, gltf_container

    path = Path(path)
    try:
        source_json, binary = gltf_container(path)
    except MeshFileError as exc:
        raise DocumentError(str(exc)) from None
    if source_json is None:
        raise DocumentError(f"{path.name} is not a glTF document (.glb or .gltf)")
    try:
        gltf = gltf_from_dict(source_json)
        gltf.set_binary_blob(binary)
    except Exception as exc:  # a JSON value of the wrong kind somewhere: many kinds of error
        raise DocumentError(f"cannot read {path.name} as a glTF document ({type(exc).__name__}: {exc})"
                            .splitlines()[0]) from None
    blobs = []
    for k, buf in enumerate(gltf.buffers):
        if buf.uri is None:
            data = gltf.binary_blob() or b""
        elif buf.uri.startswith("data:"):
            data = gltf.decode_data_uri(buf.uri)
        else:
            from urllib.parse import unquote

            data = (path.parent / unquote(buf.uri)).read_bytes()
        blobs.append(bytes(data))
    blob, base = bytearray(), []
    for data in blobs:
        blob.extend(b"\0" * ((-len(blob)) % 8))
        base.append(len(blob))
        blob.extend(data)
    for view in gltf.bufferViews:
        view.byteOffset = (view.byteOffset or 0) + base[view.buffer]
        view.buffer = 0
    gltf.buffers = [pygltflib.Buffer(byteLength=len(blob))]
    doc = Document(gltf, blob, source_json)
    for k, node in enumerate(source_json.get("nodes") or []):
        if isinstance(node, dict) and isinstance(node.get("weights"), list):
            doc.node_weights[k] = list(node["weights"])
    for img in gltf.images:
        if img.uri is None:
            continue
        if img.uri.startswith("data:"):
            mime = img.uri[5:].split(";", 1)[0] or "image/png"
            data = gltf.decode_data_uri(img.uri)
        else:
            from urllib.parse import unquote

            file = path.parent / unquote(img.uri)
            data = file.read_bytes()
            mime = "image/jpeg" if file.suffix.lower() in (".jpg", ".jpeg") else "image/png"
        img.bufferView, img.mimeType, img.uri = doc.add_view(bytes(data)), img.mimeType or mime, None
    gltf.buffers[0].byteLength = len(doc.blob)
    return doc


def _quat_matrix(q) -> np.ndarray:
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def local_matrix(node) -> np.ndarray:
    """A node's 4×4 local transform (its matrix, or T·R·S)."""
    if node.matrix is not None and len(node.matrix) == 16:
        return np.array(node.matrix, dtype=np.float64).reshape(4, 4).T
    m = np.eye(4)
    if node.scale is not None:
        m = np.diag([*node.scale, 1.0]) @ m
    if node.rotation is not None:
        r = np.eye(4)
        r[:3, :3] = _quat_matrix(node.rotation)
        m = r @ m
    if node.translation is not None:
        t = np.eye(4)
        t[:3, 3] = node.translation
        m = t @ m
    return m


def parents(gltf) -> dict[int, int]:
    return {c: i for i, n in enumerate(gltf.nodes) for c in (n.children or [])}


def world_matrices(gltf) -> dict[int, np.ndarray]:
    """Rest-pose world matrix of every node reachable from the default scene."""
    out: dict[int, np.ndarray] = {}
    scene = gltf.scenes[gltf.scene or 0] if gltf.scenes else None
    roots = list(scene.nodes) if scene is not None else [i for i in range(len(gltf.nodes)) if i not in parents(gltf)]
    stack = [(r, np.eye(4)) for r in roots]
    while stack:
        n, parent = stack.pop()
        if n in out:
            continue
        out[n] = parent @ local_matrix(gltf.nodes[n])
        stack += [(c, out[n]) for c in (gltf.nodes[n].children or [])]
    return out


@dataclass(frozen=True)
class Source:
    """Where an asset part lives in the document."""

    node: int
    mesh: int
    primitive: int


def part_sources(asset: Asset | None, doc: Document, parts=None) -> list[Source | None]:
    """For each asset part (or each of ``parts``) the node/mesh/primitive that holds exactly its triangles
    (same vertex count, same indices, same world positions, skinned ones at rest or where their node
    puts them); None where nothing matches."""
    gltf = doc.gltf
    world = world_matrices(gltf)
    parts = asset.parts if parts is None else parts
    candidates: dict[tuple[int, int], list[tuple[Source, np.ndarray, np.ndarray]]] = {}
    for n, m in world.items():
        node = gltf.nodes[n]
        if node.mesh is None:
            continue
        for p, prim in enumerate(gltf.meshes[node.mesh].primitives):
            if prim.mode not in (None, 4) or prim.attributes.POSITION is None:
                continue
            pos = doc.read(prim.attributes.POSITION).astype(np.float64)
            idx = (doc.read(prim.indices).astype(np.int64).reshape(-1, 3) if prim.indices is not None
                   else np.arange(len(pos)).reshape(-1, 3))
            placed = [pos @ m[:3, :3].T + m[:3, 3]]
            if node.skin is not None and prim.attributes.JOINTS_0 is not None and prim.attributes.WEIGHTS_0 is not None:
                sm = skin_matrices(doc, n, prim, world)
                placed.append(np.einsum("vij,vj->vi", sm[:, :3, :3], pos) + sm[:, :3, 3])
            candidates.setdefault((len(pos), len(idx)), []).append((Source(n, node.mesh, p), placed, idx))
    out: list[Source | None] = []
    taken: set[Source] = set()
    for part in parts:
        v = np.asarray(part.mesh.vertices)
        f = np.asarray(part.mesh.faces)
        found = None
        tol = 1e-5 * max(float(np.ptp(v, axis=0).max()), 1e-12)
        for src, placed, idx in candidates.get((len(v), len(f)), []):
            if src in taken or not np.array_equal(idx, f):
                continue
            if any(np.abs(p - v).max() <= tol for p in placed):
                found = src
                if gltf.nodes[src.node].name == part.name:
                    break
        if found is not None:
            taken.add(found)
        out.append(found)
    return out


# ---------------------------------------------------------------------------------------------- editing
def _extended(values: np.ndarray, cut, name: str, normalized: bool) -> np.ndarray:
    """An attribute's values for the original then the cut's new vertices, in its own type."""
    if not len(cut.vids):
        return values
    if name.startswith(("JOINTS_", "WEIGHTS_")):  # a vertex's joints and weights go together
        return np.concatenate([values, values[cut.dominant()]])
    v = values.astype(np.float64)
    if np.issubdtype(values.dtype, np.integer) and normalized:
        info = np.iinfo(values.dtype)
        v = v / info.max
    new = np.einsum("nk,nkc->nc", cut.weights, v[cut.vids])
    if name in ("NORMAL",) or name.startswith("TANGENT"):
        xyz = new[:, :3]
        norm = np.linalg.norm(xyz, axis=1, keepdims=True)
        new[:, :3] = np.where(norm > 0, xyz / np.where(norm > 0, norm, 1), xyz)
        if name.startswith("TANGENT") and new.shape[1] == 4:
            new[:, 3] = values[cut.dominant(), 3]
    if np.issubdtype(values.dtype, np.integer):
        if normalized:
            new = new * np.iinfo(values.dtype).max
        new = np.clip(np.round(new), np.iinfo(values.dtype).min, np.iinfo(values.dtype).max)
    return np.concatenate([values, new.astype(values.dtype)])


def _cut_primitive(doc: Document, prim, cut):
    """A copy of ``prim`` holding only the kept triangles (the input's own vertex values) and the cut's
    pieces; None when nothing of it is kept."""
    faces = np.concatenate([doc.read(prim.indices).astype(np.int64).reshape(-1, 3)[cut.whole] if prim.indices
                            is not None else np.arange(3 * len(cut.whole)).reshape(-1, 3)[cut.whole], cut.faces])
    if not len(faces):
        return None
    used, inverse = np.unique(faces, return_inverse=True)
    new = copy.deepcopy(prim)
    for name, index in prim.attributes.__dict__.items():
        if index is None or not isinstance(index, int):
            continue
        acc = doc.gltf.accessors[index]
        vals = _extended(doc.read(index), cut, name, bool(acc.normalized))[used]
        setattr(new.attributes, name, doc.add_accessor(vals, normalized=bool(acc.normalized),
                                                       bounds=name == "POSITION"))
    targets = []
    for target in prim.targets or []:
        t = {}
        for name, index in (target.items() if isinstance(target, dict) else target.__dict__.items()):
            if index is None:
                continue
            acc = doc.gltf.accessors[index]
            vals = _extended(doc.read(index), cut, "MORPH", bool(acc.normalized))[used]
            t[name] = doc.add_accessor(vals, normalized=bool(acc.normalized), bounds=name == "POSITION")
        targets.append(t)
    if prim.targets:
        new.targets = targets
    idx = inverse.reshape(-1, 3)
    dtype = np.uint16 if len(used) < 65535 else np.uint32
    new.indices = doc.add_accessor(idx.reshape(-1).astype(dtype), target=ELEMENT_ARRAY_BUFFER, type_="SCALAR")
    new.mode = 4
    return new


def _animated_nodes(gltf) -> set[int]:
    return {c.target.node for a in gltf.animations for c in a.channels
            if c.target is not None and c.target.node is not None and c.target.path != "weights"}


def _carrier(gltf, node: int, animated: set[int], par: dict[int, int]) -> int | None:
    """The nearest node at or above ``node`` that an animation moves (None if nothing above moves)."""
    k: int | None = node
    while k is not None:
        if k in animated:
            return k
        k = par.get(k)
    return None


def _png(image: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(image, "RGB").save(buf, format="PNG")
    return buf.getvalue()


def edit_document(asset: Asset, assembled, doc: Document) -> dict:
    """Apply an :class:`~preditor3d.extract.Assembled` result to ``doc`` in place; returns a summary
    (primitives replaced, whether the patch is skinned)."""
    gltf = doc.gltf
    sources = part_sources(asset, doc)
    cuts = getattr(assembled, "cuts", {})
    touched = {k for k in cuts}
    missing = [asset.parts[k].name for k in touched if sources[k] is None]
    if missing:
        raise DocumentError(f"cannot find the part {missing[0]!r} in {asset.path.name if asset.path else 'the input'}'s "
                            "glTF document; write .obj or .ply instead")
    # meshes used by several nodes are copied before they change, so the other instances stay as they were
    users: dict[int, list[int]] = {}
    for n, node in enumerate(gltf.nodes):
        if node.mesh is not None:
            users.setdefault(node.mesh, []).append(n)
    by_node: dict[int, list[int]] = {}
    for k in touched:
        by_node.setdefault(sources[k].node, []).append(k)
    replaced = 0
    originals = {k: gltf.meshes[s.mesh].primitives[s.primitive] for k, s in enumerate(sources) if s is not None}

    for n, parts in by_node.items():
        node = gltf.nodes[n]
        mesh_index = node.mesh
        mesh = copy.deepcopy(gltf.meshes[mesh_index])
        prims = list(mesh.primitives)
        for k in parts:
            prims[sources[k].primitive] = _cut_primitive(doc, gltf.meshes[mesh_index].primitives[sources[k].primitive],
                                                         cuts[k])
            replaced += 1
        kept = [p for p in prims if p is not None]
        if not kept:
            node.mesh = None
            node.skin = None
            node.weights = None
            for anim in gltf.animations:
                anim.channels = [c for c in anim.channels if not (c.target.node == n and c.target.path == "weights")]
            continue
        mesh.primitives = kept
        if len(users[mesh_index]) > 1 or len(kept) != len(prims):
            gltf.meshes.append(mesh)
            node.mesh = len(gltf.meshes) - 1
        else:
            gltf.meshes[mesh_index] = mesh
    summary = {"primitives_replaced": replaced, "patch_skinned": False, "patch_node": None, "patch_parent": None}
    patch = getattr(assembled, "patch", None)
    if patch is not None and len(patch.faces):
        summary.update(_add_patch(asset, assembled, doc, sources, originals))
    gltf.buffers[0].byteLength = len(doc.blob)
    return summary


def _add_patch(asset: Asset, assembled, doc: Document, sources: list[Source | None], originals: dict) -> dict:
    """The patch as a new mesh on a new node, with its own material (and texture), skinned (or hung under
    the node that carries them) when the parts around it move. ``originals``: each part's primitive as
    the input had it."""
    import pygltflib

    gltf = doc.gltf
    patch = assembled.patch
    cuts = assembled.cuts
    world = world_matrices(gltf)
    animated = _animated_nodes(gltf)
    par = parents(gltf)
    v_off = np.concatenate([[0], np.cumsum([len(p.mesh.vertices) for p in asset.parts])])
    # how each part moves: skinned (its skin), carried by an animated node, or not at all
    motion: dict[int, tuple[str, int | None]] = {}
    for k, s in enumerate(sources):
        if s is None:
            motion[k] = ("static", None)
            continue
        node = gltf.nodes[s.node]
        if node.skin is not None:
            motion[k] = ("skin", node.skin)
        else:
            c = _carrier(gltf, s.node, animated, par)
            motion[k] = ("static", None) if c is None else ("rigid", c)
    patch = split_by_motion(asset, patch, motion, v_off)
    src_part = np.searchsorted(v_off, patch.source, side="right") - 1
    src_local = patch.source - v_off[src_part]
    motion = {k: m for k, m in motion.items() if k in set(src_part.tolist())}
    skinned = any(m[0] != "static" for m in motion.values())
    positions = patch.vertices.astype(np.float64).copy()
    frame = np.broadcast_to(np.eye(3), (len(positions), 3, 3)).copy()  # input frame -> patch frame, per vertex
    # rigid parts only: where they all hang under one node (the robot's Head_2/3/4 under Head_1, itself
    # under the Head bone) the patch becomes their sibling, so it moves as they do and imports like them
    # everywhere; else, where one animated node that is no skin's joint carries them all, it hangs under
    # that one (a rigid child moves exactly as its parent, and the node stays a plain node in every tool)
    parent = None
    if skinned and all(kind == "rigid" for kind, _ in motion.values()):
        own_parents = {par.get(sources[k].node) for k in motion}
        carriers = {what for _, what in motion.values()}
        joint_nodes = {j for skin in gltf.skins for j in skin.joints}
        if len(own_parents) == 1 and None not in own_parents:
            parent = own_parents.pop()
        elif len(carriers) == 1 and not carriers & joint_nodes:
            parent = carriers.pop()
    if parent is not None:
        inv = np.linalg.inv(world[parent])
        positions = positions @ inv[:3, :3].T + inv[:3, 3]
        frame[:] = inv[:3, :3]
        skinned = False
    joint_rows = np.zeros((len(positions), 4), np.int64)
    weight_rows = np.zeros((len(positions), 4), np.float32)
    joints: list[int] = []
    ibms: list[np.ndarray] = []
    slot: dict[tuple[int, bytes], int] = {}

    # a joint that a skin of the input already binds keeps that bind matrix (tools build the armature's
    # rest pose from them: a second, different one for the same bone would move it)
    bound: dict[int, np.ndarray] = {}
    for skin in gltf.skins:
        if skin.inverseBindMatrices is None:
            continue
        mats = doc.read(skin.inverseBindMatrices).astype(np.float64).reshape(-1, 4, 4).transpose(0, 2, 1)
        for jn, m in zip(skin.joints, mats):
            bound.setdefault(jn, m)

    def joint(node: int, ibm: np.ndarray) -> int:
        ibm = bound.get(node, ibm)
        key = (node, np.asarray(ibm, np.float32).tobytes())
        if key not in slot:
            if node in joints:  # one node, two bind matrices: the first (callers fit positions to it)
                return joints.index(node)
            slot[key] = len(joints)
            joints.append(node)
            ibms.append(np.asarray(ibm, np.float64))
        return slot[key]

    if skinned:  # skinned parts first: their bind matrices are given; rigid parts fit their positions to them
        for k, (kind, what) in sorted(motion.items(), key=lambda kv: kv[1][0] != "skin"):
            sel = np.flatnonzero(src_part == k)
            s = sources[k]
            if kind == "skin":
                skin = gltf.skins[what]
                prim = originals[k]
                jv = doc.read(prim.attributes.JOINTS_0).astype(np.int64)
                wacc = gltf.accessors[prim.attributes.WEIGHTS_0]
                wv = doc.read(prim.attributes.WEIGHTS_0).astype(np.float64)
                if np.issubdtype(_DTYPE[wacc.componentType], np.integer):
                    wv = wv / np.iinfo(_DTYPE[wacc.componentType]).max
                ibm_all = (doc.read(skin.inverseBindMatrices).astype(np.float64).reshape(-1, 4, 4).transpose(0, 2, 1)
                           if skin.inverseBindMatrices is not None else np.broadcast_to(np.eye(4), (len(skin.joints), 4, 4)))
                vid = src_local[sel].copy()
                cut = cuts.get(k)
                # a vertex copied from the seam takes its kept twin's values (its dominant original vertex)
                if cut is not None and len(cut.vids):
                    nv = len(asset.parts[k].mesh.vertices)
                    vid = np.where(vid >= nv, cut.dominant()[np.clip(vid - nv, 0, None)], vid)
                lut = np.array([joint(skin.joints[j], ibm_all[j]) for j in range(len(skin.joints))])
                joint_rows[sel] = lut[jv[vid]]
                weight_rows[sel] = wv[vid]
                # positions in the skin's bind space: the rest pose's blended skinning matrix undone
                mats = skin_matrices(doc, s.node, prim, world)[vid]
                inv = np.linalg.inv(mats)
                positions[sel] = np.einsum("vij,vj->vi", inv[:, :3, :3], positions[sel]) + inv[:, :3, 3]
                frame[sel] = inv[:, :3, :3]
                # copies along the seam: their kept twin's own bind-space position
                twin = patch.seam_part[sel] == k
                if twin.any() and cut is not None:
                    local = cut.values(doc.read(prim.attributes.POSITION).astype(np.float64))
                    positions[sel[twin]] = local[patch.seam_local[sel][twin]]
                elif twin.any():
                    positions[sel[twin]] = doc.read(prim.attributes.POSITION).astype(np.float64)[patch.seam_local[sel][twin]]
            else:  # rigid: carried by one node (a static part beside moving ones: by its scene root)
                carrier = what if kind == "rigid" else _root_of(s.node if s is not None else 0, par)
                j = joint(carrier, np.linalg.inv(world.get(carrier, np.eye(4))))
                # the slot's bind matrix may be a skin's: positions in the space where it holds
                to_bind = np.linalg.inv(world.get(carrier, np.eye(4)) @ ibms[j])
                positions[sel] = positions[sel] @ to_bind[:3, :3].T + to_bind[:3, 3]
                frame[sel] = to_bind[:3, :3]
                joint_rows[sel, 0] = j
                weight_rows[sel, 0] = 1.0
        weight_rows /= np.maximum(weight_rows.sum(axis=1, keepdims=True), 1e-12)
    pos32 = positions.astype(np.float32)
    attrs = pygltflib.Attributes(POSITION=doc.add_accessor(pos32, bounds=True))
    normals = _unit_normals(positions, patch.faces)
    attrs.NORMAL = doc.add_accessor(normals)
    mat_src = _material_of(gltf, originals.get(patch.material_part))
    material = pygltflib.Material(name="preditor3d_edited_region", doubleSided=mat_src.doubleSided if mat_src else None)
    pbr = pygltflib.PbrMetallicRoughness(baseColorFactor=[1.0, 1.0, 1.0, 1.0])
    src_pbr = mat_src.pbrMetallicRoughness if mat_src is not None else None
    pbr.metallicFactor = 1.0 if src_pbr is None or src_pbr.metallicFactor is None else src_pbr.metallicFactor
    pbr.roughnessFactor = 1.0 if src_pbr is None or src_pbr.roughnessFactor is None else src_pbr.roughnessFactor
    if mat_src is None:
        pbr.metallicFactor = 0.0
    if patch.texture is not None:
        attrs.TEXCOORD_0 = doc.add_accessor(np.stack([patch.uv[:, 0], 1.0 - patch.uv[:, 1]], axis=1)
                                            .astype(np.float32))  # glTF's v runs down
        view = doc.add_view(_png(patch.texture))
        gltf.images.append(pygltflib.Image(bufferView=view, mimeType="image/png", name="preditor3d_edited_region"))
        gltf.samplers.append(pygltflib.Sampler(magFilter=9729, minFilter=9987, wrapS=33071, wrapT=33071))
        gltf.textures.append(pygltflib.Texture(source=len(gltf.images) - 1, sampler=len(gltf.samplers) - 1))
        pbr.baseColorTexture = pygltflib.TextureInfo(index=len(gltf.textures) - 1)
    else:
        lin = np.clip(srgb_to_linear(patch.colors), 0, 1)
        attrs.COLOR_0 = doc.add_accessor(np.concatenate([lin, np.ones((len(lin), 1), np.float32)], 1)
                                         .astype(np.float32))
    if skinned:
        jdtype = np.uint8 if len(joints) < 256 else np.uint16
        attrs.JOINTS_0 = doc.add_accessor(joint_rows.astype(jdtype))
        attrs.WEIGHTS_0 = doc.add_accessor(weight_rows)
    morph = _patch_targets(asset, patch, doc, sources, originals, cuts, src_part, src_local, frame, world)
    material.pbrMetallicRoughness = pbr
    gltf.materials.append(material)
    idx_dtype = np.uint16 if len(positions) < 65535 else np.uint32
    indices = doc.add_accessor(patch.faces.reshape(-1).astype(idx_dtype), target=ELEMENT_ARRAY_BUFFER, type_="SCALAR")
    prim = pygltflib.Primitive(attributes=attrs, indices=indices, material=len(gltf.materials) - 1, mode=4)
    patch_mesh = pygltflib.Mesh(name="preditor3d_edited_region", primitives=[prim])
    if morph is not None:
        prim.targets, patch_mesh.weights, names, morph_node = morph
        if names is not None:
            patch_mesh.extras = {"targetNames": names}
    gltf.meshes.append(patch_mesh)
    node = pygltflib.Node(name=PATCH_NODE, mesh=len(gltf.meshes) - 1,
                          extras={"preditor3d": {"edited_region": True}})
    if morph is not None:
        if morph_node in doc.node_weights and len(doc.node_weights[morph_node]) == len(prim.targets):
            doc.node_weights[len(gltf.nodes)] = list(doc.node_weights[morph_node])
        # the clips that play the source's shape keys play the patch's too (the same samplers)
        for anim in gltf.animations:
            for ch in list(anim.channels):
                if ch.target is not None and ch.target.node == morph_node and ch.target.path == "weights":
                    anim.channels.append(pygltflib.AnimationChannel(
                        sampler=ch.sampler, target=pygltflib.AnimationChannelTarget(node=len(gltf.nodes),
                                                                                    path="weights")))
    if skinned:
        ibm = np.stack(ibms).transpose(0, 2, 1).reshape(-1, 16).astype(np.float32)
        ibm_acc = doc.add_accessor(ibm, target=None, type_="MAT4")
        gltf.skins.append(pygltflib.Skin(name="preditor3d_edited_region", joints=joints, inverseBindMatrices=ibm_acc))
        node.skin = len(gltf.skins) - 1
    gltf.nodes.append(node)
    if parent is not None:
        gltf.nodes[parent].children = list(gltf.nodes[parent].children or []) + [len(gltf.nodes) - 1]
    else:
        if not gltf.scenes:
            gltf.scenes.append(pygltflib.Scene(nodes=[]))
            gltf.scene = 0
        gltf.scenes[gltf.scene or 0].nodes.append(len(gltf.nodes) - 1)
    return {"patch_skinned": skinned, "patch_node": len(gltf.nodes) - 1, "patch_joints": len(joints),
            "patch_parent": parent, "patch_targets": 0 if morph is None else len(morph[0])}


def _as_float(doc: Document, index: int) -> np.ndarray:
    """An accessor's values as float64, normalized integers (quantized data) scaled to [-1, 1] / [0, 1]."""
    acc = doc.gltf.accessors[index]
    v = doc.read(index)
    dtype = np.dtype(_DTYPE[acc.componentType])
    out = v.astype(np.float64)
    if acc.normalized and np.issubdtype(dtype, np.integer):
        out = np.maximum(out / np.iinfo(dtype).max, -1.0)
    return out


def _target_names(mesh) -> list | None:
    names = mesh.extras.get("targetNames") if isinstance(mesh.extras, dict) else None
    return list(names) if isinstance(names, list) else None


def _patch_targets(asset: Asset, patch, doc: Document, sources: list, originals: dict, cuts: dict,
                   src_part: np.ndarray, src_local: np.ndarray, frame: np.ndarray, world: dict):
    """Morph targets for the patch, so the input's shape keys move the edited region too: (targets, the
    mesh's default weights, its ``extras.targetNames``, the node whose weights the clips animate), or
    None when no part the patch comes from has any.

    Each patch vertex takes the delta of its source vertex (``patch.source``, the vertex its skin comes
    from; a copy along the seam takes its kept twin's own, interpolated delta, so the seam stays closed
    under every target), turned from the input's frame into the patch's (``frame``, the linear part of
    what its position went through; normal deltas by the inverse transpose). The targets are those of
    the input mesh most patch vertices come from, among meshes that have targets; other meshes with the
    same number of targets (and the same names, where both name them) lend their deltas too, meshes with
    a different count or other names do not (their vertices of the patch keep a zero delta): a mesh's
    targets mean nothing to another one's."""
    gltf = doc.gltf
    has = {k: len(originals[k].targets) for k in set(src_part.tolist())
           if k in originals and originals[k].targets}
    if not has:
        return None
    count = np.bincount(src_part, minlength=len(asset.parts))
    votes: dict[int, int] = {}
    for k in has:
        votes[sources[k].mesh] = votes.get(sources[k].mesh, 0) + int(count[k])
    chosen = max(votes, key=votes.get)
    n_targets = has[next(k for k in has if sources[k].mesh == chosen)]  # one count per mesh (glTF rule)
    names = _target_names(gltf.meshes[chosen])
    lend = [k for k in has if has[k] == n_targets and (sources[k].mesh == chosen or names is None or
            _target_names(gltf.meshes[sources[k].mesh]) in (None, names))]
    nv = len(patch.vertices)
    pos_d = np.zeros((n_targets, nv, 3))
    nrm_d = np.zeros((n_targets, nv, 3))
    with_normal = [False] * n_targets
    for k in lend:
        sel = np.flatnonzero(src_part == k)
        s, prim, cut = sources[k], originals[k], cuts.get(k)
        node = gltf.nodes[s.node]
        if node.skin is not None and prim.attributes.JOINTS_0 is not None and prim.attributes.WEIGHTS_0 is not None:
            place = skin_matrices(doc, s.node, prim, world)[src_local[sel], :3, :3]  # the asset's rest pose
        else:
            place = np.broadcast_to(world.get(s.node, np.eye(4))[:3, :3], (len(sel), 3, 3))
        to_patch = np.einsum("vij,vjk->vik", frame[sel], place)
        normal_map = np.linalg.pinv(to_patch).transpose(0, 2, 1)
        twin = (patch.seam_part[sel] == k) & (patch.seam_local[sel] >= 0) if patch.seam_part is not None else \
            np.zeros(len(sel), bool)
        for t, target in enumerate(prim.targets):
            items = target if isinstance(target, dict) else target.__dict__
            for name, into, linear in (("POSITION", pos_d, to_patch), ("NORMAL", nrm_d, normal_map)):
                if items.get(name) is None:
                    continue
                d = _as_float(doc, items[name])[:, :3]
                rows = d[src_local[sel]]
                if twin.any():
                    full = cut.values(d) if cut is not None else d
                    rows[twin] = full[patch.seam_local[sel][twin]]
                into[t, sel] = np.einsum("vij,vj->vi", linear, rows)
                with_normal[t] |= name == "NORMAL"
    targets = []
    for t in range(n_targets):
        entry = {"POSITION": doc.add_accessor(pos_d[t].astype(np.float32), bounds=True)}
        if with_normal[t]:
            entry["NORMAL"] = doc.add_accessor(nrm_d[t].astype(np.float32))
        targets.append(entry)
    weights = gltf.meshes[chosen].weights
    weights = [float(w) for w in weights] if weights and len(weights) == n_targets else None
    node = sources[max((k for k in has if sources[k].mesh == chosen), key=lambda k: int(count[k]))].node
    return targets, weights, names if names is not None and len(names) == n_targets else None, node


def split_by_motion(asset: Asset, patch, motion: dict, v_off: np.ndarray):
    """The patch with its vertices duplicated where faces that move differently meet: each face moves
    with the parts most of its corners come from, and a corner shared with a face that moves otherwise
    gets a copy there, skinned like the nearest vertex of such a part. At rest nothing moves (the copies
    lie on each other); in motion the pieces part like the input's own separate parts do, instead of
    stretching triangles between bones."""
    import dataclasses

    from scipy.spatial import cKDTree

    kinds = {m: i for i, m in enumerate(dict.fromkeys(motion.values()))}
    group_of_part = np.array([kinds[motion[k]] for k in range(len(asset.parts))])
    part = np.searchsorted(v_off, patch.source, side="right") - 1
    vg = group_of_part[part]
    faces = np.asarray(patch.faces)
    cg = vg[faces]
    fg = np.where(cg[:, 1] == cg[:, 2], cg[:, 1], cg[:, 0])
    need = cg != fg[:, None]
    if not need.any():
        return patch
    key = faces[need] * len(kinds) + np.broadcast_to(fg[:, None], faces.shape)[need]
    uniq, inv = np.unique(key, return_inverse=True)
    old, grp = uniq // len(kinds), uniq % len(kinds)
    n = len(patch.vertices)
    faces = faces.copy()
    faces[need] = n + inv.ravel()
    source = patch.source[old].copy()
    for g in np.unique(grp):
        parts = np.flatnonzero(group_of_part == g)
        ids = np.concatenate([np.arange(v_off[k], v_off[k + 1]) for k in parts])
        pts = np.concatenate([np.asarray(asset.parts[k].mesh.vertices) for k in parts])
        sel = grp == g
        source[sel] = ids[cKDTree(pts).query(patch.vertices[old[sel]])[1]]

    def grow(a):
        return None if a is None else np.concatenate([a, a[old]])

    return dataclasses.replace(patch, vertices=grow(patch.vertices), faces=faces, uv=grow(patch.uv),
                               colors=grow(patch.colors), source=np.concatenate([patch.source, source]),
                               seam=np.concatenate([patch.seam, np.zeros(len(old), bool)]),
                               seam_part=np.concatenate([patch.seam_part, np.full(len(old), -1)]),
                               seam_local=np.concatenate([patch.seam_local, np.full(len(old), -1)]))


def _unit_normals(positions: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit vertex normals (area-weighted); a vertex whose faces have no area takes its nearest
    neighbour's, so every normal is a unit vector as glTF requires."""
    from scipy.spatial import cKDTree

    fn = np.cross(positions[faces[:, 1]] - positions[faces[:, 0]], positions[faces[:, 2]] - positions[faces[:, 0]])
    n = np.zeros_like(positions)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    length = np.linalg.norm(n, axis=1)
    good = length > 1e-12 * max(float(length.max()), 1e-300)
    if not good.any():
        n[:] = (0.0, 1.0, 0.0)
    else:
        n[good] /= length[good, None]
        if (~good).any():
            n[~good] = n[good][cKDTree(positions[good]).query(positions[~good])[1]]
    return n.astype(np.float32)


def skin_matrices(doc: Document, node_index: int, prim, world: dict[int, np.ndarray]) -> np.ndarray:
    """(V,4,4): each vertex's blended skinning matrix sum_k w_k · world(joint_k) · inverseBind_k."""
    g = doc.gltf
    skin = g.skins[g.nodes[node_index].skin]
    j = doc.read(prim.attributes.JOINTS_0).astype(np.int64)
    w = doc.read(prim.attributes.WEIGHTS_0).astype(np.float64)
    wt = _DTYPE[g.accessors[prim.attributes.WEIGHTS_0].componentType]
    if np.issubdtype(wt, np.integer):
        w = w / np.iinfo(wt).max
    ibm = (doc.read(skin.inverseBindMatrices).astype(np.float64).reshape(-1, 4, 4).transpose(0, 2, 1)
           if skin.inverseBindMatrices is not None else np.broadcast_to(np.eye(4), (len(skin.joints), 4, 4)))
    mats = np.stack([world.get(skin.joints[k], np.eye(4)) @ ibm[k] for k in range(len(skin.joints))])
    return np.einsum("vk,vkij->vij", w, mats[j])


def rest_pose_parts(path: Path, parts: list) -> list:
    """Parts of a glTF as a viewer shows them at rest: skinned meshes moved by their skin (trimesh places
    them with their node's transform, which the glTF spec says skinned meshes ignore). Parts that are not
    skinned come back as they are."""
    from .asset import Part
    from .meshfiles import gltf_json

    if not (gltf_json(Path(path)) or {}).get("skins"):
        return parts
    doc = read_document(path)
    g = doc.gltf
    world = world_matrices(g)
    out = list(parts)
    for k, src in enumerate(part_sources(None, doc, parts=parts)):
        if src is None or g.nodes[src.node].skin is None:
            continue
        prim = g.meshes[src.mesh].primitives[src.primitive]
        if prim.attributes.JOINTS_0 is None or prim.attributes.WEIGHTS_0 is None:
            continue
        v = doc.read(prim.attributes.POSITION).astype(np.float64)
        m = skin_matrices(doc, src.node, prim, world)
        posed = np.einsum("vij,vj->vi", m[:, :3, :3], v) + m[:, :3, 3]
        mesh = copy_mesh(parts[k].mesh)
        mesh.vertices = posed
        out[k] = Part(parts[k].name, mesh)
    return out


def scene_meshes(doc: Document, world: dict[int, np.ndarray] | None = None) -> list:
    """Every triangle primitive of the default scene as a trimesh mesh posed by ``world`` (node world
    matrices; default: the rest pose), skinned meshes by linear blend skinning, as a viewer shows them."""
    import trimesh

    g = doc.gltf
    world = world or world_matrices(g)
    out = []
    for n, m in world.items():
        node = g.nodes[n]
        if node.mesh is None:
            continue
        for prim in g.meshes[node.mesh].primitives:
            if prim.mode not in (None, 4) or prim.attributes.POSITION is None:
                continue
            v = doc.read(prim.attributes.POSITION).astype(np.float64)
            f = (doc.read(prim.indices).astype(np.int64).reshape(-1, 3) if prim.indices is not None
                 else np.arange(len(v)).reshape(-1, 3))
            if node.skin is not None and prim.attributes.JOINTS_0 is not None:
                mats = skin_matrices(doc, n, prim, world)
                v = np.einsum("vij,vj->vi", mats[:, :3, :3], v) + mats[:, :3, 3]
            else:
                v = v @ m[:3, :3].T + m[:3, 3]
            out.append(trimesh.Trimesh(v, f, process=False))
    return out


def _root_of(node: int, par: dict[int, int]) -> int:
    while node in par:
        node = par[node]
    return node


def _material_of(gltf, prim):
    return gltf.materials[prim.material] if prim is not None and prim.material is not None else None


# ---------------------------------------------------------------------------------------------- writing
def _restore_empty(orig, new) -> None:
    """Put back into ``new`` the empty values (``{}``, ``[]``) of ``orig`` that pygltflib leaves out when
    it writes (in the user's extras, say), wherever the two have the same shape."""
    if isinstance(orig, dict) and isinstance(new, dict):
        for key, value in orig.items():
            if key not in new:
                if isinstance(value, (dict, list)) and not value:
                    new[key] = copy.deepcopy(value)
            else:
                _restore_empty(value, new[key])
    elif isinstance(orig, list) and isinstance(new, list):
        for a, b in zip(orig, new):
            _restore_empty(a, b)


def document_bytes(doc: Document, out: Path) -> dict[str, bytes]:
    """The document written as ``out``: {file name: bytes} (.glb: one file; .gltf: JSON + ``<stem>.bin``)."""
    import json
    import struct

    gltf = doc.gltf
    gltf.buffers[0].byteLength = len(doc.blob)
    glb = out.suffix.lower() == ".glb"
    gltf.buffers[0].uri = None if glb else f"{out.stem}.bin"
    data = json.loads(gltf.gltf_to_json(separators=(",", ":"), indent=None))
    if doc.source_json is not None:
        _restore_empty(doc.source_json, data)
    for k, weights in doc.node_weights.items():
        data["nodes"][k]["weights"] = list(weights)
    text = json.dumps(data, separators=(",", ":"), ensure_ascii=False, allow_nan=False).encode("utf-8")
    if not glb:
        return {out.name: text, f"{out.stem}.bin": bytes(doc.blob)}
    text += b" " * ((-len(text)) % 4)
    blob = bytes(doc.blob) + b"\0" * ((-len(doc.blob)) % 4)
    body = struct.pack("<I4s", len(text), b"JSON") + text + struct.pack("<I4s", len(blob), b"BIN\0") + blob
    return {out.name: struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body}


def write_result(asset: Asset, assembled, out: str | Path) -> list[Path]:
    """Write an edit's result to ``out`` and return the files written (all in ``out``'s folder, each
    atomically; never over the input or its companion files). A glTF/GLB input written as .glb/.gltf is
    its own document with only the touched primitives changed and the patch on a new node; other inputs
    or formats go through trimesh (OBJ + MTL + textures, PLY, GLB)."""
    from .asset import write_files, write_scene
    from .meshfiles import MeshFileError, check_representable, companions

    out = Path(out)
    suffix = out.suffix.lower()
    if asset.path is not None:
        from .safeio import same_file

        for inp in [asset.path, *companions(asset.path)]:
            if same_file(out, inp) or any(same_file(out.parent / f"{out.stem}{s}", inp) for s in (".bin", ".mtl")):
                raise MeshError(f"the output {out.name} would overwrite the input {inp.name}; choose another name")
    in_gltf = asset.path is not None and asset.path.suffix.lower() in GLTF_SUFFIXES
    if suffix in GLTF_SUFFIXES and in_gltf and "decoded" not in assembled:
        doc = read_document(asset.path)
        edit_document(asset, assembled, doc)
        try:
            check_representable(np.asarray(assembled.patch.vertices) if getattr(assembled, "patch", None) is not None
                                else np.zeros((0, 3)), ".glb", what="the result's patch")
        except MeshFileError as exc:
            raise MeshError(str(exc)) from None
        files = document_bytes(doc, out)
    elif suffix == ".gltf":
        raise MeshError("a .gltf output needs a glTF or GLB input; write .glb for this one")
    else:
        return write_scene(dict(assembled), out)
    return write_files(files, out.parent)


def summary_of(path: Path) -> dict:
    """Counts of a written glTF document (nodes, meshes, skins, animations, materials), for reports."""
    doc = read_document(path)
    g = doc.gltf
    return {"nodes": len(g.nodes), "meshes": len(g.meshes), "skins": len(g.skins), "animations": len(g.animations),
            "materials": len(g.materials), "textures": len(g.textures), "images": len(g.images)}


__all__ = ["Document", "DocumentError", "Source", "default_suffix", "document_bytes", "edit_document",
           "part_sources", "read_document", "scene_meshes", "summary_of", "world_matrices", "write_result"]
