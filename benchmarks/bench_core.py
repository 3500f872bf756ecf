#!/usr/bin/env python
"""Core benchmark (CPU): per-stage seconds and peak memory at A = 64/128/256, and the ground-truth scores.

Each grid resolution runs in a fresh process, so its peak resident memory is its own. The cases are
ground-truth edits of the bundled real meshes (replace, remove, recolour, add; see preditor3d.gtedit);
the 2D edit is the case's edited views (with simulated collateral damage), regions come from the
model-free ``change`` backend.

    python benchmarks/bench_core.py                 # 5 cases × 3 merges × A = 64, 128, 256
    python benchmarks/bench_core.py --all           # all 18 cases
    python benchmarks/bench_core.py --resolutions 128 --json out.json
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import resource
import sys
import tempfile
from dataclasses import asdict
from pathlib import Path

DEFAULT_CASES = ("character-replace", "alien-remove", "robot-recolour", "truck-add", "cow-add")


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _child(case_dirs: list[str], resolution: int, merges: list[str], queue) -> None:
    from preditor3d.evaluate.runner import run_bench
    from preditor3d.gtedit import load_case

    cases = [load_case(d) for d in case_dirs]
    base = _rss_mb()
    scores = run_bench(cases, (resolution,), merges, ("change",), progress=False)
    queue.put(([asdict(s) | {"seconds_merge_stage": s.seconds_merge_stage} for s in scores], base, _rss_mb()))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--resolutions", type=int, nargs="+", default=[64, 128, 256])
    p.add_argument("--merges", nargs="+", default=["none", "copy", "average"])
    p.add_argument("--all", action="store_true", help="every standard case, not the 5-case subset")
    p.add_argument("--json", help="also write all rows to this JSON file")
    args = p.parse_args(argv)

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

    scores = [CaseScore(**{k: v for k, v in r.items() if k != "seconds_merge_stage"}) for r in rows]
    stages = list(dict.fromkeys(k for s in scores for k in s.seconds))
    print("## Per-stage seconds (mean over cases and merge modes) and peak memory\n")
    print("| A | " + " | ".join(stages) + " | merge stage (after the edited views) | peak RSS (MB) | "
          "peak RSS above start (MB) |")
    print("| --- |" + " --- |" * (len(stages) + 3))
    for a in args.resolutions:
        group = [s for s in scores if s.resolution == a]
        cells = [f"{sum(g.seconds.get(k, 0) for g in group) / len(group):.2f}" for k in stages]
        merge_stage = sum(g.seconds_merge_stage for g in group) / len(group)
        base, peak = memory[a]
        print(f"| {a} | " + " | ".join(cells) + f" | {merge_stage:.2f} | {peak:.0f} | {peak - base:.0f} |")
    print("\n## Ground truth: Chamfer to the input outside the dilated region (the paper's merge ablation), "
          "and inside it against the ground truth\n")
    print(ablation_table(scores))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
