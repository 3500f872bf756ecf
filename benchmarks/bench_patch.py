"""Simplification and baking of real decoded patches, alone: before (a baseline copy of the modules) and
after (the package's), in the same run, on patches captured by ``capture_patches.py``.

Per case: decoded faces; "ratio": faces kept by the cut (centroid where ``where`` holds) after
simplifying, as a share of those decoded there; "cut ratio": the faces the seamless cut keeps of the
simplified patch (it refines the faces it crosses) as a share of what it keeps of the decoded one, and
"cut s" the seconds of that cut; the measured error (voxels); seconds of simplify, of the UV atlas and of
the bake (the best of ``--repeat``); the texture size and the baked texture's error against the field
colour at the patch's vertices (median / 95th percentile, in 1/255). The patch is baked as simplified,
before the cut and the zip (their faces are the output's business).

Usage: python benchmarks/capture_patches.py   # once: the patches, in /tmp/preditor3d-patches
       mkdir -p /tmp/base && git show HEAD:src/preditor3d/extract/simplify.py > /tmp/base/simplify_old.py
       git show HEAD:src/preditor3d/extract/bake.py > /tmp/base/bake_old.py
       python benchmarks/bench_patch.py [--dir /tmp/preditor3d-patches] [--baseline /tmp/base]
       [--cases a,b] [--repeat 1]
(without ``--baseline`` only the package's modules run)
"""

from __future__ import annotations

import argparse
import importlib.util
import pickle
import time
from pathlib import Path

import numpy as np

from preditor3d.asset import bilinear
from preditor3d.extract import bake as new_bake
from preditor3d.extract import simplify as new_simplify
from preditor3d.fields.grid import trilinear


def _load(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(f"preditor3d.extract.{name}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def run(rec: dict, simplify_mod, bake_mod, repeat: int) -> dict:
    a = rec["simplify_args"]
    g, region = a["where_g"], a["where_region"]
    if g is not None:
        def where(p): return g(p) >= 0.5
    else:
        from preditor3d.extract.output import faces_in

        def where(p): return faces_in(region, p)
    h = a["max_error"] / 0.5
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        v, f, err = simplify_mod.simplify(a["vertices"], a["faces"], a["target"], a["max_error"], a["density"],
                                          a["spacing"], where)
        ts.append(time.perf_counter() - t)
    decoded_in = int(where(a["vertices"][a["faces"]].mean(axis=1)).sum())
    kept_in = int(where(v[f].mean(axis=1)).sum())
    cut_faces = decoded_cut = None
    if g is not None:  # the seamless cut refines the faces it crosses: what the patch keeps of the mesh
        from preditor3d.extract.cut import cut_mesh

        t = time.perf_counter()
        pc = cut_mesh(v, f, g, h, keep_inside=True)
        cut_s = time.perf_counter() - t
        cut_faces = int(pc.whole.sum() + len(pc.faces))
        dc = cut_mesh(a["vertices"], a["faces"], g, h, keep_inside=True)
        decoded_cut = int(dc.whole.sum() + len(dc.faces))
    c = rec["color"]
    grid, origin, spec = c["grid"], c["origin"], c["spec"]

    def color_at(p): return np.clip(trilinear(grid, spec, p, origin=origin), 0, 1).astype(np.float32)

    tpu = rec["atlas_args"]["texels_per_unit"]
    ta, tb = [], []
    for _ in range(repeat):
        t = time.perf_counter()
        vmap, faces, uv, size = bake_mod.uv_atlas(v, f, tpu)
        ta.append(time.perf_counter() - t)
        t = time.perf_counter()
        tex = bake_mod.bake(v[vmap], faces, uv, size, color_at)
        tb.append(time.perf_counter() - t)
    got = bilinear(tex.astype(np.float32) / 255.0, uv.astype(np.float32))
    cerr = np.abs(got - color_at(v[vmap])).max(axis=1) * 255
    return {"decoded": len(a["faces"]), "ratio": round(kept_in / max(decoded_in, 1), 3),
            "cut ratio": "-" if cut_faces is None else round(cut_faces / max(decoded_cut, 1), 3),
            "cut s": "-" if cut_faces is None else round(cut_s, 2), "err vox": round(err / h, 3),
            "simplify s": round(min(ts), 2), "atlas s": round(min(ta), 2), "bake s": round(min(tb), 2),
            "texture": f"{size[0]}x{size[1]}",
            "colour err med/95": f"{np.median(cerr):.1f}/{np.quantile(cerr, .95):.1f}"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dir", type=Path, default=Path("/tmp/preditor3d-patches"))
    ap.add_argument("--baseline", type=Path, default=None)
    ap.add_argument("--cases", default="")
    ap.add_argument("--repeat", type=int, default=1)
    args = ap.parse_args()
    keep = {c for c in args.cases.split(",") if c}
    versions = [("new", new_simplify, new_bake)]
    if args.baseline is not None:
        versions.insert(0, ("old", _load(args.baseline / "simplify_old.py", "simplify_old"),
                            _load(args.baseline / "bake_old.py", "bake_old")))
    rows = []
    for path in sorted(args.dir.glob("*.pkl")):
        if keep and path.stem not in keep:
            continue
        rec = pickle.loads(path.read_bytes())
        for tag, s, b in versions:
            row = {"case": path.stem, "version": tag, **run(rec, s, b, args.repeat)}
            rows.append(row)
            print(" | ".join(f"{k} {v}" for k, v in row.items()), flush=True)
    keys = list(rows[0]) if rows else []
    print("\n| " + " | ".join(keys) + " |\n|" + "---|" * len(keys))
    for r in rows:
        print("| " + " | ".join(str(r[k]) for k in keys) + " |")
    for tag, _, _ in versions:
        sel = [r for r in rows if r["version"] == tag]
        if sel:
            print(f"{tag}: total simplify {sum(r['simplify s'] for r in sel):.2f}s atlas "
                  f"{sum(r['atlas s'] for r in sel):.2f}s bake {sum(r['bake s'] for r in sel):.2f}s; "
                  f"median ratio {np.median([r['ratio'] for r in sel]):.3f}, max err {max(r['err vox'] for r in sel)}")


if __name__ == "__main__":
    main()
