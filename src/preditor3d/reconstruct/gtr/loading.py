"""GTR's released checkpoint (``snap-research/gtr``, ``ckpt.pth``): where it is, a torch-free preflight,
and strict loading into :mod:`.model` (no renaming, no conversion, ``torch.load(weights_only=True)``).

The file is the official training state: ``{"pipeline": {"generator": ..., "field": ...}, ...}`` (the
state dicts of ``GeneratorV3`` and ``BaseNeRF``); a file holding ``generator`` and ``field`` at its top
level is read as well. Importing this module does not import torch.
"""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ...weights import Checkpoint, DamagedWeightsError, MissingWeightsError, WeightsSpec, resolve

if TYPE_CHECKING:  # hints only
    import torch

    from .model import GTRConfig, TriplaneField, TriplaneGenerator

CKPT_FILE = "ckpt.pth"
GTR_WEIGHTS = WeightsSpec(
    repo_id="snap-research/gtr",
    licence="Snap Inc. Non-Commercial License: non-commercial research use only",
    layout=(CKPT_FILE,),
    option="--weights-gtr",
)


def resolve_checkpoint(weights: str | Path | None = None) -> Path:
    """The ``ckpt.pth`` file: ``weights`` (the file or its folder), else ``$PREDITOR3D_WEIGHTS`` or the
    Hugging Face cache. Raises :class:`MissingWeightsError` (one line: repository, licence, flag)."""
    if weights is not None:
        p = Path(weights).expanduser()
        if p.is_file():
            return p
        return resolve(GTR_WEIGHTS, p) / CKPT_FILE
    return resolve(GTR_WEIGHTS) / CKPT_FILE


def preflight(weights: str | Path | None = None) -> Path:
    """Everything about GTR's weights that can be checked without torch (milliseconds): the checkpoint
    exists and is an intact torch archive. Returns its path; raises :class:`MissingWeightsError` or
    :class:`DamagedWeightsError` (one line naming the file). The command line calls this before it
    imports anything heavy."""
    path = resolve_checkpoint(weights)
    Checkpoint(path.parent, GTR_WEIGHTS.repo_id).check_weights(path)
    return path


def _state_dicts(path: Path, ck: Checkpoint) -> tuple[dict[str, Any], dict[str, Any]]:
    """The generator's and the field's state dicts from the checkpoint file."""
    import torch

    with ck.loading(path.name, "GTR's checkpoint"):
        data = torch.load(str(path), map_location="cpu", weights_only=True, mmap=zipfile.is_zipfile(path))
    root = data.get("pipeline", data) if isinstance(data, dict) else None
    if not (isinstance(root, dict) and isinstance(root.get("generator"), dict) and isinstance(root.get("field"), dict)):
        found = sorted(map(str, root))[:6] if isinstance(root, dict) else type(data).__name__
        raise ck.damaged(path, f"is not GTR's checkpoint: expected 'generator' and 'field' state dicts (under "
                         f"'pipeline'), found {found}")
    return root["generator"], root["field"]


def build(config: "GTRConfig | None" = None, device: "torch.device | str | None" = None
          ) -> tuple["TriplaneGenerator", "TriplaneField"]:
    """The two networks of ``config`` (the release's by default), random-initialised; ``device="meta"``
    builds them without memory (for the layout test)."""
    import torch

    from .model import GTRConfig, TriplaneField, TriplaneGenerator

    config = config or GTRConfig()
    with torch.device(device or "cpu"):
        return TriplaneGenerator(config), TriplaneField(config)


def load_gtr(weights: str | Path | None = None, device: "torch.device | str" = "cpu",
             dtype: "torch.dtype | None" = None, config: "GTRConfig | None" = None
             ) -> tuple["TriplaneGenerator", "TriplaneField"]:
    """GTR's generator and field with the released weights, loaded strictly, in eval mode.

    Runs :func:`preflight` first. Tensors that do not fit the architecture (missing, unexpected, other
    shapes) raise :class:`DamagedWeightsError` naming the file. ``dtype`` (default float32) applies to
    the generator; the field stays float32 (it is tiny and decodes the grids)."""
    import torch

    path = preflight(weights)
    ck = Checkpoint(path.parent, GTR_WEIGHTS.repo_id)
    gen_state, field_state = _state_dicts(path, ck)
    generator, field = build(config, device="meta")
    ck.check_state_dict(path, "GTR's generator (GeneratorV3)", gen_state, generator.state_dict())
    ck.check_state_dict(path, "GTR's field (BaseNeRF)", field_state, field.state_dict())
    with ck.loading(path.name, "GTR's generator and field"):
        generator.load_state_dict(gen_state, strict=True, assign=True)
        field.load_state_dict(field_state, strict=True, assign=True)
    generator = generator.to(device=device, dtype=dtype or torch.float32).eval()
    field = field.to(device=device, dtype=torch.float32).eval()
    return generator, field


__all__ = ["CKPT_FILE", "GTR_WEIGHTS", "DamagedWeightsError", "MissingWeightsError", "build", "load_gtr",
           "preflight", "resolve_checkpoint"]
