"""The ``--device`` option: checked as text without torch, then against what torch can see.

:func:`check_device` runs at once (argument parsing, preflight) and imports nothing; :func:`require_device`
runs where a learned backend first puts something on the device, once torch is imported anyway. Both fail
with one line that says what was asked for and what to pass instead.
"""

from __future__ import annotations

import re
from typing import Any

#: What ``--device`` accepts (case-insensitive): the CPU, the first or N-th CUDA GPU, Apple's GPU.
DEVICES = ("cpu", "cuda", "cuda:N", "mps")
_DEVICE = re.compile(r"(cpu|cuda(:\d+)?|mps)")


def check_device(text: Any) -> str:
    """``text`` normalised (stripped, lower case: ``"cpu"``, ``"cuda"``, ``"cuda:N"`` or ``"mps"``), or
    :class:`ValueError` with one line listing the allowed values. Imports nothing."""
    value = str(text).strip().lower() if isinstance(text, str) else None
    if value is None and text is not None and type(text).__name__ == "device":  # a torch.device
        value = str(text)
    if value is None or not _DEVICE.fullmatch(value):
        raise ValueError(f"--device must be one of {', '.join(DEVICES)} (N a GPU index), got {text!r}")
    if value.startswith("cuda:"):
        value = f"cuda:{int(value[5:])}"  # "cuda:01" → "cuda:1"
    return value


def require_device(device: Any) -> Any:
    """The ``torch.device`` for ``device`` (text or a torch.device) after checking torch can use it;
    :class:`ValueError` with one line otherwise (no CUDA GPU visible, an index past the GPUs torch sees,
    MPS unavailable)."""
    value = check_device(device)
    import torch

    if value.startswith("cuda"):
        if not torch.cuda.is_available():
            build = f"torch {torch.__version__}" + (" is a CPU-only build" if torch.version.cuda is None
                                                    else f" built for CUDA {torch.version.cuda}")
            raise ValueError(f"--device {value}: no CUDA GPU is visible to torch ({build}); use --device cpu")
        if ":" in value:
            index, count = int(value.split(":")[1]), torch.cuda.device_count()
            if index >= count:
                raise ValueError(f"--device {value}: torch sees {count} CUDA GPU{'s' if count != 1 else ''} "
                                 f"(cuda:0{f' to cuda:{count - 1}' if count > 1 else ''}); use one of those "
                                 "or --device cpu")
    elif value == "mps":
        mps = getattr(torch.backends, "mps", None)
        if mps is None or not mps.is_available():
            raise ValueError(f"--device mps: Apple's MPS backend is not available to torch {torch.__version__} "
                             "on this machine; use --device cpu")
    return torch.device(value)
