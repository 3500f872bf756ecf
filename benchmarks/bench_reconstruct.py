#!/usr/bin/env python
"""Reconstruction benchmark (CPU): carve vs fit on the edited region, colour spill, and lifting.

1. **Reconstruction**: every add and replace case of the ground-truth set (preditor3d.gtedit.make_cases)
   and curved shapes (sphere, cylinder, cone, torus) added on top of bundled meshes
   (preditor3d.gtedit.shapes) run through the pipeline with the true 2D regions and each backend; per case
   the in-region symmetric Chamfer to the ground-truth edited mesh (×10³ of the object's size; all of its
   faces, and its outer surface only: faces buried in it, e.g. a cone's base sunk into the body, no view
   sees and no field holds; the targets are judged on the outer surface), the region's IoU on novel views between the editing views
   (azimuth 45/135/225/315°) and from above (elevation 60–85°), and the reconstruction's seconds.
   Targets (issue 10): fit's Chamfer ≤ 0.6× carve's, its IoU above carve's, ≤ 20 s at A = 128.
2. **Colour spill**: a spider (body, eight thin legs) with a cylinder added just in front of a leg; leg
   surface voxels (not touching the cylinder) coloured closer to the cylinder's blue than to the legs,
   for carve as it is, carve with its colour step replaced by preditor3d.reconstruct.color.paint_surface
   (the proposed change to carve.py, applied here by a subclass), and fit.
3. **Lifting**: 3D-mask IoU (M_i ∪ M_e vs the true region) of visibility and colour-coded lifting.

    python benchmarks/bench_reconstruct.py                      # everything at A = 128
    python benchmarks/bench_reconstruct.py --quick              # 4 cases at A = 64
    python benchmarks/bench_reconstruct.py --out /tmp/rec       # also the figure and JSON there
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import warnings
from dataclasses import asdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))


def spill(resolution: int = 128, gap: float = 0.025) -> list[tuple[str, int, int, float]]:
    """(backend, spilled leg voxels, leg surface voxels, seconds) on the spider scene."""
    import trimesh
    from scipy import ndimage

    from preditor3d.asset import Part, asset_from_parts
    from preditor3d.cameras import four_view_rig
    from preditor3d.fields import from_mesh
    from preditor3d.reconstruct import CarveReconstructor
    from preditor3d.reconstruct.color import paint_surface
    from preditor3d.reconstruct.fit import FitReconstructor
    from preditor3d.render import render
    from preditor3d.types import GridSpec, UserMasks

    def coloured(mesh, rgb):
        mesh = mesh.copy()
        mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.tile([*rgb, 255], (len(mesh.vertices), 1)))
        return mesh

    body = trimesh.creation.icosphere(subdivisions=3, radius=0.18)
    body.vertices *= [1.3, 0.7, 1.0]
    body.apply_translation([0, 0.1, 0])
    legs, seg = [], None
    for k in range(8):
        d = np.array([np.cos(np.radians(22.5 + 45 * k)), 0, np.sin(np.radians(22.5 + 45 * k))])
        p0, p1 = np.array([0, 0.1, 0]) + 0.15 * d, np.array([0, -0.15, 0]) + 0.45 * d
        legs.append(trimesh.creation.cylinder(radius=0.018, segment=[p0, p1], sections=12))
        seg = (p0, p1) if k == 1 else seg
    c = seg[0] + 0.6 * (seg[1] - seg[0]) + np.array([0, 0, 0.018 + 0.06 + gap])
    cyl = trimesh.creation.cylinder(radius=0.06, segment=[c - [0, 0.12, 0], c + [0, 0.12, 0]], sections=40)
    parts = [Part("body", coloured(body, (120, 80, 40))), Part("legs", coloured(trimesh.util.concatenate(legs),
                                                                                (200, 160, 40)))]
    cylinder = Part("cylinder", coloured(cyl, (30, 60, 230)))
    orig = asset_from_parts(parts)
    edit = asset_from_parts(parts + [cylinder], frame=orig.frame)
    rig = four_view_rig(edit.radius, 256)
    views_o, views_e = render(orig, rig), render(edit, rig)
    cyl_px = np.isin(views_e.face_id, np.flatnonzero(edit.face_part == 2))
    masks = UserMasks.of(ndimage.binary_dilation(cyl_px, np.ones((1, 3, 3), bool), iterations=6), views_o)
    spec = GridSpec.unit(resolution)
    h = spec.voxel_size
    field_o = from_mesh(orig, spec)
    legs_f = from_mesh(asset_from_parts([parts[1]], frame=orig.frame), spec)
    cyl_f = from_mesh(asset_from_parts([cylinder], frame=orig.frame), spec)
    leg_rgb = views_o.rgb[np.isin(views_o.face_id, np.flatnonzero(orig.face_part == 1))].mean(0)
    blue = views_e.rgb[cyl_px].mean(0)

    class PaintedCarve(CarveReconstructor):
        """carve with the proposed change: its colour step is paint_surface."""

        def reconstruct(self, edited, original_views, original, user_masks, removed=None):
            self._views_o = original_views
            return super().reconstruct(edited, original_views, original, user_masks, removed)

        def _recolor(self, field, original, edited, cand, tol, zone):
            paint_surface(field, original, edited, cand, changed=zone, original_views=self._views_o)

    rows = []
    leg_vox = np.flatnonzero((np.abs(legs_f.sdf) < 0.7 * h).ravel())
    for name, rec in (("carve", CarveReconstructor()), ("carve + color.py", PaintedCarve()),
                      ("fit", FitReconstructor())):
        t = time.perf_counter()
        fe = rec.reconstruct(views_e, views_o, field_o, masks)
        dt = time.perf_counter() - t
        v = leg_vox[(np.abs(fe.sdf.ravel()[leg_vox]) < h) & (cyl_f.sdf.ravel()[leg_vox] > 1.2 * h)]
        col = fe.color.reshape(-1, 3)[v]
        bad = int((np.linalg.norm(col - blue, axis=1) < np.linalg.norm(col - leg_rgb, axis=1)).sum())
        rows.append((name, bad, len(v), dt))
    return rows


def floor_scores(cases, resolution: int, regions: str, merge: str) -> list:
    """Each add / replace case scored with the ground truth's own field as its "reconstruction" (row
    ``truth``): the floor the pipeline's lifting, merge and extraction leave at this resolution."""
    from preditor3d.evaluate.runner import references, score_reconstruction
    from preditor3d.fields.cache import cached_field

    class TruthField:
        def __init__(self, truth):
            self.truth = truth

        def reconstruct(self, edited, original_views, original, user_masks, removed=None):
            return cached_field(self.truth, original.spec)

    out = []
    for case in cases:
        if case.info.kind not in ("add", "replace"):
            continue
        refs = references(case)
        out.append(score_reconstruction(case, reconstruct="truth", resolution=resolution, regions=regions,
                                        refs=refs, merge=merge, reconstructor=TruthField(refs["truth"]))[0])
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--quick", action="store_true", help="4 cases at A = 64")
    ap.add_argument("--regions", default="given", help="region backend (given: the true 2D regions)")
    ap.add_argument("--merge", default="average")
    ap.add_argument("--cases", default=None, help="comma-separated case names (default: all add/replace + shapes)")
    ap.add_argument("--no-lifting", action="store_true")
    ap.add_argument("--no-floor", action="store_true", help="skip the floor: the truth's own field run through "
                    "the same pipeline (what a perfect reconstruction would score)")
    ap.add_argument("--out", default=None, help="folder for the figure and the JSON rows")
    args = ap.parse_args(argv)
    warnings.filterwarnings("ignore", category=RuntimeWarning)

    from preditor3d.evaluate.report import (
        lifting_table,
        novel_view_figure,
        reconstruction_table,
    )
    from preditor3d.evaluate.runner import run_reconstruction_bench
    from preditor3d.gtedit import load_case, make_cases
    from preditor3d.gtedit.shapes import make_shape_cases

    a = 64 if args.quick else args.resolution
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        infos = make_cases(Path(tmp) / "cases", kinds=["replace", "add"])
        infos += make_shape_cases(Path(tmp) / "cases", meshes=("truck", "cow", "duck"))
        cases = [load_case(i.dir) for i in infos]
        if args.cases:
            wanted = args.cases.split(",")
            cases = [c for c in cases if c.dir.name in wanted]
        elif args.quick:
            cases = [c for c in cases if c.dir.name in ("truck-add", "alien-replace", "cow-add-sphere",
                                                        "truck-add-cylinder")]
        print(f"{len(cases)} cases made in {time.perf_counter() - t0:.1f} s; A = {a}, regions = {args.regions}, "
              f"merge = {args.merge}", flush=True)
        scores, rows = run_reconstruction_bench(cases, resolution=a, regions=args.regions,
                                                lifting=not args.no_lifting, merge=args.merge,
                                                figure_cases=4 if args.out else 0)
        if not args.no_floor:
            scores += floor_scores(cases, a, args.regions, args.merge)
    print("\n## Reconstruction\n")
    print(reconstruction_table(scores))
    carve = {s.case: s for s in scores if s.reconstruct == "carve"}
    fit = [s for s in scores if s.reconstruct == "fit"]
    floor = {s.case: s for s in scores if s.reconstruct == "truth"}
    ok_cd = sum(s.chamfer_inside_outer_e3 <= 0.6 * carve[s.case].chamfer_inside_outer_e3 for s in fit)
    ok_iou = sum(s.iou_between > carve[s.case].iou_between and s.iou_above > carve[s.case].iou_above for s in fit)
    for group, pick in (("add/replace (standard set)", lambda s: "-add-" not in s.case),
                        ("curved shapes added", lambda s: "-add-" in s.case), ("all", lambda s: True)):
        g = [s for s in fit if pick(s)]
        if not g:
            continue
        ratio = (np.mean([s.chamfer_inside_outer_e3 for s in g])
                 / np.mean([carve[s.case].chamfer_inside_outer_e3 for s in g]))
        print(f"\n{group}: mean CD fit/carve = {ratio:.3f} (target ≤ 0.6); "
              f"IoU between {np.mean([s.iou_between for s in g]):.3f} vs {np.mean([carve[s.case].iou_between for s in g]):.3f}, "
              f"above {np.mean([s.iou_above for s in g]):.3f} vs {np.mean([carve[s.case].iou_above for s in g]):.3f}; "
              f"max seconds fit {max(s.seconds_reconstruct for s in g):.1f}"
              + (f"; floor (the truth's own field) CD {np.mean([floor[s.case].chamfer_inside_outer_e3 for s in g]):.2f}, "
                 f"carve {np.mean([carve[s.case].chamfer_inside_outer_e3 for s in g]):.2f}, "
                 f"fit {np.mean([s.chamfer_inside_outer_e3 for s in g]):.2f}" if floor else ""))
    print(f"per case: CD ≤ 0.6× carve on {ok_cd}/{len(fit)}, both IoUs above carve on {ok_iou}/{len(fit)}")
    if not args.no_lifting:
        print("\n## Lifting\n")
        print(lifting_table(scores))
    print("\n## Colour spill (spider, cylinder 0.025 in front of a leg)\n")
    print("| backend | leg voxels coloured like the cylinder | leg surface voxels | seconds |")
    print("| --- | --- | --- | --- |")
    for name, bad, n, dt in spill(a):
        print(f"| {name} | {bad} | {n} | {dt:.2f} |")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "bench_reconstruct.json").write_text(json.dumps([asdict(s) for s in scores], indent=1))
        print(f"\nfigure: {novel_view_figure(rows, out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
