"""Throughput of ``preditor3d batch``: jobs per minute with 1 and 2 local workers (and Ray, with --ray).

Builds a small asset library of ground-truth cases of the bundled meshes (edited views provided, so no
learned stage runs), writes a JOBS.jsonl of distinct recipes (cases × merge modes), and runs the whole
batch once per setting into a fresh --out with an empty field cache, timing it end to end (worker
start-up included). Prints one markdown row per setting and the per-stage p50 over all jobs.

    python benchmarks/bench_batch.py                        # 12 jobs at A = 64, workers 1 and 2
    python benchmarks/bench_batch.py --resolution 128 --jobs 8 --workers 1 2 --ray
    python benchmarks/bench_batch.py --json out.json

The machine's load average is printed with each row: other processes sharing the cores slow every row.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from preditor3d import cli  # noqa: E402,F401 - the command's environment (signal handlers, numpy advice)
from preditor3d.batch.runner import BatchOptions, run_batch_options  # noqa: E402
from preditor3d.gtedit.cases import make_case  # noqa: E402

CASES = (("character", "remove", 0), ("alien", "remove", 0), ("truck", "remove", 0), ("character", "recolour", 1))
MERGES = ("average", "copy", "none")


def library(root: Path, n_jobs: int, resolution: int) -> Path:
    """``n_jobs`` distinct recipes over the cases (one per case and merge mode, cases first)."""
    lines = []
    made: set[str] = set()
    for merge in MERGES:
        for mesh, kind, seed in CASES:
            if len(lines) == n_jobs:
                break
            name = f"{mesh}-{kind}"
            if name not in made:
                make_case(mesh, kind, root / name, seed=seed)
                made.add(name)
            lines.append({"mesh": f"{name}/original.glb", "masks": f"{name}/masks",
                          "edited_views": f"{name}/views/edited", "out": f"{name}-{merge}.glb",
                          "options": {"resolution": resolution, "merge": merge}})
    jobs = root / "jobs.jsonl"
    jobs.write_text("".join(json.dumps(x) + "\n" for x in lines))
    return jobs


def run_setting(jobs: Path, root: Path, label: str, workers: int, ray: bool, run: int) -> dict:
    out = root / f"out-{label}-{run}"
    os.environ["PREDITOR3D_CACHE"] = str(root / f"cache-{label}-{run}")  # an empty field cache per setting
    load0 = os.getloadavg()[0]
    t = time.perf_counter()
    if ray:
        import ray as _ray

        _ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, configure_logging=False)
        t_ray = time.perf_counter() - t
    code = run_batch_options(BatchOptions(jobs_file=jobs, out=out, workers=workers, ray="auto" if ray else None,
                                          progress=False))
    wall = time.perf_counter() - t
    if ray:
        _ray.shutdown()
    s = json.loads((out / "summary.json").read_text())
    done = s["counts"]["done"]
    return {"setting": label, "workers": workers, "exit": code, "jobs": done, "wall_s": round(wall, 2),
            "jobs_per_min": round(60 * done / wall, 2), "ray_start_s": round(t_ray, 2) if ray else None,
            "job_wall_p50": s["job_wall_seconds"].get("p50"), "job_wall_p95": s["job_wall_seconds"].get("p95"),
            "edit_p50": s["job_seconds"].get("p50"), "cpu_p50": s["job_cpu_seconds"].get("p50"),
            "stages_p50": {k: v["p50"] for k, v in s["stages"].items()},
            "load_before": round(load0, 2), "load_after": round(os.getloadavg()[0], 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--jobs", type=int, default=12, help="distinct recipes in the batch (at most 12)")
    ap.add_argument("--resolution", type=int, default=64)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--ray", action="store_true", help="also run each worker count on a local Ray runtime")
    ap.add_argument("--json", metavar="PATH", help="write the rows as JSON")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-batch-") as tmp:
        root = Path(tmp)
        jobs = library(root, min(args.jobs, len(CASES) * len(MERGES)), args.resolution)
        rows = []
        for i, w in enumerate(args.workers):
            rows.append(run_setting(jobs, root, f"local-{w}", w, ray=False, run=i))
            if args.ray:
                rows.append(run_setting(jobs, root, f"ray-{w}", w, ray=True, run=i))
    print(f"\n{rows[0]['jobs']} jobs at A = {args.resolution}, {os.cpu_count()} cores "
          f"(shared with other processes: see the load columns)\n")
    print("| setting | workers | jobs | wall (s) | jobs/min | job wall p50 / p95 (s) | edit p50 (s) | CPU s/job p50 "
          "| jobs/min per free core (60 / CPU s) | load before → after |")
    print("| --- | ---: | ---: | ---: | ---: | --- | ---: | ---: | ---: | --- |")
    for r in rows:
        extra = f" (Ray start {r['ray_start_s']} s)" if r["ray_start_s"] is not None else ""
        ideal = round(60 / r["cpu_p50"], 1) if r["cpu_p50"] else None
        print(f"| {r['setting']}{extra} | {r['workers']} | {r['jobs']} | {r['wall_s']} | {r['jobs_per_min']} | "
              f"{r['job_wall_p50']} / {r['job_wall_p95']} | {r['edit_p50']} | {r['cpu_p50']} | {ideal} | "
              f"{r['load_before']} → {r['load_after']} |")
    stages = list(rows[0]["stages_p50"])
    print("\nper-stage p50 (s): | setting | " + " | ".join(stages) + " |")
    for r in rows:
        print(f"| {r['setting']} | " + " | ".join(str(r["stages_p50"].get(k)) for k in stages) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
