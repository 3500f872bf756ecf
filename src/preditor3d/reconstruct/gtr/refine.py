"""GTR's per-object texture refinement (official ``MeshGen.refine_texture``, run by its inference script
for 50 steps), on our field.

As in the official code: the surface is the level set of the feed-forward triplanes and stays as it is;
each input view's pixels are traced to that surface (official: the marching-cubes mesh rasterised in the
input cameras; here: the field's surface ray-cast with :func:`preditor3d.voxels.field_depth`); the
triplanes are then optimised so that GTR's colour decoder at those surface points reproduces the views
(L1 over whole images, white where no surface is hit; AdamW, lr 0.15, betas (0.9, 0.95), weight decay
0.05 — the parameter group the official code adds for the triplanes); the colours of the mesh come from
the refined triplanes.

Two differences, on purpose: the views are compared at their own resolution (the official rasterises at
1024² and resizes to the 512² inputs); and the decoders are not updated (the official optimiser also
moves the decoder MLPs with lr 1e-4), so every object keeps GTR's released decoders and the feature grids
of several objects stay comparable (feature-space merging). The feature grid V stays the feed-forward
one: refinement changes the field's colour only.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ...types import Views
from ...voxels import field_depth
from .reconstructor import GTRField, TriplaneVolume

DEFAULT_STEPS = 50
DEFAULT_LR = 0.15


def surface_points(field: GTRField, views: Views) -> tuple[np.ndarray, np.ndarray]:
    """Per view pixel, the first surface point of ``field`` in the unit frame: (N,H,W,3) (NaN where the ray
    misses) and the (N,H,W) bool mask of hits."""
    depth = field_depth(field, views.rig)
    pts = np.stack([cam.unproject_depth(depth[k]) for k, cam in enumerate(views.rig)])
    return pts, np.isfinite(pts[..., 0])


def refine_planes(volume: TriplaneVolume, points: np.ndarray, hit: np.ndarray, target: np.ndarray,
                  steps: int = DEFAULT_STEPS, lr: float = DEFAULT_LR) -> tuple["object", list[float]]:
    """Optimise the triplanes so that the colour at the hit ``points`` (unit frame, (N,H,W,3)) matches
    ``target`` (N,H,W,3), white elsewhere. Returns the refined planes (a tensor) and the loss per step."""
    import torch

    if steps < 0:
        raise ValueError(f"refinement steps must be ≥ 0, got {steps}")
    decoder = volume.field
    frozen = [p.requires_grad for p in decoder.parameters()]
    pts = torch.from_numpy((points[hit] * volume.scale).astype(np.float32))
    hit_t = torch.from_numpy(hit)
    tgt = torch.from_numpy(np.asarray(target, dtype=np.float32))
    code = torch.nn.Parameter(volume.planes.detach().clone())
    opt = torch.optim.AdamW([code], lr=lr, betas=(0.9, 0.95), weight_decay=0.05)
    losses: list[float] = []
    try:
        for p in decoder.parameters():
            p.requires_grad_(False)
        with torch.enable_grad():
            for _ in range(steps):
                pred = torch.ones_like(tgt)
                pred[hit_t] = decoder.field.color(decoder.sample(code, pts))
                loss = (pred - tgt).abs().mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
                losses.append(float(loss.detach()))
    finally:
        for p, g in zip(decoder.parameters(), frozen):
            p.requires_grad_(g)
    return code.detach(), losses


def refine_texture(field: GTRField, views: Views, steps: int = DEFAULT_STEPS, lr: float = DEFAULT_LR) -> GTRField:
    """``field`` with its colour from triplanes refined on ``views`` (the views it was reconstructed from);
    its signed distance and its feature grid are unchanged."""
    if views.rig.size != (views.alpha.shape[1], views.alpha.shape[2]):
        raise ValueError("views and their rig disagree in size")
    points, hit = surface_points(field, views)
    if not hit.any() or steps == 0:
        return field
    planes, _ = refine_planes(field.volume, points, hit, views.rgb, steps, lr)
    textured = replace(field.volume, planes=planes)
    color = np.array(field.color, copy=True)
    band = np.abs(field.sdf) < field.trunc
    idx = np.argwhere(band)
    pts = field.spec.centers(idx) * textured.scale
    color[band] = textured.decode(textured.features_at(pts), pts, "color")
    out = GTRField(field.spec, field.sdf, color, field.trunc, field.volume, field.cameras)
    out.cache["texture_planes"] = planes
    return out
