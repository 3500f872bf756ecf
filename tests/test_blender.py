"""Outputs open in Blender itself (the ``bpy`` wheel, Blender as a Python module, run in a subprocess):
object and face counts, materials, and for the rigged robot the armature, its 14 actions and the edited
part weighted to the armature. Skips, with the reason, where bpy cannot be imported."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from functools import lru_cache

import numpy as np
import pytest
from conftest import CHARACTER
from test_document import ROBOT, notch_edit

from preditor3d.document import PATCH_NODE, read_document, write_result

SCRIPT = textwrap.dedent('''
    import json, sys
    import bpy, mathutils
    out = {}
    for path in sys.argv[1:]:
        bpy.ops.wm.read_factory_settings(use_empty=True)
        bpy.ops.import_scene.gltf(filepath=path)
        objs = {}
        for o in bpy.data.objects:
            d = {"type": o.type}
            if o.type == "MESH":
                ev = o.evaluated_get(bpy.context.evaluated_depsgraph_get())
                corners = [ev.matrix_world @ mathutils.Vector(c) for c in ev.bound_box]
                d["bounds"] = [[min(c[i] for c in corners) for i in range(3)], [max(c[i] for c in corners) for i in range(3)]]
                d["faces"] = len(o.data.polygons)
                d["triangles"] = sum(len(p.vertices) - 2 for p in o.data.polygons)
                d["materials"] = [s.material.name if s.material else None for s in o.material_slots]
                d["armatures"] = [m.object.name for m in o.modifiers if m.type == "ARMATURE" and m.object]
                d["groups"] = [g.name for g in o.vertex_groups]
                d["weighted"] = sum(1 for v in o.data.vertices if any(g.weight > 0 for g in v.groups))
                d["vertices"] = len(o.data.vertices)
                keys = o.data.shape_keys
                d["shape_keys"] = [k.name for k in keys.key_blocks] if keys else []
                anim = keys.animation_data if keys else None
                d["shape_key_action"] = anim.action.name if anim and anim.action else None
                d["images"] = sorted({n.image.name for s in o.material_slots if s.material and s.material.node_tree
                                      for n in s.material.node_tree.nodes if n.type == "TEX_IMAGE" and n.image})
            if o.type == "ARMATURE":
                d["bones"] = [b.name for b in o.data.bones]
            d["parent"] = o.parent.name if o.parent else None
            objs[o.name] = d
        out[path] = {"objects": objs, "actions": sorted(a.name for a in bpy.data.actions)}
    print("RESULT" + json.dumps(out))
''')


@lru_cache(maxsize=1)
def bpy_problem() -> str | None:
    done = subprocess.run([sys.executable, "-c", "import bpy"], capture_output=True, text=True, timeout=120)
    if done.returncode == 0:
        return None
    lines = (done.stderr or done.stdout).strip().splitlines()
    return lines[-1] if lines else f"exit code {done.returncode}"


def blender_import(*paths) -> dict:
    problem = bpy_problem()
    if problem:
        pytest.skip(f"Blender's bpy module cannot be imported here ({problem}); pip install bpy (Python 3.11)")
    done = subprocess.run([sys.executable, "-c", SCRIPT, *map(str, paths)], capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    line = next(x for x in done.stdout.splitlines() if x.startswith("RESULT"))
    return json.loads(line[len("RESULT"):])


def meshes_of(scene: dict) -> dict:
    return {k: v for k, v in scene["objects"].items() if v["type"] == "MESH"}


def test_the_edited_robot_opens_in_blender_rigged_and_animated(tmp_path):
    asset, meshes = notch_edit(ROBOT, "Head_3")
    out = write_result(asset, meshes, tmp_path / "robot-edited.glb")[0]
    got = blender_import(ROBOT, out)
    before, after = got[str(ROBOT)], got[str(out)]
    assert len(after["objects"]) == len(before["objects"]) + 1
    assert len(meshes_of(after)) == len(meshes_of(before)) + 1
    arm = [k for k, v in after["objects"].items() if v["type"] == "ARMATURE"]
    assert len(arm) == 1 and len(after["actions"]) == len(before["actions"]) == 14
    patch = after["objects"][PATCH_NODE]
    # the edited part: all its triangles, its own textured material, hung where the head's parts hang
    # (under the node that the Head bone carries), so it turns with the bone as they do
    assert patch["triangles"] == len(meshes.patch.faces)
    assert patch["materials"] == ["preditor3d_edited_region"] and patch["images"]
    assert patch["parent"] == after["objects"]["Head_3"]["parent"] == "Head_1"
    assert after["objects"]["Head_1"]["parent"] == arm[0]
    assert patch["shape_keys"] == ["Basis", "Angry", "Surprised", "Sad"]  # the face's shape keys move it too
    assert patch["shape_key_action"] is not None  # and the face's clips play them
    # the parts the cut touched have the triangles the document holds; the rest are as before
    doc = read_document(out)
    for k in meshes.cuts:
        name = asset.parts[k].name
        node = next(n for n in doc.gltf.nodes if n.name == name)
        tris = len(doc.read(doc.gltf.meshes[node.mesh].primitives[0].indices)) // 3
        assert after["objects"][name]["triangles"] == tris
    bounds = np.array([o["bounds"] for o in meshes_of(before).values()])
    tol = 0.02 * float((bounds[:, 1].max(axis=0) - bounds[:, 0].min(axis=0)).max())
    for name, obj in meshes_of(before).items():
        got = after["objects"][name]
        if name not in {asset.parts[k].name for k in meshes.cuts}:
            assert got["faces"] == obj["faces"] and got["materials"] == obj["materials"]
        # every input object stays where it was, a cut one within where it was (a second, different bind
        # matrix for a bone would move the bone's children)
        lo, hi = np.array(got["bounds"])
        assert (lo >= np.array(obj["bounds"][0]) - tol).all() and (hi <= np.array(obj["bounds"][1]) + tol).all(), name


def test_an_edited_skinned_part_opens_in_blender_weighted_to_the_armature(tmp_path):
    """The robot's hand is skinned: its patch gets a skin of its own on the same bones, and Blender binds
    every patch vertex to the armature with the hand's bones."""
    asset, meshes = notch_edit(ROBOT, "HandR_1", resolution=64, size=6, on_surface=True)
    out = write_result(asset, meshes, tmp_path / "robot-hand.glb")[0]
    after = blender_import(out)[str(out)]
    arm = [k for k, v in after["objects"].items() if v["type"] == "ARMATURE"]
    patch = after["objects"][PATCH_NODE]
    assert len(arm) == 1 and len(after["actions"]) == 14
    assert patch["armatures"] == arm and patch["groups"]
    assert set(patch["groups"]) <= set(after["objects"][arm[0]]["bones"])
    assert patch["weighted"] == patch["vertices"] > 0


def test_the_edited_character_opens_in_blender_with_its_materials(tmp_path):
    asset, meshes = notch_edit(CHARACTER, "antenna")
    out = write_result(asset, meshes, tmp_path / "character-edited.glb")[0]
    got = blender_import(CHARACTER, out)
    before, after = meshes_of(got[str(CHARACTER)]), meshes_of(got[str(out)])
    assert set(after) == set(before) | {PATCH_NODE}
    total = sum(v["triangles"] for v in after.values())
    assert total == sum(len(m.faces) for m in meshes.values())
    for name, obj in before.items():
        assert after[name]["materials"] == obj["materials"]
    assert np.all([after[PATCH_NODE]["images"]])
