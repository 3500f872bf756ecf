#!/usr/bin/env python
"""Large-input benchmark (CPU): load, render and edit a multi-million-face real mesh.

The mesh is the bundled Duck (textured GLB) subdivided until it has ``--faces`` triangles (whole-mesh
midpoint subdivision, then a last partial round to hit the count); it is cached as a GLB under
``--cache`` so repeated runs do not rebuild it. Each measurement runs in a fresh process, so its peak
resident memory (``ru_maxrss``) is its own:

* ``load``   — :func:`preditor3d.asset.load_asset`;
* ``render`` — load, then the 4 views (:func:`preditor3d.pipeline.render_views`);
* ``edit``   — what ``preditor3d edit MESH --masks M --edited-views E --regions change --merge average``
  does: load, render, :func:`preditor3d.pipeline.run_edit` at A = 128 (per-stage seconds from
  ``EditResult.timings``) and writing the output GLB.

The 2D edit is synthetic but 3D-consistent: every pixel whose surface point lies in a ball around a
surface point is recoloured, and the user masks are those pixels grown by 6 pixels (rough masks).

    python benchmarks/bench_large.py                      # 5M faces
    python benchmarks/bench_large.py --faces 1000000      # quick run
    python benchmarks/bench_large.py --json large.json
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

#: Targets of issue 8, item 7 (for 5M faces on 2 cores).
TARGET_RENDER_S = 10.0
TARGET_EDIT_S = 30.0
TARGET_RSS_MB = 3000.0
RESOLUTION = 128
SOURCE_MESH = "duck/Duck.glb"


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def build_mesh(faces: int, cache: Path) -> Path:
    """The bundled Duck subdivided to exactly ``faces`` triangles (or more, if fewer than the source has),
    cached as ``cache/duck-<faces>.glb``."""
    import numpy as np
    import trimesh

    from preditor3d.asset import flatten_parts

    out = cache / f"duck-{faces}.glb"
    if out.is_file():
        return out
    cache.mkdir(parents=True, exist_ok=True)
    src = Path(__file__).resolve().parents[1] / "src" / "preditor3d" / "assets" / "meshes" / SOURCE_MESH
    (part,) = flatten_parts(trimesh.load(str(src), force="scene", process=False))
    mesh = part.mesh
    while len(mesh.faces) * 4 <= faces:
        mesh = mesh.subdivide()
    extra = (faces - len(mesh.faces)) // 3  # each subdivided face becomes 4
    if extra > 0:
        mesh = mesh.subdivide(face_index=np.arange(extra))
    tmp = out.with_suffix(".partial.glb")
    mesh.export(str(tmp))
    tmp.replace(out)
    return out


def make_edit(mesh_path: Path, cache: Path) -> Path:
    """Original views' synthetic edit (edited rgb/alpha and user masks), cached next to the mesh."""
    import numpy as np
    from scipy import ndimage

    from preditor3d.asset import load_asset
    from preditor3d.pipeline import render_views

    out = mesh_path.with_suffix(".edit.npz")
    if out.is_file():
        return out
    asset = load_asset(mesh_path)
    views = render_views(asset)
    hit = views.face_id >= 0
    centroid = asset.vertices[asset.faces].mean(axis=1)
    # A ball around the surface point seen at the centre of view 0, a quarter of the object across.
    fid0 = views.face_id[0]
    rows, cols = np.nonzero(fid0 >= 0)
    k = np.argmin((rows - fid0.shape[0] / 2) ** 2 + (cols - fid0.shape[1] / 2) ** 2)
    centre = centroid[fid0[rows[k], cols[k]]]
    pts = np.where(hit[..., None], centroid[np.maximum(views.face_id, 0)], np.inf)
    inside = hit & (np.linalg.norm(pts - centre, axis=-1) < 0.2)
    rgb = views.rgb.copy()
    rgb[inside] = 0.6 * np.array([0.9, 0.1, 0.1], np.float32) + 0.4 * rgb[inside]
    masks = ndimage.binary_dilation(inside, structure=np.ones((1, 3, 3), bool), iterations=6)
    np.savez_compressed(out, rgb=rgb, alpha=views.alpha, masks=masks)
    return out


def _child(task: str, mesh_path: str, edit_path: str, out_dir: str, queue) -> None:
    """One measurement in a fresh process: puts (seconds per stage, peak RSS MB) on ``queue``."""
    import numpy as np

    from preditor3d.asset import load_asset, write_scene
    from preditor3d.extract.config import RAW

    times: dict[str, float] = {}
    t = time.perf_counter()
    asset = load_asset(mesh_path)
    times["load"] = time.perf_counter() - t
    if task in ("render", "edit"):
        from preditor3d.pipeline import render_views

        t = time.perf_counter()
        views = render_views(asset)
        times["render"] = time.perf_counter() - t
    if task == "edit":
        from preditor3d.edit2d import ProvidedEditor
        from preditor3d.merge import MergeConfig
        from preditor3d.pipeline import EditConfig, run_edit
        from preditor3d.segment import DETECTORS
        from preditor3d.types import Views

        data = np.load(edit_path)
        edited = Views(rgb=data["rgb"], alpha=data["alpha"], rig=views.rig)
        config = EditConfig(resolution=RESOLUTION, merge=MergeConfig(mode="average"), progress=False,
                            extract=RAW)  # the core (the artist's patch: bench_output.py)
        result = run_edit(asset, data["masks"], ProvidedEditor(edited), DETECTORS.create("change"),
                          config=config, original_views=views)
        times.update({f"  {k}": v for k, v in result.timings.items() if k != "render"})
        t = time.perf_counter()
        write_scene(result.meshes, Path(out_dir) / "edited.glb")
        times["write"] = time.perf_counter() - t
    queue.put((times, _rss_mb()))


def _measure(task: str, mesh: Path, edit: Path, out_dir: Path) -> tuple[dict[str, float], float]:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    proc = ctx.Process(target=_child, args=(task, str(mesh), str(edit), str(out_dir), q))
    proc.start()
    result = q.get()
    proc.join()
    return result


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--faces", type=float, default=5_000_000, help="triangles of the test mesh (default 5M)")
    p.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "preditor3d-bench-large"),
                   help="folder for the generated mesh and edit (kept between runs)")
    p.add_argument("--tasks", nargs="+", default=["load", "render", "edit"], choices=["load", "render", "edit"])
    p.add_argument("--json", help="also write the rows to this JSON file")
    args = p.parse_args(argv)
    faces = int(args.faces)
    cache = Path(args.cache)

    t = time.perf_counter()
    mesh = build_mesh(faces, cache)
    edit = make_edit(mesh, cache)
    print(f"mesh {mesh} ({faces} faces), ready in {time.perf_counter() - t:.1f} s "
          f"(cached after the first run); {os.cpu_count()} CPUs", file=sys.stderr)

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for task in args.tasks:
            times, rss = _measure(task, mesh, edit, Path(tmp))
            if task == "load":
                rows.append({"task": task, "stage": "load", "seconds": times["load"], "rss_mb": rss})
                continue
            for stage, s in times.items():
                rows.append({"task": task, "stage": stage, "seconds": s, "rss_mb": None})
            total = sum(v for k, v in times.items())
            target = TARGET_RENDER_S if task == "render" else TARGET_EDIT_S
            scope = "render" if task == "render" else "edit"
            # The render target is the 4 views; the edit target is the whole command.
            timed = times["render"] if task == "render" else total
            rows.append({"task": task, "stage": f"{scope} total" if task == "edit" else "render (4 views)",
                         "seconds": timed, "rss_mb": rss, "target_s": target, "target_rss_mb": TARGET_RSS_MB,
                         "pass": bool(timed <= target and rss <= TARGET_RSS_MB)})

    print("\n| faces | task | stage | seconds | peak RSS (MB) | target | PASS/MISS |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        rss = f"{r['rss_mb']:.0f}" if r["rss_mb"] is not None else ""
        tgt = f"≤ {r['target_s']:.0f} s, ≤ {r['target_rss_mb']:.0f} MB" if "target_s" in r else ""
        ok = ("PASS" if r["pass"] else "MISS") if "pass" in r else ""
        print(f"| {faces} | {r['task']} | {r['stage']} | {r['seconds']:.2f} | {rss} | {tgt} | {ok} |")
    if args.json:
        Path(args.json).write_text(json.dumps({"faces": faces, "resolution": RESOLUTION, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
