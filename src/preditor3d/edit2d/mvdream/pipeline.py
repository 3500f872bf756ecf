"""The ``mvdream`` edit backend: MVDream + edit-friendly DDPM inversion + Prompt-to-Prompt + masked blending.

One call edits the 4 views of a rig jointly. :meth:`MVDreamEditor.run` is three public stages —
``prepare`` (steps 1–3), ``step`` (step 4, once per denoising step) and ``decode`` (step 5):

1. encode the views with the VAE (x₀, 4×32×32 latents at 256²) and the prompts with the text encoder;
2. derive MVDream's camera vectors from the views' own rig (``camera.py``);
3. draw the inversion's independent noisy latents x̃_{t_i} = √ᾱ x₀ + √(1−ᾱ) ε̃_i for each seed (the
   schedule is diffusers' ``DDIMScheduler`` from the weights' scheduler config, see ``inversion.py``);
4. one UNet call per step on S seeds × (source + R targets) × (unconditional, prompted) × 4 views:
   - the **source** branch at x̃_{t_i} gives μ_i^src and the inversion's noise map
     z_i = (x̃_{t_{i+1}} − μ_i^src)/σ_i (eq. 7), so the source follows the inversion trajectory exactly and
     inversion and editing share the same UNet calls (41 calls in all, not 2 × 41);
   - every **target** branch steps with the same z_i: x_e ← μ_i^tgt + σ_i z_i (``DDIMScheduler.step`` with
     η = 1 and ``variance_noise`` = z_i); the source branch uses ``guidance_source`` (paper: 10), the targets
     ``guidance``; ``skip`` leaves out the noisiest steps;
   - Prompt-to-Prompt edits the targets' attention maps from the source's (``p2p.py``);
   - masked blending (eq. 1) keeps the targets equal to the source outside the user masks, on every
     block's features and on the latents after every step (``blend.py``);
5. decode, and composite: outside the mask the output keeps the input pixels (``keep_outside="input"``,
   the default), the source reconstruction (``"reconstruction"``) or the raw decode (``"none"``).

Alpha of the edited views: the original alpha outside the mask; inside it, a pixel is opaque when it is not
white (some channel below ``1 − background_threshold``), since MVDream paints objects on white; transparent
pixels are set to white (the Views contract).
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, field, fields, replace
from typing import Any, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from ...cameras import Rig
from ...devices import require_device
from ...types import UserMasks, Views
from .blend import BatchLayout, FeatureBlender, latent_masks
from .camera import rig_camera_embedding
from .inversion import Inversion, NoiseSchedule, Schedule, draw_noise, invert, noise_map, sample
from .config import DEFAULT_LATENT_SCALE, MVDreamEditConfig
from .p2p import P2PController, attention_controller, token_edit
from .unet import MultiViewUNet

@dataclass(frozen=True)
class EditResult:
    """Everything one :meth:`MVDreamEditor.run` produced. Arrays are numpy float32.

    rgb (S,R,N,H,W,3) and alpha (S,R,N,H,W): the edited views (after compositing) at the views' size, for
    S seeds and R targets; decoded (S,R,N,H,W,3): the raw decode of the edited latents; reconstruction
    (S,N,H,W,3): the decoded source branch; latents (S,R,N,4,h,w), source_latents (S,N,4,h,w) and
    input_latents (N,4,h,w): final latents; intermediates / predicted_x0 (T,S,R,N,4,h,w): the targets'
    latents after each step and their x̂₀ predictions, when asked for; timings: seconds per stage.
    """

    rgb: np.ndarray
    alpha: np.ndarray
    decoded: np.ndarray
    reconstruction: np.ndarray
    latents: np.ndarray
    source_latents: np.ndarray
    input_latents: np.ndarray
    rig: Rig
    seeds: tuple[int, ...]
    targets: tuple[str, ...]
    timings: dict[str, float]
    intermediates: np.ndarray | None = None
    predicted_x0: np.ndarray | None = None

    def views(self, seed_index: int = 0, target_index: int = 0) -> Views:
        """The edited views of one seed and one target, on the input rig."""
        return Views(rgb=self.rgb[seed_index, target_index], alpha=self.alpha[seed_index, target_index], rig=self.rig)


_DTYPES = {"fp32": torch.float32, "float32": torch.float32, "fp16": torch.float16, "float16": torch.float16,
           "half": torch.float16, "bf16": torch.bfloat16, "bfloat16": torch.bfloat16}


def resolve_device(device: str | torch.device) -> torch.device:
    """The torch device for ``--device`` (cpu, cuda, cuda:N, mps), checked against what torch sees
    (:func:`preditor3d.devices.require_device`: one-line ValueError otherwise)."""
    return require_device(device)


def resolve_dtype(dtype: str | torch.dtype | None, device: torch.device) -> torch.dtype:
    """None → float16 on GPU, float32 on CPU; strings fp32/fp16/bf16 (or their long names)."""
    if dtype is None:
        return torch.float16 if device.type == "cuda" else torch.float32
    if isinstance(dtype, torch.dtype):
        return dtype
    try:
        return _DTYPES[str(dtype).lower()]
    except KeyError:
        raise ValueError(f"dtype must be one of {sorted(_DTYPES)}, got {dtype!r}") from None


@dataclass(eq=False)
class EditState:
    """The edit between :meth:`MVDreamEditor.prepare` and :meth:`MVDreamEditor.decode` (mutable: ``step``
    advances ``x``). Shapes: S seeds, R targets, N views, latents 4×h×w.

    x (S,1+R,N,4,h,w): current latents of the source (branch 0) and target branches at step i; x0 (N,4,h,w):
    the input's latents; noise (S,K,N,4,h,w): the inversion's independent ε̃_i (eq. 6); context / camera: per
    UNet row (see ``blend.BatchLayout``); latent_mask (1,R,N,1,h,w): eq. 1's mask; guidance (1,1+R,1,1,1,1):
    CFG scale per branch."""

    views: Views
    masks: np.ndarray
    targets: tuple[str, ...]
    seeds: tuple[int, ...]
    layout: BatchLayout
    schedule: Schedule
    x0: torch.Tensor
    noise: torch.Tensor
    x: torch.Tensor
    context: torch.Tensor
    camera: torch.Tensor
    blender: FeatureBlender | None
    latent_mask: torch.Tensor
    guidance: torch.Tensor
    controller: P2PController | None
    return_intermediates: bool
    timings: dict[str, float]
    started: float
    intermediates: list[np.ndarray] = field(default_factory=list)
    predicted_x0: list[np.ndarray] = field(default_factory=list)


class MVDreamEditor:
    """Synchronized multi-view editor (the ``mvdream`` backend of ``edit2d``).

    Built from components — ``unet`` (:class:`~.unet.MultiViewUNet`), ``vae`` (diffusers ``AutoencoderKL``),
    ``text_encoder`` (transformers ``CLIPTextModel``; its last hidden state, as in SD 2.1), ``tokenizer``
    (``CLIPTokenizer``) and ``scheduler`` (a diffusers scheduler or its config dict, for the noise schedule)
    — or from weights on disk with :meth:`from_options`. The VAE runs in float32; the UNet and text encoder
    in ``dtype`` (float16 on GPU by default).
    """

    def __init__(self, unet: MultiViewUNet, vae: Any, text_encoder: Any, tokenizer: Any, scheduler: Any,
                 config: MVDreamEditConfig | None = None, device: str | torch.device = "cpu",
                 dtype: str | torch.dtype | None = None) -> None:
        self.config = config or MVDreamEditConfig()
        self.device = resolve_device(device)
        self.dtype = resolve_dtype(dtype, self.device)
        self.unet = unet.to(device=self.device, dtype=self.dtype).eval().requires_grad_(False)
        self.text_encoder = text_encoder.to(device=self.device, dtype=self.dtype).eval().requires_grad_(False)
        if next(vae.parameters()).dtype != torch.float32:
            vae = vae.float()
        self.vae = vae.to(device=self.device).eval().requires_grad_(False)
        self.tokenizer = tokenizer
        self.noise = NoiseSchedule.from_scheduler(scheduler)
        vae_cfg = getattr(vae, "config", {})
        scale = vae_cfg.get("scaling_factor") if hasattr(vae_cfg, "get") else getattr(vae_cfg, "scaling_factor", None)
        self.latent_scale = float(scale) if scale else DEFAULT_LATENT_SCALE
        context_dim = self.unet.config.context_dim
        hidden = int(getattr(getattr(text_encoder, "config", None), "hidden_size", context_dim))
        if hidden != context_dim:
            raise ValueError(f"text encoder width {hidden} does not match the UNet's context_dim {context_dim}")

    @classmethod
    def from_options(cls, weights: str | None = None, device: str = "cpu", dtype: str | None = None,
                     base_weights: str | None = None, **options: Any) -> "MVDreamEditor":
        """Load the real model and build the editor.

        ``weights``: the diffusers-format folder (``ashawkey/mvdream-sd2.1-diffusers``) or the original
        checkpoint file (``MVDream/MVDream``'s ``sd-v2.1-base-4view.pt``, whose VAE and text encoder then
        come from ``stabilityai/stable-diffusion-2-1-base``, found via ``base_weights``); None looks in
        ``$PREDITOR3D_WEIGHTS`` and the Hugging Face cache. Missing weights raise ``MissingWeightsError``
        before anything is built. Other keyword options are :class:`MVDreamEditConfig` fields.
        """
        known = {f.name for f in fields(MVDreamEditConfig)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise ValueError(f"unknown mvdream option(s) {unknown}; known: {sorted(known)}")
        config = MVDreamEditConfig(**options)
        dev = resolve_device(device)
        from .loading import load_components  # resolves the weights first, then builds

        components = load_components(weights, base_weights=base_weights, device=dev, dtype=resolve_dtype(dtype, dev))
        return cls(**components, config=config, device=dev, dtype=dtype)

    # -- components ---------------------------------------------------------------------------------------

    @property
    def prompt_length(self) -> int:
        n = int(getattr(self.tokenizer, "model_max_length", 77))
        max_pos = getattr(getattr(self.text_encoder, "config", None), "max_position_embeddings", None)
        return min(n, int(max_pos)) if max_pos else n

    @torch.inference_mode()
    def encode_prompts(self, prompts: Sequence[str]) -> torch.Tensor:
        """(P, L, C) text contexts (the encoder's last hidden state, SD 2.1's penultimate CLIP layer)."""
        ids = self.tokenizer(list(prompts), padding="max_length", max_length=self.prompt_length, truncation=True,
                             return_tensors="pt").input_ids.to(self.device)
        return self.text_encoder(ids)[0].to(self.dtype)

    def _images_in(self, views: Views) -> torch.Tensor:
        res = self.config.resolution
        img = torch.from_numpy(np.ascontiguousarray(views.rgb, dtype=np.float32)).permute(0, 3, 1, 2)
        if img.shape[-2:] != (res, res):
            img = F.interpolate(img, size=(res, res), mode="bilinear", align_corners=False, antialias=True)
        return (img * 2.0 - 1.0).to(self.device)

    @torch.inference_mode()
    def encode_views(self, views: Views) -> torch.Tensor:
        """(N,4,h,w) float32 latents x₀ (the posterior mean, times the VAE scale factor)."""
        return self.vae.encode(self._images_in(views)).latent_dist.mean.float() * self.latent_scale

    @torch.inference_mode()
    def decode_latents(self, latents: torch.Tensor) -> np.ndarray:
        """(M,4,h,w) latents → (M,res,res,3) float32 rgb in [0,1]."""
        img = self.vae.decode(latents.to(self.device, torch.float32) / self.latent_scale).sample
        return ((img.float() + 1.0) / 2.0).clamp(0.0, 1.0).permute(0, 2, 3, 1).cpu().numpy()

    def schedule(self) -> Schedule:
        """The sub-schedule of the edit (``steps`` steps without the first ``skip``)."""
        return self.noise.schedule(self.config.steps).tail(self.config.skip)

    def camera(self, views: Views) -> torch.Tensor:
        """(N,16) MVDream camera vectors of the views' rig."""
        return torch.from_numpy(rig_camera_embedding(views.rig)).to(self.device)

    def _check_views(self, views: Views) -> None:
        if views.count != self.config.num_views:
            raise ValueError(f"views must hold {self.config.num_views} views for MVDream, got {views.count}")

    def _guided_eps(self, uncond: torch.Tensor, cond: torch.Tensor, guidance: float, camera: torch.Tensor,
                    timesteps: tuple[int, ...]):
        """ε̂(x, i) = ε(x,∅) + g·(ε(x,c) − ε(x,∅)) for N views, both halves in one UNet call."""
        n = camera.shape[0]
        ctx = torch.cat([uncond[None].expand(n, -1, -1), cond[None].expand(n, -1, -1)])
        cam = torch.cat([camera, camera])

        def eps_fn(x: torch.Tensor, i: int) -> torch.Tensor:
            t = torch.full((2 * n,), timesteps[i], device=self.device, dtype=torch.long)
            e = self.unet(torch.cat([x, x]).to(self.dtype), t, ctx, cam, n).float()
            return e[:n] + guidance * (e[n:] - e[:n])

        return eps_fn

    # -- inversion and plain sampling (what the edit fuses) ------------------------------------------------

    @property
    def source_guidance(self) -> float:
        """Guidance of the source branch (``guidance_source``; None follows ``guidance``)."""
        g = self.config.guidance_source
        return self.config.guidance if g is None else float(g)

    @torch.inference_mode()
    def invert(self, views: Views, source: str, seed: int | None = None) -> Inversion:
        """Edit-friendly DDPM inversion of the views under the source prompt (on its own)."""
        self._check_views(views)
        cfg = self.config
        x0 = self.encode_views(views)
        emb = self.encode_prompts(["", source])
        sched = self.schedule()
        noise = draw_noise(tuple(x0.shape), len(sched), cfg.seed if seed is None else seed).to(self.device)
        eps_fn = self._guided_eps(emb[0], emb[1], self.source_guidance, self.camera(views), sched.timesteps)
        return invert(eps_fn, x0, sched, noise, zero_last_noise=cfg.zero_last_noise)

    @torch.inference_mode()
    def sample(self, inversion: Inversion, views: Views, prompt: str, guidance: float | None = None) -> torch.Tensor:
        """DDPM sampling from an inversion's start with its noise maps under ``prompt``; (N,4,h,w) latents."""
        emb = self.encode_prompts(["", prompt])
        g = self.config.guidance if guidance is None else guidance
        eps_fn = self._guided_eps(emb[0], emb[1], g, self.camera(views), inversion.schedule.timesteps)
        return sample(eps_fn, inversion.trajectory[0], inversion.zs, inversion.schedule)

    # -- the edit: prepare / step / decode -----------------------------------------------------------------

    def edit(self, views: Views, masks: UserMasks, source: str, target: str) -> Views:
        """The Editor protocol: the 4 edited views (same rig) for the user masks and a prompt pair, with the
        configured seed."""
        return self.run(views, UserMasks.of(masks, views).data, source, [target]).views(0, 0)

    @torch.inference_mode()
    def run(self, views: Views, masks: np.ndarray, source: str, targets: str | Sequence[str],
            seeds: int | Sequence[int] | None = None, return_intermediates: bool = False) -> EditResult:
        """Edit ``views`` for every seed and every (mask, target) pair in one batched pass.

        ``masks``: (N,H,W) or (R,N,H,W) bool, one mask set per target region; ``targets``: one prompt per
        region (a single prompt or mask set is broadcast). ``seeds``: one or several inversion seeds.
        The three stages are public: :meth:`prepare`, :meth:`step` (once per step), :meth:`decode`.
        """
        state = self.prepare(views, masks, source, targets, seeds, return_intermediates)
        t = time.perf_counter()
        ctrl = state.controller
        with attention_controller(self.unet, ctrl) if ctrl is not None else contextlib.nullcontext():
            for i in range(len(state.schedule)):
                self.step(state, i)
        self._sync()
        state.timings["denoise"] = time.perf_counter() - t
        return self.decode(state)

    @torch.inference_mode()
    def prepare(self, views: Views, masks: np.ndarray, source: str, targets: str | Sequence[str],
                seeds: int | Sequence[int] | None = None, return_intermediates: bool = False) -> "EditState":
        """Steps 1–3 of the edit: check the inputs, encode views (x₀) and prompts, build the batch's
        conditioning, masks and P2P controller, and draw the inversion's start x̃_{t_1} (eq. 6)."""
        t_start = time.perf_counter()
        cfg = self.config
        self._check_views(views)
        targets = [targets] if isinstance(targets, str) else list(targets)
        masks_np = self._check_masks(views, masks)
        n_regions = max(len(targets), masks_np.shape[0])
        if len(targets) not in (1, n_regions) or masks_np.shape[0] not in (1, n_regions):
            raise ValueError(f"got {len(targets)} target prompts for {masks_np.shape[0]} mask sets; give one "
                             "of each per region, or a single one to share")
        targets = targets * n_regions if len(targets) == 1 else targets
        if masks_np.shape[0] == 1 and n_regions > 1:
            masks_np = np.repeat(masks_np, n_regions, axis=0)
        if seeds is None:
            seed_list = [cfg.seed]
        elif isinstance(seeds, (int, np.integer)):
            seed_list = [int(seeds)]
        else:
            seed_list = [int(s) for s in seeds]
        if not seed_list:
            raise ValueError("seeds must hold at least one seed")
        n_views = views.count
        layout = BatchLayout(len(seed_list), n_regions, n_views)
        timings: dict[str, float] = {}

        # 1. Encode views and prompts.
        t = time.perf_counter()
        x0 = self.encode_views(views)  # x₀ (N,4,h,w)
        emb = self.encode_prompts(["", source, *targets])  # ∅, source, targets
        self._sync()
        timings["encode"] = time.perf_counter() - t
        h, w = x0.shape[-2:]

        # 2. Masks at latent resolution; per-row conditioning of the batch.
        pix = torch.tensor(masks_np, device=self.device)  # (R,N,H,W); a copy: the user masks are read-only
        lat_mask = latent_masks(pix, (h, w))  # (R,N,h,w) bool
        s_i, b_i, g_i, v_i = (a.to(self.device) for a in layout.grid())
        prompt_index = torch.where(g_i == 0, torch.zeros_like(b_i), 1 + b_i)  # ∅ | source | target r
        row_masks = torch.ones((layout.rows, h, w), dtype=torch.bool, device=self.device)
        tgt = b_i > 0
        row_masks[tgt] = lat_mask[b_i[tgt] - 1, v_i[tgt]]
        blender = FeatureBlender(row_masks, layout.source_rows().to(self.device)) if cfg.feature_blend else None

        sched = self.schedule()
        guid = torch.tensor([self.source_guidance] + [cfg.guidance] * n_regions,
                            device=self.device).view(1, -1, 1, 1, 1, 1)

        # 3. The inversion's independent noise ε̃_i per seed (eq. 6) and the start x̃_{t_1}.
        noise = torch.stack([draw_noise(tuple(x0.shape), len(sched), s) for s in seed_list]).to(self.device)
        x_src = sched.noisy(x0[None], noise[:, 0], 0)  # (S,N,4,h,w)
        x = x_src[:, None].repeat(1, layout.branches, 1, 1, 1, 1)  # (S,1+R,N,4,h,w); targets start at x̃_{t_1}
        return EditState(
            views=views, masks=masks_np, targets=tuple(targets), seeds=tuple(seed_list), layout=layout,
            schedule=sched, x0=x0, noise=noise, x=x, context=emb[prompt_index], camera=self.camera(views)[v_i],
            blender=blender, latent_mask=lat_mask[None, :, :, None], guidance=guid,
            controller=self._controller(layout, source, targets, len(sched)),
            return_intermediates=return_intermediates, timings=timings, started=t_start)

    @torch.inference_mode()
    def step(self, state: "EditState", i: int) -> None:
        """Step 4 for step i: one UNet call on every branch, the source's noise map z_t (eq. 7), every
        branch's DDPM step with that z_t (``DDIMScheduler.step``, η = 1), and eq. 1 on the latents.
        Updates ``state.x`` in place. Install ``state.controller`` around the loop (see :meth:`run`)."""
        sched, layout, x0 = state.schedule, state.layout, state.x0
        n_steps, n_views = len(sched), layout.views
        if state.controller is not None:
            state.controller.begin_step(i)
        x_t = state.x
        inp = x_t[:, :, None].expand(-1, -1, 2, -1, -1, -1, -1).reshape(layout.rows, *x0.shape[1:])
        ts = torch.full((layout.rows,), sched.timesteps[i], device=self.device, dtype=torch.long)
        e = self.unet(inp.to(self.dtype), ts, state.context, state.camera, n_views, state.blender).float()
        e = e.view(layout.seeds, layout.branches, 2, n_views, *x0.shape[1:])
        eps = e[:, :, 0] + state.guidance * (e[:, :, 1] - e[:, :, 0])  # classifier-free guidance
        last = i == n_steps - 1
        # x̃_{t_{i+1}} of eq. 6 (x₀ after the last step): where the source branch must land.
        x_next = x0[None] if last else sched.noisy(x0[None], state.noise[:, i + 1], i + 1)
        mu_src = sched.mean(eps[:, 0], i, x_t[:, 0])  # μ_t of the source branch
        z = noise_map(x_next, mu_src, sched.sigma(i), last, self.config.zero_last_noise)  # eq. 7: z_t
        x = sched.step(eps, i, x_t, z[:, None].expand_as(x_t))  # x_{t−1} = μ_t + σ_t z_t, all branches
        x[:, 1:] = torch.where(state.latent_mask, x[:, 1:], x[:, :1])  # eq. 1 on the latents
        state.x = x
        if state.return_intermediates:
            state.intermediates.append(x[:, 1:].cpu().numpy())
            state.predicted_x0.append(sched.predicted_x0(eps[:, 1:], i, x_t[:, 1:]).cpu().numpy())

    @torch.inference_mode()
    def decode(self, state: "EditState") -> EditResult:
        """Step 5: decode the source and target latents and composite them with the input views."""
        t = time.perf_counter()
        views, x, x0 = state.views, state.x, state.x0
        s_n, r_n, n_views = state.layout.seeds, state.layout.targets, views.count
        flat = torch.cat([x[:, 0].reshape(-1, *x0.shape[1:]), x[:, 1:].reshape(-1, *x0.shape[1:])])
        dec = self._to_view_size(self.decode_latents(flat), views.size)
        rec = dec[: s_n * n_views].reshape(s_n, n_views, *dec.shape[1:])
        edited = dec[s_n * n_views:].reshape(s_n, r_n, n_views, *dec.shape[1:])
        rgb, alpha = self._composite(views, state.masks, edited, rec)
        timings = dict(state.timings)
        timings["decode"] = time.perf_counter() - t
        timings["total"] = time.perf_counter() - state.started
        return EditResult(
            rgb=rgb, alpha=alpha, decoded=edited, reconstruction=rec,
            latents=x[:, 1:].cpu().numpy(), source_latents=x[:, 0].cpu().numpy(), input_latents=x0.cpu().numpy(),
            rig=views.rig, seeds=state.seeds, targets=state.targets, timings=timings,
            intermediates=np.stack(state.intermediates) if state.return_intermediates else None,
            predicted_x0=np.stack(state.predicted_x0) if state.return_intermediates else None,
        )

    # -- helpers -------------------------------------------------------------------------------------------

    def _check_masks(self, views: Views, masks: np.ndarray) -> np.ndarray:
        m = np.asarray(masks)
        if m.dtype != bool:
            raise ValueError(f"masks must be a bool array, got dtype {m.dtype}")
        if m.ndim == 3:
            m = m[None]
        if m.ndim != 4 or m.shape[1:] != views.alpha.shape:
            raise ValueError(f"masks must be (N,H,W) = {views.alpha.shape} or (R,N,H,W) with that shape per "
                             f"region, got {np.asarray(masks).shape}")
        return m

    def _controller(self, layout: BatchLayout, source: str, targets: Sequence[str],
                    n_steps: int) -> P2PController | None:
        cfg = self.config
        if cfg.p2p == "none":
            return None
        edits = [token_edit(self.tokenizer, source, tgt, cfg.p2p, self.prompt_length) for tgt in targets]
        return P2PController(layout, edits, n_steps, cfg.cross_replace, cfg.self_replace, cfg.self_max_tokens,
                             device=self.device)

    def _to_view_size(self, rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        if rgb.shape[1:3] == tuple(size):
            return rgb
        t = torch.from_numpy(rgb).permute(0, 3, 1, 2)
        t = F.interpolate(t, size=size, mode="bilinear", align_corners=False)
        return t.clamp(0.0, 1.0).permute(0, 2, 3, 1).numpy()

    def _composite(self, views: Views, masks: np.ndarray, edited: np.ndarray,
                   rec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel composite and alpha (see the module docstring). masks (R,N,H,W); edited (S,R,N,H,W,3)."""
        cfg = self.config
        m = masks[None, :, :, :, :, None]  # (1,R,N,H,W,1)
        if cfg.keep_outside == "input":
            base = np.broadcast_to(views.rgb[None, None], edited.shape)
        elif cfg.keep_outside == "reconstruction":
            base = np.broadcast_to(rec[:, None], edited.shape)
        else:
            base = edited
        opaque = edited.min(axis=-1) < 1.0 - cfg.background_threshold  # MVDream paints on white
        inside_rgb = np.where(opaque[..., None], edited, 1.0)
        rgb = np.where(m, inside_rgb, base).astype(np.float32)
        alpha = np.where(masks[None], opaque.astype(np.float32), views.alpha[None, None]).astype(np.float32)
        return rgb, alpha

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)


def with_config(editor: MVDreamEditor, **changes: Any) -> MVDreamEditor:
    """The same editor (same modules, no copy) with some settings changed."""
    other = object.__new__(MVDreamEditor)
    other.__dict__.update(editor.__dict__)
    other.config = replace(editor.config, **changes)
    return other
