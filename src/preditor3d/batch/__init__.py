"""``preditor3d batch``: run many edits from a JOBS.jsonl file, resumably, on this machine or on Ray.

Importing this package is cheap (argparse only): the command line builds its parser from
:func:`add_batch_parser` and calls :func:`run_batch`; the runner, the engines and the pipeline are
imported when a batch starts. See :mod:`.runner` for the steps, :mod:`.recipe` for the line format,
:mod:`.manifest` for how a run survives being killed, :mod:`.engines` for where jobs run.
"""

from __future__ import annotations

import argparse
import os


def _positive(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if not 1 <= v <= 1024:
        raise argparse.ArgumentTypeError(f"expected a whole number from 1 to 1024, got {v}")
    return v


def default_workers() -> int:
    """One job per core this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def add_batch_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``batch`` command to the ``preditor3d`` subparsers (the caller's parser class is used)."""
    b = subparsers.add_parser(
        "batch", help="run many edits from a JOBS.jsonl file (resumable; local processes or Ray)",
        description="Run one edit per line of JOBS (a JSON recipe: mesh, masks or \"auto\", edited_views or "
                    "source+target, optional out and options), writing every output, a manifest, per-job "
                    "logs and summary.md/summary.json under --out. Run the same command again to resume: "
                    "finished jobs are skipped, failed ones too unless --retry-failed.")
    b.add_argument("jobs", metavar="JOBS.jsonl", help="one recipe per line (paths relative to this file); a "
                   "line may also name a recipe folder (recipe.json beside masks/ and edited_views/)")
    b.add_argument("--out", required=True, metavar="DIR", help="folder for the outputs, manifest/, logs/ and "
                   "the summary")
    b.add_argument("--workers", type=_positive, default=None, metavar="N",
                   help=f"jobs at a time on this machine (default: one per core, here {default_workers()}); "
                        "jobs with a learned stage run one at a time in one more process")
    b.add_argument("--ray", metavar="auto|ADDRESS", help="run the jobs as Ray tasks: 'auto' uses the cluster "
                   "this machine belongs to (or starts a local one), ADDRESS a given cluster (needs "
                   "pip install 'preditor3d[ray]')")
    b.add_argument("--retry-failed", action="store_true", help="run again the jobs that failed in an earlier run")
    b.add_argument("--device", default="cpu", help="torch device for learned stages in local runs: cpu, cuda, "
                   "cuda:N or mps (a Ray task that is given a GPU uses cuda)")
    b.add_argument("--force", action="store_true", help="replace files in --out that this batch did not write "
                   "(inputs are never replaced)")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                   help="put tracebacks of unexpected errors into the job logs")
    return b


def run_batch(args: argparse.Namespace) -> int:
    """The ``batch`` command: 0 when every job is done, 3 when some failed (see summary.md), 2 (by the
    caller, from the one-line error raised here) when the batch cannot start."""
    from pathlib import Path

    from ..devices import check_device
    from .runner import BatchOptions, run_batch_options

    opts = BatchOptions(jobs_file=Path(args.jobs), out=Path(args.out), workers=args.workers or default_workers(),
                        ray=args.ray, retry_failed=args.retry_failed, device=check_device(args.device),
                        force=args.force, progress=not args.quiet, debug=getattr(args, "debug", False))
    return run_batch_options(opts)


__all__ = ["add_batch_parser", "run_batch", "default_workers"]
