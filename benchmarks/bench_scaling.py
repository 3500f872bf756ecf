#!/usr/bin/env python
"""Scaling benchmark (CPU): per-stage seconds of one edit over input sizes 1k … 2M faces at A = 128 and 256.

The meshes are the bundled Kenney character (550 faces, 6 textured parts) subdivided to each size
(whole-mesh midpoint subdivision, then a last partial round to hit the count), cached as GLBs under
``--cache``. The edit is synthetic but 3D-consistent (as in bench_large.py): the pixels whose surface
point lies in a ball around the surface point at the centre of view 0 are recoloured, the user masks are
those pixels grown by 6 pixels, and regions come from the model-free ``change`` backend. Every (size, A)
runs in a fresh process with an empty field cache (cold), so its peak RSS is its own. The table shows
what grows with the surface (field, reconstruct, lift, extract) and what would grow with A³; the render
column is the 4 views (target: ≤ 2 s at 2M faces).

    python benchmarks/bench_scaling.py
    python benchmarks/bench_scaling.py --faces 1000 100000 --resolutions 128 --json scaling.json
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

SOURCE_MESH = "kenney-platformer/character.glb"
DEFAULT_FACES = (1_000, 10_000, 100_000, 1_000_000, 2_000_000)
TARGET_RENDER_S = 2.0  # the 4 views of a 2M-face mesh


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def build_mesh(faces: int, cache: Path) -> Path:
    """The bundled character subdivided to exactly ``faces`` triangles (at least its own 550), every part
    alike, cached as ``cache/character-<faces>.glb``."""
    import numpy as np
    import trimesh

    from preditor3d.asset import flatten_parts

    out = cache / f"character-{faces}.glb"
    if out.is_file():
        return out
    cache.mkdir(parents=True, exist_ok=True)
    src = Path(__file__).resolve().parents[1] / "src" / "preditor3d" / "assets" / "meshes" / SOURCE_MESH
    parts = flatten_parts(trimesh.load(str(src), force="scene", process=False))
    meshes = [p.mesh for p in parts]
    while sum(len(m.faces) for m in meshes) * 4 <= faces:
        meshes = [m.subdivide() for m in meshes]
    extra = (faces - sum(len(m.faces) for m in meshes)) // 3  # each subdivided face becomes 4
    for k, m in enumerate(meshes):
        take = min(extra, len(m.faces))
        if take > 0:
            meshes[k] = m.subdivide(face_index=np.arange(take))
            extra -= take
    scene = trimesh.Scene()
    for p, m in zip(parts, meshes):
        scene.add_geometry(m, node_name=p.name, geom_name=p.name)
    tmp = out.with_suffix(".partial.glb")
    scene.export(str(tmp))
    tmp.replace(out)
    return out


def _child(mesh_path: str, resolution: int, queue) -> None:
    """One edit in a fresh process with an empty field cache: (seconds per stage, peak RSS MB, faces)."""
    import numpy as np
    from scipy import ndimage

    from preditor3d.asset import load_asset
    from preditor3d.edit2d import ProvidedEditor
    from preditor3d.extract.config import RAW
    from preditor3d.merge import MergeConfig
    from preditor3d.pipeline import EditConfig, render_views, run_edit
    from preditor3d.segment import DETECTORS
    from preditor3d.types import Views

    with tempfile.TemporaryDirectory() as tmp:
        os.environ["PREDITOR3D_CACHE"] = tmp
        times: dict[str, float] = {}
        t = time.perf_counter()
        asset = load_asset(mesh_path)
        times["load"] = time.perf_counter() - t
        t = time.perf_counter()
        views = render_views(asset)
        times["render"] = time.perf_counter() - t
        # The synthetic edit (not timed): recolour a ball around the surface point at view 0's centre.
        hit = views.face_id >= 0
        depth = np.where(hit, views.depth, np.inf)
        pts = np.stack([cam.unproject_depth(d) for cam, d in zip(views.rig, depth)])
        fid0 = views.face_id[0]
        rows, cols = np.nonzero(fid0 >= 0)
        k = np.argmin((rows - fid0.shape[0] / 2) ** 2 + (cols - fid0.shape[1] / 2) ** 2)
        centre = pts[0, rows[k], cols[k]]
        inside = hit & (np.linalg.norm(np.nan_to_num(pts, nan=1e9) - centre, axis=-1) < 0.2)
        rgb = views.rgb.copy()
        rgb[inside] = 0.6 * np.array([0.9, 0.1, 0.1], np.float32) + 0.4 * rgb[inside]
        masks = ndimage.binary_dilation(inside, structure=np.ones((1, 3, 3), bool), iterations=6)
        edited = Views(rgb=rgb, alpha=views.alpha, rig=views.rig)
        config = EditConfig(resolution=resolution, merge=MergeConfig(mode="average"), progress=False,
                            extract=RAW)  # the core (the artist's patch: bench_output.py)
        result = run_edit(asset, masks, ProvidedEditor(edited), DETECTORS.create("change"), config=config,
                          original_views=views)
        times.update({k: v for k, v in result.timings.items() if k not in ("render", "edit 2D")})
        queue.put((times, _rss_mb(), len(asset.faces)))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--faces", type=float, nargs="+", default=list(DEFAULT_FACES))
    p.add_argument("--resolutions", type=int, nargs="+", default=[128, 256])
    p.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "preditor3d-bench-scaling"),
                   help="folder for the generated meshes (kept between runs)")
    p.add_argument("--json", help="also write the rows to this JSON file")
    args = p.parse_args(argv)
    cache = Path(args.cache)
    ctx = mp.get_context("spawn")
    rows = []
    for faces in (int(f) for f in args.faces):
        mesh = build_mesh(faces, cache)
        for a in args.resolutions:
            q = ctx.Queue()
            proc = ctx.Process(target=_child, args=(str(mesh), a, q))
            proc.start()
            times, rss, n = q.get()
            proc.join()
            rows.append({"faces": n, "resolution": a, "seconds": times, "rss_mb": rss})
            print(f"{n} faces, A={a}: done", file=sys.stderr)
    stages = list(dict.fromkeys(k for r in rows for k in r["seconds"]))
    merge_stages = [k for k in stages if k not in ("load", "render")]
    print("| faces | A | " + " | ".join(stages) + " | merge stage | peak RSS (MB) | render target | PASS/MISS |")
    print("| --- | --- |" + " --- |" * (len(stages) + 4))
    for r in rows:
        s = r["seconds"]
        check = r["faces"] >= 2_000_000 - 2  # the 2M mesh (subdivision hits the count to within 2 faces)
        verdict = ("PASS" if s["render"] <= TARGET_RENDER_S else "MISS") if check else ""
        print(f"| {r['faces']} | {r['resolution']} | " + " | ".join(f"{s.get(k, 0):.2f}" for k in stages)
              + f" | {sum(s[k] for k in merge_stages):.2f} | {r['rss_mb']:.0f} | "
              + (f"≤ {TARGET_RENDER_S:g} s" if check else "") + f" | {verdict} |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
