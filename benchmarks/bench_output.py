"""What the written output is worth to an artist, on the demo case, the ground-truth set and the rigged robot.

For each case the pipeline runs with the case's (disturbed) edited views and the result is written
with :func:`preditor3d.document.write_result` (:mod:`preditor3d.evaluate.output`, which ``preditor3d
bench`` uses too); the table then shows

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
import tempfile
from pathlib import Path

from preditor3d.evaluate.output import output_row as run_case
from preditor3d.evaluate.output import output_table as table
from preditor3d.gtedit import bundled_mesh, load_case, make_case, make_cases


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
                             blender=not args.no_blender))
        print(table(rows[-1:]), flush=True)
    if "robot" in only:
        make_case(bundled_mesh("robot"), "replace", work / "robot", seed=0)
        case = load_case(work / "robot")
        rows.append(run_case("robot (RobotExpressive.glb, rigged)", case, bundled_mesh("robot"), out,
                             args.resolution, blender=not args.no_blender))
        print(table(rows[-1:]), flush=True)
    if "gt" in only:
        for info in make_cases(work / "gt"):
            case = load_case(info.dir)
            rows.append(run_case(info.dir.name, case, case.original_path, out, args.resolution))
            print(table(rows[-1:]), flush=True)
    print()
    print(f"resolution {args.resolution}; outputs in {out}")
    print(table(rows))
    (out / "bench_output.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
