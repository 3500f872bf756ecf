"""The one place that owns the camera convention (contract).

Convention (MVDream's, ``mvdream/camera_utils.py``): view k sits at azimuth ``a_k`` and elevation ``e``
on a sphere around the origin, at ``x = cos e·sin a, y = sin e, z = cos e·cos a`` (times the distance),
looking at the origin with +Y up. Camera axes are OpenGL's: +X right, +Y up, the camera looks along −Z;
the camera-to-world matrix has columns (right, up, −forward, position).

Images are row-major with +v pointing down; pixel (i, j) has its centre at (j + 0.5, i + 0.5).
The vertical field of view ``fov`` and the ``distance`` are chosen so that the object, normalised into the
unit cube, fills the frame (see :func:`fit_distance`).

MVDream's camera *embedding* (Blender axes, unit translation) is derived from these matrices next to the
MVDream backend; it never keeps a second copy of the rig.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: Name written into ``cameras.json`` so readers can check the convention.
CONVENTION = "mvdream-opengl-v1"
#: MVDream's 4-view rig.
FOUR_VIEW_AZIMUTHS = (0.0, 90.0, 180.0, 270.0)
DEFAULT_ELEVATION = 15.0
DEFAULT_SIZE = 256
DEFAULT_FOV = 40.0
#: Objects are framed so that the sphere of this radius (the bounding radius of the normalised object,
#: times a small margin) just fits the vertical field of view.
FRAME_MARGIN = 1.05


def look_at_c2w(position: np.ndarray, target: np.ndarray | None = None) -> np.ndarray:
    """OpenGL camera-to-world matrix for a camera at ``position`` looking at ``target`` with +Y up."""
    position = np.asarray(position, dtype=np.float64)
    target = np.zeros(3) if target is None else np.asarray(target, dtype=np.float64)
    forward = target - position
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.array([0.0, 1.0, 0.0]))
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, up, -forward, position
    return c2w


def spherical_position(azimuth_deg: float, elevation_deg: float, distance: float) -> np.ndarray:
    """Camera centre for the convention's azimuth/elevation (degrees)."""
    a, e = np.radians(azimuth_deg), np.radians(elevation_deg)
    return distance * np.array([np.cos(e) * np.sin(a), np.sin(e), np.cos(e) * np.cos(a)])


def fit_distance(radius: float, fov_deg: float = DEFAULT_FOV, margin: float = FRAME_MARGIN) -> float:
    """Distance at which a sphere of ``radius`` (times ``margin``) just fills the vertical field of view."""
    if not np.isfinite(radius) or radius <= 0:
        raise ValueError(f"radius must be a positive number, got {radius!r}")
    return float(radius * margin / np.sin(np.radians(fov_deg) / 2.0))


@dataclass(frozen=True)
class Camera:
    """A pinhole camera of the convention. Angles in degrees; ``fov`` is vertical."""

    azimuth: float
    elevation: float
    fov: float
    distance: float
    width: int
    height: int
    c2w: np.ndarray = field(repr=False)

    @staticmethod
    def orbit(azimuth: float, elevation: float, fov: float, distance: float, width: int, height: int) -> "Camera":
        c2w = look_at_c2w(spherical_position(azimuth, elevation, distance))
        c2w.setflags(write=False)
        return Camera(float(azimuth), float(elevation), float(fov), float(distance), int(width), int(height), c2w)

    @property
    def focal(self) -> float:
        """Focal length in pixels (square pixels)."""
        return 0.5 * self.height / np.tan(np.radians(self.fov) / 2.0)

    @property
    def K(self) -> np.ndarray:
        """3×3 intrinsics in pixels, for image coordinates with +v down."""
        f = self.focal
        return np.array([[f, 0.0, self.width / 2.0], [0.0, f, self.height / 2.0], [0.0, 0.0, 1.0]])

    @property
    def w2c(self) -> np.ndarray:
        """World-to-camera (the rigid inverse of ``c2w``)."""
        r, t = self.c2w[:3, :3], self.c2w[:3, 3]
        out = np.eye(4)
        out[:3, :3] = r.T
        out[:3, 3] = -r.T @ t
        return out

    @property
    def position(self) -> np.ndarray:
        return self.c2w[:3, 3].copy()

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N,3) → pixel coordinates (N,2) as (u, v) in pixels and depth (N,) along −Z.

        Depth is the distance along the optical axis; points behind the camera get depth ≤ 0.
        """
        pts = np.asarray(points)
        if pts.dtype not in (np.float32, np.float64):
            pts = pts.astype(np.float64)
        w2c = self.w2c.astype(pts.dtype)
        cam = pts @ w2c[:3, :3].T + w2c[:3, 3]
        depth = -cam[:, 2]
        safe = np.where(np.abs(depth) < 1e-12, 1e-12, depth)
        f = self.focal
        u = self.width / 2.0 + f * cam[:, 0] / safe
        v = self.height / 2.0 - f * cam[:, 1] / safe
        return np.stack([u, v], axis=1), depth

    def unproject(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Pixel coordinates (N,2) as (u, v) and depths (N,) along −Z → world points (N,3): the inverse of
        :meth:`project` (non-finite depths give NaN points)."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        depth = np.asarray(depth, dtype=np.float64).reshape(-1)
        if len(uv) != len(depth):
            raise ValueError(f"uv has {len(uv)} points but depth has {len(depth)}")
        d = np.where(np.isfinite(depth), depth, np.nan)
        f = self.focal
        cam = np.stack([(uv[:, 0] - self.width / 2.0) * d / f, -(uv[:, 1] - self.height / 2.0) * d / f, -d], axis=1)
        return cam @ self.c2w[:3, :3].T + self.c2w[:3, 3]

    def unproject_depth(self, depth: np.ndarray) -> np.ndarray:
        """An (H,W) depth map (along −Z, inf where nothing is hit) → (H,W,3) world points at the pixel
        centres (NaN where nothing is hit)."""
        depth = np.asarray(depth)
        if depth.shape != (self.height, self.width):
            raise ValueError(f"depth must be {(self.height, self.width)}, got {depth.shape}")
        j, i = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5)
        uv = np.stack([j.ravel(), i.ravel()], axis=1)
        return self.unproject(uv, depth.ravel()).reshape(self.height, self.width, 3)

    def pixel_index(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World points → (row, col, inside) with integer pixel indices and a mask of those in the image."""
        uv, depth = self.project(points)
        return self._pixels(uv, depth)

    def _pixels(self, uv: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        col = np.floor(uv[:, 0]).astype(np.int64)
        row = np.floor(uv[:, 1]).astype(np.int64)
        inside = (depth > 0) & (col >= 0) & (col < self.width) & (row >= 0) & (row < self.height)
        return row, col, inside

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-pixel ray origins and unit directions, each (H*W, 3), row-major, through pixel centres."""
        f = self.focal
        x = (np.arange(self.width) + 0.5 - self.width / 2.0) / f
        y = -(np.arange(self.height) + 0.5 - self.height / 2.0) / f
        d_cam = np.empty((self.height, self.width, 3))
        d_cam[..., 0] = x[None, :]
        d_cam[..., 1] = y[:, None]
        d_cam[..., 2] = -1.0
        d = d_cam.reshape(-1, 3) @ self.c2w[:3, :3].T
        # A rotation keeps lengths: |d| = √(x² + y² + 1), from the pixel grid.
        d /= np.sqrt(x[None, :] ** 2 + y[:, None] ** 2 + 1.0).reshape(-1, 1)
        o = np.empty_like(d)
        o[:] = self.c2w[:3, 3]
        return o, d

    def to_json(self) -> dict[str, Any]:
        return {
            "azimuth": self.azimuth,
            "elevation": self.elevation,
            "fov": self.fov,
            "distance": self.distance,
            "width": self.width,
            "height": self.height,
            "c2w": np.asarray(self.c2w).tolist(),
            "intrinsics": self.K.tolist(),
        }


@dataclass(frozen=True)
class Rig:
    """An ordered set of cameras; ``name`` is ``"four"`` or ``"orbit:N"``."""

    name: str
    cameras: tuple[Camera, ...]

    def __len__(self) -> int:
        return len(self.cameras)

    def __iter__(self):
        return iter(self.cameras)

    def __getitem__(self, k: int) -> Camera:
        return self.cameras[k]

    @property
    def size(self) -> tuple[int, int]:
        """(height, width) of every view."""
        return self.cameras[0].height, self.cameras[0].width

    @property
    def view_names(self) -> tuple[str, ...]:
        """File stems of the views (contract): ``view_0…view_3`` for the 4-view rig, ``view_000…`` for orbits."""
        digits = 3 if self.name.startswith("orbit") or len(self.cameras) > 10 else 1
        return tuple(f"view_{k:0{digits}d}" for k in range(len(self.cameras)))


def four_view_rig(radius: float = np.sqrt(3) / 2, size: int = DEFAULT_SIZE, fov: float = DEFAULT_FOV,
                  elevation: float = DEFAULT_ELEVATION) -> Rig:
    """MVDream's rig: azimuths 0/90/180/270, elevation 15°, framed to a sphere of ``radius``."""
    d = fit_distance(radius, fov)
    return Rig("four", tuple(Camera.orbit(a, elevation, fov, d, size, size) for a in FOUR_VIEW_AZIMUTHS))


def orbit_rig(n: int, radius: float = np.sqrt(3) / 2, size: int = DEFAULT_SIZE, fov: float = DEFAULT_FOV,
              elevation: float = DEFAULT_ELEVATION) -> Rig:
    """``n`` views evenly spaced on a 360° orbit at one elevation (n = 70 for the CLIP metrics)."""
    if n < 1:
        raise ValueError(f"an orbit needs at least 1 view, got {n}")
    d = fit_distance(radius, fov)
    az = np.arange(n) * (360.0 / n)
    return Rig(f"orbit:{n}", tuple(Camera.orbit(a, elevation, fov, d, size, size) for a in az))


def rig_from_spec(spec: str, radius: float, size: int = DEFAULT_SIZE) -> Rig:
    """Parse a rig name from the command line: ``four`` or ``orbit:N``."""
    if spec == "four":
        return four_view_rig(radius, size)
    if spec.startswith("orbit:"):
        try:
            n = int(spec.split(":", 1)[1])
        except ValueError:
            raise ValueError(f"rig must be 'four' or 'orbit:N' with N a whole number, got {spec!r}") from None
        return orbit_rig(n, radius, size)
    raise ValueError(f"rig must be 'four' or 'orbit:N', got {spec!r}")


def rig_to_json(rig: Rig) -> dict[str, Any]:
    c0 = rig.cameras[0]
    return {
        "convention": CONVENTION,
        "rig": rig.name,
        "fov": c0.fov,
        "distance": c0.distance,
        "width": c0.width,
        "height": c0.height,
        "views": [dict(name=n, **c.to_json()) for n, c in zip(rig.view_names, rig.cameras)],
    }


def rig_from_json(data: dict[str, Any]) -> Rig:
    """Rebuild a rig from ``cameras.json`` (checks the convention name)."""
    if data.get("convention") != CONVENTION:
        raise ValueError(f"cameras.json uses convention {data.get('convention')!r}, expected {CONVENTION!r}")
    cams = []
    for v in data["views"]:
        c2w = np.asarray(v["c2w"], dtype=np.float64)
        c2w.setflags(write=False)
        cams.append(Camera(float(v["azimuth"]), float(v["elevation"]), float(v["fov"]), float(v["distance"]),
                           int(v["width"]), int(v["height"]), c2w))
    return Rig(str(data.get("rig", "four")), tuple(cams))
