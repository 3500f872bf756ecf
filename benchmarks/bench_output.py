"""What the written output is worth to an artist, on the demo case, the ground-truth set and the rigged robot.

For each case the core pipeline runs with the case's (disturbed) edited views and the result is written
with :func:`preditor3d.document.write_result`; the table then shows

- open boundary edges of the input, and those the edit added (in the assembled meshes, and in the file
  as a viewer shows it at rest: float32 positions, node transforms and skins applied),
- cut loops of the kept triangles zipped to the patch / capped (hidden inside the solid) / in all,
- patch triangles (after simplification; as decoded by marching cubes) vs the triangles of the input
  part(s) the edit replaces, and the simplification's measured error in voxels,
- the share of the input's triangles kept bit-identical, and how many the cut split,
- Khronos glTF validator errors (node + tests/js; "-" where it is not installed),
- for the rigged robot (the shipped RobotExpressive.glb itself, not the flattened case original): skins
  and animations before → after, and whether Blender (bpy) imports the patch weighted to the armature.

Usage: python benchmarks/bench_output.py [--resolution 128] [--only demo,robot,gt] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from preditor3d.asset import load_asset
from preditor3d.document import read_document, scene_meshes, write_result
from preditor3d.edit2d import ProvidedEditor
from preditor3d.extract.cut import added_open_edges, open_edges
from preditor3d.gtedit import bundled_mesh, load_case, make_case, make_cases
from preditor3d.pipeline import EditConfig, run_edit
from preditor3d.render import render

ROOT = Path(__file__).resolve().parent.parent
JS = ROOT / "tests" / "js"


def validator_errors(path: Path) -> int | str:
    node = shutil.which("node")
    if node is None or not (JS / "node_modules" / "gltf-validator").is_dir():
        return "-"
    done = subprocess.run([node, str(JS / "validate.js"), str(path)], capture_output=True, text=True, timeout=300)
    if done.returncode != 0:
        return "fail"
    return int(json.loads(done.stdout)[0]["issues"]["numErrors"])


BLENDER = """
import bpy, sys, json
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_scene.gltf(filepath=sys.argv[-1])
o = bpy.data.objects.get("preditor3d_edited_region")
arm = [m.object.name for m in o.modifiers if m.type == "ARMATURE" and m.object] if o else []
parent = o.parent_bone or (o.parent.name if o.parent else "") if o else ""
print("RESULT" + json.dumps({"patch": o is not None, "armature": arm, "groups": len(o.vertex_groups) if o else 0,
                             "parent": parent, "actions": len(bpy.data.actions)}))
"""


def blender_check(path: Path) -> str:
    done = subprocess.run([sys.executable, "-c", BLENDER, str(path)], capture_output=True, text=True, timeout=300)
    if done.returncode != 0:
        return "no bpy" if "No module named 'bpy'" in done.stderr else "fail"
    r = json.loads(next(x for x in done.stdout.splitlines() if x.startswith("RESULT"))[6:])
    if not r["patch"]:
        return "no patch"
    how = f"weighted to {r['armature'][0]} ({r['groups']} bones)" if r["armature"] else \
        (f"child of {r['parent']}" if r["parent"] else "static")
    return f"{how}, {r['actions']} actions"


def _file_meshes(mesh_path: Path, out: Path, inputs, back):
    """Input and output as a viewer shows them at rest (skins applied) for glTF; as read otherwise."""
    if out.suffix.lower() in (".glb", ".gltf") and mesh_path.suffix.lower() in (".glb", ".gltf"):
        return scene_meshes(read_document(mesh_path)), scene_meshes(read_document(out))
    return inputs, [p.mesh for p in back.parts]


def run_case(name: str, case, mesh_path: Path, out_dir: Path, resolution: int, blender: bool) -> dict:
    original = load_asset(case.original_path)
    asset = load_asset(mesh_path, frame=original.frame)
    views_e = case.edited_views()
    views_i = render(asset, views_e.rig)
    t = time.perf_counter()
    result = run_edit(asset, case.user_masks(), ProvidedEditor(views_e), config=EditConfig(resolution=resolution,
                      progress=False), source=case.info.source_prompt, target=case.info.target_prompt,
                      original_views=views_i)
    seconds = time.perf_counter() - t
    meshes = result.meshes
    slug = name.split(" ")[0]
    out = out_dir / f"{slug}{mesh_path.suffix if mesh_path.suffix in ('.glb', '.obj', '.ply') else '.glb'}"
    files = write_result(asset, meshes, out)
    extent = float(np.ptp(np.concatenate([p.mesh.vertices for p in asset.parts]), axis=0).max())
    inputs = [p.mesh for p in asset.parts]
    back = load_asset(files[0])
    st = meshes.stats
    old = set(case.info.data.get("old_parts") or [])
    old_faces = sum(len(p.mesh.faces) for p in original.parts if p.name in old)
    row = {
        "case": name, "input faces": st["input_faces"],
        "open in": len(open_edges(inputs, 1e-6 * extent)),
        "added": added_open_edges(inputs, list(meshes.values()), 1e-6 * extent),
        "added (file)": added_open_edges(*_file_meshes(mesh_path, files[0], inputs, back), 1e-5 * extent),
        "loops zipped/capped/all": f"{st.get('cut_loops_zipped', 0)}/{st.get('hidden_loops_capped', 0)}/"
                                   f"{st.get('cut_loops', 0)}",
        "patch / decoded": f"{st['patch_faces']} / {st['decoded_faces']}",
        "old part faces": old_faces,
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


def table(rows: list[dict]) -> str:
    keys = list(dict.fromkeys(k for r in rows for k in r))
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(str(r.get(k, "")) for k in keys) + " |" for r in rows]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--only", default="demo,robot,gt", help="comma-separated: demo, robot, gt")
    ap.add_argument("--out", type=Path, default=None, help="keep the outputs and a JSON of the table here")
    ap.add_argument("--no-blender", action="store_true", help="skip the Blender import checks")
    args = ap.parse_args()
    only = set(args.only.split(","))
    work = Path(tempfile.mkdtemp(prefix="bench-output-"))
    out = args.out or work / "out"
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    if "demo" in only:
        from preditor3d.demo import DEMO_KIND, DEMO_MESH

        make_case(bundled_mesh(DEMO_MESH), DEMO_KIND, work / "demo", seed=0)
        case = load_case(work / "demo")
        rows.append(run_case("demo (character replace)", case, case.original_path, out, args.resolution,
                             not args.no_blender))
        print(table(rows[-1:]), flush=True)
    if "robot" in only:
        make_case(bundled_mesh("robot"), "replace", work / "robot", seed=0)
        case = load_case(work / "robot")
        rows.append(run_case("robot (RobotExpressive.glb, rigged)", case, bundled_mesh("robot"), out,
                             args.resolution, not args.no_blender))
        print(table(rows[-1:]), flush=True)
    if "gt" in only:
        for info in make_cases(work / "gt"):
            case = load_case(info.dir)
            rows.append(run_case(info.dir.name, case, case.original_path, out, args.resolution, False))
            print(table(rows[-1:]), flush=True)
    print()
    print(f"resolution {args.resolution}; outputs in {out}")
    print(table(rows))
    (out / "bench_output.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
