"""Edit3D-Bench's folder layout (VoxHammer's benchmark): its cameras, and writing our cases in it.

The layout (contract, as the benchmark's data loader reads it; ``ROOT`` is the dataset's ``data/``)::

    ROOT/metadata.json                       [{"dataset", "source_model", "source_prompt", "prompt_1".."prompt_3"}, …]
    ROOT/{dataset}/{obj}/source_model/model.glb          the source mesh (normalised: centred, extent ≈ 1)
    ROOT/{dataset}/{obj}/source_model/render/render_XXXX.png   its 16 bench views (RGBA)
    ROOT/{dataset}/{obj}/prompt_k/3d_edit_region.glb     closed mesh: the region the edit may change
    ROOT/{dataset}/{obj}/prompt_k/2d_render.png, 2d_edit.png, 2d_mask.png   view 0, its edit, the region there
    ROOT/{dataset}/{obj}/prompt_k/render/mask_XXXX.png   the region's silhouette in the 16 bench views

A method's results mirror it: ``OUT/{dataset}/{obj}/prompt_k/edit.glb`` (+ ``images/render_XXXX.png``).
Two additions of ours, ignored by the benchmark's own code: ``prompt_k/edited_views/`` (4 edited views in
the views-folder contract, so our pipeline runs offline without MVDream) and, for our ground-truth cases,
``prompt_k/edit.glb`` (the ground-truth edited mesh: the ideal submission).

The 16 bench views (``render.py`` of Edit3D-Bench): Blender cameras at radius 1.8 around the origin,
elevations 15° and 30°, Blender azimuths −90°, −45°, …, 225°, looking at the origin. Blender is Z-up and
its glTF importer maps glTF (x, y, z) to Blender (x, −z, y), so Blender azimuth φ is azimuth φ + 90° of
this project's convention (:mod:`preditor3d.cameras`): views 0…7 are our azimuths 0°, 45°, …, 315° at
15°, views 8…15 the same at 30°. Field of view: Blender's default camera (50 mm lens, 36 mm sensor),
2·atan(18/50) ≈ 39.6°. Images are 512² (the benchmark renders 1024² and its evaluation resizes to 512²).
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from PIL import Image

from ..cameras import Camera, Rig
from ..types import Frame

BENCH_RADIUS = 1.8
BENCH_ELEVATIONS = (15.0, 30.0)
BENCH_AZIMUTHS = tuple(float(a) for a in range(0, 360, 45))  # ours; Blender's are these minus 90°
BENCH_FOV = float(np.degrees(2 * np.arctan(18.0 / 50.0)))
BENCH_SIZE = 512
METADATA = "metadata.json"
IDENTITY = Frame(center=np.zeros(3), scale=1.0)
#: The source prompt of VoxHammer's doll example (its edit prompt is "A dog.").
DOLL_SOURCE_PROMPT = "A doll in a hoodie."


def bench_rig(size: int = BENCH_SIZE) -> Rig:
    """The 16 Edit3D-Bench views in a mesh's own frame (the benchmark does not normalise at render time)."""
    cams = tuple(Camera.orbit(a, e, BENCH_FOV, BENCH_RADIUS, size, size) for e in BENCH_ELEVATIONS
                 for a in BENCH_AZIMUTHS)
    return Rig(f"orbit:{len(cams)}", cams)


def view_name(k: int, prefix: str) -> str:
    """``render_0007.png``-style names of the benchmark."""
    return f"{prefix}_{k:04d}.png"


def case_dir(root: Path, dataset: str, obj: str) -> Path:
    return Path(root) / dataset / obj


def silhouette(mesh: trimesh.Trimesh, rig: Rig) -> np.ndarray:
    """(N,H,W) bool: where ``mesh`` (in the rig's frame) covers each view."""
    from ..render import cast, intersector

    h, w = rig.size
    rays = [cam.rays() for cam in rig]
    face, _ = cast(mesh, np.concatenate([o for o, _ in rays]), np.concatenate([d for _, d in rays]),
                   intersector(mesh))
    return (face >= 0).reshape(len(rig), h, w)


def _save_mask(mask: np.ndarray, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.where(mask, 255, 0).astype(np.uint8), "L").save(path)


def _save_rgba(rgb: np.ndarray, alpha: np.ndarray, path: Path) -> None:
    from ..viewsio import to_uint8

    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.concatenate([to_uint8(rgb), to_uint8(alpha)[..., None]], axis=-1), "RGBA").save(path)


def _normalised_glb(src: Path, dst: Path, frame: Frame) -> None:
    """``src`` as a GLB moved into ``frame``'s unit frame (centred, extent 1), visuals kept."""
    scene = trimesh.load(str(src), force="scene", process=False)
    scene.apply_transform(frame.matrix)
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.write_bytes(scene.export(file_type="glb"))


def write_case(root: str | Path, dataset: str, obj: str, model: str | Path, region: trimesh.Trimesh | str | Path,
               source_prompt: str, target_prompt: str, prompt_index: int = 1, edited_views=None,
               edit_mesh: str | Path | None = None, images_2d: dict[str, Path] | None = None,
               extra: dict[str, Any] | None = None, size: int = BENCH_SIZE) -> Path:
    """Write one prompt of one object in the bench layout under ``root`` and add it to ``metadata.json``;
    returns the prompt folder. ``model`` (and ``edit_mesh``) are already normalised GLBs; ``region`` a
    closed mesh (or GLB) in their frame; ``edited_views`` 4 edited views of the model's four-view rig;
    ``images_2d`` existing ``2d_render/2d_edit/2d_mask`` files to copy instead of rendering them; ``size``
    the bench renders' size (the benchmark's 512; smaller for quick tests)."""
    from ..asset import load_asset
    from ..render import render
    from ..viewsio import write_views

    root = Path(root)
    obj_dir = case_dir(root, dataset, obj)
    src_dir = obj_dir / "source_model"
    src_dir.mkdir(parents=True, exist_ok=True)
    if not (src_dir / "model.glb").exists():
        shutil.copyfile(model, src_dir / "model.glb")
    prompt_dir = obj_dir / f"prompt_{prompt_index}"
    prompt_dir.mkdir(parents=True, exist_ok=True)
    if isinstance(region, trimesh.Trimesh):
        (prompt_dir / "3d_edit_region.glb").write_bytes(region.export(file_type="glb"))
    else:
        shutil.copyfile(region, prompt_dir / "3d_edit_region.glb")
    region_mesh = _region_mesh(prompt_dir / "3d_edit_region.glb")
    source = load_asset(src_dir / "model.glb", frame=IDENTITY)
    rig = bench_rig(size)
    views = render(source, rig)
    for k in range(len(rig)):
        _save_rgba(views.rgb[k], views.alpha[k], src_dir / "render" / view_name(k, "render"))
    masks = silhouette(region_mesh, rig)
    for k in range(len(rig)):
        _save_mask(masks[k], prompt_dir / "render" / view_name(k, "mask"))
    if images_2d:
        for name, path in images_2d.items():
            shutil.copyfile(path, prompt_dir / f"{name}.png")
    else:
        _save_rgba(views.rgb[0], views.alpha[0], prompt_dir / "2d_render.png")
        _save_mask(masks[0], prompt_dir / "2d_mask.png")
        if edit_mesh is not None:
            ev = render(load_asset(edit_mesh, frame=IDENTITY), Rig("orbit:1", (rig[0],)))  # view 0 only
            _save_rgba(ev.rgb[0], ev.alpha[0], prompt_dir / "2d_edit.png")
    if edit_mesh is not None:
        shutil.copyfile(edit_mesh, prompt_dir / "edit.glb")
    if edited_views is not None:
        write_views(edited_views, prompt_dir / "edited_views", load_asset(src_dir / "model.glb").frame)
    meta_path = root / METADATA
    items = json.loads(meta_path.read_text()) if meta_path.exists() else []
    item = next((it for it in items if it.get("dataset") == dataset and it.get("source_model") == obj), None)
    if item is None:
        item = {"dataset": dataset, "source_model": obj, "source_prompt": source_prompt}
        items.append(item)
    item[f"prompt_{prompt_index}"] = target_prompt
    if extra:
        item.setdefault("preditor3d", {})[f"prompt_{prompt_index}"] = extra
    meta_path.write_text(json.dumps(items, indent=1))
    return prompt_dir


def _region_mesh(path: Path) -> trimesh.Trimesh:
    from ..region3d import read_region_mesh

    return read_region_mesh(path)


def closed_region(case, resolution: int = 128, margin_voxels: int = 2) -> trimesh.Trimesh:
    """A case's true region as one closed mesh in its unit frame: the boundary of its voxel mask
    (:func:`~preditor3d.gtedit.region_mask`, grown by ``margin_voxels``), by marching cubes."""
    from skimage.measure import marching_cubes

    from ..fields import bounding_box
    from ..types import GridSpec
    from .cases import region_mask

    spec = GridSpec.unit(resolution)
    mask = region_mask(case, spec, margin_voxels=margin_voxels)
    box = bounding_box(mask.data, pad=1)
    sub = np.pad(mask.data[box].astype(np.float32), 1)
    v, f, _, _ = marching_cubes(sub, level=0.5)
    origin = np.array([s.start - 1 for s in box], dtype=np.float64)
    mesh = trimesh.Trimesh(spec.centers(v + origin), f[:, ::-1], process=False)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def write_gtedit_case(case, root: str | Path, dataset: str = "preditor3d-gtedit", obj: str | None = None,
                      size: int = BENCH_SIZE) -> Path:
    """A ground-truth case (:func:`~preditor3d.gtedit.load_case`) in the bench layout: the original and the
    ground-truth edit normalised into the original's unit frame (``model.glb``, ``edit.glb``: the ideal
    submission), its region closed (:func:`closed_region`), the case's damaged edited views as
    ``edited_views/`` (re-framed to ``model.glb``), its prompts in ``metadata.json``."""
    from ..asset import load_asset
    from ..pipeline import render_views
    from ..types import Views

    info = case.info
    obj = obj or f"{Path(info.mesh).stem}-{info.kind}"
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        _normalised_glb(case.original_path, tmp / "model.glb", case.frame)
        _normalised_glb(case.edited_path, tmp / "edit.glb", case.frame)
        model = load_asset(tmp / "model.glb")
        rig = render_views(model, info.size).rig
        e = case.edited_views()
        edited = Views(rgb=e.rgb, alpha=e.alpha, rig=rig)
        return write_case(root, dataset, obj, tmp / "model.glb", closed_region(case), info.source_prompt,
                          info.target_prompt, edited_views=edited, edit_mesh=tmp / "edit.glb",
                          extra={"kind": info.kind, "part": info.part, "seed": info.seed}, size=size)


def make_bench_case(mesh, kind: str, out_dir: str | Path, part: str | None = None, seed: int = 0,
                    size: int = 256, bench_size: int = BENCH_SIZE):
    """:func:`~preditor3d.gtedit.make_case`, written in the bench layout under ``out_dir`` (for
    ``preditor3d make-case --layout edit3d-bench``); ``size``: the 4 editing views', ``bench_size``: the 16
    bench renders'. Returns the case's :class:`CaseInfo`."""
    from .cases import load_case, make_case

    with tempfile.TemporaryDirectory() as tmp:
        info = make_case(mesh, kind, Path(tmp) / "case", part=part, seed=seed, size=size)
        write_gtedit_case(load_case(Path(tmp) / "case"), out_dir, size=bench_size)
    return info


def write_doll_case(root: str | Path, edited_views=None, edit_mesh: str | Path | None = None,
                    size: int = BENCH_SIZE) -> Path:
    """VoxHammer's doll example (bundled) as a bench case: ``VoxHammer/doll/prompt_1``, "A dog.", its
    ``mask.glb`` as the region and its own 2D render, mask and edit."""
    doll = Path(__file__).resolve().parent.parent / "assets" / "meshes" / "doll"
    return write_case(root, "VoxHammer", "doll", doll / "model.glb", doll / "mask.glb", DOLL_SOURCE_PROMPT,
                      "A dog.", edited_views=edited_views, edit_mesh=edit_mesh,
                      images_2d={n: doll / f"{n}.png" for n in ("2d_render", "2d_edit", "2d_mask")}, size=size)
