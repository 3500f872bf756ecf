"""Sane maxima for sizes a user can ask for, and a memory estimate checked before anything is allocated.

A typo such as ``--resolution 2560`` or ``--size 100000`` should fail at once with what it would cost,
not after a minute of swapping. The estimates are deliberately generous upper bounds (bytes per voxel
or pixel of the largest working set, measured with ``benchmarks/bench_core.py``).
"""

from __future__ import annotations

import os

MIN_RESOLUTION, MAX_RESOLUTION = 16, 1024
MIN_SIZE, MAX_SIZE = 32, 4096
MAX_VIEWS = 720
MAX_STEPS = 1000  # the diffusion model was trained with 1000 timesteps
#: Peak bytes per grid voxel of the merge stage (dense grids of both fields, masks, marching cubes).
BYTES_PER_VOXEL = 80
#: Peak bytes per rendered pixel (rays in float64, hits, colour, depth, normals, face ids).
BYTES_PER_PIXEL = 260


class LimitError(ValueError):
    """A size beyond what is sane or what this machine's memory holds (one-line reason)."""


def available_memory() -> int | None:
    """Bytes of memory available to a new allocation now (Linux ``MemAvailable``), or None if unknown."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def _gb(n: float) -> str:
    return f"{n / 1e9:.1f} GB"


def check_memory(needed: float, what: str, hint: str) -> None:
    """Refuse ``what`` if it needs more than the memory available now."""
    avail = available_memory()
    if avail is not None and needed > avail:
        raise LimitError(f"{what} needs about {_gb(needed)} of memory and {_gb(avail)} are available; {hint}")


def check_range(value: float, lo: float, hi: float, option: str, hint: str = "") -> None:
    if not lo <= value <= hi:
        raise LimitError(f"{option} must be between {lo:g} and {hi:g}, got {value:g}{'; ' + hint if hint else ''}")


def check_resolution(a: int, option: str = "--resolution") -> None:
    """A grid of a³ voxels: within the maxima and this machine's memory."""
    check_range(a, MIN_RESOLUTION, MAX_RESOLUTION, option, "64, 128 (default) or 256 are typical")
    check_memory(float(a) ** 3 * BYTES_PER_VOXEL, f"{option} {a}", "use a smaller resolution (128 or 256)")


def check_render(views: int, size: int, option: str = "--size", copies: int = 1) -> None:
    """Rendering ``views`` images of size² pixels (``copies`` meshes at once): maxima and memory."""
    check_range(size, MIN_SIZE, MAX_SIZE, option)
    check_range(views, 1, MAX_VIEWS, "the number of views")
    check_memory(float(views) * size * size * BYTES_PER_PIXEL * copies, f"{views} views of {size}×{size} pixels",
                 "render fewer or smaller views")
