"""The Blender add-on in headless Blender (the ``bpy`` wheel, in a subprocess with its own HOME): the
zip builds, installs and enables as an extension; on the bundled doll with its head faces selected and 4
provided edited views, the operator imports a new object beside the original, the original is left as
it was, and every face outside the selection is in the result unchanged. Skips, with the reason, where
bpy cannot be imported."""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
import textwrap
import zipfile
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest
import trimesh

import preditor3d
from preditor3d.asset import Part, asset_from_parts, load_asset
from preditor3d.blender import MANIFEST, AddonError, build_addon
from preditor3d.blender.bridge import run as bridge_run
from preditor3d.pipeline import render_views
from preditor3d.render import render
from preditor3d.viewsio import write_views

DOLL = Path(preditor3d.__file__).resolve().parent / "assets" / "meshes" / "doll" / "model.glb"
HEAD_Z = 0.3  # Blender Z-up: the doll's head is above z = 0.3 (glTF y)

SCRIPT = textwrap.dedent('''
    import json, sys
    import bpy
    zip_path, doll, views, out, command = sys.argv[1:6]
    bpy.ops.wm.read_factory_settings(use_empty=True)
    res = bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
    info = {"install": sorted(res), "enabled": sorted(k for k in bpy.context.preferences.addons.keys() if "preditor3d" in k),
            "operator": hasattr(bpy.ops.preditor3d, "edit")}
    bpy.ops.import_scene.gltf(filepath=doll)
    obj = next(o for o in bpy.data.objects if o.type == "MESH")
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    mw = obj.matrix_world
    def tris(o):
        me = o.data
        me.calc_loop_triangles()
        return [[[round(c, 6) for c in me.vertices[i].co] for i in t.vertices] for t in me.loop_triangles], \\
               [t.polygon_index for t in me.loop_triangles]
    before, _ = tris(obj)
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.select_all(action="DESELECT")
    bpy.ops.object.mode_set(mode="OBJECT")
    for p in obj.data.polygons:
        p.select = (mw @ p.center).z > %(head)r
    selected = [p.index for p in obj.data.polygons if p.select]
    bpy.ops.object.mode_set(mode="EDIT")  # the add-on works from Edit Mode, as a user would
    s = bpy.context.scene.preditor3d
    s.edited_views = views
    s.resolution = 64
    result = bpy.ops.preditor3d.edit()
    # the same edit through the subprocess path (the command line the add-on runs when Blender's Python
    # cannot import preditor3d), and the vertex-group selection, which must name the same triangles
    s.in_process = False
    s.command = command
    bpy.context.view_layer.objects.active = obj  # the add-on leaves its new object active
    result2 = bpy.ops.preditor3d.edit()
    bpy.ops.object.mode_set(mode="OBJECT")
    import importlib
    addon = importlib.import_module("bl_ext.user_default.preditor3d")
    group = obj.vertex_groups.new(name="head")
    group.add([v for p in obj.data.polygons if p.index in set(selected) for v in p.vertices], 1.0, "REPLACE")
    by_selection, by_group = addon.selected_triangles(obj), addon.selected_triangles(obj, "head")
    info["group_matches"] = sorted(map(tuple, by_selection)) == sorted(map(tuple, by_group))
    info["result2"] = sorted(result2)
    new = [o for o in bpy.data.objects if o.name.startswith(obj.name + ".preditor3d")]
    after, poly = tris(obj)
    info.update(result=sorted(result), objects=[o.name for o in bpy.data.objects], selected=selected,
                original_before=before, original_after=after, original_poly=poly,
                new=[{"name": o.name, "location": list(o.location), "triangles": tris(o)[0]} for o in new])
    with open(out, "w") as f:
        json.dump(info, f)
''') % {"head": HEAD_Z}


@lru_cache(maxsize=1)
def bpy_problem() -> str | None:
    done = subprocess.run([sys.executable, "-c", "import bpy"], capture_output=True, text=True, timeout=120, check=False)
    if done.returncode == 0:
        return None
    lines = (done.stderr or done.stdout).strip().splitlines()
    return lines[-1] if lines else f"exit code {done.returncode}"


def edited_views(folder: Path) -> Path:
    """4 edited views of the doll: a red box over its head, larger than the head (views of the input's
    four-view rig, 256², cameras.json without a frame)."""
    asset = load_asset(DOLL)
    box = trimesh.creation.box(extents=(0.4, 0.3, 0.4))
    box.apply_translation([0.0, 0.32, 0.0])
    box.visual = trimesh.visual.ColorVisuals(box, vertex_colors=np.tile([220, 30, 30, 255], (len(box.vertices), 1)))
    edited = asset_from_parts(list(asset.parts) + [Part("box", box)], frame=asset.frame)
    write_views(render(edited, render_views(asset).rig), folder)
    return folder


def test_addon_zip_is_an_extension(tmp_path):
    out = build_addon(tmp_path / "preditor3d_blender.zip")
    with zipfile.ZipFile(out) as z:
        assert sorted(z.namelist()) == ["__init__.py", "blender_manifest.toml"]
        manifest = z.read("blender_manifest.toml").decode()
        source = z.read("__init__.py").decode()
    assert manifest == MANIFEST and 'id = "preditor3d"' in manifest and 'type = "add-on"' in manifest
    tree = ast.parse(source)  # valid Python; at module level it imports only bpy and the standard library
    imports = {a.name.split(".")[0] for n in tree.body if isinstance(n, ast.Import) for a in n.names}
    imports |= {n.module.split(".")[0] for n in tree.body if isinstance(n, ast.ImportFrom)}
    assert imports <= {"__future__", "json", "os", "shlex", "subprocess", "sys", "tempfile", "threading", "time",
                       "bpy"}
    with pytest.raises(AddonError, match="must end in .zip"):
        build_addon(tmp_path / "addon.tar")
    with pytest.raises(ValueError, match="already exists"):
        build_addon(out)


def test_bridge_refuses_bad_selection_and_writes_nothing(tmp_path):
    (tmp_path / "faces.txt").write_text("99999\n")
    code, msg = bridge_run(["edit", str(DOLL), "--faces", str(tmp_path / "faces.txt"), "--out",
                            str(tmp_path / "out.glb"), "--edited-views", str(tmp_path)])
    assert code == 2 and "face index 99999 is out of range: the mesh has 8050 faces" in msg
    assert not (tmp_path / "out.glb").exists()


def test_addon_in_headless_blender(tmp_path):
    problem = bpy_problem()
    if problem:
        pytest.skip(f"Blender's bpy module cannot be imported here ({problem}); pip install bpy (Python 3.11)")
    zip_path = build_addon(tmp_path / "preditor3d_blender.zip")
    views = edited_views(tmp_path / "views")
    script = tmp_path / "run.py"
    script.write_text(SCRIPT)
    out = tmp_path / "info.json"
    env = dict(os.environ, HOME=str(tmp_path / "home"))  # Blender's user config stays in the test's folder
    command = f"{sys.executable} -m preditor3d.blender.bridge"  # what `preditor3d edit` does with --faces
    done = subprocess.run([sys.executable, str(script), str(zip_path), str(DOLL), str(views), str(out), command],
                          capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path, check=False)
    assert out.is_file(), done.stderr[-3000:]
    info = json.loads(out.read_text())
    assert info["install"] == ["FINISHED"] and info["enabled"] == ["bl_ext.user_default.preditor3d"]
    assert info["operator"] and info["result"] == ["FINISHED"], done.stderr[-3000:]
    # the original is untouched
    assert info["original_before"] == info["original_after"]
    assert info["result2"] == ["FINISHED"] and info["group_matches"]
    # one new object per run, beside the original; in-process and subprocess give the same mesh
    assert [o["name"] for o in info["new"]] == ["geometry_0.preditor3d", "geometry_0.preditor3d.001"]
    assert all(o["location"][0] > 0.3 for o in info["new"])
    runs = [{tuple(sorted(map(tuple, t))) for t in o["triangles"]} for o in info["new"]]
    assert runs[0] == runs[1]
    selected = set(info["selected"])
    assert 0 < len(selected) < len(set(info["original_poly"]))
    outside = [t for t, p in zip(info["original_before"], info["original_poly"]) if p not in selected]
    missing = [t for t in outside if tuple(sorted(map(tuple, t))) not in runs[0]]
    assert not missing, f"{len(missing)} of {len(outside)} triangles outside the selection changed"
    inside = [t for t, p in zip(info["original_before"], info["original_poly"]) if p in selected]
    assert sum(tuple(sorted(map(tuple, t))) not in runs[0] for t in inside) > 0  # the head did change
