"""The user's glTF document kept whole: an edit changes only the primitives it touches (their kept
triangles bit for bit as stored), adds the patch on a new node, and keeps nodes, skins, animations, morph
targets and materials; the patch moves with the rig; OBJ/PLY inputs are written back as OBJ/PLY."""

from __future__ import annotations

import copy
import json
import struct

import numpy as np
import pytest
import trimesh
from conftest import BUNDLED, CHARACTER, COW

from preditor3d.asset import MeshError, Part, asset_from_parts, load_asset
from preditor3d.document import (
    PATCH_NODE,
    default_suffix,
    part_sources,
    read_document,
    world_matrices,
    write_result,
)
from preditor3d.extract import ExtractConfig, assemble
from preditor3d.fields import from_mesh
from preditor3d.types import Field, GridSpec

ROBOT = BUNDLED / "robot" / "RobotExpressive.glb"


def notch_edit(path, part: str, resolution: int = 48, size: int = 8, config: ExtractConfig = ExtractConfig(patch_colors="texture", seamless=True, simplify=True),
               asset=None, on_surface: bool = False):
    """A local edit of a real mesh: a cube of ``size`` voxels emptied at the top corner of ``part``'s box
    (``on_surface``: at its vertex farthest along +x+y+z)."""
    asset = asset or load_asset(path)
    spec = GridSpec.unit(resolution)
    field = from_mesh(asset, spec)
    k = asset.part_names.index(part)
    pts = asset.vertices[asset.faces[asset.face_part == k]].reshape(-1, 3)
    at = pts[np.argmax(pts.sum(axis=1))][None] if on_surface else pts.max(axis=0, keepdims=True)
    idx = spec.to_index(at)[0]
    sdf = field.sdf.copy()
    lo = np.maximum(idx - size // 2, 0)
    sdf[tuple(slice(a, a + size) for a in lo)] = field.trunc
    meshes, _ = assemble(asset, Field(spec, sdf, field.color, field.trunc), field, config=config)
    return asset, meshes


@pytest.fixture(scope="module")
def robot_head(tmp_path_factory):
    asset, meshes = notch_edit(ROBOT, "Head_3")
    out = tmp_path_factory.mktemp("robot") / "robot-edited.glb"
    written = write_result(asset, meshes, out)
    return asset, meshes, written


@pytest.fixture(scope="module")
def robot_hand(tmp_path_factory):
    asset, meshes = notch_edit(ROBOT, "HandR_1", resolution=64, size=6, on_surface=True)
    out = tmp_path_factory.mktemp("hand") / "robot-hand.glb"
    return asset, meshes, write_result(asset, meshes, out)


def accessor_data(doc, index):
    return None if index is None else doc.read(index)


def posed(gltf, joint_name: str, angle: float = 0.6) -> dict[int, np.ndarray]:
    """World matrices with one joint turned by ``angle`` about its local x axis (a frame of some motion)."""
    g = copy.deepcopy(gltf)
    n = next(i for i, node in enumerate(g.nodes) if node.name == joint_name)
    node = g.nodes[n]
    q = np.array(node.rotation if node.rotation is not None else [0, 0, 0, 1.0])
    turn = np.array([np.sin(angle / 2), 0, 0, np.cos(angle / 2)])
    x1, y1, z1, w1 = q
    x2, y2, z2, w2 = turn
    node.rotation = [w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2, w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                     w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2, w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2]
    return world_matrices(g)


def skinned(doc, node_index: int, world: dict[int, np.ndarray]) -> np.ndarray:
    """Positions of a skinned node's mesh under the world matrices ``world`` (linear blend skinning)."""
    g = doc.gltf
    node = g.nodes[node_index]
    prim = g.meshes[node.mesh].primitives[0]
    skin = g.skins[node.skin]
    v = doc.read(prim.attributes.POSITION).astype(np.float64)
    j = doc.read(prim.attributes.JOINTS_0).astype(np.int64)
    w = doc.read(prim.attributes.WEIGHTS_0).astype(np.float64)
    ibm = doc.read(skin.inverseBindMatrices).astype(np.float64).reshape(-1, 4, 4).transpose(0, 2, 1)
    mats = np.stack([world[skin.joints[k]] @ ibm[k] for k in range(len(skin.joints))])
    vh = np.concatenate([v, np.ones((len(v), 1))], axis=1)
    out = np.einsum("vk,vkij,vj->vi", w, mats[j], vh)
    return out[:, :3]


def test_the_robot_keeps_its_rig_animations_and_untouched_data(robot_head):
    asset, meshes, written = robot_head
    assert [p.name for p in written] == ["robot-edited.glb"]
    before, after = read_document(ROBOT), read_document(written[0])
    g0, g1 = before.gltf, after.gltf
    assert len(g1.skins) == len(g0.skins) == 4 and len(g1.animations) == len(g0.animations) == 14
    assert len(g1.nodes) == len(g0.nodes) + 1 and g1.nodes[-1].name == PATCH_NODE
    patch = len(g1.nodes) - 1
    heads = {i for i, n in enumerate(g0.nodes) if n.name.startswith("Head_") and n.mesh is not None}
    for a0, a1 in zip(g0.animations, g1.animations):
        # one channel more: the face's shape-key clip plays the patch's shape keys, with the same sampler
        assert a0.name == a1.name and len(a1.channels) == len(a0.channels) + 1
        new = a1.channels[-1]
        olds = {c.sampler for c in a0.channels if c.target.node in heads and c.target.path == "weights"}
        assert (new.target.node, new.target.path) == (patch, "weights") and new.sampler in olds
    for n0, n1 in zip(g0.nodes, g1.nodes):
        # the patch hangs beside the head's parts, under their own parent; nothing else moves
        children = [c for c in (n1.children or []) if c != patch] or n0.children
        assert (n0.name, n0.children, n0.translation, n0.rotation, n0.scale, n0.skin, n0.extras) == \
               (n1.name, children, n1.translation, n1.rotation, n1.scale, n1.skin, n1.extras)
    assert [n.name for n in g1.nodes if patch in (n.children or [])] == ["Head_1"]
    assert len(g1.materials) == len(g0.materials) + 1
    touched = {part_sources(asset, before)[k].node for k in meshes.cuts}
    assert touched and touched <= {n for n, node in enumerate(g0.nodes) if node.name.startswith("Head_")}
    for n, (n0, n1) in enumerate(zip(g0.nodes, g1.nodes)):
        if n0.mesh is None:
            continue
        p0, p1 = g0.meshes[n0.mesh].primitives[0], g1.meshes[n1.mesh].primitives[0]
        assert len(p0.targets or []) == len(p1.targets or [])  # morph targets kept, also where cut
        if n not in touched:  # untouched: the very same data
            for name, idx in p0.attributes.__dict__.items():
                a, b = accessor_data(before, idx), accessor_data(after, getattr(p1.attributes, name))
                assert (a is None and b is None) or np.array_equal(a, b)
            assert np.array_equal(before.read(p0.indices), after.read(p1.indices))


def test_cut_primitives_keep_their_triangles_bit_for_bit(robot_head):
    asset, meshes, written = robot_head
    before, after = read_document(ROBOT), read_document(written[0])
    sources = part_sources(asset, before)
    for k, cut in meshes.cuts.items():
        s = sources[k]
        p0 = before.gltf.meshes[s.mesh].primitives[0]
        p1 = after.gltf.meshes[after.gltf.nodes[s.node].mesh].primitives[0]

        def corner_rows(doc, prim):
            cols = [doc.read(i).view(np.uint8).reshape(-1, doc.read(i).dtype.itemsize * doc.read(i).shape[1])
                    for i in (prim.attributes.POSITION, prim.attributes.NORMAL)]
            rows = np.concatenate(cols, axis=1)
            f = doc.read(prim.indices).astype(np.int64).reshape(-1, 3)
            return {rows[t].tobytes() for t in f}, f, rows

        old, f0, rows0 = corner_rows(before, p0)
        new, f1, _ = corner_rows(after, p1)
        kept_whole = {rows0[t].tobytes() for t in f0[cut.whole]}
        assert kept_whole <= new  # every untouched triangle is there with the input's own bytes
        assert len(f1) == cut.whole.sum() + len(cut.faces)
        # the morph targets were cut with the same vertices
        for t0, t1 in zip(p0.targets, p1.targets):
            assert after.read(t1["POSITION"]).shape[0] == after.read(p1.attributes.POSITION).shape[0]


def test_the_patch_moves_with_the_bone_that_carries_the_head(robot_head):
    """The head's parts are rigid children of one node under the Head bone: the patch is their sibling
    (no skin of its own), so it turns exactly as they do."""
    asset, meshes, written = robot_head
    doc = read_document(written[0])
    g = doc.gltf
    patch_node = len(g.nodes) - 1
    assert g.nodes[patch_node].skin is None and len(g.skins) == 4
    local = doc.read(g.meshes[g.nodes[patch_node].mesh].primitives[0].attributes.POSITION).astype(np.float64)
    rest = world_matrices(g)
    n = len(meshes.patch.vertices)

    def placed(world):
        m = world[patch_node]
        return (local @ m[:3, :3].T + m[:3, 3])[:n]

    np.testing.assert_allclose(placed(rest), meshes.patch.vertices, atol=2e-6)
    # turn the head: the patch follows the parts under "Head" exactly
    moved = posed(g, "Head")
    head4 = next(i for i, n in enumerate(g.nodes) if n.name == "Head_4")
    expected = (moved[head4] @ np.linalg.inv(rest[head4]) @ np.c_[meshes.patch.vertices, np.ones(len(meshes.patch.vertices))].T).T[:, :3]
    assert meshes.patch.seam.sum() > 10
    np.testing.assert_allclose(placed(moved), expected, atol=2e-6)
    assert np.abs(placed(moved) - meshes.patch.vertices).max() > 1e-3  # it really moved


def test_a_skinned_part_gives_its_joints_and_weights_to_the_patch(robot_hand):
    asset, meshes, written = robot_hand
    doc = read_document(written[0])
    g = doc.gltf
    hand = next(i for i, n in enumerate(g.nodes) if n.name == "HandR_1")
    patch_node = len(g.nodes) - 1
    joints = {g.nodes[j].name for j in g.skins[g.nodes[patch_node].skin].joints}
    assert joints <= {g.nodes[j].name for j in g.skins[g.nodes[hand].skin].joints} and joints
    w = doc.read(g.meshes[g.nodes[patch_node].mesh].primitives[0].attributes.WEIGHTS_0)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-6)
    # under a pose, seam copies land exactly on their kept twins of the hand (the seam stays closed)
    moved = posed(g, sorted(joints)[0])
    kept = skinned(doc, hand, moved)
    offsets = np.cumsum([0] + [len(p.mesh.vertices) for p in asset.parts])
    of_hand = (np.searchsorted(offsets, meshes.patch.source, side="right") - 1) == asset.part_names.index("HandR_1")
    got = skinned(doc, patch_node, moved)[:len(of_hand)][meshes.patch.seam & of_hand]
    d = np.linalg.norm(got[:, None] - kept[None], axis=2).min(axis=1)
    scale = np.ptp(kept, axis=0).max()
    assert len(d) > 5 and d.max() < 1e-5 * scale


def test_character_document_keeps_materials_and_gets_a_pbr_patch(tmp_path):
    asset, meshes = notch_edit(CHARACTER, "antenna")
    written = write_result(asset, meshes, tmp_path / "character-edited.glb")
    doc = read_document(written[0])
    g0 = read_document(CHARACTER).gltf
    g = doc.gltf
    assert len(g.images) == len(g0.images) + 1 and len(g.textures) == len(g0.textures) + 1
    mat = g.materials[-1]
    src = g0.materials[g0.meshes[g0.nodes[part_sources(asset, read_document(CHARACTER))[meshes.patch.material_part]
                                             .node].mesh].primitives[0].material]
    assert mat.pbrMetallicRoughness.metallicFactor == (src.pbrMetallicRoughness.metallicFactor
                                                       if src.pbrMetallicRoughness.metallicFactor is not None else 1.0)
    assert mat.pbrMetallicRoughness.baseColorTexture.index == len(g.textures) - 1
    # the animated node that carries the antenna (no skin's joint) carries the patch as its child
    patch_node = len(g.nodes) - 1
    parent = next(i for i, n in enumerate(g.nodes) if patch_node in (n.children or []))
    assert g.nodes[parent].name in {n.name for n in g0.nodes} and g.nodes[patch_node].skin is None
    world = world_matrices(g)
    pos = doc.read(g.meshes[g.nodes[patch_node].mesh].primitives[0].attributes.POSITION).astype(np.float64)
    np.testing.assert_allclose((pos @ world[patch_node][:3, :3].T + world[patch_node][:3, 3])[:len(meshes.patch.vertices)],
                               meshes.patch.vertices, atol=1e-5)
    back = load_asset(written[0])
    assert sorted(back.part_names) == sorted(list(meshes)[:-1] + [PATCH_NODE])
    assert {len(p.mesh.faces) for p in back.parts if p.name == PATCH_NODE} == {len(meshes.patch.faces)}


def test_a_still_document_gets_the_patch_on_a_root_node(tmp_path):
    duck = BUNDLED / "duck" / "Duck.glb"
    asset, meshes = notch_edit(duck, load_asset(duck).part_names[0], resolution=32, on_surface=True)
    assert meshes.patch is not None
    g = read_document(write_result(asset, meshes, tmp_path / "duck.glb")[0]).gltf
    assert g.nodes[-1].name == PATCH_NODE and g.nodes[-1].skin is None
    assert len(g.nodes) - 1 in g.scenes[g.scene or 0].nodes and len(g.skins) == 0


def test_gltf_output_is_json_and_bin_and_vertex_colours_need_no_texture(tmp_path):
    asset, meshes = notch_edit(CHARACTER, "antenna", config=ExtractConfig(patch_colors="vertex", seamless=True, simplify=True))
    written = write_result(asset, meshes, tmp_path / "out.gltf")
    assert [p.name for p in written] == ["out.gltf", "out.bin"]
    doc = read_document(written[0])
    assert doc.gltf.buffers[0].byteLength == len(doc.blob)
    prim = doc.gltf.meshes[doc.gltf.nodes[-1].mesh].primitives[0]
    assert prim.attributes.COLOR_0 is not None and prim.attributes.TEXCOORD_0 is None
    assert len(doc.gltf.images) == len(read_document(CHARACTER).gltf.images)


@pytest.mark.parametrize("tag", ["o", "g"])
def test_an_obj_keeps_its_objects_and_groups_by_name(tmp_path, tag):
    """Objects (``o``) or groups (``g``) of an OBJ are parts with their names, and an edit of one writes
    the others back under their own names, with their own vertices."""
    from preditor3d.extract.output import PATCH_NAME

    box = trimesh.creation.box(extents=[1.0, 0.6, 1.0])
    hat = trimesh.creation.cone(radius=0.3, height=0.4)
    hat.apply_translation([0.0, 0.3, 0.0])
    lines = []
    for name, m, off in (("Body", box, 0), ("Hat", hat, len(box.vertices))):
        lines.append(f"{tag} {name}")
        lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in m.vertices]
        lines += [f"f {a + 1 + off} {b + 1 + off} {c + 1 + off}" for a, b, c in m.faces]
    src = tmp_path / "figure.obj"
    src.write_text("\n".join(lines) + "\n")
    asset = load_asset(src)
    assert sorted(asset.part_names) == ["Body", "Hat"]
    asset, meshes = notch_edit(src, "Hat", resolution=40, asset=asset, on_surface=True)
    assert len(meshes[PATCH_NAME].faces) > 0, {k: len(m.faces) for k, m in meshes.items()}
    out = write_result(asset, meshes, tmp_path / "figure-edited.obj")[0]
    names = [line.split(maxsplit=1)[1] for line in out.read_text().splitlines() if line.startswith(("o ", "g "))]
    assert sorted(names) == sorted(["Body", "Hat", PATCH_NAME])
    back = load_asset(out)
    body = back.parts[back.part_names.index("Body")].mesh
    np.testing.assert_allclose(np.sort(body.vertices, axis=0), np.sort(box.vertices, axis=0), atol=1e-6)


def test_obj_and_ply_inputs_are_written_back_in_their_own_format(tmp_path):
    assert default_suffix(COW) == ".obj" and default_suffix(ROBOT) == ".glb"
    asset, meshes = notch_edit(COW, load_asset(COW).part_names[0], resolution=40)
    written = write_result(asset, meshes, tmp_path / "cow-edited.obj")
    assert {p.suffix for p in written} >= {".obj", ".mtl", ".png"}
    back = load_asset(written[0])
    assert len(back.faces) == sum(len(m.faces) for m in meshes.values())
    # the kept vertices read back as they were (OBJ text with the digits the input had)
    orig = {tuple(v) for v in np.round(load_asset(COW).parts[0].mesh.vertices, 6)}
    got = {tuple(v) for v in np.round(back.parts[0].mesh.vertices, 6)}
    assert len(orig & got) > 0.9 * len(orig)
    ply_in = tmp_path / "ball.ply"
    ball = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    ply_in.write_bytes(trimesh.exchange.ply.export_ply(ball))
    asset = load_asset(ply_in)
    asset, meshes = notch_edit(ply_in, asset.part_names[0], resolution=32, asset=asset)
    assert default_suffix(ply_in) == ".ply"
    written = write_result(asset, meshes, tmp_path / "ball-edited.ply")
    assert [p.name for p in written] == ["ball-edited.ply"]
    assert len(load_asset(written[0]).faces) == sum(len(m.faces) for m in meshes.values())


def test_bad_outputs_are_refused_in_one_line_and_write_nothing(tmp_path):
    asset, meshes = notch_edit(COW, load_asset(COW).part_names[0], resolution=32)
    with pytest.raises(MeshError, match="needs a glTF or GLB input") as exc:
        write_result(asset, meshes, tmp_path / "cow.gltf")
    assert "\n" not in str(exc.value)
    with pytest.raises(MeshError, match="would overwrite the input"):
        write_result(asset, meshes, COW)
    assert not list(tmp_path.iterdir())
    plain = asset_from_parts([Part("p", p.mesh) for p in asset.parts])  # no file behind it: through trimesh
    assert write_result(plain, dict(meshes), tmp_path / "x.glb") == [tmp_path / "x.glb"]


# ------------------------------------------------------------------------------------- morph targets
def morph_document(path, animated: bool = False):
    """A still glTF of two spheres, each mesh with 2 named morph targets (POSITION + NORMAL, POSITION only):
    "Shape" under a rotated, non-uniformly scaled node, "Other" (untouched by the edit) off to the side.
    ``animated``: the nodes carry their own weights (``node.weights``) and a clip plays Shape's."""
    import pygltflib

    ball = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    v = np.asarray(ball.vertices, np.float32)
    n = np.asarray(ball.vertex_normals, np.float32)
    f = np.asarray(ball.faces, np.uint16).reshape(-1)
    deltas = [(0.2 * v, 0.1 * n[:, [1, 2, 0]]), (np.c_[np.zeros(len(v)), 0.3 * v[:, 0], 0.1 * v[:, 2] ** 2], None)]
    blob, views, accessors = bytearray(), [], []

    def add(arr, target, bounds=False, scalar=False):
        views.append(pygltflib.BufferView(buffer=0, byteOffset=len(blob), byteLength=arr.nbytes, target=target))
        blob.extend(arr.astype(arr.dtype).tobytes())
        blob.extend(b"\0" * ((-len(blob)) % 4))
        acc = pygltflib.Accessor(bufferView=len(views) - 1, componentType=5123 if scalar else 5126, count=len(arr),
                                 type="SCALAR" if scalar or arr.ndim == 1 else "VEC3")
        if bounds:
            acc.min, acc.max = np.atleast_1d(arr.min(axis=0)).tolist(), np.atleast_1d(arr.max(axis=0)).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    meshes = []
    for name, scale in (("Shape", 1.0), ("Other", 0.5)):
        attrs = pygltflib.Attributes(POSITION=add(v * scale, ARRAY, bounds=True), NORMAL=add(n, ARRAY))
        targets = []
        for dp, dn in deltas:
            t = {"POSITION": add((dp * scale).astype(np.float32), ARRAY, bounds=True)}
            if dn is not None:
                t["NORMAL"] = add(dn.astype(np.float32), ARRAY)
            targets.append(t)
        prim = pygltflib.Primitive(attributes=attrs, indices=add(f, 34963, scalar=True), targets=targets, mode=4)
        meshes.append(pygltflib.Mesh(name=name, primitives=[prim], weights=[0.25, 0.0],
                                     extras={"targetNames": [f"{name}_grow", f"{name}_lean"]}))
    nodes = [pygltflib.Node(name="Shape", mesh=0, rotation=[0.0, 0.0, float(np.sin(0.3)), float(np.cos(0.3))],
                            scale=[2.0, 1.0, 1.5]),
             pygltflib.Node(name="Other", mesh=1, translation=[4.0, 0.0, 0.0])]
    animations = []
    if animated:
        times = add(np.array([0.0, 1.0], np.float32), None, bounds=True)
        values = add(np.array([0.25, 0.0, 1.0, 0.5], np.float32), None)
        animations.append(pygltflib.Animation(name="Breathe", samplers=[pygltflib.AnimationSampler(
            input=times, output=values, interpolation="LINEAR")], channels=[pygltflib.AnimationChannel(
                sampler=0, target=pygltflib.AnimationChannelTarget(node=0, path="weights"))]))
    gltf = pygltflib.GLTF2(asset=pygltflib.Asset(version="2.0"), scene=0, scenes=[pygltflib.Scene(nodes=[0, 1])],
                           nodes=nodes, meshes=meshes, accessors=accessors, bufferViews=views, animations=animations,
                           buffers=[pygltflib.Buffer(byteLength=len(blob))])
    gltf.set_binary_blob(bytes(blob))
    gltf.save_binary(str(path))
    if animated:  # pygltflib's Node has no ``weights``: written into the JSON chunk by hand
        data = path.read_bytes()
        n = struct.unpack_from("<I", data, 12)[0]
        doc = json.loads(data[20:20 + n])
        doc["nodes"][0]["weights"], doc["nodes"][1]["weights"] = [0.75, 0.125], [0.5, 0.5]
        text = json.dumps(doc).encode()
        text += b" " * ((-len(text)) % 4)
        body = struct.pack("<I4s", len(text), b"JSON") + text + data[20 + n:]
        path.write_bytes(struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body)
    return path


ARRAY = 34962


@pytest.fixture(scope="module")
def morphed(tmp_path_factory):
    src = morph_document(tmp_path_factory.mktemp("morph") / "shapes.glb")
    asset, meshes = notch_edit(src, "Shape", resolution=40, size=8, on_surface=True)
    return src, asset, meshes, write_result(asset, meshes, src.with_name("shapes-edited.glb"))[0]


def test_node_weights_and_shape_key_clips_reach_the_patch(tmp_path, gltf_validator):
    """Nodes' own morph weights (which pygltflib cannot hold) are written back as the input had them; the
    patch gets its source node's, and the clip that plays the source's shape keys plays the patch's."""
    from preditor3d.meshfiles import gltf_json

    src = morph_document(tmp_path / "breathing.glb", animated=True)
    asset, meshes = notch_edit(src, "Shape", resolution=40, size=8, on_surface=True)
    out = write_result(asset, meshes, tmp_path / "breathing-edited.glb")[0]
    data = gltf_json(out)
    nodes = data["nodes"]
    assert nodes[0]["weights"] == [0.75, 0.125] and nodes[1]["weights"] == [0.5, 0.5]
    assert nodes[-1]["name"] == PATCH_NODE and nodes[-1]["weights"] == [0.75, 0.125]
    (anim,) = data["animations"]
    assert anim["channels"] == [{"sampler": 0, "target": {"node": 0, "path": "weights"}},
                                {"sampler": 0, "target": {"node": len(nodes) - 1, "path": "weights"}}]
    report = gltf_validator(out)
    assert report["issues"]["numErrors"] == 0, report["issues"]["messages"][:5]


def test_the_patch_keeps_the_edited_meshs_morph_targets(morphed):
    src, asset, meshes, out = morphed
    before, after = read_document(src), read_document(out)
    g0, g = before.gltf, after.gltf
    patch_node = g.nodes[-1]
    assert patch_node.name == PATCH_NODE and patch_node.skin is None
    mesh = g.meshes[patch_node.mesh]
    prim = mesh.primitives[0]
    assert mesh.extras == {"targetNames": ["Shape_grow", "Shape_lean"]} and mesh.weights == [0.25, 0.0]
    assert len(prim.targets) == 2 and set(prim.targets[0]) == {"POSITION", "NORMAL"} and set(prim.targets[1]) == {"POSITION"}
    nv = len(meshes.patch.vertices)
    assert g.accessors[prim.attributes.POSITION].count == nv
    # each patch vertex moves like its source vertex, seen from the patch's frame (the patch node sits at
    # the root: its frame is the world's; the source's deltas are in its rotated, scaled node's frame)
    k = asset.part_names.index("Shape")
    offset = sum(len(p.mesh.vertices) for p in asset.parts[:k])
    local = meshes.patch.source - offset
    assert ((local >= 0) & (local < len(asset.parts[k].mesh.vertices))).all()
    lin = world_matrices(g0)[0][:3, :3]
    own = ~meshes.patch.seam
    assert own.sum() > 20
    src_prim = g0.meshes[0].primitives[0]
    for t, target in enumerate(prim.targets):
        acc = g.accessors[target["POSITION"]]
        got = after.read(target["POSITION"]).astype(np.float64)
        assert acc.count == nv and acc.min is not None and acc.max is not None
        np.testing.assert_allclose(acc.min, got.min(axis=0))
        np.testing.assert_allclose(acc.max, got.max(axis=0))
        want = before.read(src_prim.targets[t]["POSITION"]).astype(np.float64)[local] @ lin.T
        np.testing.assert_allclose(got[own], want[own], atol=1e-6)
        assert np.abs(got).max() > 0.05
        if "NORMAL" in target:
            dn = before.read(src_prim.targets[t]["NORMAL"]).astype(np.float64)[local] @ np.linalg.inv(lin)
            np.testing.assert_allclose(after.read(target["NORMAL"])[own], dn[own], atol=1e-6)
    # the seam stays closed under every target: morphed seam copies land on the morphed kept triangles
    cut_prim = g.meshes[g.nodes[0].mesh].primitives[0]
    kept = after.read(cut_prim.attributes.POSITION).astype(np.float64)
    patch_pos = after.read(prim.attributes.POSITION).astype(np.float64)
    seam = meshes.patch.seam
    assert seam.sum() > 5
    for t in range(2):
        kept_m = (kept + after.read(cut_prim.targets[t]["POSITION"])) @ lin.T
        patch_m = patch_pos + after.read(prim.targets[t]["POSITION"])
        d = np.linalg.norm(patch_m[seam][:, None] - kept_m[None], axis=2).min(axis=1)
        assert d.max() < 1e-5


def test_morph_targets_of_untouched_meshes_are_the_same_bytes(morphed):
    src, asset, meshes, out = morphed
    before, after = read_document(src), read_document(out)
    assert {asset.parts[k].name for k in meshes.cuts} == {"Shape"}
    m0, m1 = before.gltf.meshes[1], after.gltf.meshes[after.gltf.nodes[1].mesh]
    assert (m1.name, m1.weights, m1.extras) == (m0.name, m0.weights, m0.extras)
    for t0, t1 in zip(m0.primitives[0].targets, m1.primitives[0].targets, strict=True):
        assert set(t0) == set(t1)
        for name in t0:
            assert before.read(t0[name]).tobytes() == after.read(t1[name]).tobytes()


def test_a_morphed_patch_passes_the_gltf_validator(morphed, gltf_validator):
    report = gltf_validator(morphed[3])
    errors = [f"{m['code']} at {m.get('pointer')}" for m in report["issues"]["messages"] if m["severity"] == 0]
    assert report["issues"]["numErrors"] == 0, errors
    assert report["info"]["hasMorphTargets"]


def test_the_robots_head_patch_gets_the_faces_shape_keys(robot_head):
    _, _, written = robot_head
    g = read_document(written[0]).gltf
    mesh = g.meshes[g.nodes[-1].mesh]
    assert mesh.extras == {"targetNames": ["Angry", "Surprised", "Sad"]} and mesh.weights == [0.0, 0.0, 0.0]
    n = g.accessors[mesh.primitives[0].attributes.POSITION].count
    assert [g.accessors[t["POSITION"]].count for t in mesh.primitives[0].targets] == [n, n, n]

