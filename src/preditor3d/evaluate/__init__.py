"""Evaluation, in three parts: metrics (:mod:`.geometry` — Chamfer, F-score, exact point-to-surface
distances; :mod:`.images` — masked PSNR / SSIM; :mod:`.clip` — the paper's directional CLIP metrics),
the runner (:mod:`.runner` — :func:`score_pair` for ``preditor3d eval``, :func:`run_bench` and
:func:`bench_command` for ``preditor3d bench``) and the report (:mod:`.report` — text, tables, plots,
pages). Geometry and image metrics are numpy/scipy only; CLIP needs the ``preditor3d[diffusion]`` extra
and real weights, and is skipped when absent.
"""

from __future__ import annotations

_RUNNER = ("BENCH_FILES", "CaseScore", "EvalConfig", "bench_command", "region_pixels", "run_bench", "score_case",
           "score_pair", "surface_points")
__all__ = list(_RUNNER)


def __getattr__(name: str):
    """The runner's API, imported when first used: ``preditor3d.evaluate.clip`` (the CLI's torch-free
    weights check) must not pull in the pipeline."""
    if name in _RUNNER:
        from . import runner

        return getattr(runner, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
