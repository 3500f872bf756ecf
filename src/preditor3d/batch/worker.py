"""What runs in a worker process (a local pool's or a Ray task's): one job = one ``preditor3d edit`` call.

The worker calls the very code the ``edit`` command runs (:func:`preditor3d.cli.main`) with ``--json``
into a private temporary folder, and hands back the files it wrote (as bytes), the JSON summary (per-stage
seconds) and what it printed. It writes nothing where the user looks: the runner alone commits outputs,
so a worker killed at any moment leaves nothing half-written. A job shipped to another machine (Ray)
carries its input files' bytes; they are laid out in the temporary folder as they were on disk.

This module imports nothing heavy at import time: a pool's workers set their thread counts first.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import socket
import tempfile
import time
from pathlib import Path
from typing import Any

THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS")


def _die_with_parent() -> None:
    """Linux: this process gets SIGKILL when the runner dies (a killed runner leaves no busy orphans)."""
    try:
        import ctypes
        import signal

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def init_worker(threads: int, parent: int, warm: bool = True) -> None:
    """A local pool worker's start: thread counts (one job per core), die with the runner, leave Ctrl-C
    to the runner (it stops the pool), and import the pipeline once for all the jobs it will run."""
    for var in THREAD_VARIABLES:
        os.environ.setdefault(var, str(max(1, threads)))
    _die_with_parent()
    if os.getppid() != parent:  # the runner died before prctl took effect
        os._exit(1)
    import signal
    import threading

    from tqdm.std import tqdm

    # no bar is ever shown here, and tqdm's default lock is a semaphore that a killed worker would leak
    tqdm.set_lock(threading.RLock())

    from .. import cli  # noqa: F401 - installs the command's signal handlers

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if warm:  # the core, once for all the jobs this worker runs (so a job's wall time is its own)
        try:
            from .. import asset, pipeline, viewsio  # noqa: F401
        except Exception:  # noqa: BLE001 - an import error shows in each job's one-line error instead
            pass


def serve(fd: int) -> None:
    """A local worker's life (``python -m preditor3d.batch.worker FD``): read its settings from the
    socket ``fd``, start, say hello, then answer each job spec with ``fn(spec)``; None or a closed socket
    ends it."""
    import importlib
    import sys
    from multiprocessing.connection import Connection

    conn = Connection(fd)
    try:
        cfg = conn.recv()
        sys.path[:] = cfg["sys_path"]  # as the runner sees modules (a test's own job function, too)
        init_worker(cfg["threads"], cfg["parent"], cfg["warm"])
        module, _, name = cfg["fn"].partition(":")
        fn = getattr(importlib.import_module(module), name)
    except BaseException as exc:  # noqa: BLE001 - told to the runner as one line, then this process ends
        text = str(exc).strip().splitlines()
        conn.send(("failed", f"{type(exc).__name__}: {text[0] if text else ''}".rstrip(": ")))
        return
    conn.send(("ready", os.getpid()))
    while True:
        try:
            spec = conn.recv()
        except (EOFError, OSError):
            return
        if spec is None:
            return
        conn.send(fn(spec))


def _error_line(code: int, stderr: str) -> str:
    lines = [ln for ln in stderr.strip().splitlines() if ln.startswith("preditor3d: ")]
    if code in (130, 143):
        return "interrupted"
    if not lines:
        tail = stderr.strip().splitlines()
        return tail[-1] if tail else f"the edit stopped with exit code {code}"
    return lines[-1].removeprefix("preditor3d: ").removeprefix("error: ")


def _materialise(shipped: dict[str, Any], into: Path) -> dict[str, Path]:
    roots = {}
    for slot, item in shipped.items():
        root = into / slot
        for rel, data in item["files"].items():
            p = root / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(data)
        root.mkdir(parents=True, exist_ok=True)
        roots[slot] = root
    return roots


def run_job(spec: dict[str, Any]) -> dict[str, Any]:
    """Run one job (see :meth:`preditor3d.batch.runner.Runner.spec`) and return its result; never raises
    for a failing edit (its one-line error is in the result)."""
    from .. import cli

    started = time.time()
    t0, c0 = time.perf_counter(), time.process_time()
    tmp = Path(tempfile.mkdtemp(prefix="preditor3d-batch-"))
    result: dict[str, Any] = {"id": spec["id"], "host": socket.gethostname(), "pid": os.getpid(),
                              "started": started, "ok": False, "error": None, "files": {}, "summary": None}
    try:
        roots = _materialise(spec["shipped"], tmp / "in") if spec.get("shipped") else None
        argv = []
        for a in spec["argv"]:
            if isinstance(a, (list, tuple)):  # ("input", slot, named): a shipped input
                argv.append(str(roots[a[1]] / a[2]) if a[2] else str(roots[a[1]]))
            else:
                argv.append(a)
        out = tmp / "out" / spec["out"]
        argv = ["edit", *argv, "--out", str(out), "--json", "--quiet", "--device", spec.get("device", "cpu")]
        if spec.get("debug"):
            argv.append("--debug")
        stdout, stderr = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
            try:
                code = cli.main(argv)
            except SystemExit as exc:  # argparse's own exit (checked before; kept for safety)
                code = exc.code if isinstance(exc.code, int) else 2
        result["code"] = code
        result["stdout"], result["stderr"] = stdout.getvalue(), stderr.getvalue()
        if code == 0:
            try:
                result["summary"] = json.loads(result["stdout"])
            except json.JSONDecodeError:
                result["error"] = "the edit printed no JSON summary"
            folder = tmp / "out"
            result["files"] = {p.relative_to(folder).as_posix(): p.read_bytes()
                               for p in sorted(folder.rglob("*")) if p.is_file()}
            if not result["files"]:
                result["error"] = "the edit wrote no output file"
            result["ok"] = result["error"] is None
        else:
            result["error"] = _error_line(code, result["stderr"])
    except Exception as exc:  # noqa: BLE001 - a worker never dies of one job; the runner records the line
        text = str(exc).strip().splitlines()
        result["error"] = f"worker error: {type(exc).__name__}: {text[0] if text else ''}".rstrip(": ")
        result.setdefault("stdout", "")
        result.setdefault("stderr", "")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    result["wall_seconds"] = round(time.perf_counter() - t0, 3)
    result["cpu_seconds"] = round(time.process_time() - c0, 3)  # all this process's threads: load-independent
    return result


def ray_job(spec: dict[str, Any]) -> dict[str, Any]:
    """A Ray task's body: the same :func:`run_job` (Ray sets the thread counts and the visible GPU)."""
    return run_job(spec)


if __name__ == "__main__":  # the runner's local worker process
    import sys

    from preditor3d.batch.worker import serve as _serve  # this module as the package knows it

    _serve(int(sys.argv[1]))
