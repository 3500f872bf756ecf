"""The page: Gradio components wired to :class:`~preditor3d.app.session.Session` methods.

Every handler takes the session (one :class:`gr.State` per browser tab, so tabs never share files) and
returns a dict of component updates; an exception becomes one line in the status box and leaves the
session as it was, so a failed edit never takes the app down. Heavy handlers share one concurrency
slot: several users' edits wait in Gradio's queue and run one after another, never mixed.
"""

from __future__ import annotations

import logging
import re
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import gradio as gr
import numpy as np

from ..config import EditConfig
from ..gtedit import BUNDLED
from ..limits import MAX_STEPS
from ..merge.config import MODES
from ..reconstruct import RECONSTRUCTORS
from .session import DEMO_EXAMPLE, EditOptions, Session, WeightsSettings, mask_from_layers, mask_layer

log = logging.getLogger("preditor3d.app")
EXAMPLES = (DEMO_EXAMPLE, *BUNDLED)
RESOLUTIONS = (32, 64, 96, 128, 192, 256)  # 32: a quick preview
CAMERA = (35.0, 70.0, None)  # azimuth, polar angle (degrees), distance: both viewers open on the same view
HEAVY = "pipeline"  # the one concurrency slot of everything that renders or edits


@dataclass(frozen=True)
class AppSettings:
    work: Path
    max_upload_bytes: int
    weights: WeightsSettings = field(default_factory=WeightsSettings)

    @property
    def sessions(self) -> Path:
        return self.work / "sessions"


def one_line(exc: BaseException) -> str:
    """The message a user sees for a failure: one line, never a traceback."""
    from ..weights import MissingWeightsError

    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    if isinstance(exc, (ValueError, MissingWeightsError)):
        return text
    if isinstance(exc, MemoryError):
        return "out of memory; try a smaller resolution"
    if isinstance(exc, ImportError):
        return f"{text}; learned backends need: pip install 'preditor3d[diffusion]'"
    if isinstance(exc, OSError):
        return f"{exc.strerror or text}" + (f": {Path(exc.filename).name}" if exc.filename else "")
    log.error("internal error in the app:\n%s", "".join(traceback.format_exception(exc)))
    return f"internal error: {type(exc).__name__}: {text} (the server's log has the traceback)"


def hide_paths(text: str, work: Path) -> str:
    """A message without the server's folders: paths in a session read from the session's folder
    (``step_1/masks``), anything else in the work folder from ``…``."""
    text = re.sub(re.escape(str(work)) + r"/sessions/[0-9a-f]+/", "", text)
    return text.replace(str(work), "…")


def availability(weights: WeightsSettings) -> dict[str, str | None]:
    """None when a learned stage's weights are on disk and intact, else the one-line reason (torch-free)."""
    from ..edit2d.mvdream.loading import preflight as mvdream_preflight
    from ..segment.grounded import preflight as grounded_preflight

    out: dict[str, str | None] = {}
    for key, check in (("mvdream", lambda: mvdream_preflight(weights.weights, weights.base_weights)),
                       ("grounded", lambda: grounded_preflight(weights.weights_dino, weights.weights_sam))):
        try:
            check()
            out[key] = None
        except Exception as exc:  # noqa: BLE001 - any failure means "not available", said in one line
            out[key] = one_line(exc)
    return out


def _note(what: str, reason: str | None) -> str:
    return f"{what}: weights found." if reason is None else f"**{what} is unavailable**: {reason}"


def build_blocks(settings: AppSettings) -> gr.Blocks:
    """The whole page (not launched)."""
    avail = availability(settings.weights)

    def session_of(state: Session | None) -> Session:
        return state if state is not None else Session(settings.sessions, settings.max_upload_bytes, settings.weights)

    with gr.Blocks(title="preditor3d", analytics_enabled=False) as demo:
        state = gr.State(None, delete_callback=lambda s: s.close() if s is not None else None)
        gr.Markdown("# preditor3d — edit a textured mesh by brushing on its views\n"
                    "1. Upload a mesh or pick an example · 2. brush the part to change on each view · 3. give the "
                    "2D edit (your 4 edited views, or MVDream from prompts) · 4. run, compare, download, edit again.")
        status = gr.Markdown("Upload a mesh (GLB, glTF, OBJ, PLY, or a zip of an OBJ with its MTL and textures) "
                             "or pick an example.", elem_id="status")
        with gr.Row():
            upload = gr.File(label="Mesh file", file_types=[".glb", ".gltf", ".obj", ".ply", ".zip"],
                             elem_id="mesh-upload")
            with gr.Column():
                example = gr.Dropdown(list(EXAMPLES), value=DEMO_EXAMPLE, label="Shipped examples", elem_id="example")
                load_example = gr.Button("Load example", elem_id="load-example")
        with gr.Row():
            before = gr.Model3D(label="Input", camera_position=CAMERA, height=360, elem_id="before-3d",
                                interactive=False)
            after = gr.Model3D(label="Result", camera_position=CAMERA, height=360, elem_id="after-3d",
                               interactive=False)

        gr.Markdown("## Masks: brush the part that may change (rough is fine; erase with the eraser)")
        brush = gr.Brush(default_size=20, colors=[("#e62828", 0.65)], color_mode="fixed")
        with gr.Row():
            editors = [gr.ImageEditor(label=f"view {k} · {90 * k}°", type="numpy", image_mode="RGBA",
                                      sources=(), transforms=(), layers=False, brush=brush,
                                      eraser=gr.Eraser(default_size=20), canvas_size=(256, 256), height=330,
                                      elem_id=f"mask-{k}", elem_classes=["mask-editor"]) for k in range(4)]
        with gr.Row():
            clear_masks = gr.Button("Clear all masks", elem_id="clear-masks")
            auto_masks = gr.Button("Automatic masks from the prompts", elem_id="auto-masks",
                                   interactive=avail["grounded"] is None)
        with gr.Accordion("Automatic masks: " + ("available" if avail["grounded"] is None else
                                                 "unavailable (the grounding weights are missing)"), open=False):
            gr.Markdown(_note("Automatic masks and grounded regions (Grounding DINO + SAM 2)", avail["grounded"]),
                        elem_id="grounded-note")

        gr.Markdown("## The 2D edit")
        with gr.Row():
            source = gr.Textbox(label="Source prompt (what the object is)", placeholder="a cartoon character",
                                elem_id="source")
            target = gr.Textbox(label="Target prompt (what it becomes)",
                                placeholder="a cartoon character with an orange box instead of its antenna",
                                elem_id="target")
        with gr.Tabs():
            with gr.Tab("Upload edited views"):
                edited_upload = gr.File(label="4 edited views (view_0 … view_3, same size as the views) or one "
                                              "2×2 sheet (view_0 view_1 / view_2 view_3)",
                                        file_count="multiple", file_types=["image"], elem_id="edited-upload")
                edited_gallery = gr.Gallery(label="Edited views (checked)", columns=4, height=220,
                                            elem_id="edited-gallery")
                clear_edited = gr.Button("Use MVDream instead (forget the uploaded views)", size="sm")
            with gr.Tab("MVDream from the prompts"):
                gr.Markdown(_note("MVDream", avail["mvdream"]) + "\n\nWithout uploaded edited views, a run edits "
                            "the 4 views with MVDream from the source and target prompts.", elem_id="mvdream-note")
        with gr.Accordion("Advanced (MVDream)", open=False), gr.Row():
            seed = gr.Number(0, label="Seed", precision=0, minimum=0, maximum=2**32 - 1)
            steps = gr.Slider(1, min(MAX_STEPS, 200), value=41, step=1, label="Steps")
            guidance = gr.Slider(0.0, 30.0, value=10.0, step=0.5, label="Guidance")

        gr.Markdown("## Options")
        with gr.Row():
            regions = gr.Radio(["change", "grounded"], value="change", label="Region detection",
                               info="change: what differs inside your masks; grounded: the prompt's changing "
                                    "words (needs the grounding weights)", elem_id="regions")
            merge = gr.Radio(list(MODES), value="average", label="Merge",
                             info="none: the reconstruction alone; copy: paste; average: Alg. 1", elem_id="merge")
            resolution = gr.Dropdown(list(RESOLUTIONS), value=128, label="Resolution (voxels per side)",
                                     elem_id="resolution")
            reconstruct = gr.Dropdown(list(RECONSTRUCTORS.names), value=EditConfig.reconstruct,
                                      label="Reconstruction backend",
                                      elem_id="reconstruct")
        run = gr.Button("Run the edit", variant="primary", elem_id="run")

        gr.Markdown("## Result")
        with gr.Row():
            edited_picture = gr.Image(label="Edited views", interactive=False, elem_id="edited-picture")
            regions_picture = gr.Image(label="Detected 2D regions (red: goes away, green: comes)",
                                       interactive=False, elem_id="regions-picture")
        timings = gr.Markdown(elem_id="timings")
        with gr.Row():
            download = gr.File(label="Download the edited mesh", interactive=False, elem_id="download")
            recipe_file = gr.File(label="Recipe (masks, views, options for the command line)", interactive=False,
                                  elem_id="recipe-file")
        with gr.Row():
            history = gr.Dropdown([], label="History (the current mesh is the last step)", elem_id="history")
            undo = gr.Button("Go back to this step", elem_id="undo")
            recipe = gr.Button("Download the recipe", elem_id="recipe")

        # ------------------------------------------------------------------------------- handlers
        def editor_values(sess: Session, masks: np.ndarray | None = None) -> dict:
            imgs = sess.view_images()
            return {e: {"background": img, "layers": [mask_layer(masks[k]) if masks is not None
                                                      else np.zeros((*img.shape[:2], 4), np.uint8)],
                        "composite": None} for k, (e, img) in enumerate(zip(editors, imgs))}

        def history_update(sess: Session) -> dict:
            labels = sess.history()
            return {history: gr.update(choices=labels, value=labels[-1] if labels else None)}

        def start(sess: Session, step, message: str) -> dict:
            out = {state: sess, status: message, before: str(step.preview), after: None, edited_picture: None,
                   regions_picture: None, timings: "", download: None, recipe_file: None,
                   edited_gallery: None, edited_upload: None}
            out |= editor_values(sess, sess.preset_masks) | history_update(sess)
            if sess.pending_edited is not None:
                out[edited_gallery] = [str(p) for p in sorted(sess.pending_edited.glob("view_*.png"))]
            return out

        def failed(sess: Session | None, exc: BaseException) -> dict:
            return {state: sess, status: f"**Error:** {hide_paths(one_line(exc), settings.work)}"}

        def on_upload(file, sess, progress=gr.Progress()):  # noqa: B008 - Gradio asks so
            if file is None:
                return {}
            sess = session_of(sess)
            try:
                step = sess.load_upload(Path(file), progress=lambda f, d: progress(f, desc=d))
            except Exception as exc:  # noqa: BLE001 - shown in the page, the app goes on
                return failed(sess, exc)
            return start(sess, step, f"Loaded **{step.mesh.name}**: brush the part to change on each view.")

        def on_example(name, sess, progress=gr.Progress()):  # noqa: B008 - Gradio asks so
            sess = session_of(sess)
            try:
                step = sess.load_example(name, progress=lambda f, d: progress(f, desc=d))
            except Exception as exc:  # noqa: BLE001
                return failed(sess, exc)
            extra = (" Its rough masks and ground-truth edited views are filled in: press **Run the edit**."
                     if name == DEMO_EXAMPLE else " Brush the part to change on each view.")
            return start(sess, step, f"Loaded the example **{name}**." + extra)

        def on_edited(files, sess):
            if not files:
                return {}
            sess = session_of(sess)
            try:
                images = sess.set_edited_views([Path(f) for f in files])
            except Exception as exc:  # noqa: BLE001
                return failed(sess, exc) | {edited_gallery: None}
            return {state: sess, edited_gallery: images,
                    status: "Edited views checked (4 views, the renders' size): press **Run the edit**."}

        def on_clear_edited(sess):
            if sess is not None:
                sess.clear_edited_views()
            return {state: sess, edited_gallery: None, edited_upload: None,
                    status: "Uploaded edited views forgotten: a run now uses MVDream from the prompts."}

        def on_clear_masks(sess):
            try:
                s = _need(sess)
            except Exception as exc:  # noqa: BLE001
                return failed(sess, exc)
            return {state: s, status: "Masks cleared."} | editor_values(s)

        def on_auto(src, tgt, sess):
            try:
                s = _need(sess)
                masks = s.auto_masks(src, tgt)
            except Exception as exc:  # noqa: BLE001
                return failed(sess, exc)
            return {state: s, status: "Automatic masks filled in: check them, brush or erase, then run."} \
                | editor_values(s, masks)

        def on_run(e0, e1, e2, e3, src, tgt, reg, mrg, res, rec, sd, st, gd, sess,
                   progress=gr.Progress(track_tqdm=True)):  # noqa: B008 - tracks the stages
            try:
                s = _need(sess)
                size = s.views.rig.size
                masks = np.stack([mask_from_layers((v or {}).get("layers"), size) for v in (e0, e1, e2, e3)])
                options = EditOptions(regions=reg, merge=mrg, resolution=int(res), reconstruct=rec,
                                      seed=int(sd or 0), steps=int(st), guidance=float(gd))
                step = s.edit(masks, options, src, tgt, progress=lambda f, d: progress(f, desc=d))
            except Exception as exc:  # noqa: BLE001 - the one-line error in the page; the app keeps working
                return failed(sess, exc)
            seconds = " · ".join(f"{k} {v:.2f} s" for k, v in step.timings.items() if k != "total")
            out = {state: s, after: str(step.preview), download: str(step.mesh),
                   edited_picture: str(step.pictures["edited views"]), regions_picture: str(step.pictures["regions"]),
                   timings: f"**Seconds per stage:** {seconds} — **total {step.timings['total']:.2f} s**",
                   recipe_file: None,
                   edited_gallery: None, edited_upload: None,
                   before: str(s.steps[-2].preview),
                   status: f"**Done:** Step {step.index} done in {step.timings['total']:.1f} s. The views below show "
                           "the result: brush again to edit it further, or go back to an earlier step."}
            return out | editor_values(s) | history_update(s)

        def on_undo(choice, sess):
            try:
                s = _need(sess)
                labels = s.history()
                if choice not in labels:
                    raise ValueError("pick a step of the history first")
                step = s.undo_to(labels.index(choice))
            except Exception as exc:  # noqa: BLE001
                return failed(sess, exc)
            out = {state: s, before: str(step.preview), after: None, download: str(step.mesh) if step.edit else None,
                   status: f"Back at step {step.index}: later steps were dropped.", edited_gallery: None,
                   edited_upload: None, recipe_file: None}
            return out | editor_values(s) | history_update(s)

        def on_recipe(sess):
            try:
                path = _need(sess).recipe()
            except Exception as exc:  # noqa: BLE001
                return failed(sess, exc)
            return {state: sess, recipe_file: str(path),
                    status: "Recipe ready: unzip it and run `preditor3d batch recipe.json` (or the `edit` command "
                            "its recipe.json spells out)."}

        everything = [state, status, before, after, edited_picture, regions_picture, timings, download, recipe_file,
                      edited_gallery, edited_upload, history, *editors]
        # progress shows in the status line only: the editors and viewers stay usable and uncovered
        heavy = {"concurrency_limit": 1, "concurrency_id": HEAVY, "show_progress_on": [status]}
        upload.upload(on_upload, [upload, state], everything, api_name="upload", **heavy)
        load_example.click(on_example, [example, state], everything, api_name="example", **heavy)
        edited_upload.upload(on_edited, [edited_upload, state], [state, status, edited_gallery],
                             api_name="edited_views", **heavy)
        clear_edited.click(on_clear_edited, [state], [state, status, edited_gallery, edited_upload],
                           api_name="clear_edited_views", show_progress="hidden")
        clear_masks.click(on_clear_masks, [state], [state, status, *editors], api_name="clear_masks",
                          show_progress="hidden")
        auto_masks.click(on_auto, [source, target, state], [state, status, *editors], api_name="auto_masks",
                         **heavy)
        run.click(on_run, [*editors, source, target, regions, merge, resolution, reconstruct, seed, steps, guidance,
                           state], everything, api_name="run", **heavy)
        undo.click(on_undo, [history, state], everything, api_name="undo", **heavy)
        recipe.click(on_recipe, [state], [state, status, recipe_file], api_name="recipe", **heavy)
    return demo


def _need(sess: Session | None) -> Session:
    if sess is None or not sess.steps:
        raise ValueError("upload a mesh or pick an example first")
    return sess
