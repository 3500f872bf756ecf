"""One browser session of the web app, without any web code: a mesh, its history of edits, and the
files of each step in the session's own folder.

A step is a mesh you can edit: step 0 is the upload (or a shipped example), step k the result of the
k-th edit. An edit reads the masks painted on the current step's 4 views and the 2D edit (4 uploaded
views, a 2×2 sheet, or MVDream from the prompts), runs :func:`preditor3d.pipeline.run_edit` with the
same stages the ``edit`` command builds, writes the result (staged, like the CLI) and makes it the next
step. Going back to an earlier step drops the later ones. :meth:`Session.recipe` writes what was done as
files the command line accepts (``recipe.json`` in the batch format, masks, edited views, the mesh).
"""

from __future__ import annotations

import json
import re
import secrets
import shutil
import time
import zipfile
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from ..asset import Asset, load_asset, write_scene
from ..config import EditConfig
from ..document import write_result
from ..demo import strip
from ..meshfiles import companions
from ..types import Views
from ..viewsio import read_masks, read_views, to_uint8, write_masks, write_views
from .files import copy_mesh_files, unpack_upload

Progress = Callable[[float, str], None]
#: Output file of every edit (the 3D viewer shows GLB; the CLI writes .obj/.ply too).
OUT_NAME = "edited.glb"
#: Shipped examples (BUNDLED short names) plus the ground-truth demo case.
DEMO_EXAMPLE = "demo: character, antenna → box (ground-truth edited views and masks)"


class SessionError(ValueError):
    """Something the user must do first or differently (one line)."""


@dataclass(frozen=True)
class EditOptions:
    """The options the app offers; names are the ``edit`` command's long options (recipe.json)."""

    regions: str = "change"
    merge: str = "average"
    resolution: int = 128
    reconstruct: str = EditConfig.reconstruct
    seed: int = 0
    steps: int = 41
    guidance: float = 10.0

    def cli_options(self, mvdream: bool) -> dict:
        """The options as the ``edit`` command takes them (without dashes), for recipe.json."""
        out: dict = {"resolution": int(self.resolution), "merge": self.merge, "regions": self.regions}
        if self.reconstruct != EditConfig.reconstruct:  # the command's default goes unnamed
            out["reconstruct"] = self.reconstruct
        if mvdream:
            out |= {"seed": int(self.seed), "steps": int(self.steps), "guidance": float(self.guidance)}
        return out


@dataclass(frozen=True)
class WeightsSettings:
    """Where the learned stages' weights are (None: $PREDITOR3D_WEIGHTS, then the Hugging Face cache)."""

    weights: str | None = None
    base_weights: str | None = None
    weights_dino: str | None = None
    weights_sam: str | None = None
    device: str = "cpu"


@dataclass
class Step:
    """A mesh of the history, with the files that show it and (from step 1 on) what made it."""

    index: int
    folder: Path
    mesh: Path
    label: str
    preview: Path
    views_dir: Path
    edit: dict | None = None  # recipe of the edit that made it: masks, edited views, prompts, options
    timings: dict[str, float] = field(default_factory=dict)
    pictures: dict[str, Path] = field(default_factory=dict)


def mask_from_layers(layers: list | None, size: tuple[int, int]) -> np.ndarray:
    """(H,W) bool of brush strokes: any painted pixel (alpha > 0) of any layer. Layers of another size
    (a resized canvas) are scaled to the view's with nearest neighbours."""
    h, w = size
    out = np.zeros((h, w), dtype=bool)
    for layer in layers or []:
        if layer is None:
            continue
        arr = np.asarray(layer)
        if arr.ndim != 3 or arr.shape[2] < 4:
            continue
        if arr.shape[:2] != (h, w):
            arr = np.asarray(Image.fromarray(arr.astype(np.uint8)).resize((w, h), Image.NEAREST))
        out |= arr[..., 3] > 0
    return out


def mask_layer(mask: np.ndarray, rgb: tuple[int, int, int] = (230, 40, 40), alpha: int = 160) -> np.ndarray:
    """An RGBA brush layer (H,W,4) uint8 showing ``mask`` in the brush colour, transparent elsewhere."""
    layer = np.zeros((*mask.shape, 4), dtype=np.uint8)
    layer[mask] = (*rgb, alpha)
    return layer


_VIEW_NAME = re.compile(r"view_(\d+)\.", re.IGNORECASE)


def edited_view_images(files: list[Path], size: tuple[int, int], names: tuple[str, ...]) -> list[Image.Image]:
    """The 4 edited views from 4 image files (named ``view_k.*``, else taken in name order) or one 2×2
    sheet (``view_0 view_1`` over ``view_2 view_3``), checked against the views' size."""
    h, w = size
    n = len(names)
    if len(files) not in (1, n):
        raise SessionError(f"give {n} edited views ({', '.join(names)}) or one 2×2 sheet of them; got "
                           f"{len(files)} file(s)")
    images = []
    for f in files:  # the size is in the header: checked before any pixel is decoded (no image bombs)
        try:
            img = Image.open(f)
        except Exception as exc:  # noqa: BLE001 - PIL raises many kinds on a broken image
            raise SessionError(f"cannot read image {Path(f).name}: {exc}".splitlines()[0]) from None
        want = (2 * w, 2 * h) if len(files) == 1 else (w, h)
        if img.size != want:
            if len(files) == 1:
                raise SessionError(f"a 2×2 sheet must be {2 * w}×{2 * h} (4 views of {w}×{h}: {names[0]} "
                                   f"{names[1]} on top, {names[2]} {names[3]} below); {Path(f).name} is "
                                   f"{img.size[0]}×{img.size[1]}")
            raise SessionError(f"{Path(f).name} is {img.size[0]}×{img.size[1]}; the views are {w}×{h}")
        try:
            img.load()
        except Exception as exc:  # noqa: BLE001 - truncated or damaged data
            raise SessionError(f"cannot read image {Path(f).name}: {exc}".splitlines()[0]) from None
        images.append(img)
    if len(files) == 1:
        sheet = images[0]
        return [sheet.crop(((k % 2) * w, (k // 2) * h, (k % 2 + 1) * w, (k // 2 + 1) * h)) for k in range(n)]
    numbered = [_VIEW_NAME.search(Path(f).name) for f in files]
    if all(numbered) and sorted(int(m.group(1)) for m in numbered) == list(range(n)):
        order = sorted(range(n), key=lambda i: int(numbered[i].group(1)))
    else:
        order = sorted(range(n), key=lambda i: Path(files[i]).name)
    return [images[i] for i in order]


class Session:
    """One user's work: the history of steps and the pending inputs of the next edit."""

    def __init__(self, sessions_root: Path, max_upload_bytes: int, weights: WeightsSettings = WeightsSettings()):
        self.id = secrets.token_hex(16)
        self.root = Path(sessions_root) / self.id
        self.root.mkdir(parents=True)
        self.max_upload_bytes = max_upload_bytes
        self.weights = weights
        self.steps: list[Step] = []
        self._asset: Asset | None = None
        self._views: Views | None = None
        self.pending_edited: Path | None = None  # folder of the 4 checked edited views for the next edit
        self.preset_masks: np.ndarray | None = None

    # ------------------------------------------------------------------ the current step
    @property
    def current(self) -> Step:
        if not self.steps:
            raise SessionError("upload a mesh or pick an example first")
        return self.steps[-1]

    @property
    def views(self) -> Views:
        self.current  # noqa: B018 - raises the "upload first" error
        assert self._views is not None
        return self._views

    def view_images(self) -> list[np.ndarray]:
        """The current step's 4 views as RGB uint8 images (white background), for painting on."""
        return [to_uint8(v) for v in self.views.rgb]

    def _make_step(self, index: int, folder: Path, mesh: Path, label: str, progress: Progress | None) -> Step:
        from ..pipeline import render_views

        if progress:
            progress(0.1, "loading the mesh")
        asset = load_asset(mesh)
        if progress:
            progress(0.4, "rendering the 4 views")
        views = render_views(asset)
        views_dir = write_views(views, folder / "views", asset.frame)
        # the 3D viewer fetches one file: a GLB that refers to files beside it (textures) is re-exported whole
        preview = mesh if mesh.suffix.lower() == ".glb" and not companions(mesh) else folder / "preview.glb"
        if preview != mesh:
            write_scene({p.name: p.mesh for p in asset.parts}, preview)
        self._asset, self._views = asset, views
        return Step(index=index, folder=folder, mesh=mesh, label=label, preview=preview, views_dir=views_dir)

    def _new_upload_folder(self) -> Path:
        """A fresh folder for a new step 0 (the current one stays until the new one has loaded)."""
        return self.root / f"upload-{secrets.token_hex(4)}"

    def load_upload(self, upload: Path, progress: Progress | None = None) -> Step:
        """Start over from an uploaded mesh file (or zip); checked as the CLI checks files."""
        folder = self._new_upload_folder()
        try:
            mesh = unpack_upload(Path(upload), folder / "mesh", self.max_upload_bytes)
            step = self._make_step(0, folder, mesh, f"0: {mesh.name} (upload)", progress)
        except BaseException:
            shutil.rmtree(folder, ignore_errors=True)
            raise
        self._replace_history(step)
        return step

    def load_example(self, name: str, progress: Progress | None = None) -> Step:
        """Start over from a shipped mesh (a short name of :data:`preditor3d.gtedit.BUNDLED`) or the demo case,
        whose ground-truth edited views and rough masks are then filled in."""
        from ..gtedit import BUNDLED, bundled_mesh

        folder = self._new_upload_folder()
        try:
            if name == DEMO_EXAMPLE:
                from ..demo import DEMO_KIND, DEMO_MESH
                from ..gtedit import load_case, make_case

                if progress:
                    progress(0.05, "making the ground-truth case")
                make_case(bundled_mesh(DEMO_MESH), DEMO_KIND, folder / "case")
                case = load_case(folder / "case")
                mesh = copy_mesh_files(case.original_path, folder / "mesh")
                step = self._make_step(0, folder, mesh, f"0: {DEMO_MESH} (demo case)", progress)
                masks = case.user_masks()
                edited_dir = case.path("views_edited")
                files = [edited_dir / f"{n}.png" for n in self._views.rig.view_names]
            elif name in BUNDLED:
                mesh = copy_mesh_files(bundled_mesh(name), folder / "mesh")
                step = self._make_step(0, folder, mesh, f"0: {name} (example)", progress)
                masks, files = None, None
            else:
                raise SessionError(f"unknown example {name!r}; known: {', '.join([*BUNDLED, DEMO_EXAMPLE])}")
        except BaseException:
            shutil.rmtree(folder, ignore_errors=True)
            raise
        self._replace_history(step)
        if files is not None:
            self.set_edited_views(files)
            self.preset_masks = masks
        return step

    def _replace_history(self, step: Step) -> None:
        """A new step 0: earlier history (and its files) go; the upload folder becomes step 0's."""
        for s in self.steps:
            if s.folder != step.folder:
                shutil.rmtree(s.folder, ignore_errors=True)
        shutil.rmtree(self.root / "pending", ignore_errors=True)
        self.steps = [step]
        self.pending_edited, self.preset_masks = None, None

    # ------------------------------------------------------------------ inputs of the next edit
    def set_edited_views(self, files: list[Path]) -> list[np.ndarray]:
        """Check and keep the user's edited views (4 images or a 2×2 sheet); returns them as RGB uint8."""
        views = self.views
        names = views.rig.view_names
        images = edited_view_images([Path(f) for f in files], views.rig.size, names)
        folder = self.root / "pending" / "edited_views"
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir(parents=True)
        for name, img in zip(names, images):
            if img.mode not in ("RGB", "RGBA"):
                img = img.convert("RGBA" if "A" in img.mode or "transparency" in img.info else "RGB")
            img.save(folder / f"{name}.png")
        try:
            edited = read_views(folder, rig=views.rig, frame=self._asset.frame)  # the CLI's own checks
        except BaseException:
            shutil.rmtree(folder, ignore_errors=True)
            self.pending_edited = None
            raise
        self.pending_edited = folder
        return [to_uint8(v) for v in edited.rgb]

    def clear_edited_views(self) -> None:
        if self.pending_edited is not None:
            shutil.rmtree(self.pending_edited, ignore_errors=True)
        self.pending_edited = None

    def auto_masks(self, source: str, target: str, dilation: int = 8) -> np.ndarray:
        """Masks of the concept that goes away (from the prompts), by the grounded detector; a clear error
        naming the missing weights when they are not on disk."""
        from ..segment import DETECTORS
        from ..segment.concepts import changing_concepts
        from ..segment.grounded import preflight

        _need_prompts(source, target, "automatic masks")
        preflight(self.weights.weights_dino, self.weights.weights_sam)
        detector = DETECTORS.create("grounded", device=self.weights.device, weights_dino=self.weights.weights_dino,
                                    weights_sam=self.weights.weights_sam)
        concept = changing_concepts(source, target).source_concept
        masks = np.asarray(detector.auto_masks(self.views, concept, dilation))
        if not masks.any():
            raise SessionError(f"no {concept!r} was found in the views; brush the masks instead")
        return masks

    # ------------------------------------------------------------------ the edit
    def edit(self, masks: np.ndarray, options: EditOptions, source: str = "", target: str = "",
             progress: Progress | None = None) -> Step:
        """Run the pipeline on the current step with ``masks`` (N,H,W) and the pending 2D edit (or MVDream
        from the prompts); on success the result is the new current step. On failure nothing changes."""
        from .. import limits
        from ..config import EditConfig
        from ..edit2d import EDITORS, ProvidedEditor
        from ..merge.config import MergeConfig
        from ..pipeline import run_edit
        from ..reconstruct import RECONSTRUCTORS
        from ..safeio import iter_files, staged_file
        from ..segment import DETECTORS

        step = self.current
        views, asset = self.views, self._asset
        source, target = (source or "").strip(), (target or "").strip()
        mvdream = self.pending_edited is None
        if mvdream and not (source and target):
            raise SessionError("give the 2D edit: upload 4 edited views (or a 2×2 sheet), or enter source and "
                               "target prompts for MVDream")
        if bool(source) != bool(target):
            raise SessionError("give both prompts (source and target) or neither")
        if options.regions == "grounded":
            _need_prompts(source, target, "grounded region detection")
        limits.check_resolution(int(options.resolution), option="resolution")
        config = EditConfig(resolution=int(options.resolution), merge=MergeConfig(mode=options.merge))
        if mvdream:  # before any heavy work: the weights are on disk and intact (milliseconds, no torch)
            from ..edit2d.mvdream.loading import preflight

            preflight(self.weights.weights, self.weights.base_weights)
        if options.regions == "grounded":
            from ..segment.grounded import preflight as grounded_preflight

            grounded_preflight(self.weights.weights_dino, self.weights.weights_sam)

        index = step.index + 1
        folder = self.root / f"step_{index}"
        shutil.rmtree(folder, ignore_errors=True)
        try:
            names = views.rig.view_names
            write_masks(np.asarray(masks, dtype=bool), folder / "masks", names)
            user_masks = read_masks(folder / "masks", views.rig)  # the CLI's check: not all empty, sizes
            if mvdream:
                if progress:
                    progress(0.02, "loading MVDream")
                editor = EDITORS.create("mvdream", weights=self.weights.weights, device=self.weights.device,
                                        base_weights=self.weights.base_weights, seed=int(options.seed),
                                        steps=int(options.steps), guidance=float(options.guidance))
            else:
                shutil.copytree(self.pending_edited, folder / "edited_views")
                editor = ProvidedEditor(read_views(folder / "edited_views", rig=views.rig, frame=asset.frame))
            if options.regions == "grounded":
                w = self.weights
                detector = DETECTORS.create("grounded", device=w.device, weights_dino=w.weights_dino,
                                            weights_sam=w.weights_sam)
            else:
                detector = DETECTORS.create(options.regions)
            reconstructor = RECONSTRUCTORS.create(options.reconstruct)
            if progress:
                progress(0.05, "editing (8 stages)")
            t = time.perf_counter()
            result = run_edit(asset, user_masks, editor, detector, reconstructor, config=config, source=source,
                              target=target, original_views=views)
            out = folder / "out" / OUT_NAME
            inputs = [step.mesh, *iter_files(step.mesh.parent)]
            with staged_file(out, inputs=inputs, option="the output") as stage:
                write_result(asset, result.meshes, stage.dir / out.name)
            edit_seconds = time.perf_counter() - t
            pictures = self._pictures(folder, result)
            new = self._make_step(index, folder, out, f"{index}: edit ({options.merge}, {options.resolution}³)",
                                  progress)
        except BaseException:
            shutil.rmtree(folder, ignore_errors=True)
            if self.steps:  # the current step's mesh and views stay as they were
                self._asset, self._views = asset, views
            raise
        new.timings = {k: round(v, 3) for k, v in result.timings.items()} | {"total": round(edit_seconds, 3)}
        new.pictures = pictures
        new.edit = {"source": source, "target": target, "mvdream": mvdream, "options": asdict(options),
                    "masks": folder / "masks", "edited_views": None if mvdream else folder / "edited_views",
                    "input": step.mesh}
        self.steps.append(new)
        self.pending_edited, self.preset_masks = None, None
        shutil.rmtree(self.root / "pending", ignore_errors=True)
        return new

    @staticmethod
    def _pictures(folder: Path, result) -> dict[str, Path]:
        """Strips of the edited views and of the detected 2D regions (red: went away; green: came)."""
        out = {}
        edited = folder / "edited_views.png"
        Image.fromarray(strip(result.edited_views.rgb)).save(edited)
        out["edited views"] = edited
        top = strip(result.original_views.rgb, result.regions.original)
        rgb = result.edited_views.rgb.copy()
        sel = result.regions.edited
        rgb[sel] = 0.5 * rgb[sel] + 0.5 * np.array([0.2, 0.85, 0.3], dtype=np.float32)
        regions = folder / "regions.png"
        Image.fromarray(np.concatenate([top, to_uint8(np.concatenate(list(rgb), axis=1))], axis=0)).save(regions)
        out["regions"] = regions
        return out

    # ------------------------------------------------------------------ history
    def history(self) -> list[str]:
        return [s.label for s in self.steps]

    def undo_to(self, index: int) -> Step:
        """Make step ``index`` current again; later steps and their files are dropped."""
        if not self.steps:
            raise SessionError("upload a mesh or pick an example first")
        if not isinstance(index, (int, np.integer)) or not 0 <= index < len(self.steps):
            raise SessionError(f"no step {index!r} in this session (steps 0 to {len(self.steps) - 1})")
        for s in self.steps[index + 1:]:
            shutil.rmtree(s.folder, ignore_errors=True)
        self.steps = self.steps[:index + 1]
        step = self.steps[-1]
        from ..pipeline import render_views

        self._asset = load_asset(step.mesh)
        self._views = render_views(self._asset)  # with depth and face ids, as the pipeline's stages need
        self.clear_edited_views()
        self.preset_masks = None
        return step

    # ------------------------------------------------------------------ the recipe
    def recipe(self) -> Path:
        """A zip of the session's edits as command-line input: at its root the last edit (``recipe.json``,
        ``mesh/``, ``masks/``, ``edited_views/``), and each earlier edit under ``history/step_k/``."""
        self.current  # noqa: B018 - raises the "upload first" error
        edits = [s for s in self.steps if s.edit is not None]
        if not edits:
            raise SessionError("run an edit first: the recipe holds the masks, views and options of each edit")
        build = self.root / "recipe"
        shutil.rmtree(build, ignore_errors=True)
        for s in edits:
            dest = build if s is edits[-1] else build / "history" / f"step_{s.index}"
            _write_recipe(s, dest)
        zpath = self.root / f"preditor3d-recipe-step{edits[-1].index}.zip"
        with zipfile.ZipFile(zpath, "w", zipfile.ZIP_DEFLATED) as zf:
            for f in sorted(build.rglob("*")):
                if f.is_file():
                    zf.write(f, f.relative_to(build).as_posix())
        shutil.rmtree(build, ignore_errors=True)
        return zpath

    def close(self) -> None:
        """Delete the session's files (the browser tab closed or the state expired)."""
        shutil.rmtree(self.root, ignore_errors=True)


def _need_prompts(source: str, target: str, what: str) -> None:
    if not (source or "").strip() or not (target or "").strip():
        raise SessionError(f"{what} needs the source and target prompts (what the object is, what it becomes)")


def _write_recipe(step: Step, dest: Path) -> None:
    """One edit as a folder the CLI accepts: recipe.json (batch format) with its inputs beside it."""
    e = step.edit
    mesh = copy_mesh_files(Path(e["input"]), dest / "mesh")
    shutil.copytree(e["masks"], dest / "masks")
    recipe: dict = {"mesh": mesh.relative_to(dest).as_posix(), "masks": "masks"}
    if e["edited_views"] is not None:
        shutil.copytree(e["edited_views"], dest / "edited_views")
        recipe["edited_views"] = "edited_views"
    if e["source"]:
        recipe |= {"source": e["source"], "target": e["target"]}
    recipe["out"] = OUT_NAME
    recipe["options"] = EditOptions(**e["options"]).cli_options(mvdream=e["mvdream"])
    (dest / "recipe.json").write_text(json.dumps(recipe, indent=1) + "\n")


def recipe_argv(recipe_path: Path, out: Path | None = None) -> list[str]:
    """The ``preditor3d edit`` arguments a recipe.json stands for (paths resolved beside it)."""
    recipe_path = Path(recipe_path)
    base = recipe_path.parent
    r = json.loads(recipe_path.read_text())
    argv = ["edit", str(base / r["mesh"]), "--masks", str(base / r["masks"]), "--out", str(out or base / r["out"])]
    if "edited_views" in r:
        argv += ["--edited-views", str(base / r["edited_views"])]
    for key in ("source", "target"):
        if key in r:
            argv += [f"--{key}", r[key]]
    for key, value in r.get("options", {}).items():
        argv += [f"--{key.replace('_', '-')}", str(value)]
    return argv
