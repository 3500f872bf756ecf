"""A small shared thread pool for numpy work cut into chunks: numpy releases the GIL inside its loops
(arithmetic, gathers), so chunks of one array operation run on every core the process may use.

``$PREDITOR3D_THREADS`` sets the number of threads (1: everything in the calling thread).
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

from ._signals import check_interrupted

_LOCK = threading.Lock()
_POOL: ThreadPoolExecutor | None = None
_POOL_SIZE = 0


def threads() -> int:
    """Threads to use: ``$PREDITOR3D_THREADS``, else the processors this process may run on (at most 8)."""
    env = os.environ.get("PREDITOR3D_THREADS", "").strip()
    if env.isdigit() and int(env) > 0:
        return int(env)
    try:
        return max(1, min(len(os.sched_getaffinity(0)), 8))
    except AttributeError:  # not Linux
        return max(1, min(os.cpu_count() or 1, 8))


def _pool(size: int) -> ThreadPoolExecutor:
    global _POOL, _POOL_SIZE
    with _LOCK:
        if _POOL is None or _POOL_SIZE != size:
            if _POOL is not None:
                _POOL.shutdown(wait=False)
            _POOL, _POOL_SIZE = ThreadPoolExecutor(size, thread_name_prefix="preditor3d"), size
        return _POOL


def for_chunks(n: int, fn: Callable[[slice], None], step: int = 1 << 16) -> None:
    """Call ``fn(slice)`` for consecutive slices that cover ``range(n)`` (``step`` long), spread over the
    pool; ``fn`` must write only its own slice of shared outputs. Exceptions reach the caller.

    A Ctrl-C that something swallowed earlier (an import that catches everything) is raised again after
    each chunk: the heavy loops all run through here, so it stops the run within a chunk's time rather
    than at the end of the stage; chunks not yet started are then cancelled."""
    slices = [slice(s, min(s + step, n)) for s in range(0, n, step)]
    k = threads()
    if k <= 1 or len(slices) <= 1 or threading.current_thread().name.startswith("preditor3d"):
        for sl in slices:
            fn(sl)
            check_interrupted()
        return
    futures = [_pool(k).submit(fn, sl) for sl in slices]
    try:
        for future in futures:
            future.result()
            check_interrupted()
    except BaseException:  # an error or a Ctrl-C: the chunks not yet started are dropped, not run
        for future in futures:
            future.cancel()
        raise
