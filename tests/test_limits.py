"""Sizes checked before anything is allocated: maxima and the memory this machine has free."""

from __future__ import annotations

import pytest

from preditor3d import limits
from preditor3d.limits import LimitError, available_memory, check_render, check_resolution


def test_available_memory_is_known_here():
    mem = available_memory()
    assert mem is None or mem > 0


def test_resolution_maxima_and_memory(monkeypatch):
    check_resolution(128)
    with pytest.raises(LimitError, match="--resolution must be between 16 and 1024, got 2000"):
        check_resolution(2000)
    monkeypatch.setattr(limits, "available_memory", lambda: 2 * 10**9)
    check_resolution(256)  # 1.3 GB estimated
    with pytest.raises(LimitError, match=r"--resolution 512 needs about 10.7 GB of memory and 2.0 GB are available"):
        check_resolution(512)


def test_render_maxima_and_memory(monkeypatch):
    check_render(4, 256)
    with pytest.raises(LimitError, match="--size must be between 32 and 4096"):
        check_render(4, 100000)
    with pytest.raises(LimitError, match="number of views must be between 1 and 720"):
        check_render(100000, 256)
    monkeypatch.setattr(limits, "available_memory", lambda: 10**9)
    with pytest.raises(LimitError, match="360 views of 1024×1024 pixels needs about"):
        check_render(360, 1024)


def test_unknown_memory_does_not_block(monkeypatch):
    monkeypatch.setattr(limits, "available_memory", lambda: None)
    check_resolution(1024)
