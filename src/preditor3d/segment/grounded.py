"""``grounded`` region backend: Grounding DINO boxes inside the user masks, SAM 2 per view, SAM 2 tracking (§3.2).

PrEditor3D finds the intended editing regions by grounding the *changing concept* (eq. 2,
``bbox_x ← Grounding(x, M_user, y_i, y_e)``) and segmenting it (``SAM(x, bbox_x)``), on both the original
views x_i (the concept that goes away) and the edited views x_e (the concept that comes). Following
the supplementary, SAM 2 is constrained by each frame's own boxes separately; and, as the paper says, it
"segments and tracks": a view in which Grounding DINO finds no box (the concept is small or seen edge-on
there) still gets its region from SAM 2's **video** model, which treats the 4 views in rig order as the
frames of a video, takes the regions of the views that have boxes as mask prompts (conditioning frames, as
Grounded-SAM-2's tracking demo registers its first frame's masks) and propagates them through its memory
bank to the others (forward from the first prompted view, then backward). A tracked region is kept where
the view's user mask allows a box (the same ``min_overlap`` rule); views with an empty user mask are never
tracked into. Geometric carry-over through cameras and depth was the alternative; SAM 2's own tracker was
chosen because transformers ships it (``Sam2VideoModel``, same checkpoint), it runs on the tiny random
models offline, and it is what the paper names — it also needs no depth, so it works on edited views too.

* Grounding DINO (``IDEA-Research/grounding-dino-tiny``) through transformers'
  ``GroundingDinoForObjectDetection``; its processor (the PIL/numpy one works without torchvision)
  tokenises and resizes; boxes above ``box_threshold`` are kept only where they overlap the user mask.
* SAM 2 (``facebook/sam2.1-hiera-tiny`` in transformers format) through ``Sam2Model``. Its image
  processor needs torchvision, so the preprocessing is done here in torch, as that processor does it:
  resize to the model's square input, scale to [0,1], normalise with the checkpoint's mean/std; box
  corners rescaled to the model's input frame; low-resolution mask logits upsampled bilinearly to the
  view size and thresholded at 0.
* Tracking: ``Sam2VideoModel`` with a ``Sam2VideoInferenceSession`` built from the same preprocessed frames
  (the video processor, like the image one, needs torchvision); masks resized to the model's input size
  and thresholded at 0.5 as ``Sam2VideoProcessor`` does. ``facebook/sam2.1-*`` checkpoints are ``sam2_video``
  ones: the image model and the tracker both load from them (two copies of the ~39 M weights); a plain
  ``sam2`` checkpoint has no memory modules, and then views without boxes stay empty.

Without user masks, :meth:`GroundedDetector.auto_masks` grounds a concept on the whole views and dilates
(or erodes) the result — the granularity trade-off of the supplementary (§6.3).

:func:`preflight` checks both checkpoints on disk without torch or transformers (this module imports them
only where a model runs), so a missing or damaged file is one line before any model is built.
"""

from __future__ import annotations

import inspect
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import numpy as np
from scipy import ndimage

from ..devices import require_device
from ..types import Regions2D, UserMasks, Views
from ..weights import Checkpoint, DamagedWeightsError, MissingWeightsError, WeightsSpec, resolve
from .concepts import ConceptChange, changing_concepts, grounding_text

if TYPE_CHECKING:  # hints only: importing this module must not import torch
    import torch

DINO_WEIGHTS = WeightsSpec(
    repo_id="IDEA-Research/grounding-dino-tiny", licence="Apache-2.0",
    layout=("config.json", "model.safetensors", "tokenizer_config.json"), option="--weights-dino")
SAM_WEIGHTS = WeightsSpec(
    repo_id="facebook/sam2.1-hiera-tiny", licence="Apache-2.0",
    layout=("config.json", "model.safetensors"), option="--weights-sam")

#: SAM 2's normalisation when the checkpoint carries no ``preprocessor_config.json`` (ImageNet's).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
#: Where each checkpoint's image-processor settings may be (transformers ≥ 5 writes processor_config.json).
PROCESSOR_CONFIGS = ("preprocessor_config.json", "processor_config.json")


def preflight(weights_dino: str | Path | None = None, weights_sam: str | Path | None = None) -> dict[str, Path]:
    """Everything about both checkpoints that can be checked without torch (milliseconds), before loading.

    Resolves both folders (``{"dino": folder, "sam": folder}``; both are looked up first, so a missing pair
    is one error), then checks: ``config.json`` is a JSON object of the right model type
    (``grounding-dino``; ``sam2_video`` or ``sam2``), ``model.safetensors`` has a readable header and
    exactly the data it declares, Grounding DINO's tokenizer (``tokenizer.json`` or ``vocab.txt``) holds a
    vocabulary no larger than its text model's and its image-processor config is there, SAM 2's
    image-processor config (optional) parses and holds 3 means and 3 standard deviations. Raises
    :class:`MissingWeightsError` (absent) or :class:`DamagedWeightsError` (damaged), one line."""
    paths: dict[str, Path] = {}
    errors: list[MissingWeightsError] = []
    for key, spec, explicit in (("dino", DINO_WEIGHTS, weights_dino), ("sam", SAM_WEIGHTS, weights_sam)):
        try:
            paths[key] = resolve(spec, explicit)
        except MissingWeightsError as err:
            errors.append(err)
    if errors:
        kind = DamagedWeightsError if any(isinstance(e, DamagedWeightsError) for e in errors) else MissingWeightsError
        raise kind(" | ".join(str(e) for e in errors))
    dino = Checkpoint(paths["dino"], DINO_WEIGHTS.repo_id)
    cfg = dino.json_object("config.json", model_types=("grounding-dino",), what="Grounding DINO") or {}
    dino.weight_file("", ("model.safetensors",))
    text = cfg.get("text_config")
    vocab = text.get("vocab_size") if isinstance(text, dict) else None
    dino.tokenizer("", "wordpiece", vocab_size=vocab if isinstance(vocab, int) else None)
    found = [dino.json_object(name, required=False) for name in PROCESSOR_CONFIGS]
    if all(f is None for f in found):
        raise dino.damaged(paths["dino"] / PROCESSOR_CONFIGS[0], f"is missing (nor is {PROCESSOR_CONFIGS[1]} there: "
                           "the image processor's settings)")
    sam = Checkpoint(paths["sam"], SAM_WEIGHTS.repo_id)
    sam.json_object("config.json", model_types=("sam2_video", "sam2"), what="SAM 2")
    sam.weight_file("", ("model.safetensors",))
    for name in PROCESSOR_CONFIGS:
        data = sam.json_object(name, required=False)
        if data is not None:
            _normalisation_from(data, sam, paths["sam"] / name)
    return paths


@dataclass(frozen=True)
class Detections:
    """Grounding DINO's boxes on one view: ``boxes`` (K,4) float32 pixel corners (x0, y0, x1, y1) with
    +y down, ``scores`` (K,) float32 in [0,1], ``labels`` the matched phrases."""

    boxes: np.ndarray
    scores: np.ndarray
    labels: tuple[str, ...] = ()

    def select(self, keep: np.ndarray) -> "Detections":
        return Detections(self.boxes[keep], self.scores[keep],
                          tuple(lbl for lbl, k in zip(self.labels, keep) if k))


@dataclass
class GroundedConfig:
    """Options of the ``grounded`` backend."""

    box_threshold: float = 0.4
    """Grounding DINO box score (max over the text tokens) a detection needs; 0.4 as Grounded-SAM-2's demo."""
    text_threshold: float = 0.3
    """Token score for a word to join a detection's label (labels only; 0.3 as Grounded-SAM-2's demo)."""
    min_overlap: float = 0.5
    """A box is kept when the user mask covers at least this fraction of the smaller of the box and the
    view's user mask (1 = fully inside one another, 0 = any touch). Boxes with no overlap never pass."""
    clip_to_user_mask: bool = False
    """Also cut the SAM 2 masks to the user masks. Off by default: the paper grounds *within* the user
    masks but keeps SAM 2's whole-object masks, since rough masks may miss parts of the concept."""
    batch_size: int = 4
    """Views per forward pass of either model."""
    source_concept: str | None = None
    """Override the concept grounded on the original views (default: from the prompt pair)."""
    target_concept: str | None = None
    """Override the concept grounded on the edited views (default: from the prompt pair)."""
    track: bool = True
    """Give views where Grounding DINO finds no box the region SAM 2's video model tracks into them from the
    views that have one (the paper's "segment and track"); needs a ``sam2_video`` checkpoint."""

    def __post_init__(self) -> None:
        for name in ("box_threshold", "text_threshold", "min_overlap"):
            v = getattr(self, name)
            if not (0.0 <= float(v) <= 1.0):
                raise ValueError(f"{name} must be in [0, 1], got {v!r}")
        if int(self.batch_size) < 1:
            raise ValueError(f"batch_size must be at least 1, got {self.batch_size!r}")


def threshold_kwargs(post_process: Callable[..., Any], box_threshold: float,
                     text_threshold: float) -> dict[str, float]:
    """Keyword arguments for ``post_process_grounded_object_detection`` of any transformers version:
    ``box_threshold`` up to 4.4x, ``threshold`` after the rename (read from the signature)."""
    params = inspect.signature(post_process).parameters
    if "threshold" in params:
        kwargs = {"threshold": float(box_threshold)}
    elif "box_threshold" in params:
        kwargs = {"box_threshold": float(box_threshold)}
    else:
        raise RuntimeError("this transformers version's post_process_grounded_object_detection takes neither "
                           "'threshold' nor 'box_threshold'; supported: transformers >= 4.40")
    if "text_threshold" in params:
        kwargs["text_threshold"] = float(text_threshold)
    return kwargs


def box_mask_overlap(boxes: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(K,) fraction |box ∩ mask| / min(|box|, |mask|) for pixel boxes (K,4) on a (H,W) bool mask.

    A box covers the pixels whose centres it may touch: columns floor(x0)…ceil(x1)−1, clipped to the
    image. Counts come from a summed-area table, so the cost is O(HW + K). Empty boxes or masks give 0.
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    h, w = mask.shape
    sat = np.zeros((h + 1, w + 1), np.int64)
    sat[1:, 1:] = np.cumsum(np.cumsum(mask, axis=0, dtype=np.int64), axis=1)
    x0 = np.clip(np.floor(boxes[:, 0]), 0, w).astype(np.int64)
    y0 = np.clip(np.floor(boxes[:, 1]), 0, h).astype(np.int64)
    x1 = np.clip(np.ceil(boxes[:, 2]), 0, w).astype(np.int64)
    y1 = np.clip(np.ceil(boxes[:, 3]), 0, h).astype(np.int64)
    x1, y1 = np.maximum(x1, x0), np.maximum(y1, y0)
    inside = sat[y1, x1] - sat[y0, x1] - sat[y1, x0] + sat[y0, x0]
    denom = np.minimum((x1 - x0) * (y1 - y0), int(mask.sum()))
    return np.where(denom > 0, inside / np.maximum(denom, 1), 0.0)


def mask_overlap(a: np.ndarray, b: np.ndarray) -> float:
    """|a ∩ b| / min(|a|, |b|) of two (H,W) bool masks (0 when either is empty): :func:`box_mask_overlap`'s
    rule for a tracked region instead of a box."""
    denom = min(int(a.sum()), int(b.sum()))
    return float(np.logical_and(a, b).sum()) / denom if denom else 0.0


def dilate_masks(masks: np.ndarray, pixels: int) -> np.ndarray:
    """Grow (``pixels`` > 0) or shrink (< 0) each (H,W) mask of an (N,H,W) stack by a Euclidean disk.

    Dilation keeps every pixel within ``pixels`` of the mask; erosion keeps the pixels farther than
    ``|pixels|`` from the mask's outside (the image border does not erode). Exact, via distance transforms.
    """
    masks = np.asarray(masks, dtype=bool)
    if masks.ndim != 3:
        raise ValueError(f"masks must be (N,H,W), got shape {masks.shape}")
    if int(pixels) != pixels:
        raise ValueError(f"dilation must be a whole number of pixels, got {pixels!r}")
    pixels = int(pixels)
    if pixels == 0:
        return masks.copy()
    out = np.empty_like(masks)
    for k, m in enumerate(masks):  # one distance transform per view (vectorised inside)
        if pixels > 0:
            out[k] = ndimage.distance_transform_edt(~m) <= pixels if m.any() else m
        else:
            out[k] = ndimage.distance_transform_edt(m) > -pixels if not m.all() else m
    return out


def _check_views(views: Views, name: str) -> None:
    if not isinstance(views, Views):
        raise ValueError(f"{name} must be a Views, got {type(views).__name__}")


class GroundedDetector:
    """Grounding DINO + SAM 2 region detector (``grounded`` backend of the segment stage).

    Build with :meth:`from_options` for real checkpoints, or pass built models (tests use tiny random
    ones): ``dino`` a ``GroundingDinoForObjectDetection``, ``processor`` a ``GroundingDinoProcessor``
    (tokeniser + image processor + post-processing), ``sam`` a ``Sam2Model``; ``sam_mean``/``sam_std``
    the normalisation of SAM 2's checkpoint; ``tracker`` a ``Sam2VideoModel`` of the same checkpoint (None:
    no tracking, views without boxes stay empty).
    """

    def __init__(self, dino: Any, processor: Any, sam: Any, config: GroundedConfig | None = None,
                 sam_mean: tuple[float, float, float] = IMAGENET_MEAN,
                 sam_std: tuple[float, float, float] = IMAGENET_STD, device: "str | torch.device" = "cpu",
                 tracker: Any | None = None) -> None:
        import torch

        self.config = config or GroundedConfig()
        self.device = require_device(device)
        self.dino = dino.to(self.device).eval()
        self.processor = processor
        self.sam = sam.to(self.device).eval()
        self.tracker = tracker.to(self.device).eval() if tracker is not None else None
        self.sam_mean = torch.tensor(sam_mean, dtype=torch.float32).view(1, 3, 1, 1)
        self.sam_std = torch.tensor(sam_std, dtype=torch.float32).view(1, 3, 1, 1)
        backbone = sam.config.vision_config.backbone_config
        size = backbone.image_size
        self.sam_input_size: tuple[int, int] = (int(size[0]), int(size[1])) if isinstance(size, (list, tuple)) \
            else (int(size), int(size))
        # Box and point coordinates are given in the prompt encoder's square frame (1024 for SAM 2).
        self.sam_prompt_size = int(sam.config.prompt_encoder_config.image_size)
        self.timings: dict[str, float] = {}

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_options(cls, weights_dino: str | None = None, weights_sam: str | None = None, device: str = "cpu",
                     box_threshold: float = 0.4, text_threshold: float = 0.3, min_overlap: float = 0.5,
                     clip_to_user_mask: bool = False, batch_size: int = 4, source_concept: str | None = None,
                     target_concept: str | None = None, dtype: str = "float32",
                     track: bool = True) -> "GroundedDetector":
        """Load both checkpoints from local folders or the Hugging Face cache (never downloads).

        ``weights_dino``/``weights_sam``: folders holding the transformers checkpoints; default: resolved
        through :mod:`preditor3d.weights`. Both are looked up first, so a missing pair is one error.
        """
        config = GroundedConfig(box_threshold=box_threshold, text_threshold=text_threshold,
                                min_overlap=min_overlap, clip_to_user_mask=clip_to_user_mask,
                                batch_size=batch_size, source_concept=source_concept,
                                target_concept=target_concept, track=track)
        if dtype not in ("float32", "float16", "bfloat16"):
            raise ValueError(f"dtype must be 'float32', 'float16' or 'bfloat16', got {dtype!r}")
        require_device(device)
        paths = preflight(weights_dino, weights_sam)
        try:
            from transformers import GroundingDinoForObjectDetection, GroundingDinoProcessor
        except ImportError as err:  # pragma: no cover - depends on the installed version
            raise ImportError("the grounded backend needs transformers >= 4.40 for Grounding DINO "
                              "(pip install 'preditor3d[diffusion]')") from err
        try:
            from transformers import Sam2Model
        except ImportError as err:  # pragma: no cover
            raise ImportError("the grounded backend needs transformers >= 4.56 for SAM 2 "
                              "(pip install 'preditor3d[diffusion]')") from err
        import torch

        torch_dtype = getattr(torch, dtype)
        dino_ck = Checkpoint(paths["dino"], DINO_WEIGHTS.repo_id)
        sam_ck = Checkpoint(paths["sam"], SAM_WEIGHTS.repo_id)
        dino_ck.load_config("", "Grounding DINO")
        sam_ck.load_config("", "SAM 2")
        with dino_ck.loading("", "a GroundingDinoProcessor (tokenizer and image processor)"):
            processor = GroundingDinoProcessor.from_pretrained(str(paths["dino"]), local_files_only=True)
        dino = dino_ck.load_pretrained(GroundingDinoForObjectDetection, "", "Grounding DINO", weights="model.safetensors",
                                       local_files_only=True, ignore_mismatched_sizes=True)
        # facebook/sam2.1-* ship a ``sam2_video`` config; Sam2Model takes its image part unchanged.
        sam = sam_ck.load_pretrained(Sam2Model, "", "SAM 2", weights="model.safetensors", local_files_only=True,
                                     ignore_mismatched_sizes=True)
        tracker = None
        sam_type = (sam_ck.json_object("config.json") or {}).get("model_type")
        if track and sam_type == "sam2_video":  # the same checkpoint's memory modules: SAM 2's tracker
            try:
                from transformers import Sam2VideoModel
            except ImportError as err:  # pragma: no cover
                raise ImportError("tracking needs transformers >= 4.56 for SAM 2's video model "
                                  "(pip install 'preditor3d[diffusion]'), or track=False") from err
            tracker = sam_ck.load_pretrained(Sam2VideoModel, "", "SAM 2's video model", weights="model.safetensors",
                                             local_files_only=True, ignore_mismatched_sizes=True).to(torch_dtype)
        mean, std = _sam_normalisation(paths["sam"])
        return cls(dino.to(torch_dtype), processor, sam.to(torch_dtype), config,
                   sam_mean=mean, sam_std=std, device=device, tracker=tracker)

    # ------------------------------------------------------------------ the stage
    def detect(self, original: Views, edited: Views, user_masks: np.ndarray,
               source: str | None = None, target: str | None = None) -> Regions2D:
        """Regions that went away (source concept on ``original``) and came (target concept on ``edited``).

        ``user_masks`` (N,H,W) bool restrict the boxes. A deletion has an empty edited side, an insertion
        an empty original side.
        """
        _check_views(original, "original")
        _check_views(edited, "edited")
        masks = UserMasks.of(user_masks, original).data
        change = self.concepts(source, target)
        self.timings = {}
        empty = np.zeros(original.alpha.shape, dtype=bool)
        gone = self.regions(original, change.source_concept, masks, "original") if change.source_concept else empty
        came = self.regions(edited, change.target_concept, masks, "edited") if change.target_concept else empty.copy()
        return Regions2D(original=gone, edited=came)

    def concepts(self, source: str | None, target: str | None) -> ConceptChange | _Concepts:
        """The concepts to ground: the configured overrides, else :func:`changing_concepts` of the prompts."""
        cfg = self.config
        if cfg.source_concept is not None or cfg.target_concept is not None:
            return _Concepts(grounding_text(cfg.source_concept or ""), grounding_text(cfg.target_concept or ""))
        if not isinstance(source, str) or not isinstance(target, str) or not source.strip() or not target.strip():
            raise ValueError("the grounded region detector needs the source and target prompts (or explicit "
                             f"source_concept/target_concept options), got source={source!r}, target={target!r}")
        change = changing_concepts(source, target)
        if change.kind == "none":
            raise ValueError(f"no changing concept between {source!r} and {target!r}: nothing to ground; "
                             "name it with the source_concept/target_concept options or use the 'change' backend")
        return change

    def regions(self, views: Views, concept: str, restrict: np.ndarray | None = None,
                label: str = "views") -> np.ndarray:
        """(N,H,W) bool SAM 2 masks of ``concept``, prompted per view by its boxes that overlap ``restrict``;
        views without such a box get the region SAM 2 tracks into them (see the module docstring)."""
        t0 = time.perf_counter()
        dets = self.ground(views.rgb, concept)
        t1 = time.perf_counter()
        min_overlap = max(self.config.min_overlap, 1e-9)
        if restrict is not None:
            dets = [d.select(box_mask_overlap(d.boxes, m) >= min_overlap) for d, m in zip(dets, restrict)]
        boxes = [d.boxes for d in dets]
        out = self.segment(views.rgb, boxes)
        t2 = time.perf_counter()
        if self.tracker is not None and self.config.track:
            prompted = [k for k in range(len(boxes)) if len(boxes[k]) and out[k].any()]
            todo = [k for k in range(len(boxes)) if not len(boxes[k])
                    and (restrict is None or restrict[k].any())]
            if prompted and todo:
                tracked = self.track(views.rgb, out, prompted)
                for k in todo:
                    if restrict is None or mask_overlap(tracked[k], restrict[k]) >= min_overlap:
                        out[k] = tracked[k]
                self.timings[f"track_{label}"] = time.perf_counter() - t2
        if restrict is not None and self.config.clip_to_user_mask:
            out &= restrict
        self.timings[f"ground_{label}"] = t1 - t0
        self.timings[f"segment_{label}"] = t2 - t1
        return out

    def auto_masks(self, views: Views, concept: str, dilation: int = 0) -> np.ndarray:
        """Automatic user masks (supp. §6.2–6.3): SAM 2 masks of ``concept`` grounded on the whole views,
        dilated by ``dilation`` pixels (negative erodes). (N,H,W) bool."""
        _check_views(views, "views")
        text = grounding_text(concept or "")
        if not text:
            raise ValueError("automatic masks need a concept to ground on the original views (the one that goes "
                             f"away), got {concept!r}; an insertion has none — draw the masks instead")
        return dilate_masks(self.regions(views, text, None, "auto"), dilation)

    # ------------------------------------------------------------------ Grounding DINO
    def ground(self, rgb: np.ndarray, concept: str) -> list[Detections]:
        """Grounding DINO detections of ``concept`` on each image of ``rgb`` (N,H,W,3) float in [0,1]."""
        import torch

        with torch.no_grad():
            return self._ground(rgb, concept)

    def _ground(self, rgb: np.ndarray, concept: str) -> list[Detections]:
        import torch

        rgb = _check_rgb(rgb)
        text = grounding_text(concept)
        if not text:
            raise ValueError(f"concept to ground must name something, got {concept!r}")
        n, h, w, _ = rgb.shape
        images = list(np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8))
        post = self.processor.post_process_grounded_object_detection
        kwargs = threshold_kwargs(post, self.config.box_threshold, self.config.text_threshold)
        dtype = next(self.dino.parameters()).dtype
        out: list[Detections] = []
        for lo in range(0, n, self.config.batch_size):
            batch = images[lo:lo + self.config.batch_size]
            inputs = self.processor(images=batch, text=[text] * len(batch), return_tensors="pt")
            inputs = {k: (v.to(self.device, dtype) if k == "pixel_values" else v.to(self.device))
                      for k, v in inputs.items() if isinstance(v, torch.Tensor)}
            outputs = self.dino(**inputs)
            outputs.logits = outputs.logits.float()
            outputs.pred_boxes = outputs.pred_boxes.float()
            results = post(outputs, inputs["input_ids"], target_sizes=[(h, w)] * len(batch), **kwargs)
            for r in results:
                boxes = r["boxes"].detach().float().cpu().numpy().reshape(-1, 4)
                boxes = np.clip(boxes, 0.0, [w, h, w, h]).astype(np.float32)
                labels = r["text_labels"] if "text_labels" in r else dict.get(r, "labels", ())
                out.append(Detections(boxes, r["scores"].detach().float().cpu().numpy().astype(np.float32),
                                      tuple(str(x) for x in labels)))
        return out

    # ------------------------------------------------------------------ SAM 2
    def sam_pixels(self, rgb: np.ndarray) -> "torch.Tensor":
        """SAM 2's input (N,3,S,S): resized bilinearly (antialiased) to the model's size, normalised."""
        import torch
        import torch.nn.functional as F

        x = torch.from_numpy(np.ascontiguousarray(_check_rgb(rgb))).permute(0, 3, 1, 2).float()
        x = F.interpolate(x, size=self.sam_input_size, mode="bilinear", align_corners=False, antialias=True)
        return (x - self.sam_mean) / self.sam_std

    def sam_boxes(self, boxes: np.ndarray, size: tuple[int, int]) -> "torch.Tensor":
        """Pixel boxes (K,4) of an (H,W) view → (1,K,4) in SAM 2's prompt frame."""
        import torch

        h, w = size
        s = self.sam_prompt_size
        scale = np.array([s / w, s / h, s / w, s / h], dtype=np.float32)
        return torch.from_numpy(np.asarray(boxes, np.float32).reshape(-1, 4) * scale)[None]

    @staticmethod
    def upsample_masks(logits: "torch.Tensor", size: tuple[int, int]) -> "torch.Tensor":
        """Low-resolution mask logits (K,h,w) → (K,H,W) bool: bilinear to the view size, > 0."""
        import torch.nn.functional as F

        up = F.interpolate(logits[:, None].float(), size=size, mode="bilinear", align_corners=False)
        return up[:, 0] > 0.0

    def segment(self, rgb: np.ndarray, boxes: list[np.ndarray]) -> np.ndarray:
        """(N,H,W) bool: per view, the union of SAM 2's masks for that view's own boxes (none → empty)."""
        import torch

        with torch.no_grad():
            return self._segment(rgb, boxes)

    def _segment(self, rgb: np.ndarray, boxes: list[np.ndarray]) -> np.ndarray:
        rgb = _check_rgb(rgb)
        n, h, w, _ = rgb.shape
        if len(boxes) != n:
            raise ValueError(f"boxes must hold one (K,4) array per view ({n}), got {len(boxes)}")
        out = np.zeros((n, h, w), dtype=bool)
        todo = [k for k in range(n) if np.asarray(boxes[k]).size]
        if not todo:
            return out
        dtype = next(self.sam.parameters()).dtype
        for lo in range(0, len(todo), self.config.batch_size):
            views = todo[lo:lo + self.config.batch_size]
            pixels = self.sam_pixels(rgb[views]).to(self.device, dtype)
            embeddings = self.sam.get_image_embeddings(pixels)
            for b, k in enumerate(views):
                # The paper constrains each frame separately: view k sees only its own boxes.
                result = self.sam(image_embeddings=[e[b:b + 1] for e in embeddings],
                                  input_boxes=self.sam_boxes(boxes[k], (h, w)).to(self.device, dtype),
                                  multimask_output=False)
                masks = self.upsample_masks(result.pred_masks[0, :, 0], (h, w))
                out[k] = masks.any(dim=0).cpu().numpy()
        return out


    # ------------------------------------------------------------------ SAM 2 tracking
    def track(self, rgb: np.ndarray, masks: np.ndarray, prompted: list[int]) -> np.ndarray:
        """(N,H,W) bool: SAM 2's video model run over the N views in rig order as frames, ``masks[k]`` the
        mask prompt of each view k in ``prompted`` (conditioning frames), propagated forward from the first
        prompted view and then backward; entries of ``prompted`` views are their own masks."""
        import torch

        if self.tracker is None:
            raise ValueError("tracking needs SAM 2's video model (a sam2_video checkpoint)")
        with torch.no_grad():
            return self._track(rgb, np.asarray(masks, bool), sorted(set(prompted)))

    def _track(self, rgb: np.ndarray, masks: np.ndarray, prompted: list[int]) -> np.ndarray:
        import torch
        import torch.nn.functional as F
        from transformers import Sam2VideoInferenceSession

        rgb = _check_rgb(rgb)
        n, h, w, _ = rgb.shape
        if masks.shape != (n, h, w) or not prompted or not all(0 <= k < n for k in prompted):
            raise ValueError(f"track needs (N,H,W) = {(n, h, w)} masks and prompted views in [0, {n}), got "
                             f"{masks.shape} and {prompted}")
        dtype = next(self.tracker.parameters()).dtype
        session = Sam2VideoInferenceSession(
            video=self.sam_pixels(rgb).to(self.device, dtype), video_height=h, video_width=w,
            inference_device=self.device, inference_state_device=self.device, video_storage_device=self.device,
            dtype=dtype)
        obj = session.obj_id_to_idx(0)  # one object: the concept's region
        size = int(self.tracker.config.image_size)
        prompts = torch.from_numpy(masks[prompted]).float()[:, None]  # (P,1,H,W)
        prompts = (F.interpolate(prompts, size=(size, size), mode="bilinear", align_corners=False,
                                 antialias=True) >= 0.5).float()  # as Sam2VideoProcessor resizes a mask prompt
        for p, k in enumerate(prompted):  # conditioning frames: the mask is taken as the frame's output
            session.add_mask_inputs(obj, k, prompts[p:p + 1])
            session.obj_with_new_inputs = [0]
            self.tracker(inference_session=session, frame_idx=k)
        logits: dict[int, torch.Tensor] = {}
        start = prompted[0]
        for reverse in (False, True):
            if reverse and start == 0:
                break
            for frame in self.tracker.propagate_in_video_iterator(session, start_frame_idx=start, reverse=reverse):
                logits.setdefault(int(frame.frame_idx), frame.pred_masks[:, 0])  # (objects, h', w')
        out = masks.copy()
        for k, lg in logits.items():
            if k not in prompted:
                out[k] = self.upsample_masks(lg, (h, w)).any(dim=0).cpu().numpy()
        return out


@dataclass(frozen=True)
class _Concepts:
    """Explicit concepts (the override options) in the shape :meth:`GroundedDetector.detect` reads."""

    source_concept: str
    target_concept: str
    kind: str = field(default="explicit")


def _check_rgb(rgb: np.ndarray) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.ndim != 4 or rgb.shape[-1] != 3:
        raise ValueError(f"rgb must be (N,H,W,3) floats in [0,1], got shape {rgb.shape}")
    return rgb.astype(np.float32, copy=False)


def _sam_normalisation(folder: Path) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """SAM 2's mean/std from the checkpoint's image-processor config, else ImageNet's."""
    ck = Checkpoint(Path(folder), SAM_WEIGHTS.repo_id)
    for name in PROCESSOR_CONFIGS:
        data = ck.json_object(name, required=False)
        if data is None:
            continue
        found = _normalisation_from(data, ck, Path(folder) / name)
        if found is not None:
            return found
    return IMAGENET_MEAN, IMAGENET_STD


def _normalisation_from(data: dict[str, Any], ck: Checkpoint,
                        path: Path) -> tuple[tuple[float, ...], tuple[float, ...]] | None:
    """(mean, std) from an image-processor config, None when it has neither; damaged when they are not
    three numbers each (std positive)."""
    inner = data.get("image_processor", data)
    inner = inner if isinstance(inner, dict) else data
    if "image_mean" not in inner and "image_std" not in inner:
        return None
    try:
        mean = tuple(float(v) for v in inner["image_mean"])
        std = tuple(float(v) for v in inner["image_std"])
        ok = len(mean) == 3 and len(std) == 3 and all(s > 0 for s in std)
    except (KeyError, TypeError, ValueError):
        ok = False
    if not ok:
        raise ck.damaged(path, f"has no usable image_mean/image_std (3 numbers each, std > 0): "
                         f"{str(inner.get('image_mean'))[:40]} / {str(inner.get('image_std'))[:40]}")
    return mean, std
