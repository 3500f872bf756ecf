"""Views and masks on disk (contract).

A views folder holds ``view_0.png … view_3.png`` (RGBA, 8-bit, white where alpha is 0; orbit rigs use
``view_000.png …``) and ``cameras.json`` (convention, fov, distance, size, per-view cameras and the Frame
of the mesh it was rendered in). A masks folder holds one 8-bit grey PNG per view, named like the view it
belongs to; a value > 127 is inside.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image

from .cameras import Rig, rig_from_json, rig_to_json
from .types import Frame, Views


class ViewsError(ValueError):
    """A views or masks folder that cannot be used, with a one-line reason."""


def to_uint8(x: np.ndarray) -> np.ndarray:
    return np.round(np.clip(x, 0.0, 1.0) * 255.0).astype(np.uint8)


def write_views(views: Views, folder: str | Path, frame: Frame | None = None) -> Path:
    """Write RGBA PNGs and ``cameras.json``; returns the folder."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for name, rgb, a in zip(views.rig.view_names, views.rgb, views.alpha):
        rgba = np.concatenate([to_uint8(rgb), to_uint8(a)[..., None]], axis=-1)
        Image.fromarray(rgba, "RGBA").save(folder / f"{name}.png")
    meta = rig_to_json(views.rig)
    if frame is not None:
        meta["frame"] = frame.to_json()
    (folder / "cameras.json").write_text(json.dumps(meta, indent=1))
    return folder


def read_cameras(folder: str | Path) -> tuple[Rig, Frame | None]:
    """The rig and Frame of a views folder's ``cameras.json``; a damaged file is a :class:`ViewsError`
    naming it."""
    path = Path(folder) / "cameras.json"
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ViewsError(f"no cameras.json in {folder}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ViewsError(f"cannot read {path}: {getattr(exc, 'strerror', None) or exc}") from None
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ViewsError(f"{path} is not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    try:
        if not isinstance(meta, dict):
            raise ValueError("expected a JSON object")
        rig = rig_from_json(meta)
        frame = Frame.from_json(meta["frame"]) if "frame" in meta else None
        if frame is not None and not (np.isfinite(frame.center).all() and np.isfinite(frame.scale) and frame.scale > 0):
            raise ValueError("its frame is not finite")
        for cam in rig:
            if not (np.isfinite(cam.c2w).all() and cam.width > 0 and cam.height > 0 and 0 < cam.fov < 180):
                raise ValueError("a camera has non-finite or impossible values")
    except (ValueError, KeyError, TypeError, IndexError, AttributeError) as exc:
        what = f"missing key {exc}" if isinstance(exc, KeyError) else str(exc).splitlines()[0]
        raise ViewsError(f"{path} is not a valid cameras file: {what}") from None
    if len(rig) == 0:
        raise ViewsError(f"{path} holds no views")
    return rig, frame


def check_same_rig(found: Rig, expected: Rig, where: str, found_frame: Frame | None = None,
                   expected_frame: Frame | None = None) -> None:
    """Refuse views whose cameras are not the expected ones (count, names, size, fov, pose, frame)."""
    hint = "render the views to edit with `preditor3d render MESH` and keep its cameras.json, or delete it"
    if found.view_names != expected.view_names:
        raise ViewsError(f"{where} holds views {', '.join(found.view_names)}; expected "
                         f"{', '.join(expected.view_names)} of the {expected.name} rig; {hint}")
    if found.size != expected.size:
        raise ViewsError(f"{where} is for {found.size[1]}×{found.size[0]} images; the renders are "
                         f"{expected.size[1]}×{expected.size[0]}; {hint}")
    for name, a, b in zip(found.view_names, found.cameras, expected.cameras):
        if abs(a.fov - b.fov) > 1e-4 or not np.allclose(a.c2w, b.c2w, atol=1e-4):
            raise ViewsError(f"{where}: the camera of {name} (azimuth {a.azimuth:g}°, elevation {a.elevation:g}°, "
                             f"fov {a.fov:g}°, distance {a.distance:.4g}) is not the renders' (azimuth "
                             f"{b.azimuth:g}°, elevation {b.elevation:g}°, fov {b.fov:g}°, distance "
                             f"{b.distance:.4g}); {hint}")
    if found_frame is not None and expected_frame is not None and not (
            np.allclose(found_frame.center, expected_frame.center, rtol=1e-6, atol=1e-9 / expected_frame.scale)
            and abs(found_frame.scale - expected_frame.scale) <= 1e-6 * expected_frame.scale):
        raise ViewsError(f"{where} was rendered in another frame (another mesh's size and centre) than this "
                         f"mesh; {hint}")


def _png(path: Path) -> Image.Image:
    try:
        img = Image.open(path)
        img.load()
        return img
    except Exception as exc:
        raise ViewsError(f"cannot read image {path}: {exc}".splitlines()[0]) from None


def read_views(folder: str | Path, rig: Rig | None = None, frame: Frame | None = None) -> Views:
    """Read a views folder. ``rig`` is used when the folder has no ``cameras.json`` (edited views made in
    another tool); when it has one and ``rig`` is given, its cameras (and Frame, with ``frame``) must be
    ``rig``'s, or the views would be lifted from the wrong places. Alpha comes from the PNG's alpha
    channel, or, for RGB images, from non-white pixels."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ViewsError(f"views folder not found: {folder}" if not folder.exists() else f"{folder} is not a folder")
    if (folder / "cameras.json").exists():
        found, found_frame = read_cameras(folder)
        if rig is not None:
            check_same_rig(found, rig, str(folder / "cameras.json"), found_frame, frame)
        rig = found
    elif rig is None:
        raise ViewsError(f"{folder} has no cameras.json and no rig was given")
    h, w = rig.size
    rgbs, alphas = [], []
    for name in rig.view_names:
        path = folder / f"{name}.png"
        if not path.is_file():
            raise ViewsError(f"missing view image {path} (expected {', '.join(rig.view_names)}.png)")
        img = _png(path)
        if img.size != (w, h):
            raise ViewsError(f"{path} is {img.size[0]}×{img.size[1]}, expected {w}×{h}")
        if img.mode in ("RGBA", "LA", "PA") or "transparency" in img.info:
            arr = _unit_array(img.convert("RGBA"))
            alpha = arr[..., 3]
            rgb = arr[..., :3] * alpha[..., None] + (1.0 - alpha[..., None])  # composite on white
        else:
            rgb = _unit_array(img.convert("RGB") if img.mode not in ("RGB", "I;16", "I", "F") else img)
            if rgb.ndim == 2:
                rgb = np.repeat(rgb[..., None], 3, axis=-1)
            alpha = alpha_from_white(rgb)
        rgbs.append(rgb)
        alphas.append(alpha.astype(np.float32))
    return Views(rgb=np.stack(rgbs).astype(np.float32), alpha=np.stack(alphas), rig=rig)


def _unit_array(img: Image.Image) -> np.ndarray:
    """Pixel values scaled to [0, 1] by the image's own bit depth (8- or 16-bit, integer or float)."""
    arr = np.asarray(img)
    if arr.dtype == np.uint8:
        return arr.astype(np.float32) / 255.0
    if img.mode.startswith("I;16") or arr.dtype == np.uint16:
        return arr.astype(np.float32) / 65535.0
    if img.mode == "I":  # 32-bit integer greys: PNG's 16-bit greys load this way in older Pillow
        return np.clip(arr.astype(np.float32) / (65535.0 if arr.max() > 255 else 255.0), 0, 1)
    return np.clip(arr.astype(np.float32), 0, 1)


def alpha_from_white(rgb: np.ndarray, tol: float = 0.02) -> np.ndarray:
    """Coverage of an object rendered on white: pixels that are not (almost) pure white."""
    return (rgb.min(axis=-1) < 1.0 - tol).astype(np.float32)


def write_masks(masks: np.ndarray, folder: str | Path, names: tuple[str, ...]) -> Path:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for name, m in zip(names, masks):
        Image.fromarray(np.where(m, 255, 0).astype(np.uint8), "L").save(folder / f"{name}.png")
    return folder


def mask_from_image(img: Image.Image) -> np.ndarray:
    """(H,W) bool of a mask image as its painter meant it: grey > 50 % is inside, at any bit depth
    (8- or 16-bit, palette); with transparency, a stroke of one colour on a transparent layer is its
    alpha, and otherwise transparent pixels are outside."""
    has_alpha = img.mode in ("RGBA", "LA", "PA") or (img.mode == "P" and "transparency" in img.info)
    if img.mode == "P" or img.mode == "1" or img.mode in ("RGB", "CMYK", "YCbCr", "HSV", "LAB"):
        grey_img = img.convert("LA" if has_alpha else "L")
    elif img.mode in ("RGBA", "PA"):
        grey_img = img.convert("LA")
    else:
        grey_img = img
    if has_alpha:
        la = np.asarray(grey_img).astype(np.float32) / 255.0
        grey, alpha = la[..., 0], la[..., 1]
        if (alpha < 1).any():
            painted = alpha > 0
            if painted.any() and np.ptp(grey[painted]) == 0:
                return alpha > 0.5  # one colour on a transparent layer: the alpha is the mask
            return grey * alpha > 0.5
        return grey > 127 / 255
    return _unit_array(grey_img) > 127 / 255  # no alpha here: grey_img is L, 1-bit-as-L, I;16, I or F


def read_masks(folder: str | Path, rig: Rig, allow_empty: bool = False) -> np.ndarray:
    """Read one mask image per view of ``rig`` (named like the views); (N,H,W) bool, > 50 % is inside
    (:func:`mask_from_image`). All empty is an error unless ``allow_empty`` (one of two region sets:
    nothing came in a removal, nothing went in an addition)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ViewsError(f"masks folder not found: {folder}" if not folder.exists() else f"{folder} is not a folder")
    h, w = rig.size
    expected = [f"{n}.png" for n in rig.view_names]
    pngs = sorted(p.name for p in folder.glob("*.png"))
    missing = [e for e in expected if not (folder / e).is_file()]
    if missing:
        raise ViewsError(f"{folder} must hold {len(expected)} masks named {', '.join(expected)}; "
                         f"found {len(pngs)} PNG(s), missing {', '.join(missing)}")
    masks = []
    for name in expected:
        img = _png(folder / name)
        if img.size != (w, h):
            raise ViewsError(f"mask {folder / name} is {img.size[0]}×{img.size[1]}, expected {w}×{h} like the views")
        m = mask_from_image(img)
        if m.shape != (h, w):
            raise ViewsError(f"mask {folder / name} is not a single image of {w}×{h} pixels")
        masks.append(m)
    out = np.stack(masks)
    if not out.any() and not allow_empty:
        raise ViewsError(f"all masks in {folder} are empty: paint the region to edit in white")
    return out
