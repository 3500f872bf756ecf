"""Our rig → GTR's camera input (numpy only; no torch).

GTR's world is ours scaled: ``x_gtr = scale · x_unit``. Both are +Y up with the cameras at
``(cos e·sin a, sin e, cos e·cos a)`` (GTR's ``prepare_mv.py`` places its views the same way), so no
rotation is needed. ``scale`` puts our cameras at GTR's example distance (4, ``prepare_mv.py``) unless
given, at most 1.8 so that the unit cube stays inside GTR's scene box ([-1, 1]³, its ``aabb``; the default
rig gives 1.50, the cube spanning ±0.75); grid points outside the box decode as empty space, as GTR's own
marching-cubes grid spans exactly the box.

Cameras are OpenCV's in GTR (+X right, +Y down, looking along +Z; camera-to-world ``poses``): our OpenGL
matrices with their Y and Z columns negated. Intrinsics (fx, fy, cx, cy) are in pixels of the 512² input.
Each view becomes 10 channels (``MeshGen._gen_triplane``, ``cond_mode: rgba``): RGB on white, the unit
ray direction d through the pixel centre, the Plücker moment ``d × o`` (official order: ``cross(d, o)``),
and the mask. Images are resized to 512² as the official loader does (8-bit, PIL bicubic).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from PIL import Image

from ...cameras import Camera, Rig
from ...types import Views

#: GTR's input side and the camera distance of its example inputs (``scripts/prepare_mv.py``).
GTR_IMAGE_SIZE = 512
GTR_CAMERA_DISTANCE = 4.0
#: The largest default scale: the unit cube then spans ±0.9 of GTR's scene box (±1).
MAX_SCALE = 1.8
#: OpenGL camera axes → OpenCV camera axes (flip Y and Z).
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass(frozen=True)
class GTRCameras:
    """GTR's cameras for one rig: ``poses`` (V,4,4) OpenCV camera-to-world in GTR's world, ``intrinsics``
    (V,4) fx, fy, cx, cy at ``size``², and ``scale`` (GTR world per unit-frame unit)."""

    poses: np.ndarray
    intrinsics: np.ndarray
    scale: float
    size: int

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Ray origins and unit directions (V, size, size, 3) through the pixel centres (official
        ``get_cam_rays`` with ``norm=True``)."""
        n, s = len(self.poses), self.size
        px = np.arange(s, dtype=np.float64) + 0.5
        fx, fy, cx, cy = (self.intrinsics[:, k, None, None] for k in range(4))
        x = np.broadcast_to((px[None, None, :] - cx) / fx, (n, s, s))
        y = np.broadcast_to((px[None, :, None] - cy) / fy, (n, s, s))
        d_cam = np.stack([x, y, np.ones_like(x)], axis=-1)
        d = np.einsum("vhwj,vij->vhwi", d_cam, self.poses[:, :3, :3])
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        o = np.broadcast_to(self.poses[:, None, None, :3, 3], d.shape)
        return o, d


def default_scale(rig: Rig, distance: float = GTR_CAMERA_DISTANCE) -> float:
    """The scale that puts the rig's first camera at GTR's example distance, at most
    :data:`MAX_SCALE` (so the unit cube stays inside GTR's scene box when the rig frames a small object
    closely)."""
    return float(min(distance / np.linalg.norm(rig.cameras[0].position), MAX_SCALE))


def gtr_cameras(rig: Rig, scale: float | None = None, size: int = GTR_IMAGE_SIZE) -> GTRCameras:
    """GTR's poses and intrinsics for ``rig`` (images resized to ``size``²)."""
    scale = default_scale(rig) if scale is None else float(scale)
    if not np.isfinite(scale) or scale <= 0:
        raise ValueError(f"GTR world scale must be a positive number, got {scale!r}")
    poses, intr = [], []
    for cam in rig.cameras:
        pose = cam.c2w @ GL_TO_CV
        pose[:3, 3] *= scale
        poses.append(pose)
        intr.append(_intrinsics(cam, size))
    return GTRCameras(np.stack(poses), np.stack(intr), scale, int(size))


def _intrinsics(cam: Camera, size: int) -> np.ndarray:
    sx, sy = size / cam.width, size / cam.height
    k = cam.K
    return np.array([k[0, 0] * sx, k[1, 1] * sy, k[0, 2] * sx, k[1, 2] * sy])


def resize_views(views: Views, size: int = GTR_IMAGE_SIZE) -> tuple[np.ndarray, np.ndarray]:
    """RGB (V,size,size,3) and mask (V,size,size) in [0,1] as GTR's loader makes them: 8-bit images on
    white, resized with PIL's bicubic filter (its ``Image.resize`` default)."""
    rgb8 = np.clip(np.rint(np.asarray(views.rgb) * 255.0), 0, 255).astype(np.uint8)
    a8 = np.clip(np.rint(np.asarray(views.alpha) * 255.0), 0, 255).astype(np.uint8)
    if views.size == (size, size):
        return rgb8.astype(np.float32) / 255.0, a8.astype(np.float32) / 255.0
    rgb = np.stack([np.asarray(Image.fromarray(x).resize((size, size), Image.BICUBIC)) for x in rgb8])
    alpha = np.stack([np.asarray(Image.fromarray(x).resize((size, size), Image.BICUBIC)) for x in a8])
    return rgb.astype(np.float32) / 255.0, alpha.astype(np.float32) / 255.0


def gtr_inputs(views: Views, scale: float | None = None, size: int = GTR_IMAGE_SIZE) -> tuple[np.ndarray, GTRCameras]:
    """The generator's input (V, 10, size, size) float32 for ``views``, and the cameras used."""
    cams = gtr_cameras(views.rig, scale, size)
    rgb, mask = resize_views(views, size)
    o, d = cams.rays()
    moment = np.cross(d, o)
    x = np.concatenate([rgb, d.astype(np.float32), moment.astype(np.float32), mask[..., None]], axis=-1)
    return np.ascontiguousarray(x.transpose(0, 3, 1, 2), dtype=np.float32), cams

