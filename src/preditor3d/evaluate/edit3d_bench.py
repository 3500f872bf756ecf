"""Edit3D-Bench (VoxHammer's benchmark: 100 objects × 3 prompts): run our edit per case and score edits
the way its evaluation code (``Edit3D-Bench/eval_modules``) defines the metrics; our own implementation.

``preditor3d edit3d-bench DIR --out OUT [--cases N] [--eval-only]``: DIR is the benchmark's ``data/``
folder (or its parent), laid out as :mod:`preditor3d.gtedit.edit3d` describes. Without ``--eval-only``
each case is edited (MVDream from ``source_prompt`` → ``prompt_k``, or the case's own ``edited_views/``;
the user masks are the region mesh's silhouettes, and the 3D masks are clipped to it) and written to
``OUT/{dataset}/{obj}/prompt_k/edit.glb``; with it, the ``edit.glb`` files already under OUT (ours or
another method's) are scored. Either way OUT gets ``edit3d_bench.json`` and ``edit3d_bench.md``.

The metrics, as the benchmark's code computes them (each differs from it only where said):

* **PSNR / SSIM / LPIPS** between the source model's and the edit's renders in the 16 bench views
  (:func:`~preditor3d.gtedit.edit3d.bench_rig`, 512²), composited on grey (127, 127, 127), over the
  pixels outside the region's mask in that view (mask value 0). PSNR: 20·log10(255/√MSE) with the MSE
  over kept pixels and channels; a view with no kept pixel or zero error is left out. SSIM: 11×11
  Gaussian window, σ 1.5, zero padding, channel mean, then mean over kept pixels. LPIPS: AlexNet v0.1,
  spatial map, mean over kept pixels; images go in as [0,1] (the benchmark does not rescale them to
  LPIPS' [−1,1]; we do the same so the numbers compare). Differences: our renders are the exact
  ray-caster's unlit albedo, not Blender Cycles under an HDRI, and the region masks are our projection
  of ``3d_edit_region.glb`` (the same cameras); so numbers compare between methods scored here, not to
  the paper's tables.
* **DINO-I**: cosine of the token-mean of DINOv2-base's last hidden state (resize 256, crop 224) between
  the two renders of each view (whole image, grey background).
* **CLIP-T**: cosine between CLIP ViT-B/32 image and text features, the edit's views 0, 1, 7, 8, 9, 15
  (the front ±45°) against ``prompt_k``.
* **FID**: Inception-v3 (2048 pool features, torch-fidelity's FID weights) between all source renders
  and all edit renders, composited on white (the benchmark's FID loader uses white).
* **Chamfer**: 20,480 area-uniform samples on each mesh, the points inside the region mesh removed,
  voxel down-sampling at 0.01 (Open3D's rule), the mean of the two directed mean nearest-neighbour
  distances (unsquared), in the benchmark's own frame.

Image metrics are pooled over every view of every case (the benchmark's mean over image pairs); the
table also gives each case's mean. Learned metrics whose weights are not on disk are skipped with a
note naming them; the rest still run.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..weights import MissingWeightsError, WeightsSpec, resolve

# Importing this module stays light (the command line builds its parser from it): the layout, renderer
# and metrics are imported where used.
#: The bench renders' size (as :data:`preditor3d.gtedit.edit3d.BENCH_SIZE`).
BENCH_SIZE = 512
#: Edit3D-Bench's voxel size for the Chamfer samples (as :data:`preditor3d.evaluate.geometry.EDIT3D_VOXEL`).
EDIT3D_VOXEL = 0.01
METADATA = "metadata.json"

BENCH_FILES = ("edit3d_bench.json", "edit3d_bench.md")
CLIP_T_VIEWS = (0, 1, 7, 8, 9, 15)
GREY = 127
CHAMFER_POINTS = 20480
PROMPTS = ("prompt_1", "prompt_2", "prompt_3")
#: Metric key → (table label, higher is better).
METRICS: dict[str, tuple[str, bool]] = {
    "psnr": ("PSNR", True), "ssim": ("SSIM", True), "lpips": ("LPIPS", False), "dino_i": ("DINO-I", True),
    "clip_t": ("CLIP-T", True), "chamfer": ("Chamfer", False), "fid": ("FID", False),
}


class BenchError(ValueError):
    """A benchmark folder or option that cannot be used (one line)."""


# ------------------------------------------------------------------------------------------ the layout
@dataclass(frozen=True)
class BenchCase:
    """One (object, prompt) of the benchmark: where its files are, and its prompts."""

    root: Path
    dataset: str
    obj: str
    prompt: str  # "prompt_1" …
    source_prompt: str
    target_prompt: str

    @property
    def id(self) -> str:
        return f"{self.dataset}/{self.obj}/{self.prompt}"

    @property
    def model_path(self) -> Path:
        return self.root / self.dataset / self.obj / "source_model" / "model.glb"

    @property
    def prompt_dir(self) -> Path:
        return self.root / self.dataset / self.obj / self.prompt

    @property
    def region_path(self) -> Path:
        return self.prompt_dir / "3d_edit_region.glb"

    @property
    def edited_views_dir(self) -> Path:
        return self.prompt_dir / "edited_views"

    def out_path(self, out: Path) -> Path:
        """Where a method's ``edit.glb`` for this case lies under a results folder."""
        return Path(out) / self.dataset / self.obj / self.prompt / "edit.glb"


def find_root(folder: str | Path) -> Path:
    """The folder holding ``metadata.json``: ``folder`` itself or its ``data/``."""
    p = Path(folder)
    if not p.is_dir():
        raise BenchError(f"Edit3D-Bench folder not found: {p}")
    for cand in (p, p / "data"):
        if (cand / METADATA).is_file():
            return cand
    raise BenchError(f"{p} is not an Edit3D-Bench folder: no {METADATA} in it or in {p / 'data'} (get the "
                     "benchmark as the README says, or write cases with `preditor3d make-case --layout edit3d-bench`)")


def read_cases(folder: str | Path, limit: int | None = None) -> tuple[list[BenchCase], list[str]]:
    """The cases of ``metadata.json`` in order (the first ``limit``), and notes on the ones skipped
    because a file of the layout is missing."""
    root = find_root(folder)
    try:
        items = json.loads((root / METADATA).read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise BenchError(f"{root / METADATA} is not valid JSON: {exc.msg} (line {exc.lineno})") from None
    if not isinstance(items, list) or not all(isinstance(it, dict) for it in items):
        raise BenchError(f"{root / METADATA} must be a JSON list of objects, one per source model")
    cases, notes = [], []
    for n, it in enumerate(items):
        if not isinstance(it.get("dataset"), str) or not isinstance(it.get("source_model"), str):
            raise BenchError(f"{root / METADATA}: entry {n} lacks \"dataset\" or \"source_model\"")
        for key in PROMPTS:
            if key not in it:
                continue
            case = BenchCase(root, it["dataset"], it["source_model"], key, str(it.get("source_prompt", "")),
                             str(it[key]))
            missing = [p.name for p in (case.model_path, case.region_path) if not p.is_file()]
            if missing:
                notes.append(f"{case.id}: skipped, missing {', '.join(missing)}")
                continue
            cases.append(case)
    if limit is not None:
        cases = cases[:limit]
    if not cases:
        raise BenchError(f"{root} holds no usable case" + (f" ({notes[0]})" if notes else ""))
    return cases, notes


# ------------------------------------------------------------------------------------------ renders
def composite(views, grey: int = GREY) -> np.ndarray:
    """(N,H,W,3) float in [0,1]: renders on a flat background of value ``grey``/255, through 8 bits (as
    the benchmark's PNGs are)."""
    a = views.alpha[..., None]
    x = views.rgb * a + (grey / 255.0) * (1.0 - a)
    return np.round(np.clip(x, 0, 1) * 255.0) / 255.0


def _load_own(path: Path):
    from ..asset import load_asset
    from ..gtedit.edit3d import IDENTITY

    return load_asset(path, frame=IDENTITY)


# ------------------------------------------------------------------------------------------ chamfer
def chamfer_outside(source, edit, region_mesh, n: int = CHAMFER_POINTS, voxel: float = EDIT3D_VOXEL,
                    seed: int = 0) -> float:
    """The benchmark's Chamfer: ``n`` samples per mesh (own frame) outside the closed ``region_mesh``,
    voxel-downsampled, mean of both directions. +inf when a side has no point left."""
    import trimesh

    from ..region3d import _contains
    from .geometry import chamfer, voxel_downsample

    sides = []
    for asset in (source, edit):
        mesh = asset.unit_mesh()
        pts, _ = trimesh.sample.sample_surface(mesh, int(n), seed=seed)  # one seed: a mesh against itself is 0
        pts = np.asarray(pts, np.float64)[~_contains(region_mesh, np.asarray(pts, np.float64))]
        sides.append(voxel_downsample(pts, voxel))
    if not len(sides[0]) or not len(sides[1]):
        return float("inf")
    return chamfer(sides[0], sides[1]).mean


# ------------------------------------------------------------------------------------------ learned metrics
LPIPS_ALEXNET = "alexnet-owt-7be5be79.pth"
LPIPS_LINEAR = "alex.pth"
DINO_SPEC = WeightsSpec(repo_id="facebook/dinov2-base", licence="Apache-2.0",
                        layout=("config.json", "model.safetensors"), option="--dino-weights")
INCEPTION_FILE = "pt_inception-2015-12-05-6726825d.pth"
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


def _torch_cache() -> Path:
    home = os.environ.get("TORCH_HOME") or os.path.join(os.environ.get("XDG_CACHE_HOME", "~/.cache"), "torch")
    return Path(home).expanduser() / "hub" / "checkpoints"


def resolve_lpips(weights: str | os.PathLike | None = None) -> tuple[Path, Path]:
    """(AlexNet ImageNet weights, LPIPS v0.1 linear layers): ``weights`` (a folder holding both), else
    ``$PREDITOR3D_WEIGHTS/lpips/``, else torch's hub cache for the AlexNet file and the ``lpips`` package
    for ``alex.pth``. Raises :class:`MissingWeightsError` naming both files and where they come from."""
    tried: list[str] = []
    folders = [Path(weights).expanduser()] if weights is not None else []
    if weights is None and os.environ.get("PREDITOR3D_WEIGHTS"):
        folders.append(Path(os.environ["PREDITOR3D_WEIGHTS"]).expanduser() / "lpips")
    for f in folders:
        if (f / LPIPS_ALEXNET).is_file() and (f / LPIPS_LINEAR).is_file():
            return f / LPIPS_ALEXNET, f / LPIPS_LINEAR
        tried.append(str(f))
    if weights is None:
        alex = _torch_cache() / LPIPS_ALEXNET
        lin = None
        try:
            import importlib.util

            spec = importlib.util.find_spec("lpips")
            if spec and spec.origin:
                lin = Path(spec.origin).parent / "weights" / "v0.1" / LPIPS_LINEAR
        except (ImportError, ValueError):
            lin = None
        if alex.is_file() and lin is not None and lin.is_file():
            return alex, lin
        tried += [str(alex), str(lin) if lin else "the lpips package (not installed)"]
    raise MissingWeightsError(
        f"missing LPIPS weights: {LPIPS_ALEXNET} (torchvision's ImageNet AlexNet, BSD-3-Clause) and "
        f"{LPIPS_LINEAR} (LPIPS v0.1 linear layers, BSD-2-Clause; shipped inside `pip install lpips`). Looked in: "
        f"{'; '.join(tried)}. Put both in one folder and pass it with --lpips-weights PATH")


def build_lpips():
    """An untrained LPIPS-AlexNet module (torch), parameter names as torchvision's ``features.N.*`` and
    LPIPS' ``linK.model.1.weight``, so the two real checkpoints load into it as they are."""
    import torch
    from torch import nn

    class LpipsAlex(nn.Module):
        """LPIPS (Zhang et al. 2018), AlexNet v0.1: unit-normalised relu1…relu5 features, squared
        differences weighted by 1×1 convolutions, upsampled to the image (spatial map) and summed."""

        chans = (64, 192, 384, 256, 256)
        taps = (1, 4, 7, 9, 11)  # indices of the ReLUs in torchvision's AlexNet.features

        def __init__(self) -> None:
            super().__init__()
            self.features = nn.Sequential(
                nn.Conv2d(3, 64, 11, 4, 2), nn.ReLU(), nn.MaxPool2d(3, 2), nn.Conv2d(64, 192, 5, padding=2),
                nn.ReLU(), nn.MaxPool2d(3, 2), nn.Conv2d(192, 384, 3, padding=1), nn.ReLU(),
                nn.Conv2d(384, 256, 3, padding=1), nn.ReLU(), nn.Conv2d(256, 256, 3, padding=1), nn.ReLU())
            for k, c in enumerate(self.chans):
                setattr(self, f"lin{k}", nn.Module())
                getattr(self, f"lin{k}").model = nn.Sequential(nn.Dropout(), nn.Conv2d(c, 1, 1, bias=False))
            self.register_buffer("shift", torch.tensor([-0.030, -0.088, -0.188]).view(1, 3, 1, 1))
            self.register_buffer("scale", torch.tensor([0.458, 0.448, 0.450]).view(1, 3, 1, 1))

        def _taps(self, x):
            out = []
            for i, layer in enumerate(self.features):
                x = layer(x)
                if i in self.taps:
                    out.append(x)
            return out

        def forward(self, a, b):
            """(B,1,H,W) spatial distance of image batches ``a``, ``b`` (B,3,H,W)."""
            fa, fb = self._taps((a - self.shift) / self.scale), self._taps((b - self.shift) / self.scale)
            total = 0
            for k, (x, y) in enumerate(zip(fa, fb)):
                x = x / (torch.sqrt((x * x).sum(1, keepdim=True)) + 1e-10)
                y = y / (torch.sqrt((y * y).sum(1, keepdim=True)) + 1e-10)
                d = getattr(self, f"lin{k}").model((x - y) ** 2)
                total = total + nn.functional.interpolate(d, size=a.shape[2:], mode="bilinear", align_corners=False)
            return total

    return LpipsAlex()


def load_lpips(weights=None, device: str = "cpu"):
    """LPIPS-AlexNet with the real weights (see :func:`resolve_lpips`), in eval mode."""
    import torch

    alex, lin = resolve_lpips(weights)
    model = build_lpips()
    feats = torch.load(alex, map_location="cpu", weights_only=True)
    state = {k: v for k, v in feats.items() if k.startswith("features.")}
    state.update(torch.load(lin, map_location="cpu", weights_only=True))
    missing, unexpected = model.load_state_dict(state, strict=False)
    missing = [k for k in missing if k not in ("shift", "scale")]
    if missing or unexpected:
        raise MissingWeightsError(f"LPIPS weights {alex.name} + {lin.name} do not fit AlexNet-LPIPS "
                                  f"(missing {missing[:3]}, unexpected {unexpected[:3]})")
    return model.eval().to(device)


def lpips_masked(model, a: np.ndarray, b: np.ndarray, keep: np.ndarray, batch: int = 4) -> np.ndarray:
    """(N,) mean LPIPS map over kept pixels per view (NaN where none is kept); images (N,H,W,3) in [0,1]."""
    import torch

    out = np.full(len(a), np.nan)
    dev = next(model.parameters()).device
    with torch.inference_mode():
        for s in range(0, len(a), batch):
            ta = torch.from_numpy(np.ascontiguousarray(a[s:s + batch].transpose(0, 3, 1, 2))).float().to(dev)
            tb = torch.from_numpy(np.ascontiguousarray(b[s:s + batch].transpose(0, 3, 1, 2))).float().to(dev)
            m = model(ta, tb)[:, 0].cpu().numpy()
            for j, k in enumerate(range(s, min(s + batch, len(a)))):
                if keep[k].any():
                    out[k] = float(m[j][keep[k]].mean())
    return out


def _resize_crop(rgb: np.ndarray, short: int, crop: int) -> np.ndarray:
    """(N,H,W,3) [0,1] → (N,3,crop,crop) ImageNet-normalised: shortest side to ``short`` (bicubic), centre crop."""
    from PIL import Image

    out = np.empty((len(rgb), crop, crop, 3), np.float32)
    for k, view in enumerate(np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8)):  # one resize per view
        img = Image.fromarray(view)
        w, h = img.size
        s = short / min(w, h)
        img = img.resize((max(round(w * s), crop), max(round(h * s), crop)), Image.BICUBIC)
        w, h = img.size
        top, left = (h - crop) // 2, (w - crop) // 2
        out[k] = np.asarray(img, np.float32)[top:top + crop, left:left + crop] / 255.0
    return ((out - IMAGENET_MEAN) / IMAGENET_STD).transpose(0, 3, 1, 2).copy()


class DinoScorer:
    """DINO-I: cosine of the token-mean of a ``Dinov2Model``'s last hidden state (resize 256, crop 224,
    as ``AutoImageProcessor`` of facebook/dinov2-base does)."""

    def __init__(self, model, device: str = "cpu", short: int = 256, crop: int = 224) -> None:
        self.model = model.eval().to(device)
        self.device = device
        self.short, self.crop = short, crop

    @classmethod
    def from_options(cls, weights=None, device: str = "cpu") -> DinoScorer:
        folder = resolve(DINO_SPEC, weights)
        from transformers import Dinov2Model

        return cls(Dinov2Model.from_pretrained(str(folder), local_files_only=True), device)

    def embed(self, rgb: np.ndarray, batch: int = 8) -> np.ndarray:
        import torch

        pix = _resize_crop(rgb, self.short, self.crop)
        out = []
        with torch.inference_mode():
            for s in range(0, len(pix), batch):
                h = self.model(pixel_values=torch.from_numpy(pix[s:s + batch]).to(self.device)).last_hidden_state
                out.append(h.mean(dim=1).float().cpu().numpy())
        e = np.concatenate(out).astype(np.float64)
        return e / np.linalg.norm(e, axis=1, keepdims=True)

    def similarity(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.einsum("nd,nd->n", self.embed(a), self.embed(b))


def load_inception(weights=None, device: str = "cpu"):
    """torch-fidelity's FID Inception-v3 (2048 pool features) with ``pt_inception-2015-12-05`` weights:
    ``weights`` (the file or its folder), else torch's hub cache. Returns a function uint8 (N,3,H,W) →
    (N,2048) features; :class:`MissingWeightsError` when the package or the file is absent."""
    try:
        from torch_fidelity.feature_extractor_inceptionv3 import (
            FeatureExtractorInceptionV3,
        )
    except ImportError:
        raise MissingWeightsError("FID needs torch-fidelity's Inception-v3 (pip install torch-fidelity) and its "
                                  f"weights {INCEPTION_FILE} (Apache-2.0); pass the file with --inception-weights") from None
    p = Path(weights).expanduser() if weights is not None else _torch_cache() / INCEPTION_FILE
    if p.is_dir():
        p = p / INCEPTION_FILE
    if not p.is_file():
        raise MissingWeightsError(f"missing FID Inception weights {INCEPTION_FILE} (torch-fidelity's, Apache-2.0); "
                                  f"looked in {p}; pass the file with --inception-weights")
    import torch

    net = FeatureExtractorInceptionV3("inception-v3-compat", ["2048"], feature_extractor_weights_path=str(p))
    net = net.eval().to(device)

    def features(x: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return net(torch.from_numpy(x).to(device))[0].double().cpu().numpy()
    return features


def frechet_distance(real: np.ndarray, fake: np.ndarray) -> float:
    """‖μ_r − μ_f‖² + Tr(Σ_r + Σ_f − 2(Σ_r Σ_f)^½) of two feature sets (N,D), as FID defines it."""
    from scipy import linalg

    real, fake = np.asarray(real, np.float64), np.asarray(fake, np.float64)
    if len(real) < 2 or len(fake) < 2:
        raise ValueError("FID needs at least 2 images on each side")
    mu_r, mu_f = real.mean(0), fake.mean(0)
    s_r, s_f = np.cov(real, rowvar=False), np.cov(fake, rowvar=False)
    root = linalg.sqrtm(s_r @ s_f)
    if not np.isfinite(root).all():
        eps = 1e-6 * np.eye(len(s_r))
        root = linalg.sqrtm((s_r + eps) @ (s_f + eps))
    root = np.real(root)
    return float(((mu_r - mu_f) ** 2).sum() + np.trace(s_r) + np.trace(s_f) - 2 * np.trace(root))


@dataclass
class Learned:
    """The learned metrics' models that could be loaded (None where not), and a note for each that was
    skipped."""

    lpips: Any = None
    dino: Any = None
    clip: Any = None
    inception: Any = None
    notes: list[str] = field(default_factory=list)

    @staticmethod
    def load(lpips_weights=None, dino_weights=None, clip_weights=None, inception_weights=None,
             device: str = "cpu", skip: Sequence[str] = ()) -> Learned:
        """Load what is on disk; a missing checkpoint becomes a note ("LPIPS skipped: …")."""
        from .clip import ClipScorer

        out = Learned()
        loaders = (("lpips", "LPIPS", lambda: load_lpips(lpips_weights, device)),
                   ("dino", "DINO-I", lambda: DinoScorer.from_options(dino_weights, device)),
                   ("clip", "CLIP-T", lambda: ClipScorer.from_options(clip_weights, device)),
                   ("inception", "FID", lambda: load_inception(inception_weights, device)))
        for attr, label, load in loaders:
            if attr in skip:
                out.notes.append(f"{label} skipped (asked)")
                continue
            try:
                setattr(out, attr, load())
            except (MissingWeightsError, ImportError) as exc:
                out.notes.append(f"{label} skipped: {' '.join(str(exc).split())}")
        return out


# ------------------------------------------------------------------------------------------ scoring
def score_case(case: BenchCase, edit_path: Path, learned: Learned, seed: int = 0,
               size: int = BENCH_SIZE) -> dict[str, Any]:
    """Every metric of one case: per-view lists for the image metrics, the Chamfer distance, and the
    white-background renders for FID (``_fid``, not written to JSON)."""
    from ..gtedit.edit3d import bench_rig, silhouette
    from ..region3d import read_region_mesh
    from ..render import render
    from .images import masked_psnr, masked_ssim

    rig = bench_rig(size)
    source, edit = _load_own(case.model_path), _load_own(edit_path)
    region = read_region_mesh(case.region_path)
    vs, ve = render(source, rig), render(edit, rig)
    keep = ~silhouette(region, rig)
    gs, ge = composite(vs), composite(ve)
    psnr = masked_psnr(ge, gs, keep, reduce="none")
    exact = int(np.isposinf(psnr).sum())
    psnr = np.where(np.isfinite(psnr), psnr, np.nan)  # zero error or nothing kept: left out, as theirs
    ssim = masked_ssim(ge, gs, keep, reduce="none")
    row: dict[str, Any] = {"case": case.id, "psnr": psnr.tolist(), "ssim": ssim.tolist(),
                           "psnr_exact_views": exact, "kept_pixels": keep.sum(axis=(1, 2)).tolist(),
                           "chamfer": chamfer_outside(source, edit, region, seed=seed)}
    if learned.lpips is not None:
        row["lpips"] = lpips_masked(learned.lpips, gs, ge, keep).tolist()
    if learned.dino is not None:
        row["dino_i"] = learned.dino.similarity(gs, ge).tolist()
    if learned.clip is not None:
        img = learned.clip.image_embeddings(ge[list(CLIP_T_VIEWS)])
        txt = learned.clip.text_embeddings([case.target_prompt])[0]
        row["clip_t"] = (img @ txt).tolist()
    if learned.inception is not None:
        row["_fid"] = (composite(vs, 255), composite(ve, 255))
    return row


def _nanmean(values: Sequence[float]) -> float | None:
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    return float(v.mean()) if len(v) else None


def summarise(rows: list[dict[str, Any]], learned: Learned) -> dict[str, Any]:
    """Pooled scores (image metrics: mean over every view of every case; Chamfer: mean over cases; FID:
    one number over all renders), each with its count."""
    out: dict[str, Any] = {}
    for key in ("psnr", "ssim", "lpips", "dino_i", "clip_t"):
        vals = [x for r in rows for x in r.get(key, [])]
        if any(key in r for r in rows):
            v = np.asarray(vals, np.float64)
            v = v[np.isfinite(v)]
            out[key] = {"mean": float(v.mean()) if len(v) else None, "std": float(v.std()) if len(v) else None,
                        "count": len(v)}
    ch = np.asarray([r["chamfer"] for r in rows], np.float64)
    ch = ch[np.isfinite(ch)]
    out["chamfer"] = {"mean": float(ch.mean()) if len(ch) else None, "std": float(ch.std()) if len(ch) else None,
                      "count": len(ch)}
    if learned.inception is not None and rows:
        real = np.concatenate([r["_fid"][0] for r in rows])
        fake = np.concatenate([r["_fid"][1] for r in rows])
        to8 = lambda x: np.round(x * 255).astype(np.uint8).transpose(0, 3, 1, 2).copy()
        fr = np.concatenate([learned.inception(to8(real[s:s + 16])) for s in range(0, len(real), 16)])
        ff = np.concatenate([learned.inception(to8(fake[s:s + 16])) for s in range(0, len(fake), 16)])
        out["fid"] = {"mean": frechet_distance(fr, ff), "count": len(real)}
    return out


def _fmt(v: float | None, key: str) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return f"{v:.2f}" if key in ("psnr", "fid") else f"{v:.4f}"


def _psnr_cell(value: float | None, exact: int) -> str:
    """PSNR as the benchmark averages it, with the views it left out for zero error (``∞×n``)."""
    text = _fmt(value, "psnr")
    return text if not exact else ("∞" if text == "–" else text) + f" (∞×{exact})"


def format_table(rows: list[dict[str, Any]], summary: dict[str, Any], notes: list[str]) -> str:
    """A Markdown table: one row per case (its own means), then the pooled row, then the notes. PSNR
    cells say how many views had zero error outside the region (left out of the mean, as the benchmark
    does): ``∞×16`` is an edit that changed no pixel outside the region in any view."""
    keys = [k for k in METRICS if k in summary]
    head = "| case | " + " | ".join(f"{METRICS[k][0]} {'↑' if METRICS[k][1] else '↓'}" for k in keys) + " |"
    lines = ["# Edit3D-Bench", "", head, "|" + " --- |" * (len(keys) + 1)]
    for r in rows:
        cells = [_psnr_cell(_nanmean(r[k]), r.get("psnr_exact_views", 0)) if k == "psnr" else
                 _fmt(_nanmean(r[k]) if isinstance(r.get(k), list) else r.get(k), k) for k in keys]
        lines.append(f"| {r['case']} | " + " | ".join(cells) + " |")
    exact = sum(r.get("psnr_exact_views", 0) for r in rows)
    lines.append("| **all** | " + " | ".join(_psnr_cell(summary[k]["mean"], exact) if k == "psnr" else
                                            _fmt(summary[k]["mean"], k) for k in keys) + " |")
    if notes:
        lines += ["", "Notes:", *[f"- {n}" for n in notes]]
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------ our edit
def edit_case(case: BenchCase, resolution: int = 128, mask_dilation: int = 2, mvdream: dict | None = None,
              device: str = "cpu"):
    """Run our pipeline on one case: masks from the region mesh, edited views from ``edited_views/`` or
    MVDream (``mvdream``: its options, None when its weights are missing). Returns (meshes, note)."""
    from ..asset import load_asset
    from ..config import EditConfig
    from ..edit2d import EDITORS, ProvidedEditor
    from ..pipeline import render_views
    from ..region3d import edit_in_region, load_region
    from ..types import GridSpec
    from ..viewsio import read_cameras, read_views

    asset = load_asset(case.model_path)
    region = load_region(asset, GridSpec.unit(resolution), region_mesh=case.region_path)
    size = read_cameras(case.edited_views_dir)[0].size[0] if case.edited_views_dir.is_dir() else 256
    views = render_views(asset, size)
    if case.edited_views_dir.is_dir():
        editor = ProvidedEditor(read_views(case.edited_views_dir, rig=views.rig, frame=asset.frame))
    elif mvdream is not None:
        editor = EDITORS.create("mvdream", device=device, **mvdream)
    else:
        return None, "no edited_views/ and no MVDream weights: the learned 2D edit was skipped"
    meshes, _ = edit_in_region(asset, region, editor, EditConfig(resolution=resolution, size=size, progress=False),
                               views=views, dilation=mask_dilation, source=case.source_prompt,
                               target=case.target_prompt)
    return meshes, None


def run_bench(folder: str | Path, out: Path, write_dir: Path | None = None, cases: int | None = None,
              eval_only: bool = False, resolution: int = 128, mask_dilation: int = 2,
              mvdream: dict | None = None, learned: Learned | None = None, device: str = "cpu",
              seed: int = 0, size: int = BENCH_SIZE, log=print) -> dict[str, Any]:
    """Edit (unless ``eval_only``) and score the cases of ``folder``. Edits are written under
    ``write_dir`` (a staging folder mirroring ``out``, default ``out``) and scored from there; with
    ``eval_only`` the ``edit.glb`` files under ``out`` are scored. ``size``: the bench renders' size (the
    benchmark's 512; smaller for quick checks). Returns the report (JSON-ready) with ``markdown``."""
    from ..asset import write_scene

    found, notes = read_cases(folder, cases)
    learned = learned or Learned()
    notes = list(notes) + learned.notes
    write_dir = write_dir or out
    rows = []
    for case in found:
        t = time.perf_counter()
        if eval_only:
            path = case.out_path(out)
            if not path.is_file():
                notes.append(f"{case.id}: no edit.glb under {out}; not scored")
                continue
        else:
            meshes, note = edit_case(case, resolution, mask_dilation, mvdream, device)
            if note:
                notes.append(f"{case.id}: {note}")
            if meshes is None:
                continue
            path = case.out_path(write_dir)
            path.parent.mkdir(parents=True, exist_ok=True)
            write_scene(meshes, path)
        row = score_case(case, path, learned, seed=seed, size=size)
        row["seconds"] = round(time.perf_counter() - t, 2)
        rows.append(row)
        log(f"{case.id}: PSNR {_fmt(_nanmean(row['psnr']), 'psnr')}, SSIM {_fmt(_nanmean(row['ssim']), 'ssim')}, "
            f"Chamfer {_fmt(row['chamfer'], 'chamfer')} ({row['seconds']:.1f} s)")
    summary = summarise(rows, learned)
    for r in rows:
        r.pop("_fid", None)
    report = {"format": "preditor3d-edit3d-bench-v1", "root": str(find_root(folder)), "eval_only": bool(eval_only),
              "cases": rows, "summary": summary, "notes": notes,
              "conventions": {"views": 16, "size": size, "background": GREY, "chamfer_points": CHAMFER_POINTS,
                              "chamfer_voxel": EDIT3D_VOXEL, "clip_t_views": list(CLIP_T_VIEWS)}}
    report["markdown"] = format_table(rows, summary, notes)
    return report


# ------------------------------------------------------------------------------------------ command line
def add_edit3d_bench_parser(sub, parents: Sequence[argparse.ArgumentParser] = ()) -> argparse.ArgumentParser:
    """The ``edit3d-bench`` subcommand (the lead's cli.py adds it with its ``common`` and ``writes`` parents)."""
    def count(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if v < 1:
            raise argparse.ArgumentTypeError(f"expected a whole number ≥ 1, got {v}")
        return v

    p = sub.add_parser("edit3d-bench", parents=list(parents),
                       help="Edit3D-Bench: edit its cases and score them (or score existing edit.glb files)",
                       description="Run our edit on each case of an Edit3D-Bench folder (DIR/metadata.json, "
                                   "DIR/{dataset}/{obj}/…) and score it as the benchmark does; writes "
                                   "OUT/{dataset}/{obj}/prompt_k/edit.glb, edit3d_bench.json and edit3d_bench.md.")
    p.add_argument("dir", help="the benchmark's data/ folder (or its parent)")
    p.add_argument("--out", required=True, help="results folder (the benchmark's per-method layout)")
    p.add_argument("--cases", type=count, metavar="N", help="only the first N cases")
    p.add_argument("--eval-only", action="store_true", help="score the edit.glb files already under --out "
                   "(ours or another method's) instead of editing")
    p.add_argument("--resolution", type=count, default=128, metavar="A", help="grid resolution of our edit")
    p.add_argument("--size", type=count, default=BENCH_SIZE, metavar="PX",
                   help="size of the 16 bench renders (the benchmark's 512; smaller for a quick look)")
    p.add_argument("--mask-dilation", type=int, default=2, metavar="PX",
                   help="grow the region's projected masks by this many pixels")
    p.add_argument("--weights", help="MVDream weights folder (ashawkey/mvdream-sd2.1-diffusers)")
    p.add_argument("--lpips-weights", metavar="PATH", help=f"folder with {LPIPS_ALEXNET} and {LPIPS_LINEAR}")
    p.add_argument("--dino-weights", metavar="PATH", help="folder with facebook/dinov2-base")
    p.add_argument("--clip-weights", metavar="PATH", help="folder with openai/clip-vit-base-patch32")
    p.add_argument("--inception-weights", metavar="PATH", help=f"torch-fidelity's {INCEPTION_FILE}")
    p.add_argument("--device", default="cpu", help="torch device for the learned stages and metrics")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    return p


def edit3d_bench_command(args) -> int:
    """Handler of ``preditor3d edit3d-bench``: checks, then edits/scores into a staged --out."""
    from ..devices import check_device
    from ..safeio import iter_files, staged_folder

    root = find_root(args.dir)
    read_cases(root, args.cases)  # the layout, before any work
    out = Path(args.out)
    device = check_device(args.device)
    mvdream = None
    if not args.eval_only:
        try:
            from ..edit2d.mvdream.loading import preflight

            preflight(args.weights, None)
            mvdream = {"weights": args.weights}
        except MissingWeightsError as exc:
            if args.weights is not None:
                raise
            print(f"note: MVDream weights not found ({' '.join(str(exc).split())[:160]}…); cases without "
                  "edited_views/ are skipped")
    inputs = list(iter_files(root)) + (list(iter_files(out)) if args.eval_only else [])
    stage = staged_folder(out, force=getattr(args, "force", False), names=BENCH_FILES, inputs=inputs)
    learned = Learned.load(args.lpips_weights, args.dino_weights, args.clip_weights, args.inception_weights, device)
    with stage:
        report = run_bench(root, out, write_dir=stage.dir, cases=args.cases, eval_only=args.eval_only,
                           resolution=args.resolution, mask_dilation=args.mask_dilation, mvdream=mvdream,
                           learned=learned, device=device, size=args.size,
                           log=(lambda s: None) if args.json else print)
        (stage.dir / BENCH_FILES[1]).write_text(report["markdown"], encoding="utf-8")
        (stage.dir / BENCH_FILES[0]).write_text(json.dumps(json_ready(report), indent=1, allow_nan=False),
                                                encoding="utf-8")
    print(json.dumps(report["summary"], indent=1) if args.json else report["markdown"])
    return 0


def json_ready(x: Any) -> Any:
    """The report without its Markdown, NaN and infinities as null (strict JSON)."""
    if isinstance(x, dict):
        return {k: json_ready(v) for k, v in x.items() if k != "markdown"}
    if isinstance(x, (list, tuple)):
        return [json_ready(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x
