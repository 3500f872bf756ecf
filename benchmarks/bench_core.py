#!/usr/bin/env python
"""Core benchmark (CPU): per-stage seconds (cold and warm field cache) and peak memory at A = 64/128/256,
against the targets, and the ground-truth scores.

Each grid resolution runs in a fresh process, so its peak resident memory is its own. The cases are
ground-truth edits of the bundled real meshes (replace, remove, recolour, add; see preditor3d.gtedit);
the 2D edit is the case's edited views (with simulated collateral damage), regions come from the
model-free ``change`` backend. Every (case, merge) runs twice: *cold* with an empty field cache (a fresh
``$PREDITOR3D_CACHE``), then *warm* with the entry the cold run stored. The targets (issue 9) are on the
mean merge stage (everything after the edited views exist) and on the peak RSS of the A = 256 process.
The patch is the core's raw one (``extract.config.RAW``: marching cubes beside the kept triangles, vertex
colours); the edit's default artist's patch (stitched, decimated, textured) is timed by bench_output.py.

    python benchmarks/bench_core.py                 # 5 cases × 3 merges × A = 64, 128, 256
    python benchmarks/bench_core.py --all           # all 18 cases
    python benchmarks/bench_core.py --resolutions 128 --json out.json
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import resource
import sys
import tempfile
from dataclasses import asdict
from pathlib import Path

DEFAULT_CASES = ("character-replace", "alien-remove", "robot-recolour", "truck-add", "cow-add")


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


#: Targets (seconds of the mean merge stage; MB of peak RSS) by (resolution, cache state).
TARGET_SECONDS = {(128, "cold"): 1.0, (256, "cold"): 3.0, (256, "warm"): 1.5}
TARGET_RSS_MB = {256: 2048.0}


def _child(case_dirs: list[str], resolution: int, merges: list[str], queue) -> None:
    import os

    from preditor3d.evaluate.runner import make_detector, references, score_case
    from preditor3d.gtedit import load_case

    cases = [load_case(d) for d in case_dirs]
    base = _rss_mb()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n, case in enumerate(cases):
            refs = {"dir": case.dir, **references(case)}
            detector = make_detector(case, "change")
            for m in merges:
                os.environ["PREDITOR3D_CACHE"] = str(Path(tmp) / f"{n}-{m}")  # empty: a cold start
                for cache in ("cold", "warm"):
                    s = score_case(case, merge=m, resolution=resolution, regions="change", detector=detector,
                                   refs=refs)
                    rows.append(asdict(s) | {"seconds_merge_stage": s.seconds_merge_stage, "cache": cache})
    queue.put((rows, base, _rss_mb()))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--resolutions", type=int, nargs="+", default=[64, 128, 256])
    p.add_argument("--merges", nargs="+", default=["none", "copy", "average"])
    p.add_argument("--all", action="store_true", help="every standard case, not the 5-case subset")
    p.add_argument("--json", help="also write all rows to this JSON file")
    p.add_argument("--hugepages", action="store_true",
                   help="leave numpy's hugepage madvise on in the child processes (default: "
                        "NUMPY_MADVISE_HUGEPAGE=0, as the command-line entry sets it)")
    args = p.parse_args(argv)
    # The children are fresh interpreters (spawn): they import numpy after reading this.
    os.environ["NUMPY_MADVISE_HUGEPAGE"] = "1" if args.hugepages else os.environ.get("NUMPY_MADVISE_HUGEPAGE", "0")

    from preditor3d.evaluate.report import ablation_table
    from preditor3d.evaluate.runner import CaseScore
    from preditor3d.gtedit import make_cases

    with tempfile.TemporaryDirectory() as tmp:
        infos = make_cases(Path(tmp) / "cases")
        dirs = [str(i.dir) for i in infos if args.all or i.dir.name in DEFAULT_CASES]
        ctx = mp.get_context("spawn")
        rows, memory = [], {}
        for a in args.resolutions:
            q = ctx.Queue()
            proc = ctx.Process(target=_child, args=(dirs, a, args.merges, q))
            proc.start()
            got, base, peak = q.get()
            proc.join()
            rows += got
            memory[a] = (base, peak)
            print(f"A={a}: done ({len(got)} runs)", file=sys.stderr)

    def score(r: dict) -> CaseScore:
        return CaseScore(**{k: v for k, v in r.items() if k not in ("seconds_merge_stage", "cache")})

    cold = [score(r) for r in rows if r["cache"] == "cold"]
    warm = [score(r) for r in rows if r["cache"] == "warm"]
    stages = list(dict.fromkeys(k for s in cold for k in s.seconds if k not in ("render", "edit 2D")))
    print("## Per-stage seconds (mean over cases and merge modes), merge stage against the targets, peak memory\n")
    print("| A | field cache | " + " | ".join(stages) + " | merge stage (mean) | max | target | PASS/MISS | "
          "peak RSS (MB) | RSS target | PASS/MISS |")
    print("| --- | --- |" + " --- |" * (len(stages) + 7))
    for a in args.resolutions:
        for state, group in (("cold", [s for s in cold if s.resolution == a]),
                             ("warm", [s for s in warm if s.resolution == a])):
            cells = [f"{sum(g.seconds.get(k, 0) for g in group) / len(group):.2f}" for k in stages]
            merge_stage = [g.seconds_merge_stage for g in group]
            mean = sum(merge_stage) / len(merge_stage)
            target = TARGET_SECONDS.get((a, state))
            verdict = "" if target is None else ("PASS" if mean <= target else "MISS")
            base, peak = memory[a]
            rss_target = TARGET_RSS_MB.get(a)
            rss_verdict = "" if rss_target is None else ("PASS" if peak <= rss_target else "MISS")
            print(f"| {a} | {state} | " + " | ".join(cells) + f" | {mean:.2f} | {max(merge_stage):.2f} | "
                  + (f"≤ {target:g} s" if target else "") + f" | {verdict} | {peak:.0f} | "
                  + (f"≤ {rss_target:.0f}" if rss_target else "") + f" | {rss_verdict} |")
    same = all(c.chamfer_outside_e3 == w.chamfer_outside_e3 and c.mask_iou == w.mask_iou for c, w in zip(cold, warm))
    print(f"\nWarm runs give the same scores as cold ones: {'yes' if same else 'NO'}")
    print("\n## Ground truth: Chamfer to the input outside the dilated region (the paper's merge ablation), "
          "and inside it against the ground truth\n")
    print(ablation_table(cold))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
