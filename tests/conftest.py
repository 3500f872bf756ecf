"""Shared fixtures and helpers of the test suite.

Everything here is built in memory with trimesh or read from the meshes bundled in the package
(``preditor3d/assets/meshes``); nothing reads outside the repository. The Khronos glTF validator is
installed on first use from ``tests/js/package-lock.json`` (``npm ci``), offline-reproducible and pinned.
"""

from __future__ import annotations

import itertools
import json
import os
import shutil
import socket
import subprocess
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

import preditor3d
from preditor3d.asset import Asset, Part, asset_from_parts

TESTS = Path(__file__).resolve().parent
JS = TESTS / "js"
BUNDLED = Path(preditor3d.__file__).resolve().parent / "assets" / "meshes"
CHARACTER = BUNDLED / "kenney-platformer" / "character.glb"
DUCK = BUNDLED / "duck" / "Duck.glb"
COW = BUNDLED / "spot" / "cow.obj"


# --------------------------------------------------------------------------------------------------
# geometry helpers (independent of the code under test: trimesh's own closest point, KD-trees)
# --------------------------------------------------------------------------------------------------
def point_mesh_distance(points: np.ndarray, mesh: trimesh.Trimesh) -> np.ndarray:
    """Exact distance from each point (M,3) to the triangles of ``mesh``.

    Exact, not sampled: the nearest vertex at distance r0 bounds the answer, so only triangles with a
    vertex within r0 + (longest edge) can hold the closest point; those are tested with
    ``trimesh.triangles.closest_point``.
    """
    points = np.asarray(points, dtype=np.float64)
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    tri = v[f]
    longest = float(np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max())
    tree = cKDTree(v)
    r0, _ = tree.query(points)
    near = tree.query_ball_point(points, r0 + longest + 1e-12)
    counts = np.array([len(n) for n in near])
    row = np.repeat(np.arange(len(points)), counts)
    vert = np.fromiter(itertools.chain.from_iterable(near), dtype=np.int64, count=int(counts.sum()))
    # vertex → faces as a padded table
    order = np.argsort(f.ravel(), kind="stable")
    fv = f.ravel()[order]
    starts = np.searchsorted(fv, np.arange(len(v) + 1))
    deg = np.diff(starts)
    table = np.full((len(v), max(int(deg.max()), 1)), -1, dtype=np.int64)
    slot = np.arange(len(fv)) - starts[fv]
    table[fv, slot] = order // 3
    cand = table[vert]  # (pairs, maxdeg)
    rows = np.repeat(row, cand.shape[1])
    cand = cand.ravel()
    ok = cand >= 0
    key = np.unique(rows[ok] * len(f) + cand[ok])
    rows, cand = key // len(f), key % len(f)
    q = trimesh.triangles.closest_point(tri[cand], points[rows])
    d = np.linalg.norm(q - points[rows], axis=1)
    out = np.full(len(points), np.inf)
    np.minimum.at(out, rows, d)
    return out


def chamfer(a: trimesh.Trimesh, b: trimesh.Trimesh, n: int = 1500, seed: int = 0) -> float:
    """Symmetric Chamfer distance (mean of the two mean point-to-surface distances, exact distances)."""
    pa, _ = trimesh.sample.sample_surface(a, n, seed=seed)
    pb, _ = trimesh.sample.sample_surface(b, n, seed=seed + 1)
    return 0.5 * (point_mesh_distance(pa, b).mean() + point_mesh_distance(pb, a).mean())


def concat(meshes) -> trimesh.Trimesh:
    """Plain geometry of several meshes as one (no visuals)."""
    meshes = list(meshes)
    v = np.concatenate([m.vertices for m in meshes])
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    f = np.concatenate([m.faces + o for m, o in zip(meshes, offsets)])
    return trimesh.Trimesh(v, f, process=False)


def coloured(mesh: trimesh.Trimesh, rgb) -> trimesh.Trimesh:
    mesh = mesh.copy()
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.tile([*rgb, 255], (len(mesh.vertices), 1)))
    return mesh


def sphere_and_hat() -> tuple[list[Part], list[Part]]:
    """A two-part object: a finely tessellated red sphere (the body) and a blue box (the hat) standing
    just above it (a gap of 0.02, so the parts never overlap). Returns (both parts, body only)."""
    body = coloured(trimesh.creation.icosphere(subdivisions=3, radius=0.35), (200, 60, 60))
    hat = trimesh.creation.box(extents=(0.2, 0.3, 0.2))
    hat.apply_translation([0.0, 0.52, 0.0])
    hat = coloured(hat, (60, 60, 200))
    return [Part("body", body), Part("hat", hat)], [Part("body", body)]


@pytest.fixture(scope="session")
def hat_assets() -> tuple[Asset, Asset]:
    """(original two-part asset, ground-truth edited asset with the hat removed, in the original's frame)."""
    both, body = sphere_and_hat()
    original = asset_from_parts(both)
    return original, asset_from_parts(body, frame=original.frame)


# --------------------------------------------------------------------------------------------------
# Khronos glTF validator (npm package gltf-validator, pinned in tests/js/package.json + lock file)
# --------------------------------------------------------------------------------------------------
@pytest.fixture(scope="session")
def gltf_validator():
    """A function ``validate(path) -> report dict`` backed by the Khronos glTF validator.

    Installs ``tests/js/node_modules`` once with ``npm ci`` when missing; skips only when node or npm is
    not on PATH (CI has both).
    """
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        pytest.skip("the Khronos glTF validator needs node and npm on PATH (not found)")
    if not (JS / "node_modules" / "gltf-validator").is_dir():
        done = subprocess.run([npm, "ci", "--prefix", str(JS), "--no-audit", "--no-fund"],
                              capture_output=True, text=True, timeout=300)
        if done.returncode != 0:
            pytest.fail(f"npm ci in tests/js failed:\n{done.stdout}\n{done.stderr}")

    def validate(path: str | Path) -> dict:
        done = subprocess.run([node, str(JS / "validate.js"), str(path)], capture_output=True, text=True,
                              timeout=120)
        assert done.returncode == 0, f"glTF validator failed on {path}: {done.stderr}"
        return json.loads(done.stdout)[0]

    return validate


@pytest.fixture(scope="session", autouse=True)
def _private_field_cache(tmp_path_factory):
    """The field cache lives in a temporary folder for the whole session (set before any other fixture,
    and inherited by the CLI subprocesses): nothing is written to the user's cache."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("PREDITOR3D_CACHE", str(tmp_path_factory.mktemp("field-cache")))
        yield


def console_script() -> str:
    """The installed ``preditor3d`` command (beside this Python, or on the PATH); skips without it."""
    import shutil
    import sys

    exe = Path(sys.executable).parent / "preditor3d"
    found = str(exe) if exe.exists() else shutil.which("preditor3d")
    if found is None:
        pytest.skip("the preditor3d console script is not installed (pip install -e .)")
    return found


def free_port() -> int:
    """A loopback port nobody listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def served_app(work: Path, max_upload_mb: int):
    """The web app serving on a free loopback port from a new work folder ``work``; yields (url, work,
    blocks). The environment variables the server sets are undone afterwards."""
    from preditor3d.app.files import prepare_work_folder
    from preditor3d.app.server import ServeSettings, launch

    with pytest.MonkeyPatch.context() as mp:
        for key in ("GRADIO_TEMP_DIR", "GRADIO_ANALYTICS_ENABLED", "HF_HUB_OFFLINE"):
            value = os.environ.get(key)  # recorded, so that what the server sets is undone afterwards
            mp.setenv(key, value or "")
            if value is None:
                mp.delenv(key)
        work = prepare_work_folder(work)
        blocks, url = launch(ServeSettings(port=free_port(), max_upload_mb=max_upload_mb), work, block=False)
        try:
            yield url, work, blocks
        finally:
            blocks.close()
