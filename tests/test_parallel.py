"""The shared chunked thread pool (preditor3d._parallel)."""

import signal
import time

import numpy as np
import pytest

from preditor3d import _parallel, _signals


def test_chunks_cover_the_range_once_on_threads_and_alone(monkeypatch):
    for k in ("1", "2"):
        monkeypatch.setenv("PREDITOR3D_THREADS", k)
        hits = np.zeros(1000, dtype=int)

        def fn(sl):
            hits[sl] += 1

        _parallel.for_chunks(len(hits), fn, step=64)
        assert (hits == 1).all(), k


def test_a_swallowed_ctrl_c_stops_the_work_after_a_chunk(monkeypatch):
    """A signal recorded earlier (its KeyboardInterrupt swallowed by an import) is raised again after the
    first chunk, in the calling thread, on one thread or many."""
    monkeypatch.setattr(_signals, "_received", [signal.SIGINT])
    for k in ("1", "2"):
        monkeypatch.setenv("PREDITOR3D_THREADS", k)
        calls = []

        def fn(sl):
            calls.append(sl)
            time.sleep(0.01)  # work that takes time: the chunks queue up behind the first

        with pytest.raises(KeyboardInterrupt):
            _parallel.for_chunks(64 * 100, fn, step=64)
        assert len(calls) < 20, k  # a chunk per thread may have started; the rest are cancelled
