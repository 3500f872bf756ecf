"""The batch runner: JOBS.jsonl → one ``edit`` per distinct recipe, resumable, with a summary.

1. Read and check every line (:mod:`.recipe`); a line that cannot be a job is reported and skipped.
2. Drop repeated recipes (same id), and refuse a second recipe that wants an output name already taken.
3. Against the manifest (:mod:`.manifest`): a job done before, whose outputs are still there with the
   same bytes, is skipped; one that failed before is skipped unless ``--retry-failed``.
4. Run the rest on an engine (:mod:`.engines`), and for each finished job: stage its outputs, move them
   into place (:mod:`preditor3d.safeio`), then record the manifest entry and write its log.
5. Write ``summary.json`` and ``summary.md`` (counts, seconds per stage with p50/p95, throughput).
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .manifest import Manifest, write_atomic
from .recipe import RESERVED, Job, load_jobs

SUMMARY_FORMAT = "preditor3d-batch-summary-v1"
EXIT_FAILED = 3  # the batch ran to its end, but some jobs failed or some lines were not jobs


class BatchError(ValueError):
    """A batch that cannot start (bad JOBS file, unusable --out), one line."""


@dataclass
class BatchOptions:
    """What ``preditor3d batch`` was asked to do."""

    jobs_file: Path
    out: Path
    workers: int = 1
    ray: str | None = None
    retry_failed: bool = False
    device: str = "cpu"
    force: bool = False
    progress: bool = True
    debug: bool = False


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _stats(values: list[float]) -> dict[str, float | int]:
    import numpy as np

    v = np.asarray([x for x in values if x is not None], dtype=float)
    if not len(v):
        return {"count": 0}
    return {"count": int(len(v)), "total": round(float(v.sum()), 3), "mean": round(float(v.mean()), 3),
            "p50": round(float(np.percentile(v, 50)), 3), "p95": round(float(np.percentile(v, 95)), 3),
            "max": round(float(v.max()), 3)}


class Runner:
    """One run of a batch (see the module docstring)."""

    def __init__(self, opts: BatchOptions) -> None:
        self.o = opts
        self.out = Path(opts.out)
        self.counts = dict.fromkeys(("done", "skipped", "failed", "failed_earlier", "invalid_lines",
                                     "duplicates"), 0)
        self.failures: list[dict[str, Any]] = []
        self.duplicates: list[dict[str, Any]] = []
        self.status: dict[str, str] = {}
        self.claims: dict[str, set[str]] = {}  # output path → ids of the manifest files that name it
        self.bar = None

    # ------------------------------------------------------------------------------------ messages
    def _say(self, text: str) -> None:
        line = f"preditor3d: batch: {text}"
        if self.bar is not None and not self.bar.disable:
            self.bar.write(line, file=sys.stderr)
        else:
            print(line, file=sys.stderr)

    def _where(self, line: int) -> str:
        return f"{self.o.jobs_file.name}:{line}"

    def _fail(self, line: int, job_id: str | None, error: str, when: str = "this run") -> None:
        self.failures.append({"line": line, "id": job_id, "error": error, "when": when})
        self._say(f"{self._where(line)}: " + (f"job {job_id} failed: " if job_id else "") + error
                  + (" (failed in an earlier run; --retry-failed runs it again)" if when == "earlier" else ""))

    # ------------------------------------------------------------------------------------ planning
    def _check_out(self) -> None:
        out = self.out
        if out.exists() and not out.is_dir():
            raise BatchError(f"--out {out} is a file, not a folder")
        if out.is_dir() and not (out / "manifest").is_dir() and not self.o.force:
            taken = [n for n in RESERVED if (out / n).exists()]
            if taken:
                raise BatchError(f"--out {out} already has {taken[0]}, not written by preditor3d batch; choose "
                                 "another folder or pass --force")

    def plan(self) -> list[Job]:
        """Every distinct job of the JOBS file; reports the lines that are not jobs and the repeats."""
        jobs, errors = load_jobs(self.o.jobs_file)
        self.lines = len(jobs) + len(errors)
        for e in errors:
            self.counts["invalid_lines"] += 1
            self._fail(e.line, None, e.error)
        unique: dict[str, Job] = {}
        by_out: dict[str, Job] = {}
        for job in jobs:
            if job.id in unique:
                self.counts["duplicates"] += 1
                self.duplicates.append({"line": job.line, "same_as_line": unique[job.id].line, "id": job.id})
                continue
            clash = by_out.get(job.out.casefold())
            if clash is not None:
                self.counts["invalid_lines"] += 1
                self._fail(job.line, None, f"out {job.out!r} is already the output of line {clash.line}; "
                                           "give this recipe another 'out'")
                continue
            unique[job.id] = job
            by_out[job.out.casefold()] = job
        out = self.out.resolve()
        for job in unique.values():
            for inp in job.inputs:
                if inp.slot != "mesh" and (out == inp.root.resolve() or inp.root.resolve() in out.parents):
                    raise BatchError(f"--out {self.out} is inside the input folder {inp.root} "
                                     f"({self._where(job.line)}); choose a folder outside the inputs")
        self.inputs = {p.resolve() for j in unique.values() for p in j.input_paths()}
        return list(unique.values())

    # ------------------------------------------------------------------------------------ running
    def spec(self, job: Job, ship: bool) -> dict[str, Any]:
        """What a worker needs: the edit's arguments with inputs as paths (or, shipped, as bytes)."""
        spec: dict[str, Any] = {"id": job.id, "out": job.out, "device": self.o.device, "debug": self.o.debug}
        if not ship:
            spec["argv"] = [job.resolve(a) for a in job.argv]
            return spec
        shipped, argv = {}, []
        for a in job.argv:
            if isinstance(a, tuple):
                inp = next(i for i in job.inputs if i.slot == a[1])
                shipped[inp.slot] = {"files": {rel: (inp.root / rel).read_bytes() for rel in inp.files
                                               if (inp.root / rel).is_file()}}
                argv.append(("input", inp.slot, inp.named))
            else:
                argv.append(a)
        spec["argv"], spec["shipped"] = argv, shipped
        return spec

    def _unclaimed(self, rel: str, job: Job) -> str | None:
        dest = self.out / rel
        if dest.resolve() in self.inputs:
            return f"{dest} is an input of this batch; an input is never overwritten (choose another 'out')"
        if dest.is_dir():
            return f"{dest} is a folder, where the job's output file goes"
        if (dest.exists() or dest.is_symlink()) and rel not in self.claims and not self.o.force:
            return f"{dest} already exists and was not written by this batch; pass --force to replace it"
        return None

    def _entry(self, job: Job, status: str, engine: str, result: dict[str, Any] | None = None,
               error: str | None = None) -> dict[str, Any]:
        e: dict[str, Any] = {"id": job.id, "status": status, "line": job.line, "jobs_file": str(self.o.jobs_file),
                             "out": job.out, "recipe": job.recipe, "learned": job.learned, "engine": engine,
                             "finished": _now(), "command": job.command(job.out)}
        if error:
            e["error"] = error
        if result:
            summary = result.get("summary") or {}
            e |= {"seconds": summary.get("seconds", {}), "seconds_total": summary.get("seconds_total"),
                  "wall_seconds": result.get("wall_seconds"), "cpu_seconds": result.get("cpu_seconds"),
                  "host": result.get("host"), "pid": result.get("pid")}
        return e

    def _log(self, job: Job, result: dict[str, Any] | None, entry: dict[str, Any]) -> None:
        parts = [f"# preditor3d batch job {job.id} ({self._where(job.line)}) — {entry['status']} {entry['finished']}",
                 f"recipe: {json.dumps(job.recipe, sort_keys=True)}",
                 f"command: {entry['command']}"]
        if result:
            parts += [f"host: {result.get('host')} pid {result.get('pid')} wall {result.get('wall_seconds')} s",
                      "--- stdout", (result.get("stdout") or "").rstrip(), "--- stderr",
                      (result.get("stderr") or "").rstrip()]
        if entry.get("error"):
            parts.append(f"error: {entry['error']}")
        (self.out / "logs").mkdir(exist_ok=True)
        write_atomic(self.out / "logs" / f"{job.id}.log", ("\n".join(parts) + "\n").encode())

    def commit(self, man: Manifest, job: Job, result: dict[str, Any], engine: str) -> None:
        """Put a finished job's outputs in place and record it (see :mod:`.manifest` for the order)."""
        from ..safeio import OutputError, StagedOutput

        error = result.get("error") if not result.get("ok") else None
        files: dict[str, bytes] = result.get("files") or {}
        if error is None:
            problem = next((p for p in (self._unclaimed(r, job) for r in files) if p), None)
            if problem:  # the folder, not the recipe, is at fault: not recorded, so a rerun tries again
                self.counts["failed"] += 1
                self.status[job.id] = "failed"
                self._fail(job.line, job.id, problem)
                return
            man.write_pending(job.id, list(files))
            for rel in files:
                self.claims.setdefault(rel, set()).add(job.id)
            stage = StagedOutput(self.out, force=True, inputs=job.input_paths())
            stage.label = self.out / job.out
            try:
                with stage:
                    for rel, data in files.items():
                        p = stage.path(rel)
                        with open(p, "wb") as f:
                            f.write(data)
                            f.flush()
                            os.fsync(f.fileno())
            except OutputError as exc:
                error = str(exc)
        if error is None:
            import hashlib

            entry = self._entry(job, "done", engine, result)
            entry["outputs"] = {rel: {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}
                                for rel, data in files.items()}
            man.record(entry)
            for rel in files:  # an older recipe that wrote the same file no longer owns it
                for other in self.claims.get(rel, set()) - {job.id}:
                    man.forget(other)
                self.claims[rel] = {job.id}
            self.counts["done"] += 1
            self.status[job.id] = "done"
        else:
            entry = self._entry(job, "failed", engine, result, error=error)
            man.record(entry)
            self.counts["failed"] += 1
            self.status[job.id] = "failed"
            self._fail(job.line, job.id, error)
        self._log(job, result, entry)

    def run(self) -> dict[str, Any]:
        """Run the batch; returns the summary (also written to ``summary.json`` / ``summary.md``)."""
        from tqdm.auto import tqdm

        self._check_out()
        if self.o.ray:
            import importlib.util

            if importlib.util.find_spec("ray") is None:
                raise BatchError("--ray needs Ray: pip install 'preditor3d[ray]'")
        t_start = time.perf_counter()
        jobs = self.plan()
        self.out.mkdir(parents=True, exist_ok=True)
        with Manifest(self.out) as man:
            entries = man.entries()
            todo: list[Job] = []
            for job in jobs:
                e = entries.get(job.id)
                if job.error is not None:
                    if not (e and e.get("status") == "failed" and e.get("error") == job.error):
                        entry = self._entry(job, "failed", "none", error=job.error)
                        man.record(entry)
                        self._log(job, None, entry)
                    self.counts["failed"] += 1
                    self.status[job.id] = "failed"
                    self._fail(job.line, job.id, job.error)
                elif e and e.get("status") == "done" and man.verify(e) is None:
                    # a runner killed between writing this entry and dropping its pending note left both
                    man.drop_pending(job.id)
                    self.counts["skipped"] += 1
                    self.status[job.id] = "skipped"
                elif e and e.get("status") == "failed" and not self.o.retry_failed:
                    self.counts["failed_earlier"] += 1
                    self.status[job.id] = "failed"
                    self._fail(job.line, job.id, e.get("error", "failed"), when="earlier")
                else:
                    todo.append(job)
            self.claims = man.claims()
            for job in list(todo):  # a file in the way is known now: do not run the job for nothing
                problem = self._unclaimed(job.out, job)
                if problem:
                    todo.remove(job)
                    self.counts["failed"] += 1
                    self.status[job.id] = "failed"
                    self._fail(job.line, job.id, problem)
            engine_name = "none"
            self.bar = tqdm(total=len(jobs), unit="job", desc="batch", file=sys.stderr, leave=True,
                            disable=None if self.o.progress else True, initial=len(jobs) - len(todo))
            t_run = time.perf_counter()
            interrupted = False
            try:
                if todo:
                    engine = self._engine()
                    engine_name = engine.name
                    try:
                        self._drive(man, engine, todo)
                    except BaseException as exc:  # Ctrl-C, a worker that cannot start: stop them all now
                        interrupted = isinstance(exc, KeyboardInterrupt)
                        engine.close(cancel=True)
                        raise
                    engine.close()
            finally:
                self.bar.close()
                summary = self.summary(man, jobs, engine_name, time.perf_counter() - t_run,
                                       time.perf_counter() - t_start, interrupted)
                self.write_summary(summary)
                if interrupted:
                    finished = summary["counts"]["done"] + summary["counts"]["skipped"]
                    self._say(f"stopped: {finished} of {len(jobs)} jobs finished and kept; run the same command "
                              "again to go on")
        return summary

    def _engine(self):
        from .engines import LocalEngine, RayEngine

        if self.o.ray:
            return RayEngine(self.o.ray, self.o.workers, self.o.device, debug=self.o.debug)
        return LocalEngine(self.o.workers)

    def _drive(self, man: Manifest, engine, todo: list[Job]) -> None:
        from collections import deque

        waiting = {True: deque(j for j in todo if j.learned), False: deque(j for j in todo if not j.learned)}
        by_id = {j.id: j for j in todo}
        ship = engine.name == "ray"
        while waiting[True] or waiting[False] or engine.busy():
            for learned in (True, False):
                while waiting[learned] and engine.free(learned):
                    engine.submit(self.spec(waiting[learned].popleft(), ship), learned)
            for result in engine.wait(timeout=0.5):
                self.commit(man, by_id[result["id"]], result, engine.name)
                self.bar.update(1)
                self.bar.set_postfix(done=self.counts["done"], failed=self.counts["failed"], refresh=False)

    # ------------------------------------------------------------------------------------ summary
    def summary(self, man: Manifest, jobs: list[Job], engine: str, run_seconds: float, wall: float,
                interrupted: bool) -> dict[str, Any]:
        entries = man.entries()
        finished = [entries[j.id] for j in jobs if self.status.get(j.id) in ("done", "skipped") and j.id in entries]
        stages: dict[str, list[float]] = {}
        for e in finished:
            for k, v in (e.get("seconds") or {}).items():
                stages.setdefault(k, []).append(v)
        done = self.counts["done"]
        return {
            "format": SUMMARY_FORMAT, "jobs_file": str(self.o.jobs_file), "out": str(self.out),
            "engine": engine, "workers": self.o.workers, "device": self.o.device, "finished_at": _now(),
            "interrupted": interrupted, "lines": self.lines, "jobs": len(jobs), "counts": dict(self.counts),
            "complete": all(self.status.get(j.id) in ("done", "skipped") for j in jobs) and not self.failures,
            "wall_seconds": round(wall, 3), "run_seconds": round(run_seconds, 3),
            "jobs_per_minute": round(60.0 * done / run_seconds, 2) if done and run_seconds > 0 else None,
            "stages": {k: _stats(v) for k, v in stages.items()},
            "job_seconds": _stats([e.get("seconds_total") for e in finished]),
            "job_wall_seconds": _stats([e.get("wall_seconds") for e in finished]),
            "job_cpu_seconds": _stats([e.get("cpu_seconds") for e in finished]),
            "failures": sorted(self.failures, key=lambda f: f["line"]), "duplicates": self.duplicates,
            "results": [{"line": j.line, "id": j.id, "out": j.out, "status": self.status.get(j.id, "not run")}
                        for j in jobs],
        }

    def write_summary(self, s: dict[str, Any]) -> None:
        write_atomic(self.out / "summary.json", json.dumps(s, indent=1, allow_nan=False).encode())
        write_atomic(self.out / "summary.md", format_summary(s).encode())


def format_summary(s: dict[str, Any]) -> str:
    """summary.md: counts, per-stage seconds (p50/p95 over finished jobs), failures."""
    c = s["counts"]
    rate = f", {s['jobs_per_minute']} jobs/min" if s.get("jobs_per_minute") else ""
    lines = [f"# Batch summary: {Path(s['jobs_file']).name}", "",
             f"{s['jobs']} jobs from {s['lines']} lines, engine {s['engine']} ({s['workers']} workers, device "
             f"{s['device']}), {s['run_seconds']:.1f} s running{rate}" + (" — interrupted" if s["interrupted"] else ""),
             "", "| done | skipped (done before) | failed | failed earlier (not retried) | invalid lines | repeats |",
             "| ---: | ---: | ---: | ---: | ---: | ---: |",
             f"| {c['done']} | {c['skipped']} | {c['failed']} | {c['failed_earlier']} | {c['invalid_lines']} | "
             f"{c['duplicates']} |", ""]
    if s["stages"]:
        lines += ["## Seconds per stage (finished jobs)", "", "| stage | jobs | mean | p50 | p95 | max |",
                  "| --- | ---: | ---: | ---: | ---: | ---: |"]
        rows = [*s["stages"].items(), ("total (edit)", s["job_seconds"]), ("wall (worker)", s["job_wall_seconds"]),
                ("CPU (worker)", s["job_cpu_seconds"])]
        for name, st in rows:
            if st.get("count"):
                lines.append(f"| {name} | {st['count']} | {st['mean']:.3f} | {st['p50']:.3f} | {st['p95']:.3f} | "
                             f"{st['max']:.3f} |")
        lines.append("")
    if s["failures"]:
        lines += ["## Failures", "", "| line | id | error |", "| ---: | --- | --- |"]
        for f in s["failures"]:
            err = f["error"].replace("|", "\\|") + (" (earlier run)" if f["when"] == "earlier" else "")
            lines.append(f"| {f['line']} | {f['id'] or '—'} | {err} |")
        lines.append("")
    if s["duplicates"]:
        lines += ["## Repeated recipes (run once)", ""]
        lines += [f"- line {d['line']} is line {d['same_as_line']} again ({d['id']})" for d in s["duplicates"]]
        lines.append("")
    return "\n".join(lines)


def run_batch_options(opts: BatchOptions) -> int:
    """Run a batch and print its one-line result; the exit code (0, or 3 when jobs failed)."""
    from .recipe import RecipeError

    try:
        s = Runner(opts).run()
    except RecipeError as exc:  # the JOBS file itself (not found, empty, not text)
        raise BatchError(str(exc)) from None
    c = s["counts"]
    print(f"batch: {c['done']} done, {c['skipped']} skipped, {c['failed'] + c['failed_earlier']} failed, "
          f"{c['invalid_lines']} invalid lines, {c['duplicates']} repeated; summary in {Path(s['out']) / 'summary.md'}")
    return 0 if s["complete"] else EXIT_FAILED
