"""Make, write and read ground-truth edit cases (folder layout: see the package docstring)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import trimesh
from PIL import Image

from ..asset import Asset, Part, load_asset, write_scene
from ..cameras import Rig, four_view_rig
from ..render import render
from ..types import Frame, GridSpec, Mask3D, Regions2D, Views
from ..viewsio import read_cameras, read_masks, read_views, write_masks, write_views
from . import masks as _masks
from .edits import Edit, add_object, gltf_safe, recolour_part, remove_part, replace_part
from .parts import default_part, group_key, part_groups, part_words, select_parts, stable_names
from .region import region_mask as mesh_file_region_mask

EditKind = Literal["replace", "remove", "recolour", "add"]
KINDS: tuple[str, ...] = ("replace", "remove", "recolour", "add")
CASE_FORMAT = "preditor3d-gtedit-v1"

#: Bundled real meshes (name → path under ``preditor3d/assets/meshes``); see LICENSES.md there.
BUNDLED: dict[str, str] = {
    "character": "kenney-platformer/character.glb",
    "alien": "kenney-space/alien.glb",
    "robot": "robot/RobotExpressive.glb",
    "truck": "kenney-racing/vehicle-truck-green.glb",
    "cow": "spot/cow.obj",
    "duck": "duck/Duck.glb",
}
#: The meshes of the standard case set (:func:`make_cases`).
DEFAULT_MESHES: tuple[str, ...] = ("character", "alien", "robot", "truck", "cow", "duck")
#: What each bundled mesh shows, for the prompts (keyed by file stem).
SUBJECTS: dict[str, str] = {
    "character": "a cartoon character",
    "alien": "a cartoon alien",
    "RobotExpressive": "a robot",
    "vehicle-truck-green": "a green toy truck",
    "cow": "a cow",
    "Duck": "a rubber duck",
}
#: Case folder layout (contract), relative to the case folder.
LAYOUT: dict[str, str] = {
    "case": "case.json",
    "original": "original.glb",
    "edited": "edited.glb",
    "region": "region.glb",
    "views_original": "views/original",
    "views_edited": "views/edited",
    "views_edited_clean": "views/edited_clean",
    "masks": "masks",
    "regions_original": "regions/original",
    "regions_edited": "regions/edited",
}


def bundled_mesh(name: str) -> Path:
    """Path of a bundled mesh by short name (``character``, ``alien``, ``robot``, ``truck``, ``cow``,
    ``duck``)."""
    if name not in BUNDLED:
        raise ValueError(f"unknown bundled mesh {name!r}; known: {', '.join(BUNDLED)}")
    return Path(__file__).resolve().parent.parent / "assets" / "meshes" / BUNDLED[name]


@dataclass(frozen=True)
class CaseInfo:
    """A case's ``case.json``, parsed. ``old_parts`` / ``new_parts`` are the node names of the region's
    parts in ``original.glb`` / ``edited.glb``; ``region_bbox_unit`` is (lo, hi) in the original's unit
    frame; ``data`` is the whole JSON (masks, disturbance and edit parameters)."""

    dir: Path
    kind: str
    mesh: str
    subject: str
    part: str | None
    old_parts: tuple[str, ...]
    new_parts: tuple[str, ...]
    source_prompt: str
    target_prompt: str
    instruction: str
    seed: int
    size: int
    frame: Frame
    region_bbox_unit: tuple[tuple[float, float, float], tuple[float, float, float]]
    data: dict[str, Any] = field(repr=False)

    @staticmethod
    def from_json(folder: Path, data: dict[str, Any]) -> "CaseInfo":
        lo, hi = data["region"]["bbox_unit"]
        return CaseInfo(dir=folder, kind=data["kind"], mesh=data["mesh"], subject=data["subject"],
                        part=data.get("part"), old_parts=tuple(data["old_parts"]),
                        new_parts=tuple(data["new_parts"]), source_prompt=data["source_prompt"],
                        target_prompt=data["target_prompt"], instruction=data["instruction"],
                        seed=int(data["seed"]), size=int(data["size"]), frame=Frame.from_json(data["frame"]),
                        region_bbox_unit=(tuple(lo), tuple(hi)), data=data)


@dataclass(frozen=True)
class Case:
    """A case folder on disk: paths of the layout and readers for its views and masks."""

    dir: Path
    info: CaseInfo

    def path(self, key: str) -> Path:
        return self.dir / LAYOUT[key]

    @property
    def original_path(self) -> Path:
        return self.path("original")

    @property
    def edited_path(self) -> Path:
        return self.path("edited")

    @property
    def region_path(self) -> Path:
        return self.path("region")

    @property
    def frame(self) -> Frame:
        return self.info.frame

    @property
    def rig(self) -> Rig:
        return read_cameras(self.path("views_original"))[0]

    def original_views(self) -> Views:
        return read_views(self.path("views_original"))

    def edited_views(self, clean: bool = False) -> Views:
        """The edited views a 2D editor would give (with collateral damage), or the clean GT renders."""
        return read_views(self.path("views_edited_clean" if clean else "views_edited"))

    def user_masks(self) -> np.ndarray:
        return read_masks(self.path("masks"), self.rig)

    def regions(self) -> Regions2D:
        """The exact 2D true regions (what went away on the original views, what came on the edited)."""
        names = self.rig.view_names
        return Regions2D(original=_read_bool_pngs(self.path("regions_original"), names),
                         edited=_read_bool_pngs(self.path("regions_edited"), names))


def region_mask(source: "str | Path | trimesh.Trimesh | Case", spec: GridSpec, frame: Frame | None = None,
                margin_voxels: int = 1) -> Mask3D:
    """The true region of a case on ``spec`` (unit frame of the original).

    ``source`` is a case folder or :class:`Case` (its ``region.glb`` and the frame in ``case.json``), a
    region mesh file, or a Trimesh; a mesh is in the original's own frame and needs ``frame`` (the
    original's), which also overrides a case's frame when given.
    """
    if isinstance(source, (str, Path)) and Path(source).is_dir():
        source = load_case(source)
    if isinstance(source, Case):
        return mesh_file_region_mask(source.region_path, spec, frame or source.frame, margin_voxels)
    return mesh_file_region_mask(source, spec, frame, margin_voxels)


def _read_bool_pngs(folder: Path, names: tuple[str, ...]) -> np.ndarray:
    """Masks that may all be empty (a remove has no edited region), unlike user masks."""
    return np.stack([np.asarray(Image.open(folder / f"{n}.png").convert("L")) > 127 for n in names])


def load_case(case_dir: str | Path) -> Case:
    """Read a case folder written by :func:`make_case`; raises ValueError naming what is missing."""
    folder = Path(case_dir)
    meta = folder / LAYOUT["case"]
    if not meta.is_file():
        raise ValueError(f"{folder} is not a ground-truth case folder: no {LAYOUT['case']}")
    data = json.loads(meta.read_text())
    if data.get("format") != CASE_FORMAT:
        raise ValueError(f"{meta} has format {data.get('format')!r}, expected {CASE_FORMAT!r}")
    missing = [rel for key, rel in LAYOUT.items() if not (folder / rel).exists()]
    if missing:
        raise ValueError(f"case folder {folder} is incomplete: missing {', '.join(missing)}")
    return Case(folder, CaseInfo.from_json(folder, data))


# ------------------------------------------------------------------------------------------- making
def _face_region(asset: Asset, names: tuple[str, ...], face_id: np.ndarray) -> np.ndarray:
    """(N,H,W) bool: pixels whose visible face belongs to a part named in ``names``."""
    in_region = np.isin(np.asarray(asset.part_names), list(names))[asset.face_part]
    return (face_id >= 0) & in_region[np.maximum(face_id, 0)]


def _a(word: str) -> str:
    return f"an {word}" if word[:1].lower() in "aeiou" else f"a {word}"


def _prompts(kind: str, subject: str, group: str | None, d: dict[str, Any]) -> tuple[str, str]:
    """(target prompt, instruction) for an edit."""
    if kind == "add" and d.get("curved"):  # a curved shape of :mod:`.shapes`
        thing = _a(f"{d['colour']} {d['shape']}")
        return f"{subject} with {thing} on top", f"add {thing} on top"
    if kind == "add":
        thing = _a(f"{d['colour']} cone hat" if d["shape"] == "cone" else f"{d['colour']} ball")
        if d["shape"] == "cone":
            return f"{subject} wearing {thing}", f"add {thing} on top"
        if d["where"] == "top":
            return f"{subject} with {thing} on top", f"add {thing} on top"
        return f"{subject} with {thing} at its side", f"add {thing} at the side"
    pw = part_words(group_key(group) if group else "part")
    if kind == "replace":
        shape = {"sphere": "sphere", "cone": "cone", "cylinder": "cylinder", "box": "box"}[d["shape"]]
        thing = _a(f"{d['colour']} {shape}")
        return f"{subject} with {thing} instead of its {pw}", f"replace the {pw} with {thing}"
    if kind == "remove":
        return f"{subject} without its {pw}", f"remove the {pw}"
    return f"{subject} with {_a(d['colour'] + ' ' + pw)}", f"make the {pw} {d['colour']}"


def _json_ready(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _json_ready(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_ready(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return x


def make_case(mesh: str | Path, kind: EditKind, out_dir: str | Path, part: str | None = None, seed: int = 0,
              size: int = 256, subject: str | None = None, shape: str | None = None) -> CaseInfo:
    """Make one ground-truth edit of ``mesh`` and write its case folder ``out_dir``.

    ``mesh``: a mesh file, or a bundled mesh's short name. ``kind``: replace, remove, recolour or add.
    ``part``: the part (node name or group, e.g. ``"head"``) to replace/remove/recolour; None picks a
    default (:func:`~preditor3d.gtedit.parts.default_part`); must be None for ``add``. ``seed`` fixes
    every random choice (colour, shape, placement, masks, disturbance). ``size``: view size in pixels.
    ``subject``: the source prompt (default: from :data:`SUBJECTS` or the file name).
    ``shape`` (``add`` only): add that curved shape of :data:`.shapes.CURVED` on top instead of the
    standard cone hat or ball (:func:`.shapes.add_shape`).
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")
    if not isinstance(size, (int, np.integer)) or size < 32:
        raise ValueError(f"size must be an integer of at least 32 pixels, got {size!r}")
    if shape is not None and kind != "add":
        raise ValueError(f"shape is only used by an 'add' edit, got kind={kind!r}")
    if kind == "add" and part is not None:
        raise ValueError(f"part is not used by an 'add' edit (it adds a new object); got part={part!r}")
    path = bundled_mesh(str(mesh)) if str(mesh) in BUNDLED else Path(mesh)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / LAYOUT["case"]).unlink(missing_ok=True)  # case.json is written last: it marks a complete case
    rng_edit, rng_mask, rng_damage = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3))

    # 1. The original, exported as a GLB of flattened parts (the reference every score uses).
    source = load_asset(path)
    parts = gltf_safe(source.parts, gltf=path.suffix.lower() in (".glb", ".gltf"))
    parts = [Part(n, p.mesh) for n, p in zip(stable_names([p.name for p in parts]), parts)]
    write_scene({p.name: p.mesh for p in parts}, out / LAYOUT["original"])
    original = load_asset(out / LAYOUT["original"])
    rig = four_view_rig(original.radius, int(size))
    views_o = render(original, rig)

    # 2. The edit, in the original's own frame.
    group, idx = None, []
    if kind != "add":
        if len(part_groups(original.part_names)) < 2:
            raise ValueError(f"a {kind!r} edit needs a mesh with named parts; {path.name} has a single part "
                             f"(use kind='add')")
        group, idx = select_parts(original.part_names, part or default_part(original, kind, views_o.face_id))
    ref = _face_region(original, tuple(original.part_names[k] for k in idx), views_o.face_id)
    if kind == "replace":
        edit: Edit = replace_part(original, group, idx, rng_edit, views_o.rgb, ref)
    elif kind == "remove":
        edit = remove_part(original, group, idx)
    elif kind == "recolour":
        edit = recolour_part(original, group, idx, rng_edit, views_o.rgb, ref)
    elif shape is not None:
        from .shapes import add_shape

        edit = add_shape(original, shape, rng_edit, views_o.rgb, views_o.silhouette)
    else:
        edit = add_object(original, rng_edit, views_o.rgb, views_o.silhouette)
    write_scene({p.name: p.mesh for p in edit.parts}, out / LAYOUT["edited"])
    write_scene({p.name: p.mesh for p in edit.region_parts}, out / LAYOUT["region"])

    # 3. The GT edited mesh rendered in the original's frame with the original's rig.
    edited = load_asset(out / LAYOUT["edited"], frame=original.frame)
    views_e = render(edited, rig)
    reg_o = _face_region(original, edit.old_names, views_o.face_id)
    reg_e = _face_region(edited, edit.new_names, views_e.face_id)
    region2d = reg_o | reg_e
    if not region2d.any():
        raise ValueError(f"the {kind} edit of {path.name} ({group or 'new object'}) is invisible in every view")

    # 4. Rough user masks and collateral damage in the edited views.
    user, mask_params = _masks.rough_masks(region2d, rng_mask)
    zone = _masks.damage_zone(user, region2d, views_e.silhouette)
    rgb_d, damage_params = _masks.disturb(views_e.rgb, zone, rng_damage)
    views_d = Views(rgb=rgb_d, alpha=views_e.alpha.copy(), rig=rig)

    names = rig.view_names
    write_views(views_o, out / LAYOUT["views_original"], original.frame)
    write_views(views_e, out / LAYOUT["views_edited_clean"], original.frame)
    write_views(views_d, out / LAYOUT["views_edited"], original.frame)
    write_masks(user, out / LAYOUT["masks"], names)
    write_masks(reg_o, out / LAYOUT["regions_original"], names)
    write_masks(reg_e, out / LAYOUT["regions_edited"], names)

    # 5. case.json.
    rv = np.concatenate([original.frame.to_unit(p.mesh.vertices) for p in edit.region_parts])
    subject = subject or SUBJECTS.get(path.stem, f"a 3D model of a {path.stem.replace('_', ' ').replace('-', ' ')}")
    target, instruction = _prompts(kind, subject, group, edit.details)
    data = {
        "format": CASE_FORMAT,
        "kind": kind,
        "mesh": path.name,
        "subject": subject,
        "part": group,
        "old_parts": list(edit.old_names),
        "new_parts": list(edit.new_names),
        "source_prompt": subject,
        "target_prompt": target,
        "instruction": instruction,
        "seed": int(seed),
        "size": int(size),
        "rig": rig.name,
        "views": list(names),
        "frame": original.frame.to_json(),
        "edit": edit.details,
        "region": {
            "bbox_unit": [rv.min(0).round(6).tolist(), rv.max(0).round(6).tolist()],
            "faces": int(sum(len(p.mesh.faces) for p in edit.region_parts)),
            "pixels_original": [int(x) for x in reg_o.sum((1, 2))],
            "pixels_edited": [int(x) for x in reg_e.sum((1, 2))],
        },
        "masks": {"views": mask_params, "pixels": [int(x) for x in user.sum((1, 2))],
                  "dilation_range_px": list(_masks.DILATION_PX), "blob_gain": _masks.BLOB_GAIN},
        "disturbance": {
            "views": damage_params,
            "clearance_px": _masks.CLEARANCE_PX,
            "shift_amplitude_range": list(_masks.SHIFT_AMPLITUDE),
            "shift_sigma_range_px": list(_masks.SHIFT_SIGMA_PX),
            "speckle_radius_range_px": list(_masks.SPECKLE_RADIUS_PX),
            "speckle_amplitude": _masks.SPECKLE_AMPLITUDE,
            "alpha_changed": False,
        },
        "files": dict(LAYOUT),
    }
    (out / LAYOUT["case"]).write_text(json.dumps(_json_ready(data), indent=1))
    return CaseInfo.from_json(out, _json_ready(data))


def case_plan(meshes: tuple[str | Path, ...] | list[str | Path] | None = None,
              kinds: tuple[str, ...] | list[str] = KINDS, seed: int = 0) -> list[tuple[Path, str, str, int]]:
    """The standard case set as (mesh path, case name ``<mesh>-<kind>``, kind, seed), in order, without
    making any: every mesh × every kind it supports (meshes with a single part only get ``add``); case i
    of mesh m gets seed ``seed + 100·m + i``. Default meshes: :data:`DEFAULT_MESHES` (bundled)."""
    meshes = list(DEFAULT_MESHES if meshes is None else meshes)
    bad = [k for k in kinds if k not in KINDS]
    if bad or not kinds:
        raise ValueError(f"kinds must be a non-empty subset of {', '.join(KINDS)}, got {list(kinds)!r}")
    plan = []
    for m, mesh in enumerate(meshes):
        path = bundled_mesh(str(mesh)) if str(mesh) in BUNDLED else Path(mesh)
        name = str(mesh) if str(mesh) in BUNDLED else path.stem
        multi = len(part_groups(load_asset(path).part_names)) >= 2
        for i, kind in enumerate(KINDS):
            if kind in kinds and (kind == "add" or multi):
                plan.append((path, f"{name}-{kind}", kind, seed + 100 * m + i))
    return plan


def make_cases(out_root: str | Path, meshes: tuple[str | Path, ...] | list[str | Path] | None = None,
               kinds: tuple[str, ...] | list[str] = KINDS, seed: int = 0, size: int = 256,
               only: "set[str] | None" = None) -> list[CaseInfo]:
    """The standard case set (:func:`case_plan`), written to ``out_root/<mesh>-<kind>/`` (existing case
    files there are overwritten); ``only``: just the cases of these names, with the seeds they have in
    the whole set."""
    root = Path(out_root)
    return [make_case(path, kind, root / name, seed=s, size=size)
            for path, name, kind, s in case_plan(meshes, kinds, seed) if only is None or name in only]
