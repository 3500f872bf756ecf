"""Where the seamless cut leaves open edges: for each case, the edges the edit added, sorted by where
they lie (kept side of the cut, patch rim, zip strip) and why (not zipped, junction, other).

Usage: python benchmarks/diag_seam.py [--cases truck-add,alien-replace] [--resolution 128]
The pipeline's inputs to the extraction are cached under /tmp/seam_cases (first run only).
"""

from __future__ import annotations

import argparse
import pickle
import tempfile
import time
from pathlib import Path

import numpy as np

from preditor3d import pipeline
from preditor3d.asset import load_asset
from preditor3d.edit2d import ProvidedEditor
from preditor3d.extract import cut
from preditor3d.extract.config import ExtractConfig
from preditor3d.extract.cut import open_edges
from preditor3d.extract.output import PATCH_NAME, assemble
from preditor3d.gtedit import load_case, make_cases
from preditor3d.pipeline import EditConfig, run_edit
from preditor3d.render import render

CACHE = Path("/tmp/seam_cases")


def capture(names: list[str], resolution: int) -> None:
    """Run the pipeline up to the extraction for the cases not yet cached, pickling assemble's inputs."""
    todo = [n for n in names if not (CACHE / f"{n}.pkl").exists()]
    if not todo:
        return
    CACHE.mkdir(exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="diag-seam-"))
    got = {}
    real = pipeline.assemble

    def grab(asset, merged, original, **kw):
        got["args"] = (asset, merged, original, kw.get("where"))
        return real(asset, merged, original, **kw)

    pipeline.assemble = grab
    for info in make_cases(work / "gt"):
        if info.dir.name not in todo:
            continue
        case = load_case(info.dir)
        asset = load_asset(case.original_path)
        views_e = case.edited_views()
        run_edit(asset, case.user_masks(), ProvidedEditor(views_e), config=EditConfig(resolution=resolution,
                 progress=False), source=case.info.source_prompt, target=case.info.target_prompt,
                 original_views=render(asset, views_e.rig))
        with open(CACHE / f"{info.dir.name}.pkl", "wb") as fh:
            pickle.dump(got["args"], fh)
    pipeline.assemble = real


def diagnose(name: str) -> dict:
    with open(CACHE / f"{name}.pkl", "rb") as fh:
        asset, merged, original, where = pickle.load(fh)
    fills = []
    real_fill = cut._fill

    def spy(plan, kept, kept_pos, patch, patch_pos, *args, **kw):
        more = real_fill(plan, kept, kept_pos, patch, patch_pos, *args, **kw)
        if more and len(more[-1][2]):
            a, q, tri = more[-1]
            pts = np.where(tri[..., :1] == 0, kept_pos[a][tri[..., 1].clip(0, len(a) - 1)],
                           patch_pos[q][tri[..., 1].clip(0, len(q) - 1)])
            fills.append(pts)
        return more

    cut._fill = spy
    t = time.perf_counter()
    out, _ = assemble(asset, merged, original, where=where, config=ExtractConfig(seamless=True))
    sec = time.perf_counter() - t
    cut._fill = real_fill
    h = merged.spec.voxel_size
    pts = np.concatenate(fills) if fills else np.zeros((0, 3, 3))
    # the fill's triangles, and how much of their area is outside the edited solid (visible)
    area = 0.5 * np.linalg.norm(np.cross(pts[:, 1] - pts[:, 0], pts[:, 2] - pts[:, 0]), axis=1)
    sdf = np.zeros(len(pts))
    if len(pts):
        idx = np.clip(merged.spec.to_index(pts.mean(axis=1)), 0, merged.spec.resolution - 1)
        sdf = merged.sdf_at(np.ravel_multi_index(tuple(idx.T), merged.spec.shape))
    inputs = [p.mesh for p in asset.parts]
    extent = float(np.ptp(np.concatenate([p.mesh.vertices for p in asset.parts]), axis=0).max())
    tol = 1e-6 * extent
    added = open_edges(list(out.values()), tol) - open_edges(inputs, tol)
    # which mesh each added edge lies in, and for the patch which kind of vertices it joins
    row = {"case": name, "added": len(added), "extract s": round(sec, 2), "fill tris": len(pts),
           "fill area h2": round(float(area.sum() / h ** 2), 1),
           "visible fill h2": round(float(area[sdf > 0.5 * h].sum() / h ** 2), 1)}
    kept_keys, patch_own, patch_copy = set(), set(), set()
    for key, mesh in out.items():
        v = np.round(np.asarray(mesh.vertices, np.float64) / tol).astype(np.int64)
        f = np.asarray(mesh.faces)
        e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        keys = [(tuple(v[a]), tuple(v[b])) for a, b in e]
        if key == PATCH_NAME:
            seam = out.patch.seam
            for (a, b), k in zip(e, keys):
                ks = k if k[0] <= k[1] else (k[1], k[0])
                if ks in added or (k[1], k[0]) in added or k in added:
                    (patch_copy if seam[a] and seam[b] else patch_own if not (seam[a] or seam[b]) else
                     kept_keys.add(("mixed",) + k) or set()).add(k)
        else:
            for k in keys:
                if k in added or (k[1], k[0]) in added:
                    kept_keys.add(k)
    mixed = sum(1 for k in kept_keys if k[0] == "mixed")
    row.update({"kept side": len(kept_keys) - mixed, "patch rim": len(patch_own), "strip kept-copy": len(patch_copy),
                "strip mixed": mixed, **{k: out.stats.get(k) for k in ("cut_loops_zipped", "hidden_loops_capped",
                                                                       "cut_loops", "cut_lines", "patch_lines",
                                                                       "stretches_zipped", "split")}})
    return row


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", default="truck-add,alien-replace,robot-remove,character-recolour,truck-recolour")
    ap.add_argument("--resolution", type=int, default=128)
    args = ap.parse_args()
    names = args.cases.split(",")
    capture(names, args.resolution)
    rows = [diagnose(n) for n in names]
    keys = list(dict.fromkeys(k for r in rows for k in r))
    print("| " + " | ".join(keys) + " |")
    for r in rows:
        print("| " + " | ".join(str(r.get(k, "")) for k in keys) + " |")


if __name__ == "__main__":
    main()
