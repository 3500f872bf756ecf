"""Loading the real MVDream weights, without conversion, through ``preditor3d.weights``.

Two sources are understood:

* the **diffusers-format release** ``ashawkey/mvdream-sd2.1-diffusers`` (a folder, or its Hugging Face cache
  snapshot): ``unet/`` (``config.json`` + ``diffusion_pytorch_model.safetensors``, or the ``.fp16`` variant)
  whose tensors carry MVDream's own LDM names and load into :class:`~.unet.MultiViewUNet` with
  ``strict=True``; ``vae/`` (diffusers ``AutoencoderKL``), ``text_encoder/`` and ``tokenizer/`` (SD 2.1's
  transformers ``CLIPTextModel``/``CLIPTokenizer``) and ``scheduler/`` (its config: scaled_linear
  0.00085–0.012, 1000 steps, ε-prediction), from which diffusers' ``DDIMScheduler`` is built.
* the **original checkpoint** ``MVDream/MVDream`` → ``sd-v2.1-base-4view.pt`` (a pickled state dict, read
  with ``torch.load(weights_only=True)``): its UNet tensors are the ``model.diffusion_model.*`` keys. Its VAE
  and OpenCLIP text encoder use LDM/OpenCLIP names that would need converting, so they are taken instead
  from ``stabilityai/stable-diffusion-2-1-base`` (the same frozen SD 2.1 parts, in diffusers form); its
  noise schedule is :data:`MVDREAM_SCHEDULER_CONFIG` (MVDream's own, not SD 2.1's PNDM config).

Nothing is downloaded: a missing folder or file raises ``MissingWeightsError`` with the repository ids, the
layout expected and the options that point to a local copy. :func:`preflight` checks everything that can be
checked on disk without torch (this module imports torch, diffusers and transformers only inside the
loading functions): every config is a JSON object, the tokenizer is complete, the weight files' headers and
lengths are intact. A damaged file raises one-line ``DamagedWeightsError`` naming it, before, or when
loading finds what the preflight cannot (tensors that do not fit the model).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from ...weights import Checkpoint, DamagedWeightsError, MissingWeightsError, WeightsSpec, first_existing, resolve

if TYPE_CHECKING:  # hints only: importing this module must not import torch
    import torch

    from .unet import MultiViewUNet, UNetConfig

MVDREAM_DIFFUSERS = WeightsSpec(
    repo_id="ashawkey/mvdream-sd2.1-diffusers",
    licence="CreativeML OpenRAIL-M (MVDream's weights licence)",
    layout=("unet/config.json", "vae/config.json", "text_encoder/config.json", "tokenizer",
            "scheduler/scheduler_config.json"),
    option="--weights",
)
UNET_FILES = ("diffusion_pytorch_model.safetensors", "diffusion_pytorch_model.fp16.safetensors")
#: What diffusers' ``AutoencoderKL`` and transformers' ``CLIPTextModel`` read, preferred first (the fp16
#: variants are loaded with ``variant="fp16"`` when they are the only copy).
VAE_FILES = ("diffusion_pytorch_model.safetensors", "diffusion_pytorch_model.fp16.safetensors",
             "diffusion_pytorch_model.bin", "diffusion_pytorch_model.fp16.bin")
TEXT_ENCODER_FILES = ("model.safetensors", "model.fp16.safetensors", "pytorch_model.bin", "pytorch_model.fp16.bin")
ORIGINAL_FILE = "sd-v2.1-base-4view.pt"
MVDREAM_ORIGINAL = WeightsSpec(
    repo_id="MVDream/MVDream",
    licence="CreativeML OpenRAIL-M",
    layout=(ORIGINAL_FILE,),
    option="--weights (the .pt file or its folder)",
)
SD21_BASE = WeightsSpec(
    repo_id="stabilityai/stable-diffusion-2-1-base",
    licence="CreativeML OpenRAIL++-M",
    layout=("vae/config.json", "text_encoder/config.json", "tokenizer", "scheduler/scheduler_config.json"),
    option="base_weights (only with the original MVDream checkpoint)",
)
ORIGINAL_PREFIX = "model.diffusion_model."
#: MVDream's noise schedule as a diffusers ``DDIMScheduler`` config: the diffusers port's
#: ``scheduler/scheduler_config.json``, and the equivalent of the original checkpoint's ``sd-v2-base.yaml``
#: (1000 steps, ``linear_start`` 0.00085, ``linear_end`` 0.012 with LDM's "linear" = linear in √β, i.e.
#: diffusers' "scaled_linear"; LDM's uniform DDIM steps c·k + 1 = "leading" spacing with ``steps_offset`` 1;
#: ᾱ_prev of the last step ᾱ_0 = ``set_alpha_to_one`` off), used for the ``.pt`` whose SD 2.1 parts carry a
#: PNDM config. LDM's uniform spacing takes range(0, 1000, 1000 // K), which is K steps only when K divides
#: 1000 (41 requested steps give 42 there; diffusers gives 41).
MVDREAM_SCHEDULER_CONFIG = {
    "_class_name": "DDIMScheduler", "beta_start": 0.00085, "beta_end": 0.012, "beta_schedule": "scaled_linear",
    "num_train_timesteps": 1000, "steps_offset": 1, "clip_sample": False, "set_alpha_to_one": False,
    "prediction_type": "epsilon", "timestep_spacing": "leading",
}
#: MVDream's UNet context width when its checkpoint has no config (the original ``.pt``).
DEFAULT_CONTEXT_DIM = 1024


def resolve_sources(weights: str | Path | None = None, base_weights: str | Path | None = None) -> dict[str, Path]:
    """Where each part comes from: ``{"unet": file or unet folder, "parts": folder with vae/ text_encoder/
    tokenizer/ scheduler/}``. Raises :class:`MissingWeightsError` (never downloads)."""
    if weights is not None:
        p = Path(weights).expanduser()
        if p.is_file():
            return {"unet": p, "parts": resolve(SD21_BASE, base_weights)}
        if (p / ORIGINAL_FILE).is_file():
            return {"unet": p / ORIGINAL_FILE, "parts": resolve(SD21_BASE, base_weights)}
        folder = resolve(MVDREAM_DIFFUSERS, p)
        return {"unet": _unet_weights_dir(folder), "parts": folder}
    try:
        folder = resolve(MVDREAM_DIFFUSERS)
        return {"unet": _unet_weights_dir(folder), "parts": folder}
    except DamagedWeightsError:
        raise
    except MissingWeightsError as primary:
        try:
            ckpt = resolve(MVDREAM_ORIGINAL) / ORIGINAL_FILE
            return {"unet": ckpt, "parts": resolve(SD21_BASE, base_weights)}
        except MissingWeightsError as secondary:
            raise MissingWeightsError(
                f"{primary} (unet/ also holds {' or '.join(UNET_FILES)}.) Alternatively, the original "
                f"checkpoint: {secondary}"
            ) from None


def _unet_weights_dir(folder: Path) -> Path:
    """``folder/unet`` after checking it holds the UNet tensors (so a half-copied folder fails at once)."""
    unet = folder / "unet"
    if not any((unet / name).is_file() for name in UNET_FILES):
        raise DamagedWeightsError(
            f"missing UNet weights for {MVDREAM_DIFFUSERS.repo_id}: expected {' or '.join(UNET_FILES)} in {unet}; "
            f"get a good copy with `huggingface-cli download {MVDREAM_DIFFUSERS.repo_id}` and pass the folder with "
            "--weights PATH"
        )
    return unet


def _checkpoint_of(unet_source: Path, parts: Path) -> tuple[Checkpoint, Checkpoint]:
    """The checkpoints (folder + repository for the messages) of the UNet and of the other parts."""
    if unet_source.is_dir():  # the diffusers port: one folder for everything
        port = Checkpoint(unet_source.parent, MVDREAM_DIFFUSERS.repo_id)
        return port, (port if parts == unet_source.parent else Checkpoint(parts, SD21_BASE.repo_id))
    return Checkpoint(unet_source.parent, MVDREAM_ORIGINAL.repo_id), Checkpoint(parts, SD21_BASE.repo_id)


def preflight(weights: str | Path | None = None, base_weights: str | Path | None = None) -> dict[str, Path]:
    """Everything about MVDream's weights that can be checked without torch (milliseconds), before loading.

    Resolves the folders as :func:`resolve_sources` does (same result: ``{"unet": unet/ folder or the
    original .pt, "parts": folder with vae/ text_encoder/ tokenizer/ scheduler/}``), then checks: each
    config read later (``unet/config.json``, ``vae/config.json``, ``text_encoder/config.json``,
    ``scheduler/scheduler_config.json``, the tokenizer's JSON files) is a JSON object; the tokenizer holds a
    vocabulary (``tokenizer.json`` or ``vocab.json`` + ``merges.txt``) no larger than the text encoder's;
    the UNet, VAE and text-encoder weight files exist (fp16 variants accepted) and each safetensors
    header is readable and declares exactly the data the file holds (a ``.pt``: an intact archive); the
    text encoder's width is the UNet's context width (diffusers folder). Raises
    :class:`MissingWeightsError` (absent) or :class:`DamagedWeightsError` (present but incomplete or damaged),
    one line naming the file."""
    sources = resolve_sources(weights, base_weights)
    unet_ck, parts_ck = _checkpoint_of(sources["unet"], sources["parts"])
    if sources["unet"].is_dir():
        unet_cfg = unet_ck.json_object("unet/config.json") or {}
        unet_ck.weight_file("unet", UNET_FILES)
        context = unet_cfg.get("context_dim", DEFAULT_CONTEXT_DIM)
    else:
        unet_ck.check_weights(sources["unet"])
        context = None  # the original checkpoint has no config to compare with
    parts_ck.json_object("vae/config.json")
    parts_ck.weight_file("vae", VAE_FILES)
    text_cfg = parts_ck.json_object("text_encoder/config.json", model_types=("clip_text_model",),
                                    what="a CLIP text encoder") or {}
    parts_ck.weight_file("text_encoder", TEXT_ENCODER_FILES)
    vocab = text_cfg.get("vocab_size")
    parts_ck.tokenizer("tokenizer", "bpe", vocab_size=vocab if isinstance(vocab, int) else None)
    parts_ck.json_object("scheduler/scheduler_config.json")
    hidden = text_cfg.get("hidden_size")
    if isinstance(hidden, int) and isinstance(context, int) and hidden != context:
        raise parts_ck.damaged(parts_ck.root / "text_encoder" / "config.json",
                               f"describes a text encoder of width {hidden} but the UNet reads context of width "
                               f"{context}: the parts come from different checkpoints", "get matching parts")
    return sources


def _unet_state_dict(source: Path) -> tuple[dict[str, "torch.Tensor"], "UNetConfig", Path, Checkpoint]:
    """The UNet tensors (LDM names), config, the file they came from and its checkpoint (for messages),
    from a diffusers ``unet/`` folder or an original checkpoint."""
    from .unet import UNetConfig

    if source.is_dir():
        ck = Checkpoint(source.parent, MVDREAM_DIFFUSERS.repo_id)
        cfg_file = source / "config.json"
        config = UNetConfig()
        if cfg_file.is_file():
            data = ck.json_object(f"{source.name}/config.json") or {}
            try:
                config = UNetConfig.from_dict(data)
            except (TypeError, ValueError) as exc:
                raise ck.damaged(cfg_file, f"does not describe MVDream's UNet ({exc})") from None
        name = first_existing(source, UNET_FILES)
        if name is None or not (source / name).is_file():
            raise DamagedWeightsError(
                f"missing UNet weights for {MVDREAM_DIFFUSERS.repo_id}: expected {' or '.join(UNET_FILES)} in "
                f"{source}; get a good copy with `huggingface-cli download {MVDREAM_DIFFUSERS.repo_id}` and pass "
                "the folder with --weights PATH")
        return _read_tensors(source / name, ck), config, source / name, ck
    ck = Checkpoint(source.parent, MVDREAM_ORIGINAL.repo_id)
    state = _read_tensors(source, ck)
    if isinstance(state, dict) and isinstance(state.get("state_dict"), dict):
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise ck.damaged(source, f"holds a {type(state).__name__}, not a state dict of tensors")
    if any(k.startswith(ORIGINAL_PREFIX) for k in state):
        state = {k[len(ORIGINAL_PREFIX):]: v for k, v in state.items() if k.startswith(ORIGINAL_PREFIX)}
    return state, UNetConfig(), source, ck


def _read_tensors(path: Path, ck: Checkpoint) -> Any:
    """A safetensors file or a ``torch.save`` file (``weights_only``), any failure one line naming it."""
    ck.check_weights(path)  # the torch-free checks first: a truncated file says so
    with ck.loading(path.relative_to(ck.root).as_posix(), "tensors"):
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            return load_file(str(path))
        import torch

        mmap = _is_zip(path)  # torch can memory-map only its zip format
        return torch.load(str(path), map_location="cpu", weights_only=True, mmap=mmap)


def _is_zip(path: Path) -> bool:
    import zipfile

    return zipfile.is_zipfile(path)


def load_unet(source: str | Path, device: "torch.device | str" = "cpu", dtype: "torch.dtype | None" = None,
              config: "UNetConfig | None" = None) -> "MultiViewUNet":
    """Build :class:`MultiViewUNet` and load its weights strictly (no renaming, no conversion).

    ``config`` overrides the architecture read from ``unet/config.json`` (an original checkpoint has none:
    it is MVDream's ``sd-v2-base.yaml`` UNet, the default :class:`UNetConfig`). ``dtype`` defaults to
    float32. Tensors that do not fit (missing, unexpected, other shapes) raise :class:`DamagedWeightsError`
    naming the file."""
    import torch

    from .unet import MultiViewUNet

    state, found, file, ck = _unet_state_dict(Path(source))
    config = config or found
    described_by = (file.parent / "config.json") if Path(source).is_dir() else file
    with ck.loading(described_by.relative_to(ck.root).as_posix(), "MVDream's UNet"), torch.device("meta"):
        unet = MultiViewUNet(config)
    ck.check_state_dict(file, "MVDream's UNet layout", state, unet.state_dict())
    unet.load_state_dict(state, strict=True, assign=True)
    return unet.to(device=device, dtype=dtype or torch.float32)


def _variant(folder: Path, names: tuple[str, ...]) -> str | None:
    """``"fp16"`` when the fp16 copy is the one to load (the only one there), else None."""
    name = first_existing(folder, names)
    return "fp16" if name is not None and ".fp16." in name else None


def load_components(weights: str | Path | None = None, base_weights: str | Path | None = None,
                    device: "torch.device | str" = "cpu", dtype: "torch.dtype | None" = None) -> dict[str, Any]:
    """unet, vae, text_encoder, tokenizer, scheduler (config dict) for :class:`~.pipeline.MVDreamEditor`.

    Runs :func:`preflight` first (fails before anything is built), then loads every part, refusing one whose
    tensors do not all fit its model (one line naming the file)."""
    sources = preflight(weights, base_weights)
    import torch
    from diffusers import AutoencoderKL
    from transformers import CLIPTextModel, CLIPTokenizer

    from .inversion import NoiseSchedule

    _, parts_ck = _checkpoint_of(sources["unet"], sources["parts"])
    parts = sources["parts"]
    vae_file = first_existing(parts / "vae", VAE_FILES)
    vae = parts_ck.load_pretrained(AutoencoderKL, "vae", "diffusers' AutoencoderKL", weights=vae_file,
                                   torch_dtype=torch.float32, variant=_variant(parts / "vae", VAE_FILES))
    parts_ck.load_config("text_encoder", "a CLIPTextModel")
    text_file = first_existing(parts / "text_encoder", TEXT_ENCODER_FILES)
    text_encoder = parts_ck.load_pretrained(CLIPTextModel, "text_encoder", "a CLIPTextModel", weights=text_file,
                                            ignore_mismatched_sizes=True,
                                            variant=_variant(parts / "text_encoder", TEXT_ENCODER_FILES))
    with parts_ck.loading("tokenizer", "a CLIPTokenizer"):
        tokenizer = CLIPTokenizer.from_pretrained(str(parts / "tokenizer"))
    if sources["unet"].is_dir():  # the diffusers port: its own DDIM config
        scheduler = parts_ck.json_object("scheduler/scheduler_config.json") or {}
    else:  # the original checkpoint: MVDream's schedule, not SD 2.1's PNDM config
        scheduler = dict(MVDREAM_SCHEDULER_CONFIG)
    with parts_ck.loading("scheduler/scheduler_config.json", "MVDream's noise schedule"):
        NoiseSchedule.from_config(scheduler)
    unet = load_unet(sources["unet"], device=device, dtype=dtype)
    return {"unet": unet, "vae": vae, "text_encoder": text_encoder, "tokenizer": tokenizer, "scheduler": scheduler}
