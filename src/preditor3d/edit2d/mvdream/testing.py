"""Random-initialised components of the real architecture, for tests, smoke runs and the GPU benchmark.

Nothing here is a trained model and nothing pretends to be: ``tiny_components`` builds a MultiViewUNet,
AutoencoderKL and CLIPTextModel small enough to run the whole edit in well under a second on CPU;
``full_size_components`` builds them at MVDream's real sizes (same FLOPs and memory as the real model) with
random weights. Both use a toy CLIP tokenizer whose vocabulary is built from a word list.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch

from ...cameras import four_view_rig
from ...types import Views
from .loading import MVDREAM_SCHEDULER_CONFIG
from .unet import MultiViewUNet, UNetConfig

TOY_WORDS = ("a", "an", "the", "red", "blue", "green", "cat", "dog", "chicken", "racing", "car", "jeep",
             "in", "with", "hat", "party", "helmet", "wooden", "cart", "cannon", "mustache", "viking",
             "truck", "carrying", "clay", "pizza", "house", "forest", "3d", "asset", "tall", "small")

#: MVDream's scheduler config (ashawkey/mvdream-sd2.1-diffusers ``scheduler/scheduler_config.json``).
MVDREAM_SCHEDULER = dict(MVDREAM_SCHEDULER_CONFIG)

TINY_UNET = UNetConfig(model_channels=16, channel_mult=(1, 2), num_res_blocks=1, attention_resolutions=(1, 2),
                       num_head_channels=8, transformer_depth=1, context_dim=16, camera_dim=16, norm_groups=8)


def toy_tokenizer(words: Sequence[str] = TOY_WORDS, max_length: int = 77) -> Any:
    """A CLIPTokenizer (byte-level BPE with CLIP's pre-tokenizer) over a small vocabulary: every letter,
    and merges that spell each word of ``words`` as a single token. Pads with "!" as SD 2.1's does."""
    from transformers import CLIPTokenizer

    vocab: dict[str, int] = {}

    def add(tok: str) -> None:
        vocab.setdefault(tok, len(vocab))

    add("!")
    for c in "abcdefghijklmnopqrstuvwxyz0123456789,.":
        add(c)
        add(c + "</w>")
    merges: list[tuple[str, str]] = []
    for word in words:
        if len(word) < 2:
            continue
        cur = word[0]
        for i, c in enumerate(word[1:], 1):
            nxt = c + ("</w>" if i == len(word) - 1 else "")
            if (cur, nxt) not in merges:
                merges.append((cur, nxt))
            cur = cur + nxt
            add(cur)
    add("<|startoftext|>")
    add("<|endoftext|>")
    return CLIPTokenizer(vocab=vocab, merges=merges, pad_token="!", model_max_length=max_length)


def _text_encoder(tokenizer: Any, hidden: int, layers: int, heads: int, intermediate: int,
                  vocab: int | None = None) -> Any:
    from transformers import CLIPTextConfig, CLIPTextModel

    cfg = CLIPTextConfig(vocab_size=vocab or len(tokenizer), hidden_size=hidden, intermediate_size=intermediate,
                         num_hidden_layers=layers, num_attention_heads=heads, max_position_embeddings=77,
                         hidden_act="gelu", bos_token_id=tokenizer.bos_token_id, eos_token_id=tokenizer.eos_token_id,
                         pad_token_id=tokenizer.pad_token_id, projection_dim=hidden)
    return CLIPTextModel(cfg)


def _vae(channels: Sequence[int], layers: int, groups: int, size: int) -> Any:
    from diffusers import AutoencoderKL

    return AutoencoderKL(in_channels=3, out_channels=3, down_block_types=("DownEncoderBlock2D",) * len(channels),
                         up_block_types=("UpDecoderBlock2D",) * len(channels), block_out_channels=tuple(channels),
                         layers_per_block=layers, latent_channels=4, norm_num_groups=groups, sample_size=size,
                         scaling_factor=0.18215)


def tiny_components(seed: int = 0, image_size: int = 64) -> dict[str, Any]:
    """unet, vae, text_encoder, tokenizer, scheduler: the real architectures at toy width (CPU, seconds).

    UNet: 16 channels, 2 levels, 3D self-attention and cross-attention at both; text encoder: 2 layers of
    width 16; VAE: 4 blocks of 8 channels (×8 down-sampling like the real one)."""
    torch.manual_seed(seed)
    tokenizer = toy_tokenizer()
    return {
        "unet": MultiViewUNet(TINY_UNET),
        "vae": _vae((8, 8, 8, 8), 1, 4, image_size),
        "text_encoder": _text_encoder(tokenizer, 16, 2, 2, 32),
        "tokenizer": tokenizer,
        "scheduler": dict(MVDREAM_SCHEDULER),
    }


def full_size_components(device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32,
                         seed: int = 0) -> dict[str, Any]:
    """MVDream's real architectures (UNet 867.6 M parameters, SD 2.1 VAE and 23-layer OpenCLIP-H text
    encoder) with random weights, created directly on ``device``."""
    torch.manual_seed(seed)
    tokenizer = toy_tokenizer()
    with torch.device(device):
        unet = MultiViewUNet(UNetConfig()).to(dtype)
        vae = _vae((128, 256, 512, 512), 2, 32, 256)
        text = _text_encoder(tokenizer, 1024, 23, 16, 4096, vocab=49408).to(dtype)
    return {"unet": unet, "vae": vae, "text_encoder": text, "tokenizer": tokenizer,
            "scheduler": dict(MVDREAM_SCHEDULER)}


def synthetic_views(size: int = 64, seed: int = 0) -> Views:
    """Four views of the default rig showing a smooth coloured blob on white (alpha 1 on the blob)."""
    rng = np.random.default_rng(seed)
    rig = four_view_rig(size=size)
    yy, xx = np.mgrid[0:size, 0:size] / (size - 1) * 2.0 - 1.0
    rgb = np.ones((4, size, size, 3), dtype=np.float32)
    alpha = np.zeros((4, size, size), dtype=np.float32)
    for k in range(4):
        cx, cy = rng.uniform(-0.2, 0.2, 2)
        inside = (xx - cx) ** 2 / 0.45 + (yy - cy) ** 2 / 0.3 < 1.0
        colour = rng.uniform(0.1, 0.9, 3)
        shade = 0.6 + 0.4 * np.clip(1.0 - (xx - cx) ** 2 - (yy - cy) ** 2, 0.0, 1.0)
        rgb[k][inside] = (colour[None] * shade[inside][:, None]).astype(np.float32)
        alpha[k][inside] = 1.0
    return Views(rgb=rgb, alpha=alpha, rig=rig)


def box_masks(size: int, views: int = 4, lo: float = 0.25, hi: float = 0.6) -> np.ndarray:
    """(views, size, size) bool masks of one axis-aligned box (fractions of the image)."""
    m = np.zeros((views, size, size), dtype=bool)
    a, b = int(lo * size), int(hi * size)
    m[:, a:b, a:b] = True
    return m
