"""Where jobs run: a local process pool (default) or Ray tasks (``--ray``). Both take job specs and hand
back result dicts (:func:`preditor3d.batch.worker.run_job`); the runner alone writes files.

Local: ``workers`` processes for the geometric jobs (one per core; numpy's threads split the cores) and
one more process for jobs with a learned stage (MVDream, grounding), so those run one at a time on the
GPU, with one model in memory. A worker that dies (killed, out of memory, a crash in native code) is
replaced, and only the job it held is recorded as failed. Ray: each job is a task asking for 1 CPU, and
1 GPU when it has a learned stage and the cluster has GPUs; inputs travel with the task (no shared file
system needed).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from multiprocessing.connection import Connection
from multiprocessing.connection import wait as mp_wait
from typing import Any

from . import worker

DIED = ("the worker process died while running this job (killed, out of memory, or a crash in native "
        "code); see its log")


class EngineError(ValueError):
    """An engine that cannot start (Ray missing or unreachable), one line."""


def died(spec: dict[str, Any], why: str = DIED) -> dict[str, Any]:
    return {"id": spec["id"], "ok": False, "error": why, "files": {}, "summary": None, "stdout": "",
            "stderr": "", "wall_seconds": None, "host": None, "pid": None}


class _Worker:
    """One worker process (``python -m preditor3d.batch.worker``) and the socket to it; ``job`` is the
    spec it runs now (None: idle). A fresh interpreter, not a fork of the runner (which has threads) and
    not multiprocessing's spawn (which re-runs the caller's main script)."""

    def __init__(self, fn, threads: int, warm: bool) -> None:
        mine, theirs = socket.socketpair()
        self.proc = subprocess.Popen([sys.executable, "-m", "preditor3d.batch.worker", str(theirs.fileno())],
                                     pass_fds=[theirs.fileno()], stdin=subprocess.DEVNULL)
        theirs.close()
        self.conn = Connection(mine.detach())
        self.conn.send({"sys_path": list(sys.path), "fn": f"{fn.__module__}:{fn.__qualname__}",
                        "threads": threads, "parent": os.getpid(), "warm": warm})
        self.ready = False
        self.job: dict[str, Any] | None = None

    def started(self) -> None:
        """Wait for the worker's hello (its imports done); a worker that cannot start is an EngineError."""
        try:
            msg = self.conn.recv()
        except (EOFError, OSError):
            msg = ("failed", f"it exited with code {self.proc.wait()}")
        if msg[0] != "ready":
            self.kill()
            raise EngineError(f"a local worker process cannot start: {msg[1]}")
        self.ready = True

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()
        self.conn.close()


class LocalEngine:
    """Worker processes on this machine: ``workers`` for geometric jobs, 1 for jobs with a learned stage.

    Each worker has its own pipe, so the runner knows which job each one holds: a worker that dies is
    replaced, and only the job it held is recorded as failed.
    """

    name = "local"

    def __init__(self, workers: int, cores: int | None = None, fn=worker.run_job, warm: bool = True) -> None:
        self.fn = fn  # what a worker runs per job (module-level, so a spawned process can import it)
        self.warm = warm  # import the pipeline when a worker starts
        self.workers = max(1, int(workers))
        cores = cores or len(os.sched_getaffinity(0))
        self.threads = max(1, cores // self.workers)
        self.size = {"cpu": self.workers, "learned": 1}
        self.groups: dict[str, list[_Worker]] = {"cpu": [], "learned": []}

    def _busy(self) -> list[_Worker]:
        return [w for g in self.groups.values() for w in g if w.job is not None]

    def free(self, learned: bool) -> bool:
        """Whether a job of this kind can start now."""
        kind = "learned" if learned else "cpu"
        group = self.groups[kind]
        return len(group) < self.size[kind] or any(w.job is None for w in group)

    def busy(self) -> bool:
        return bool(self._busy())

    def submit(self, spec: dict[str, Any], learned: bool) -> None:
        group = self.groups["learned" if learned else "cpu"]
        w = next((w for w in group if w.job is None), None)
        if w is None:
            w = _Worker(self.fn, self.threads, self.warm)
            group.append(w)
            w.started()
        w.conn.send(spec)
        w.job = spec

    def wait(self, timeout: float) -> list[dict[str, Any]]:
        """Results of the jobs that finished within ``timeout`` seconds (possibly none)."""
        busy = self._busy()
        if not busy:
            return []
        ready = set(mp_wait([w.conn for w in busy], timeout=timeout))
        results = []
        for w in busy:
            if w.conn not in ready:
                continue
            try:
                results.append(w.conn.recv())
                w.job = None
                continue
            except (EOFError, OSError):  # the process ended without a result: the job it held killed it
                pass
            results.append(died(w.job))
            w.kill()
            for g in self.groups.values():
                if w in g:
                    g.remove(w)
        return results

    def close(self, cancel: bool = False) -> None:
        """Stop the workers: at once (``cancel``; a running job writes only to its private folder), or
        after asking each to finish."""
        workers = [w for g in self.groups.values() for w in g]
        if not cancel:
            for w in workers:
                try:
                    w.conn.send(None)
                except OSError:
                    pass
            for w in workers:
                try:
                    w.proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    pass
        for w in workers:
            w.kill()
        self.groups = {"cpu": [], "learned": []}


class RayEngine:
    """Ray tasks: on the running cluster (``auto``: the one this machine knows, else a local runtime of
    ``workers`` CPUs; or an ADDRESS), or on the runtime this process has already started."""

    name = "ray"

    def __init__(self, address: str, workers: int, device: str, debug: bool = False) -> None:
        if not debug:  # Ray's native warnings (retries while connecting, …) would flood stderr
            os.environ.setdefault("RAY_BACKEND_LOG_LEVEL", "error")
        try:
            import ray
        except ImportError:
            raise EngineError("--ray needs Ray: pip install 'preditor3d[ray]'") from None
        self.ray = ray
        self.owns = False
        if not ray.is_initialized():
            kwargs = {"log_to_driver": False, "include_dashboard": False, "configure_logging": False}
            try:
                if address == "auto":
                    try:
                        ray.init(address="auto", **kwargs)
                    except ConnectionError:
                        ray.init(num_cpus=max(1, int(workers)), **kwargs)
                else:
                    ray.init(address=address, **kwargs)
            except (ConnectionError, ValueError, RuntimeError) as exc:
                why = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                raise EngineError(f"--ray {address}: cannot connect to a Ray cluster: {why}") from None
            self.owns = True
        res = ray.cluster_resources()
        self.cpus = max(1, int(res.get("CPU", 1)))
        self.gpus = int(res.get("GPU", 0))
        self.device = device
        self.task = ray.remote(worker.ray_job)
        self.inflight: dict[Any, tuple[bool, dict[str, Any]]] = {}

    def free(self, learned: bool) -> bool:
        """Keep every CPU (GPU) busy plus one task queued, so inputs in the object store stay bounded."""
        if learned:
            n = sum(1 for lrn, _ in self.inflight.values() if lrn)
            return n < (self.gpus + 1 if self.gpus else 1)
        n = sum(1 for lrn, _ in self.inflight.values() if not lrn)
        return n < self.cpus + 1

    def busy(self) -> bool:
        return bool(self.inflight)

    def submit(self, spec: dict[str, Any], learned: bool) -> None:
        gpu = learned and self.gpus > 0
        spec = dict(spec, device="cuda" if gpu else spec.get("device", self.device))
        ref = self.task.options(num_cpus=1, num_gpus=1 if gpu else 0, max_retries=2,
                                retry_exceptions=False).remote(spec)
        self.inflight[ref] = (learned, spec)

    def wait(self, timeout: float) -> list[dict[str, Any]]:
        if not self.inflight:
            return []
        ready, _ = self.ray.wait(list(self.inflight), num_returns=1, timeout=timeout)
        if ready:
            rest = [r for r in self.inflight if r not in ready]
            if rest:
                more, _ = self.ray.wait(rest, num_returns=len(rest), timeout=0)
                ready += more
        results = []
        for ref in ready:
            _, spec = self.inflight.pop(ref)
            try:
                results.append(self.ray.get(ref))
            except self.ray.exceptions.RayError as exc:  # a worker or node that died, out of memory
                text = str(exc).strip().splitlines()
                results.append(died(spec, f"Ray: {type(exc).__name__}: {text[0] if text else ''}".rstrip(": ")))
        return results

    def close(self, cancel: bool = False) -> None:
        if cancel:
            for ref in list(self.inflight):
                try:
                    self.ray.cancel(ref, force=True)
                except Exception:  # noqa: BLE001 - best effort on the way out
                    pass
        self.inflight.clear()
        if self.owns:
            self.ray.shutdown()
