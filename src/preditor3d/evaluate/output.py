"""What an edit's written file is worth to an artist (issue 11): ``bench``'s output table, and
``benchmarks/bench_output.py``'s.

Per case the pipeline runs with the case's (disturbed) edited views, its result is written into the input's
own document (:func:`preditor3d.document.write_result`), and the row says

- open boundary edges of the input, and those the edit added (in the assembled meshes, and in the file as a
  viewer shows it at rest: float32 positions, node transforms and skins applied),
- cut loops of the kept triangles zipped to the patch / capped (hidden inside the solid) / in all,
- patch triangles (after simplification; as decoded by marching cubes) vs the triangles of the input
  part(s) the edit replaces, and the simplification's measured error in voxels,
- the share of the input's triangles kept bit-identical, and how many the cut split,
- Khronos glTF validator errors ("-" where node or the validator, ``tests/js``, is not installed),
- for a rigged input (the shipped RobotExpressive.glb itself): skins and animations before → after, and
  how Blender (bpy, in a subprocess) imports the patch ("no bpy" where it cannot be imported).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

#: How ``bench``'s report explains the table.
OUTPUT_CONVENTION = (
    "Each case edited with the command's defaults and written into the input's own document. open in: "
    "open boundary edges of the input; added: those the edit added (in the assembled meshes; in the file as "
    "a viewer shows it at rest); loops: cut loops zipped to the patch / capped inside the solid / all; "
    "patch / decoded: triangles after simplification / from marching cubes, next to the input part(s) it "
    "replaces; err vox: simplification error (0.0: not simplified); kept identical: input triangles kept "
    "bit for bit; split: triangles the cut split; validator: Khronos glTF validator errors ('-': not "
    "installed); blender: how Blender imports the patch ('no bpy': not installed). The first row is the "
    "shipped rigged RobotExpressive.glb itself.")

#: The Khronos validator's driver (a checkout's ``tests/js``; ``npm ci --prefix tests/js`` installs it).
VALIDATOR_JS = Path(__file__).resolve().parents[3] / "tests" / "js"

_BLENDER = """
import bpy, sys, json
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_scene.gltf(filepath=sys.argv[-1])
o = bpy.data.objects.get("preditor3d_edited_region")
arm = [m.object.name for m in o.modifiers if m.type == "ARMATURE" and m.object] if o else []
parent = (o.parent_bone or (o.parent.name if o.parent else "")) if o else ""
keys = o.data.shape_keys if o else None
print("RESULT" + json.dumps({"patch": o is not None, "armature": arm, "groups": len(o.vertex_groups) if o else 0,
                             "parent": parent, "actions": len(bpy.data.actions),
                             "shape_keys": len(keys.key_blocks) - 1 if keys else 0,
                             "objects": len(bpy.data.objects)}))
"""


def validator_errors(path: Path) -> int | str:
    """The Khronos glTF validator's error count for ``path``; "-" where it is not installed."""
    node = shutil.which("node")
    if node is None or not (VALIDATOR_JS / "node_modules" / "gltf-validator").is_dir():
        return "-"
    done = subprocess.run([node, str(VALIDATOR_JS / "validate.js"), str(path)], capture_output=True, text=True,
                          timeout=300, check=False)
    if done.returncode != 0:
        return "fail"
    return int(json.loads(done.stdout)[0]["issues"]["numErrors"])


def blender_check(path: Path) -> str:
    """How Blender (bpy) imports the file's patch: weighted to an armature, a child of a node, or static;
    with the file's actions and the patch's shape keys. "no bpy" where bpy cannot be imported."""
    try:
        done = subprocess.run([sys.executable, "-c", _BLENDER, str(path)], capture_output=True, text=True,
                              timeout=300, check=False)
    except subprocess.TimeoutExpired:
        return "timeout"
    if done.returncode != 0:
        return "no bpy" if "No module named 'bpy'" in done.stderr else "fail"
    r = json.loads(next(x for x in done.stdout.splitlines() if x.startswith("RESULT"))[6:])
    if not r["patch"]:
        return "no patch"
    how = f"weighted to {r['armature'][0]} ({r['groups']} bones)" if r["armature"] else \
        (f"child of {r['parent']}" if r["parent"] else "static")
    keys = f", {r['shape_keys']} shape keys" if r["shape_keys"] else ""
    return f"{how}, {r['actions']} actions{keys}, {r['objects']} objects"


def _file_meshes(mesh_path: Path, out: Path, inputs: list, back) -> tuple[list, list]:
    """Input and output as a viewer shows them at rest (skins applied) for glTF; as read otherwise."""
    from ..document import read_document, scene_meshes

    if out.suffix.lower() in (".glb", ".gltf") and mesh_path.suffix.lower() in (".glb", ".gltf"):
        return scene_meshes(read_document(mesh_path)), scene_meshes(read_document(out))
    return inputs, [p.mesh for p in back.parts]


def output_row(name: str, case, mesh_path: Path, out_dir: Path, resolution: int, extract=None,
               blender: bool = False) -> dict:
    """Edit ``mesh_path`` (the case's original, or a richer file with the same geometry, e.g. the rigged
    robot the case was flattened from) with the case's edited views, write it into ``out_dir`` in the
    input's own format, and measure what an artist gets (see the module's docstring)."""
    from ..asset import load_asset
    from ..config import EditConfig
    from ..document import read_document, write_result
    from ..edit2d import ProvidedEditor
    from ..extract.config import ExtractConfig
    from ..extract.cut import added_open_edges, open_edges
    from ..pipeline import run_edit
    from ..render import render

    original = load_asset(case.original_path)
    asset = load_asset(mesh_path, frame=original.frame)
    views_e = case.edited_views()
    views_i = render(asset, views_e.rig)
    config = EditConfig(resolution=resolution, progress=False, extract=extract or ExtractConfig())
    t = time.perf_counter()
    result = run_edit(asset, case.user_masks(), ProvidedEditor(views_e), config=config,
                      source=case.info.source_prompt, target=case.info.target_prompt, original_views=views_i)
    seconds = time.perf_counter() - t
    meshes = result.meshes
    suffix = mesh_path.suffix.lower() if mesh_path.suffix.lower() in (".glb", ".gltf", ".obj", ".ply") else ".glb"
    out_dir.mkdir(parents=True, exist_ok=True)
    files = write_result(asset, meshes, out_dir / f"{name.split(' ')[0]}{suffix}")
    extent = float(np.ptp(np.concatenate([p.mesh.vertices for p in asset.parts]), axis=0).max())
    inputs = [p.mesh for p in asset.parts]
    back = load_asset(files[0])
    st = meshes.stats
    old = set(case.info.data.get("old_parts") or [])
    row = {
        "case": name, "input faces": st["input_faces"],
        "open in": len(open_edges(inputs, 1e-6 * extent)),
        "added": added_open_edges(inputs, list(meshes.values()), 1e-6 * extent),
        "added (file)": added_open_edges(*_file_meshes(mesh_path, files[0], inputs, back), 1e-5 * extent),
        "loops zipped/capped/all": f"{st.get('cut_loops_zipped', 0)}/{st.get('hidden_loops_capped', 0)}/"
                                   f"{st.get('cut_loops', 0)}",
        "patch / decoded": f"{st['patch_faces']} / {st['decoded_faces']}",
        "old part faces": sum(len(p.mesh.faces) for p in original.parts if p.name in old),
        "err vox": st["simplification_error_voxels"],
        "kept identical %": round(100.0 * st["kept_identical"] / max(st["input_faces"], 1), 1),
        "split": st["split"],
        "validator errors": validator_errors(files[0]) if files[0].suffix in (".glb", ".gltf") else "-",
        "edit s": round(seconds, 1), "extract s": round(result.timings.get("extract", 0.0), 1),
    }
    if mesh_path.suffix.lower() in (".glb", ".gltf"):
        g0, g1 = read_document(mesh_path).gltf, read_document(files[0]).gltf
        row["skins / anims"] = f"{len(g0.skins)}->{len(g1.skins)} / {len(g0.animations)}->{len(g1.animations)}"
    if blender:
        row["blender"] = blender_check(files[0])
    return row


def output_rows(cases: list, out_dir: Path, resolution: int, extract=None, rigged: bool = True,
                blender: bool = True, blender_cases: bool = True, progress: bool = False) -> list[dict]:
    """:func:`output_row` for every case (on its own original), and, with ``rigged``, for the shipped
    rigged robot itself edited with a "replace" case of it (its skins, animations). ``blender``: Blender
    imports the rigged robot's output, ``blender_cases``: every glTF case's too."""
    import tempfile

    from tqdm.auto import tqdm

    from ..gtedit import bundled_mesh, load_case, make_case

    rows = []
    if rigged:
        with tempfile.TemporaryDirectory() as tmp:
            make_case(bundled_mesh("robot"), "replace", Path(tmp) / "robot", seed=0)
            rows.append(output_row("robot (RobotExpressive.glb, rigged)", load_case(Path(tmp) / "robot"),
                                   bundled_mesh("robot"), out_dir, resolution, extract, blender))
    for case in tqdm(cases, disable=not progress, desc="output", unit="case"):
        rows.append(output_row(case.dir.name, case, case.original_path, out_dir, resolution, extract,
                               blender_cases and case.original_path.suffix.lower() in (".glb", ".gltf")))
    return rows


def output_table(rows: list[dict]) -> str:
    """Markdown table of :func:`output_row` rows (columns in first-seen order)."""
    if not rows:
        return "No cases."
    keys = list(dict.fromkeys(k for r in rows for k in r))
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(str(r.get(k, "")) for k in keys) + " |" for r in rows]
    return "\n".join(lines)
