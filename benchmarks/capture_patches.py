"""Capture the decoded patches of real cases (what :func:`preditor3d.extract.simplify.simplify` and the bake
get), so that :mod:`bench_patch` can time and compare simplification and baking on them alone.

The core pipeline runs on the demo case and the ground-truth set at the artist's settings (seamless,
simplify, texture); the arguments of ``simplify`` (mesh, target, error bound, density, and the cut function
or region behind ``where``), of ``uv_atlas`` and of ``bake`` (the colour grid behind ``color_at``) are
pickled, one file per case, with the extraction's own time and the time spent inside the two modules
and in the cut (``cut_mesh``, both calls).

Usage: python benchmarks/capture_patches.py [--resolution 128] [--only demo,gt] [--cases a,b] [--out DIR]
"""

from __future__ import annotations

import argparse
import pickle
import tempfile
import time
from pathlib import Path

from preditor3d.asset import load_asset
from preditor3d.config import EditConfig
from preditor3d.edit2d import ProvidedEditor
from preditor3d.extract import ExtractConfig
from preditor3d.extract import bake as bake_mod
from preditor3d.extract import output as output_mod
from preditor3d.extract import simplify as simplify_mod
from preditor3d.gtedit import bundled_mesh, load_case, make_case, make_cases
from preditor3d.pipeline import run_edit
from preditor3d.render import render

FULL = ExtractConfig(patch_colors="texture", seamless=True, simplify=True)


def _cells(fn) -> dict:
    """A closure's captured variables by name (how ``where`` and ``color_at`` are rebuilt later)."""
    return {n: c.cell_contents for n, c in zip(fn.__code__.co_freevars, fn.__closure__ or ())}


def capture(case, resolution: int) -> dict:
    """Run the case and return what the patch stages were given, plus their times."""
    rec: dict = {"simplify_s": 0.0, "uv_atlas_s": 0.0, "bake_s": 0.0, "cut_s": 0.0}
    orig = simplify_mod.simplify, bake_mod.uv_atlas, bake_mod.bake
    orig_cut = output_mod.cut_mesh

    def cut_mesh(*a, **kw):
        t = time.perf_counter()
        out = orig_cut(*a, **kw)
        rec["cut_s"] += time.perf_counter() - t
        return out

    def simplify(vertices, faces, target, max_error, density=0.0, spacing=None, where=None):
        cells = _cells(where) if where is not None else {}
        rec["simplify_args"] = {"vertices": vertices, "faces": faces, "target": target, "max_error": max_error,
                                    "density": density, "spacing": spacing,
                                    "where_g": cells.get("g"), "where_region": cells.get("region")}
        t = time.perf_counter()
        out = orig[0](vertices, faces, target, max_error, density, spacing, where)
        rec["simplify_s"] += time.perf_counter() - t
        rec["simplify_out"] = (len(out[1]), out[2])
        return out

    def uv_atlas(vertices, faces, texels_per_unit):
        rec["atlas_args"] = {"vertices": vertices, "faces": faces, "texels_per_unit": texels_per_unit}
        t = time.perf_counter()
        out = orig[1](vertices, faces, texels_per_unit)
        rec["uv_atlas_s"] += time.perf_counter() - t
        return out

    def bake(positions, faces, uv, size, color_at):
        cells = _cells(color_at)
        rec["color"] = {"grid": cells["colour_grid"], "origin": cells["origin"], "spec": cells["spec"]}
        t = time.perf_counter()
        out = orig[2](positions, faces, uv, size, color_at)
        rec["bake_s"] += time.perf_counter() - t
        return out

    simplify_mod.simplify, bake_mod.uv_atlas, bake_mod.bake = simplify, uv_atlas, bake
    output_mod.cut_mesh = cut_mesh
    try:
        original = load_asset(case.original_path)
        views_e = case.edited_views()
        result = run_edit(original, case.user_masks(), ProvidedEditor(views_e),
                          config=EditConfig(resolution=resolution, progress=False, extract=FULL),
                          source=case.info.source_prompt, target=case.info.target_prompt,
                          original_views=render(original, views_e.rig))
    finally:
        simplify_mod.simplify, bake_mod.uv_atlas, bake_mod.bake = orig
        output_mod.cut_mesh = orig_cut
    rec["extract_s"] = result.timings.get("extract", 0.0)
    rec["stats"] = dict(result.meshes.stats)
    return rec


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--only", default="demo,gt")
    ap.add_argument("--cases", default="", help="comma-separated case names to keep (default: all)")
    ap.add_argument("--out", type=Path, default=Path("/tmp/preditor3d-patches"))
    args = ap.parse_args()
    only, keep = set(args.only.split(",")), {c for c in args.cases.split(",") if c}
    work = Path(tempfile.mkdtemp(prefix="capture-"))
    args.out.mkdir(parents=True, exist_ok=True)
    cases = []
    if "demo" in only:
        from preditor3d.demo import DEMO_KIND, DEMO_MESH

        make_case(bundled_mesh(DEMO_MESH), DEMO_KIND, work / "demo", seed=0)
        cases.append(("demo", work / "demo"))
    if "gt" in only:
        cases += [(info.dir.name, info.dir) for info in make_cases(work / "gt")]
    for name, d in cases:
        if keep and name not in keep:
            continue
        rec = capture(load_case(d), args.resolution)
        if "simplify_args" not in rec:
            print(f"{name}: no patch")
            continue
        (args.out / f"{name}.pkl").write_bytes(pickle.dumps(rec))
        st = rec["stats"]
        print(f"{name}: decoded {st['decoded_faces']} simplified {st['simplified_faces']} err "
              f"{st['simplification_error_voxels']} patch {st['patch_faces']} | extract {rec['extract_s']:.2f}s "
              f"(less the cut {rec['extract_s'] - rec['cut_s']:.2f}s) cut {rec['cut_s']:.2f}s simplify "
              f"{rec['simplify_s']:.2f}s atlas {rec['uv_atlas_s']:.2f}s bake {rec['bake_s']:.2f}s", flush=True)


if __name__ == "__main__":
    main()
