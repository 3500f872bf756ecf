"""GTR's two networks, written from the official inference code (``snap-research/snap_gtr``,
``configs/config_texrefine.yaml``): the triplane generator (``GeneratorV3``) and the field decoder
(``BaseNeRF`` with a ``TriplaneDecoder`` and a ``SeparateField``). Module names follow the official
ones, so the released ``ckpt.pth`` loads as it is (``load_state_dict(strict=True)``, no renaming).

Generator: every view (10 channels: RGB, ray direction, Plücker moment d × o, mask) is cut into
16×16 patches by a convolution (no bias) and layer-normalised; 3·32² learned plane tokens are put in
front of the image tokens; 24 pre-norm blocks (self-attention, then a GEGLU feed-forward) run over all
tokens; the plane tokens are normalised, projected by a 1×1 convolution to 40·8² channels and
pixel-shuffled ×8: triplanes (3, 40, 256, 256) in the order xy, xz, yz.

Field: a point x in GTR's world samples each plane bilinearly (``align_corners=False``, border padding)
at (x, y), (x, z), (y, z); the 3 × 40 features are concatenated channel-major (feature 3·c + p is channel
c of plane p), and two GELU MLPs of width 32 give the density (softplus) and the colour (sigmoid, widened
by 0.001 each side, as the official ``sigmoid_saturation``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


@dataclass(frozen=True)
class GTRConfig:
    """GTR's architecture; the defaults are the released model's (``config_texrefine.yaml``)."""

    in_channels: int = 10
    """Channels of an input view: RGB, ray direction, Plücker moment, mask."""
    plane_resolution: int = 32
    """Side of the learned plane tokens (before upsampling)."""
    out_channels: int = 40
    """Feature channels of each output plane."""
    patch_size: int = 16
    """Image patch size of the tokeniser."""
    model_channels: int = 1024
    """Transformer width."""
    num_layers: int = 24
    """Self-attention blocks."""
    num_heads: int = 16
    """Attention heads."""
    head_channels: int = 64
    """Channels per head."""
    upsample_factor: int = 8
    """Pixel-shuffle factor from the plane tokens to the output planes."""
    field_width: int = 32
    """Width of the decoder MLPs."""
    sigma_layers: int = 3
    """Linear layers of the density MLP."""
    color_layers: int = 4
    """Linear layers of the colour MLP."""
    sigmoid_saturation: float = 0.001
    """Colour widening of the official ``SeparateField`` (rgb·(1 + 2s) − s)."""
    bound: float = 1.0
    """Half side of GTR's scene box (its ``aabb``; the checkpoint's own buffer is loaded over it)."""
    image_size: int = 512
    """Side of the input views the model was trained on."""

    @property
    def plane_size(self) -> int:
        """Side of the output planes (256 for the release)."""
        return self.plane_resolution * self.upsample_factor

    @property
    def feature_dim(self) -> int:
        """Features per point: the three planes' channels concatenated (120 for the release)."""
        return 3 * self.out_channels


class Attention(nn.Module):
    """Multi-head self-attention (the official ``MemoryEfficientCrossAttention`` used on itself)."""

    def __init__(self, dim: int, heads: int, head_dim: int) -> None:
        super().__init__()
        inner = heads * head_dim
        self.heads = heads
        self.to_q = nn.Linear(dim, inner, bias=False)
        self.to_k = nn.Linear(dim, inner, bias=False)
        self.to_v = nn.Linear(dim, inner, bias=False)
        self.to_out = nn.Sequential(nn.Linear(inner, dim), nn.Dropout(0.0))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, _ = x.shape

        def split(t: torch.Tensor) -> torch.Tensor:  # (b, n, h·d) → (b, h, n, d)
            return t.view(b, n, self.heads, -1).transpose(1, 2)

        out = F.scaled_dot_product_attention(split(self.to_q(x)), split(self.to_k(x)), split(self.to_v(x)))
        return self.to_out(out.transpose(1, 2).reshape(b, n, -1))


class GEGLU(nn.Module):
    """``x·gelu(gate)`` with both halves from one projection."""

    def __init__(self, dim_in: int, dim_out: int) -> None:
        super().__init__()
        self.proj = nn.Linear(dim_in, 2 * dim_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        value, gate = self.proj(x).chunk(2, dim=-1)
        return value * F.gelu(gate)


class FeedForward(nn.Module):
    """GEGLU feed-forward, 4× wide (``net.0`` the gated projection, ``net.2`` the output)."""

    def __init__(self, dim: int, mult: int = 4) -> None:
        super().__init__()
        self.net = nn.Sequential(GEGLU(dim, mult * dim), nn.Dropout(0.0), nn.Linear(mult * dim, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class SelfAttentionBlock(nn.Module):
    """Pre-norm block: ``x + attn(norm1(x))``, then ``x + ff(norm2(x))`` (official ``BasicSelfAttnBlock``)."""

    def __init__(self, dim: int, heads: int, head_dim: int) -> None:
        super().__init__()
        self.self_attn = Attention(dim, heads, head_dim)
        self.ff = FeedForward(dim)
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.self_attn(self.norm1(x)) + x
        return self.ff(self.norm2(x)) + x


class PixelShuffleUpsampler(nn.Module):
    """1×1 convolution to ``out·r²`` channels, then pixel shuffle ×r."""

    def __init__(self, dim: int, out_channels: int, factor: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(dim, out_channels * factor ** 2, kernel_size=1)
        self.pixelshuffle = nn.PixelShuffle(factor)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.pixelshuffle(self.proj(x))


class TriplaneGenerator(nn.Module):
    """Posed views → triplanes (official ``GeneratorV3``, state-dict names unchanged)."""

    def __init__(self, config: GTRConfig = GTRConfig()) -> None:
        super().__init__()
        c, r = config.model_channels, config.plane_resolution
        self.config = config
        self.planes = nn.Parameter(torch.randn(1, 3, c, r, r) * c ** -0.5)
        self.conv_proj = nn.Conv2d(config.in_channels, c, kernel_size=config.patch_size, stride=config.patch_size,
                                   bias=False)
        self.norm1 = nn.LayerNorm(c)  # image tokens (img_token_normalization)
        self.norm2 = nn.LayerNorm(c)  # plane tokens, after the blocks
        self.attn_layers = nn.ModuleList(SelfAttentionBlock(c, config.num_heads, config.head_channels)
                                         for _ in range(config.num_layers))
        self.out = PixelShuffleUpsampler(c, config.out_channels, config.upsample_factor)

    def forward(self, views: torch.Tensor) -> torch.Tensor:
        """(B, V, 10, H, W) views → (B, 3, 40, 256, 256) triplanes (xy, xz, yz)."""
        if views.ndim != 5 or views.shape[2] != self.config.in_channels:
            raise ValueError(f"GTR takes views of shape (B, V, {self.config.in_channels}, H, W), got "
                             f"{tuple(views.shape)}")
        b, v = views.shape[:2]
        tokens = self.conv_proj(views.flatten(0, 1))  # (B·V, C, h, w)
        tokens = tokens.view(b, v, *tokens.shape[1:]).permute(0, 1, 3, 4, 2).reshape(b, -1, tokens.shape[1])
        tokens = self.norm1(tokens)  # image tokens in (view, row, column) order
        _, n_planes, c, h, w = self.planes.shape
        planes = self.planes.permute(0, 1, 3, 4, 2).reshape(1, n_planes * h * w, c).expand(b, -1, -1)
        x = torch.cat([planes, tokens], dim=1)
        for block in self.attn_layers:
            x = block(x)
        x = self.norm2(x[:, :n_planes * h * w])
        x = x.view(b * n_planes, h, w, c).permute(0, 3, 1, 2)
        out = self.out(x)
        return out.view(b, n_planes, *out.shape[1:])


class MLP(nn.Module):
    """Linear layers with an activation between them (none after the last): the official ``MLP``."""

    def __init__(self, in_dim: int, num_layers: int, width: int, out_dim: int) -> None:
        super().__init__()
        dims = [in_dim] + [width] * (num_layers - 1) + [out_dim]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.activation = nn.GELU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for k, layer in enumerate(self.layers):
            x = layer(x)
            if k < len(self.layers) - 1:
                x = self.activation(x)
        return x


class SeparateField(nn.Module):
    """Density and colour MLPs on the concatenated plane features."""

    def __init__(self, config: GTRConfig) -> None:
        super().__init__()
        self.mlp_sigma = MLP(config.feature_dim, config.sigma_layers, config.field_width, 1)
        self.mlp_color = MLP(config.feature_dim, config.color_layers, config.field_width, 3)
        self.saturation = config.sigmoid_saturation

    def density(self, features: torch.Tensor) -> torch.Tensor:
        """(N, 120) → (N,) density (softplus, ≥ 0)."""
        return F.softplus(self.mlp_sigma(features))[..., 0]

    def color(self, features: torch.Tensor) -> torch.Tensor:
        """(N, 120) → (N, 3) colour, sRGB (slightly beyond [0, 1] by the saturation, as GTR's)."""
        rgb = torch.sigmoid(self.mlp_color(features))
        return rgb * (1 + 2 * self.saturation) - self.saturation if self.saturation > 0 else rgb


class _Decoder(nn.Module):
    """Holds the field under the name ``field`` (the official ``TriplaneDecoder``)."""

    def __init__(self, config: GTRConfig) -> None:
        super().__init__()
        self.field = SeparateField(config)


class TriplaneField(nn.Module):
    """GTR's field decoder (official ``BaseNeRF``: its ``aabb`` buffer and ``decoder.field``); the volume
    renderer of the official class is not needed here, only the point queries."""

    def __init__(self, config: GTRConfig = GTRConfig()) -> None:
        super().__init__()
        b = float(config.bound)
        self.register_buffer("aabb", torch.tensor([-b, -b, -b, b, b, b], dtype=torch.float32))
        self.decoder = _Decoder(config)

    @property
    def field(self) -> SeparateField:
        return self.decoder.field

    @staticmethod
    def sample(planes: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        """Features (N, 3·C) of points (N, 3) in GTR's world from one triplane (3, C, S, S): the planes
        xy, xz, yz sampled bilinearly (``align_corners=False``, border padding), channel-major."""
        uv = torch.stack([points[:, :2], points[:, ::2], points[:, 1:]], dim=0)[:, None]  # (3, 1, N, 2)
        feats = F.grid_sample(planes.to(points.dtype), uv, mode="bilinear", padding_mode="border",
                              align_corners=False)  # (3, C, 1, N)
        return feats[:, :, 0].permute(2, 1, 0).reshape(points.shape[0], -1)  # (N, C, 3) → (N, 3·C)

    def inside(self, points: torch.Tensor) -> torch.Tensor:
        """(N,) bool: points inside the scene box (the official marching-cubes grid spans exactly it)."""
        lo, hi = self.aabb[:3].to(points), self.aabb[3:].to(points)
        return ((points >= lo) & (points <= hi)).all(dim=-1)
