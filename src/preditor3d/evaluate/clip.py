"""Directional CLIP metrics of PrEditor3D (supplementary §6.4, eqs. 4–9), and the CLIP model behind them.

The formulas are the paper's own text (arXiv 2412.06592v1, supplementary §6.4 "Directional CLIP
Metrics"); where it leaves a case open (a zero direction, non-positive similarities in |x−y|_rel), the
function docstrings say which reading is used.

Symbols (the paper's, with N rendered views on a 360° orbit, N = 70 in the paper):
  F_II^i, F_IE^i  L2-normalised CLIP image embeddings of view i of the input / edited shape
  F_TI, F_TE      L2-normalised text embeddings of the input (source) / edited (target) prompt
  F_TW            text embedding of the edited word or phrase ("cat" for "a chicken riding a bike" →
                  "cat riding a bike"); F_TG the "generic" text ("object riding a bike"); both texts come
                  from ``segment.concepts`` (:func:`edit_phrases`), the differ that feeds grounding
  <·,·>           inner product; C(·,·) cosine (the paper calls it "cosine distance" but reports it with ↑,
                  i.e. uses the cosine *similarity*, as we do)

:func:`directional_metrics` is pure numpy; :class:`ClipScorer` wraps OpenAI's ViT-B/32 through
transformers (``openai/clip-vit-base-patch32``), imported lazily, from a local folder or the HF cache;
:func:`preflight` checks that folder on disk without torch or transformers.
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from PIL import Image

from ..devices import require_device
from ..segment.concepts import changing_concepts  # the prompt differ of an earlier stage (pure Python)
from .config import CLIP_VIEWS  # noqa: F401 - the paper's N = 70, re-exported
from ..weights import ENV_VAR, Checkpoint, DamagedWeightsError, MissingWeightsError, WeightsSpec, first_existing, hf_cache_dir, resolve

#: OpenAI CLIP's preprocessing (``clip.load(...)[1]``): resize the shortest side to 224 with bicubic
#: filtering, centre-crop 224×224, scale to [0,1], normalise with these per-channel statistics.
CLIP_MEAN = np.array([0.48145466, 0.4578275, 0.40821073], dtype=np.float32)
CLIP_STD = np.array([0.26862954, 0.26130258, 0.27577711], dtype=np.float32)

#: Scores are reported ×100 (paper, Tab. 3).
CLIP_SCALE = 100.0

#: Where the ViT-B/32 weights come from (licence: MIT, OpenAI CLIP). transformers reads
#: ``model.safetensors`` when present; the repository's main branch may hold only ``pytorch_model.bin``,
#: which transformers loads with ``torch.load(weights_only=True)``. The tokenizer is read from
#: ``tokenizer.json`` or ``vocab.json`` + ``merges.txt`` (the repository holds both).
CLIP_SPEC = WeightsSpec(
    repo_id="openai/clip-vit-base-patch32",
    licence="MIT",
    layout=("config.json", "model.safetensors", "tokenizer_config.json"),
    option="--clip-weights",
)
#: The weight files transformers reads, preferred first.
CLIP_WEIGHT_FILES = ("model.safetensors", "pytorch_model.bin")
_CLIP_SPEC_BIN = replace(CLIP_SPEC, layout=("config.json", "pytorch_model.bin", "tokenizer_config.json"))
_CLIP_SPEC_MSG = replace(CLIP_SPEC, layout=("config.json", "model.safetensors (or pytorch_model.bin)",
                                            "tokenizer_config.json with tokenizer.json or vocab.json + merges.txt"))

#: Each key of :func:`directional_metrics`: (label in the paper / literature, better when higher?).
METRICS: dict[str, tuple[str, bool]] = {
    "clip_dir": ("CLIP_dir (eq. 4)", True),
    "clip_dir_cos": ("CLIP_dir-cos (eq. 5)", True),
    "clip_dir_avg": ("CLIP_dir-avg (eq. 6)", True),
    "clip_dir_avg_cos": ("CLIP_dir-avg-cos (eq. 7)", True),
    "clip_diff_edit": ("CLIP_diff-edit (eq. 8)", False),
    "clip_diff_noedit": ("CLIP_diff-noedit (eq. 9)", False),
    "voxe_dir": ("Vox-E directional CLIP (raw dot of un-renormalised differences)", True),
    "nada_dir": ("StyleGAN-NADA directional CLIP (cosine of renormalised directions)", True),
}


def _unit_rows(name: str, x: np.ndarray, ndim: int) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != ndim:
        want = "(N,D)" if ndim == 2 else "(D,)"
        raise ValueError(f"{name} must be a {want} embedding array, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} holds NaN or infinite values")
    norm = np.linalg.norm(a, axis=-1, keepdims=True)
    if (norm == 0).any():
        raise ValueError(f"{name} holds a zero embedding, which has no direction")
    return a / norm


def _cos(x: np.ndarray, y: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Cosine along the last axis; 0 where either vector is (numerically) zero."""
    num = (x * y).sum(axis=-1)
    den = np.linalg.norm(x, axis=-1) * np.linalg.norm(y, axis=-1)
    return np.where(den > eps, num / np.maximum(den, eps), 0.0)


def relative_difference(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """|x − y|_rel = |x − y| / max(x, y) (paper, below eq. 9), element-wise.

    CLIP image–text cosines of renders are positive in practice; for the case max(x, y) ≤ 0, which the
    paper leaves undefined, we divide by max(|x|, |y|) instead (our extension), and x = y = 0 gives 0.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    den = np.maximum(x, y)
    den = np.where(den > 0, den, np.maximum(np.abs(x), np.abs(y)))
    diff = np.abs(x - y)
    return np.where(den > 0, diff / np.where(den > 0, den, 1.0), 0.0)


def directional_metrics(img_orig: np.ndarray, img_edit: np.ndarray, text_src: np.ndarray, text_tgt: np.ndarray,
                        text_word: np.ndarray, text_generic: np.ndarray) -> dict[str, float]:
    """All directional CLIP scores of one edit, ×100, from per-view image and prompt embeddings.

    img_orig, img_edit (N,D): embeddings of the same N views of the input / edited shape (row i ↔ view i);
    text_src, text_tgt, text_word, text_generic (D,): F_TI, F_TE, F_TW, F_TG. Every embedding is
    L2-normalised here first (a no-op for :class:`ClipScorer`'s outputs). With ΔI_i = F_IE^i − F_II^i and
    ΔT = F_TE − F_TI (differences *not* renormalised unless stated):

    * ``clip_dir``         eq. 4: (1/N) Σ_i <ΔI_i, ΔT>                                          ↑
    * ``clip_dir_cos``     eq. 5: (1/N) Σ_i C(ΔI_i, ΔT)                                         ↑
    * ``clip_dir_avg``     eq. 6: <(1/N) Σ_i ΔI_i, ΔT>                                          ↑
    * ``clip_dir_avg_cos`` eq. 7: C((1/N) Σ_i ΔI_i, ΔT)                                         ↑
    * ``clip_diff_edit``   eq. 8: (1/N) Σ_i |C(F_II^i, F_TW) − C(F_IE^i, F_TW)|_rel             ↓
    * ``clip_diff_noedit`` eq. 9: (1/N) Σ_i |C(F_II^i, F_TG) − C(F_IE^i, F_TG)|_rel             ↓
    * ``voxe_dir``  Vox-E's ``get_avg_CLIP_directional_sim``: (1/N) Σ_i <F_TI − F_TE, F_II^i − F_IE^i>, the
      raw dot product of un-renormalised differences. It is eq. 4 term by term (both signs flip), so it
      equals ``clip_dir``; it is kept under its own name because papers quote it as "Vox-E's".
    * ``nada_dir``  StyleGAN-NADA's direction score (1 − its directional loss): (1/N) Σ_i
      <ΔI_i/‖ΔI_i‖, ΔT/‖ΔT‖>, the cosine of renormalised directions — equal to ``clip_dir_cos`` by
      definition (Instruct-NeRF2NeRF's "CLIP directional similarity" is the same number).

    By linearity eq. 6 equals eq. 4 exactly (the paper's Tab. 3 shows them differing only in the last
    digit). A view whose embedding does not change (ΔI_i = 0) has cosine 0 in eqs. 5 and ``nada_dir``.
    """
    f_ii = _unit_rows("img_orig", img_orig, 2)
    f_ie = _unit_rows("img_edit", img_edit, 2)
    if f_ii.shape != f_ie.shape:
        raise ValueError(f"img_orig and img_edit must match view for view, got {f_ii.shape} and {f_ie.shape}")
    if len(f_ii) == 0:
        raise ValueError("img_orig holds no views")
    d = f_ii.shape[1]
    texts = {}
    for name, t in (("text_src", text_src), ("text_tgt", text_tgt), ("text_word", text_word),
                    ("text_generic", text_generic)):
        v = _unit_rows(name, t, 1)
        if v.shape != (d,):
            raise ValueError(f"{name} must have the image embeddings' width ({d},), got {v.shape}")
        texts[name] = v
    f_ti, f_te = texts["text_src"], texts["text_tgt"]
    f_tw, f_tg = texts["text_word"], texts["text_generic"]

    delta_i = f_ie - f_ii          # ΔI_i, (N,D)
    delta_t = f_te - f_ti          # ΔT, (D,)
    mean_delta_i = delta_i.mean(axis=0)

    clip_dir = float((delta_i @ delta_t).mean())
    clip_dir_cos = float(_cos(delta_i, delta_t[None]).mean())
    clip_dir_avg = float(mean_delta_i @ delta_t)
    clip_dir_avg_cos = float(_cos(mean_delta_i, delta_t))
    diff_edit = float(relative_difference(f_ii @ f_tw, f_ie @ f_tw).mean())
    diff_noedit = float(relative_difference(f_ii @ f_tg, f_ie @ f_tg).mean())

    # Vox-E's own arrangement: reference minus output for both text and image.
    voxe = float(((f_ii - f_ie) @ (f_ti - f_te)).mean())
    # StyleGAN-NADA: renormalise each direction, then the dot product.
    n_i = np.linalg.norm(delta_i, axis=1, keepdims=True)
    dir_i = np.where(n_i > 1e-12, delta_i / np.maximum(n_i, 1e-12), 0.0)
    dir_t = delta_t / max(float(np.linalg.norm(delta_t)), 1e-12)
    nada = float((dir_i @ dir_t).mean())

    values = {"clip_dir": clip_dir, "clip_dir_cos": clip_dir_cos, "clip_dir_avg": clip_dir_avg,
              "clip_dir_avg_cos": clip_dir_avg_cos, "clip_diff_edit": diff_edit,
              "clip_diff_noedit": diff_noedit, "voxe_dir": voxe, "nada_dir": nada}
    return {k: v * CLIP_SCALE for k, v in values.items()}


def edit_phrases(source: str, target: str) -> tuple[str, str]:
    """F_TW's and F_TG's texts from a prompt pair, from the project's one prompt differ
    (:func:`preditor3d.segment.concepts.changing_concepts`, which also feeds Grounding DINO): the edited
    phrase as the target names it and the generic prompt with it replaced by "object".

    The paper's example "a chicken riding a bike" → "cat riding a bike" gives ("cat", "object riding a
    bike"); an insertion "a pink monster" → "a pink monster with sunglasses" gives "sunglasses"; a deletion
    "a sofa with a red pillow" → "a sofa with no pillow" gives "pillow" (the target's own word for it).
    Raises ValueError when the prompts are the same or change no concept (pass the texts explicitly then).
    """
    if not isinstance(target, str) or not target.strip():
        raise ValueError("target prompt is empty")
    if isinstance(source, str) and source.lower().split() == target.lower().split():
        raise ValueError(f"source and target prompts are the same ({target!r}): there is no edit to score")
    change = changing_concepts(source, target)
    if change.kind == "none" or not change.edit_text:
        raise ValueError(f"no changing concept between {source!r} and {target!r}: name the edited phrase and the "
                         "generic text explicitly (--edit-word, --generic)")
    return change.edit_text, change.generic_prompt


def clip_preprocess(rgb: np.ndarray, size: int = 224) -> np.ndarray:
    """(N,H,W,3) float images in [0,1] → (N,3,size,size) float32 pixel values, as OpenAI CLIP does.

    Each view is quantised to 8 bits (as a saved render would be), resized so its shortest side is
    ``size`` with PIL's bicubic filter (``int(size·long/short)`` for the other side, torchvision's
    rule), centre-cropped (offsets rounded like torchvision's ``CenterCrop``), and normalised with
    :data:`CLIP_MEAN` / :data:`CLIP_STD`. No torchvision needed.
    """
    x = np.asarray(rgb)
    if x.ndim != 4 or x.shape[-1] != 3:
        raise ValueError(f"rgb must be (N,H,W,3) images, got shape {x.shape}")
    if size < 1:
        raise ValueError(f"size must be a positive pixel count, got {size}")
    if np.issubdtype(x.dtype, np.floating):
        if not np.isfinite(x).all() or x.min() < 0 or x.max() > 1:
            raise ValueError("rgb must hold finite values in [0,1]")
        x8 = np.round(x * 255.0).astype(np.uint8)
    elif x.dtype == np.uint8:
        x8 = x
    else:
        raise ValueError(f"rgb must be float in [0,1] or uint8, got dtype {x.dtype}")
    out = np.empty((len(x8), size, size, 3), dtype=np.uint8)
    for k, view in enumerate(x8):  # one PIL resize per view (N ≈ 70), not per pixel
        img = Image.fromarray(view)
        w, h = img.size
        short, long = (w, h) if w <= h else (h, w)
        if short != size:
            new_long = int(size * long / short)
            img = img.resize((size, new_long) if w <= h else (new_long, size), Image.BICUBIC)
        w, h = img.size
        if w < size or h < size:
            raise ValueError(f"view {k} is {h}×{w} after resizing, smaller than the {size}×{size} crop")
        top, left = int(round((h - size) / 2.0)), int(round((w - size) / 2.0))
        out[k] = np.asarray(img)[top:top + size, left:left + size]
    pix = (out.astype(np.float32) / 255.0 - CLIP_MEAN) / CLIP_STD
    return np.ascontiguousarray(pix.transpose(0, 3, 1, 2))


def resolve_clip_weights(weights: str | os.PathLike | None = None) -> Path:
    """The folder with ViT-B/32's config, weights and tokenizer files, or one MissingWeightsError that
    names the repository, the layout (safetensors or the .bin pickle) and every place looked in."""
    damaged = False
    for spec in (CLIP_SPEC, _CLIP_SPEC_BIN):
        try:
            return resolve(spec, weights)
        except DamagedWeightsError:  # an explicit folder holding part of either layout
            damaged = True
        except MissingWeightsError:
            pass
    if damaged and weights is not None:
        folder = Path(weights).expanduser()
        lacking = [rel for rel in ("config.json", "tokenizer_config.json") if not (folder / rel).exists()]
        if not any((folder / name).exists() for name in CLIP_WEIGHT_FILES):
            lacking.append("model.safetensors (or pytorch_model.bin)")
        raise DamagedWeightsError(f"incomplete weights folder for {CLIP_SPEC.repo_id}: {folder} lacks "
                                  f"{', '.join(lacking)}; get a good copy with `huggingface-cli download "
                                  f"{CLIP_SPEC.repo_id}` and pass it with {CLIP_SPEC.option} PATH")
    # The same places weights.resolve looked in, for the one message.
    names = (CLIP_SPEC.repo_id.replace("/", "--"), CLIP_SPEC.repo_id)
    if weights is not None:
        tried = [str(Path(weights).expanduser())]
    else:
        root = os.environ.get(ENV_VAR)
        tried = [str(Path(root).expanduser() / n) for n in names] if root else []
        tried.append(str(hf_cache_dir() / f"models--{names[0]}" / "snapshots"))
    raise MissingWeightsError(_CLIP_SPEC_MSG.message(tried))


def preflight(weights: str | os.PathLike | None = None) -> Path:
    """The ViT-B/32 folder (as :func:`resolve_clip_weights`) after the checks that need no torch
    (milliseconds): ``config.json`` is a JSON object of model type ``clip``; ``model.safetensors`` (or
    ``pytorch_model.bin``) has a readable header and exactly the data it declares (a ``.bin``: an intact
    archive); the tokenizer (``tokenizer.json``, or ``vocab.json`` + ``merges.txt``; ``tokenizer_config.json``
    and the other JSON files) parses, holds a vocabulary and merges, and no more tokens than the text
    model embeds. Raises :class:`MissingWeightsError` (absent) or
    :class:`~preditor3d.weights.DamagedWeightsError` (damaged), one line naming the file."""
    folder = resolve_clip_weights(weights)
    ck = Checkpoint(folder, CLIP_SPEC.repo_id)
    cfg = ck.json_object("config.json", model_types=("clip",), what="CLIP") or {}
    ck.weight_file("", CLIP_WEIGHT_FILES)
    text = cfg.get("text_config")
    vocab = text.get("vocab_size") if isinstance(text, dict) else None
    ck.tokenizer("", "bpe", vocab_size=vocab if isinstance(vocab, int) else None)
    return folder


def _check_tokenizer(text_config: Any, tokenizer: Any) -> None:
    """The text embedding is read at the end-of-text token: make sure model and tokenizer agree on it.

    CLIP's text model pools the token whose id is ``eos_token_id``; configs with the legacy value 2
    (ViT-B/32's own config.json) pool the largest id instead, which must then be the tokenizer's EOT.
    A mismatch would silently give every prompt the same embedding.
    """
    vocab = tokenizer.get_vocab()
    eot = tokenizer.eos_token_id
    if len(vocab) > int(text_config.vocab_size):
        raise ValueError(f"tokenizer has {len(vocab)} tokens but the text model only {text_config.vocab_size}")
    cfg_eos = int(text_config.eos_token_id)
    if cfg_eos == 2:
        if eot != max(vocab.values()):
            raise ValueError(f"the text model pools the largest token id (legacy eos_token_id 2), but the "
                             f"tokenizer's end-of-text id {eot} is not its largest")
    elif eot != cfg_eos:
        raise ValueError(f"the text model pools token id {cfg_eos} but the tokenizer's end-of-text id is {eot}")


class ClipScorer:
    """CLIP image and text embeddings (L2-normalised numpy arrays) from a transformers ``CLIPModel``.

    ``ClipScorer(model, tokenizer)`` takes any ``CLIPModel`` and ``CLIPTokenizer`` (tests pass tiny random
    ones); :meth:`from_options` loads OpenAI ViT-B/32 from disk. Image size and text length follow the
    model's config (224 and 77 for ViT-B/32).
    """

    def __init__(self, model: Any, tokenizer: Any, device: str = "cpu", batch_size: int = 16) -> None:
        if batch_size < 1:
            raise ValueError(f"batch_size must be at least 1, got {batch_size}")
        self.device = require_device(device)
        self.model = model.eval().to(self.device)
        self.tokenizer = tokenizer
        self.batch_size = int(batch_size)
        self.image_size = int(model.config.vision_config.image_size)
        self.max_length = int(model.config.text_config.max_position_embeddings)
        _check_tokenizer(model.config.text_config, tokenizer)

    @classmethod
    def from_options(cls, weights: str | os.PathLike | None = None, device: str = "cpu") -> "ClipScorer":
        """Load ViT-B/32 from ``weights`` (a folder), ``$PREDITOR3D_WEIGHTS`` or the HF cache; never
        downloads. Raises :class:`MissingWeightsError` naming the repository and layout when absent,
        :class:`~preditor3d.weights.DamagedWeightsError` naming the file when it is damaged or its tensors
        do not fit the model."""
        require_device(device)
        folder = preflight(weights)
        from transformers import CLIPModel, CLIPTokenizer  # lazy: the metrics extra

        ck = Checkpoint(folder, CLIP_SPEC.repo_id)
        ck.load_config("", "CLIP")
        model = ck.load_pretrained(CLIPModel, "", "CLIP", weights=first_existing(folder, CLIP_WEIGHT_FILES),
                                   local_files_only=True, ignore_mismatched_sizes=True)
        with ck.loading("", "a CLIPTokenizer"):
            tokenizer = CLIPTokenizer.from_pretrained(str(folder), local_files_only=True)
        try:
            return cls(model, tokenizer, device=device)
        except ValueError as exc:  # model and tokenizer disagree (_check_tokenizer)
            if "tokenizer" not in str(exc):
                raise
            raise ck.damaged(folder, f"holds a tokenizer the model cannot use ({exc})") from None

    def image_embeddings(self, rgb: np.ndarray) -> np.ndarray:
        """(N,H,W,3) images in [0,1] → (N,D) float64 unit-norm image embeddings (F_I)."""
        import torch

        pix = clip_preprocess(rgb, self.image_size)
        out = []
        with torch.inference_mode():
            for s in range(0, len(pix), self.batch_size):
                x = torch.from_numpy(pix[s:s + self.batch_size]).to(self.device, dtype=self.model.dtype)
                pooled = self.model.vision_model(pixel_values=x).pooler_output
                out.append(self.model.visual_projection(pooled).float().cpu().numpy())
        return _unit_rows("image embeddings", np.concatenate(out).astype(np.float64), 2)

    def text_embeddings(self, texts: Sequence[str]) -> np.ndarray:
        """Prompts → (M,D) float64 unit-norm text embeddings (F_T), padded to the model's 77 tokens."""
        import torch

        if isinstance(texts, str) or not all(isinstance(t, str) for t in texts) or not len(texts):
            raise ValueError("texts must be a non-empty list of strings")
        enc = self.tokenizer(list(texts), padding="max_length", truncation=True, max_length=self.max_length,
                             return_tensors="pt")
        with torch.inference_mode():
            pooled = self.model.text_model(input_ids=enc["input_ids"].to(self.device),
                                           attention_mask=enc["attention_mask"].to(self.device)).pooler_output
            emb = self.model.text_projection(pooled).float().cpu().numpy()
        return _unit_rows("text embeddings", emb.astype(np.float64), 2)

    def score(self, rgb_orig: np.ndarray, rgb_edit: np.ndarray, source: str, target: str,
              edit_word: str | None = None, generic: str | None = None) -> dict[str, float]:
        """:func:`directional_metrics` of two renders of one rig; F_TW / F_TG texts from
        :func:`edit_phrases` unless given."""
        if edit_word is None or generic is None:
            w, g = edit_phrases(source, target)
            edit_word = w if edit_word is None else edit_word
            generic = g if generic is None else generic
        t = self.text_embeddings([source, target, edit_word, generic])
        return directional_metrics(self.image_embeddings(rgb_orig), self.image_embeddings(rgb_edit),
                                   t[0], t[1], t[2], t[3])
