"""The original's field, cached on disk per (mesh content, grid, code version).

Iterative editing of one mesh, and ``bench`` (three merge modes per case), compute Field_i once: the
sparse :class:`~.mesh.BandField` is stored in the user's cache folder — ``$PREDITOR3D_CACHE`` if set,
else ``$XDG_CACHE_HOME/preditor3d`` (``~/.cache/preditor3d``) — as one ``field-<key>.npz`` per entry.

* The key hashes what the field is computed from: the asset's unit-frame vertices, faces and colour
  data (corner colours, UVs, textures), the grid (A, bounds), the truncation, the entry format and the
  source of the code that computes the field (so a changed algorithm never reads an old entry).
* Entries are written whole (temporary file + :func:`os.replace`) and carry their format, code version,
  key and a checksum of their arrays; an entry that is truncated, damaged, of another version or of the
  wrong shape is ignored (and rebuilt), never an error. A cache folder that cannot be written is skipped.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from functools import lru_cache
from pathlib import Path

import numpy as np

from ..asset import Asset
from ..types import Field, GridSpec
from .mesh import DEFAULT_TRUNC_VOXELS, BandField, band_field

#: Layout of an entry; bump when the arrays stored change.
FORMAT = 1
_ARRAYS = ("index", "sdf", "color", "inside")


def cache_dir() -> Path:
    """The cache folder: ``$PREDITOR3D_CACHE``, else ``$XDG_CACHE_HOME/preditor3d``, else
    ``~/.cache/preditor3d`` (read at each call, so tests and users can redirect it)."""
    explicit = os.environ.get("PREDITOR3D_CACHE")
    if explicit:
        return Path(explicit).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    return base / "preditor3d"


@lru_cache(maxsize=1)
def code_version() -> str:
    """Digest of the source of the modules the field depends on (and the entry format)."""
    from .. import asset as asset_module, types as types_module
    from . import grid, mesh, queries

    h = hashlib.blake2b(f"format {FORMAT}".encode(), digest_size=16)
    for module in (queries, grid, mesh, asset_module, types_module):
        try:
            h.update(Path(module.__file__).read_bytes())
        except (OSError, TypeError):  # no source on disk (zipped install): the package version decides
            from .. import __version__

            h.update(f"{module.__name__} {__version__}".encode())
    return h.hexdigest()


def _update(h, array: np.ndarray) -> None:
    """Hash an array by dtype, shape and values; broadcast (zero-stride) axes are hashed once."""
    a = np.asarray(array)
    core = a[tuple(slice(0, 1) if s == 0 and n > 1 else slice(None) for s, n in zip(a.strides, a.shape))]
    h.update(f"{a.dtype.str} {a.shape} {core.shape}".encode())
    h.update(memoryview(np.ascontiguousarray(core)).cast("B"))


def field_key(asset: Asset, spec: GridSpec, trunc_voxels: float = DEFAULT_TRUNC_VOXELS) -> str:
    """The cache key of ``asset``'s field on ``spec``."""
    h = hashlib.blake2b(digest_size=20)
    h.update(json.dumps([code_version(), spec.resolution, spec.lo, spec.hi, float(trunc_voxels)]).encode())
    for array in (asset.vertices, asset.faces, asset.corner_color, asset.corner_uv, asset.face_texture,
                  *asset.textures):
        _update(h, array)
    return h.hexdigest()


def _checksum(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.blake2b(digest_size=16)
    for name in _ARRAYS:
        _update(h, arrays[name])
    return h.hexdigest()


def _meta(key: str, band: BandField) -> dict:
    return {"format": FORMAT, "code": code_version(), "key": key, "resolution": band.spec.resolution,
            "lo": band.spec.lo, "hi": band.spec.hi, "trunc": band.trunc, "box_lo": list(band.box_lo),
            "box_shape": list(band.box_shape)}


def save(path: Path, key: str, band: BandField) -> bool:
    """Write an entry atomically; False (and nothing left behind) if the folder cannot be written."""
    arrays = {"index": band.index, "sdf": band.sdf, "color": band.color, "inside": band.inside}
    meta = _meta(key, band) | {"checksum": _checksum(arrays)}
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".field-", suffix=".tmp")
        with os.fdopen(fd, "wb") as f:
            np.savez(f, meta=np.array(json.dumps(meta)), **arrays)
        os.replace(tmp, path)
        return True
    except OSError:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass
        return False


def load(path: Path, key: str, spec: GridSpec) -> BandField | None:
    """The entry at ``path`` if it is whole and belongs to ``key`` on ``spec``; None otherwise."""
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"][()]))
            arrays = {name: data[name] for name in _ARRAYS}
    except Exception:  # missing, truncated, not a zip, damaged member, bad JSON: a miss
        return None
    try:
        if (meta.get("format") != FORMAT or meta.get("code") != code_version() or meta.get("key") != key
                or meta.get("resolution") != spec.resolution or meta.get("lo") != spec.lo
                or meta.get("hi") != spec.hi or meta.get("checksum") != _checksum(arrays)):
            return None
        index, sdf, color, inside = (arrays[n] for n in _ARRAYS)
        box_lo, box_shape = tuple(int(x) for x in meta["box_lo"]), tuple(int(x) for x in meta["box_shape"])
        n = len(index)
        ok = (index.dtype == np.int64 and index.ndim == 1 and sdf.dtype == np.float32 and sdf.shape == (n,)
              and color.dtype == np.float32 and color.shape == (n, 3) and inside.dtype == np.uint8
              and len(box_lo) == 3 and len(box_shape) == 3
              and all(lo >= 0 and s >= 0 and lo + s <= spec.resolution for lo, s in zip(box_lo, box_shape))
              and inside.shape == (-(-int(np.prod(box_shape)) // 8),)
              and (n == 0 or (index[0] >= 0 and index[-1] < spec.resolution ** 3
                              and bool(np.all(index[1:] > index[:-1])))))
        if not ok:
            return None
        return BandField(spec, float(meta["trunc"]), index, sdf, color, box_lo, box_shape, inside)
    except Exception:  # a field of the wrong type in the metadata
        return None


def cached_band_field(asset: Asset, spec: GridSpec, trunc_voxels: float = DEFAULT_TRUNC_VOXELS,
                      folder: Path | None = None) -> tuple[BandField, bool]:
    """``band_field(asset, spec)`` through the cache; returns it and whether it came from the cache."""
    key = field_key(asset, spec, trunc_voxels)
    path = (folder or cache_dir()) / f"field-{key}.npz"
    band = load(path, key, spec)
    if band is not None:
        return band, True
    band = band_field(asset, spec, trunc_voxels)
    save(path, key, band)
    return band, False


def cached_field(asset: Asset, spec: GridSpec, trunc_voxels: float = DEFAULT_TRUNC_VOXELS,
                 use_cache: bool = True, folder: Path | None = None) -> Field:
    """Field_i of ``asset`` on ``spec`` (as :func:`~.mesh.from_mesh`), read from or stored in the cache
    unless ``use_cache`` is False."""
    if not use_cache:
        return band_field(asset, spec, trunc_voxels).to_field()
    return cached_band_field(asset, spec, trunc_voxels, folder)[0].to_field()
