"""Edit3D-Bench offline: our ground-truth cases (``make-case --layout edit3d-bench``) and VoxHammer's doll,
edited by our pipeline (masks from the region mesh, 3D masks clipped to it) and scored with the
benchmark's metrics (:mod:`preditor3d.evaluate.edit3d_bench`); then the ground-truth edits (the ideal
submissions) scored by the same code. Prints both Markdown tables.

No MVDream weights here, so every case runs on provided edited views: the ground-truth cases' damaged
edited views, and for the doll 4 views of the doll with a red box over its head (a synthetic edit, larger
than the region; the bench prompt "A dog." needs MVDream). Learned metrics run where their weights are on
disk (--lpips-weights etc.), else they are skipped with a note.

    python benchmarks/bench_edit3d.py                    # 4 cases + the doll, A = 128, 512² bench renders
    python benchmarks/bench_edit3d.py --resolution 96 --size 256 --keep /tmp/e3d
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

import numpy as np
import trimesh

from preditor3d import cli
from preditor3d.asset import Part, asset_from_parts, load_asset
from preditor3d.evaluate.edit3d_bench import Learned, read_cases, run_bench
from preditor3d.gtedit.edit3d import DOLL_SOURCE_PROMPT, make_bench_case, write_case
from preditor3d.pipeline import render_views
from preditor3d.render import render

CASES = (("character", "replace", 0), ("alien", "remove", 1), ("truck", "recolour", 2), ("duck", "add", 3))


def doll_box_views(doll: Path):
    asset = load_asset(doll)
    box = trimesh.creation.box(extents=(0.4, 0.3, 0.4))
    box.apply_translation([0.0, 0.32, 0.0])
    box.visual = trimesh.visual.ColorVisuals(box, vertex_colors=np.tile([220, 30, 30, 255], (len(box.vertices), 1)))
    return render(asset_from_parts(list(asset.parts) + [Part("box", box)], frame=asset.frame), render_views(asset).rig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--size", type=int, default=512, help="bench render size")
    ap.add_argument("--keep", help="write the bench folders here instead of a temporary folder")
    ap.add_argument("--lpips-weights")
    ap.add_argument("--dino-weights")
    ap.add_argument("--clip-weights")
    ap.add_argument("--inception-weights")
    a = ap.parse_args()
    work = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="edit3d-"))
    root = work / "data"
    shutil.rmtree(work, ignore_errors=True)
    t = time.perf_counter()
    for mesh, kind, seed in CASES:
        make_bench_case(mesh, kind, root, seed=seed, bench_size=a.size)
    doll = Path(cli.__file__).resolve().parent / "assets" / "meshes" / "doll"
    write_case(root, "VoxHammer", "doll-boxedit", doll / "model.glb", doll / "mask.glb", DOLL_SOURCE_PROMPT,
               "A doll with a red box for a head.", edited_views=doll_box_views(doll / "model.glb"), size=a.size,
               images_2d={n: doll / f"{n}.png" for n in ("2d_render", "2d_edit", "2d_mask")})
    print(f"wrote {len(read_cases(root)[0])} cases in {time.perf_counter() - t:.0f} s under {root}")
    learned = Learned.load(a.lpips_weights, a.dino_weights, a.clip_weights, a.inception_weights)
    t = time.perf_counter()
    ours = run_bench(root, work / "ours", resolution=a.resolution, size=a.size, learned=learned)
    print(f"\n## ours (A = {a.resolution}, {time.perf_counter() - t:.0f} s)\n")
    print(ours["markdown"])
    ideal = work / "ideal"
    for case in read_cases(root)[0]:
        gt = case.prompt_dir / "edit.glb"
        if gt.is_file():
            dst = case.out_path(ideal)
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(gt, dst)
    best = run_bench(root, ideal, eval_only=True, size=a.size, learned=learned, log=lambda s: None)
    print("\n## ground-truth edits (ideal submissions), same code\n")
    print(best["markdown"])


if __name__ == "__main__":
    main()
