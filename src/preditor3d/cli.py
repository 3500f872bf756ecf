"""The ``preditor3d`` command: a thin shell over the pipeline.

Its promises (README, "Bad input"): every failure is one line ``preditor3d: error: …`` with exit code 2
and no traceback; Ctrl-C or SIGTERM at any moment exits 130 (143) with one line and leaves nothing
behind; every option is checked — values, sizes against maxima and available memory, weights on disk,
prompts — before any heavy work; outputs are staged and moved into place whole
(:mod:`preditor3d.safeio`), never over an existing file without ``--force`` and never over an input.
An unexpected internal error prints one line that points to ``--debug``, which shows the traceback.
"""

from __future__ import annotations

from ._signals import install_signal_handlers

install_signal_handlers()  # first: Ctrl-C during the imports below must not be lost
import os  # noqa: E402
os.environ.setdefault("NUMPY_MADVISE_HUGEPAGE", "0")  # before numpy: with huge pages big new arrays fault slowly

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

EXIT_USAGE = 2
EXIT_INTERNAL = 1
MESH_SUFFIXES_OUT = (".glb", ".gltf", ".obj", ".ply")


class CliError(Exception):
    """A user-facing error: printed as one line."""


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line naming the option and what it accepts (no usage dump)."""

    def error(self, message: str):  # noqa: D401 - argparse's API
        message = message.replace("\n", " ")
        if "invalid choice" in message:
            message = message.replace("(choose from", "(allowed:")
        self.exit(EXIT_USAGE, f"preditor3d: error: {self.prog.removeprefix('preditor3d ')}: {message}"
                              f" (see {self.prog} --help)\n")


# ------------------------------------------------------------------------------------------ option types
def _int_range(lo: int, hi: int | None = None):
    """An argparse type: a whole number in [lo, hi]."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if v < lo or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"expected a whole number from {lo} to {hi}, got {v}" if hi is not None
                                             else f"expected a whole number ≥ {lo}, got {v}")
        return v
    return parse


def _float_range(lo: float, hi: float):
    """An argparse type: a finite number in [lo, hi] (NaN and infinities refused)."""
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not math.isfinite(v) or not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"expected a number from {lo:g} to {hi:g}, got {text!r}")
        return v
    return parse


def _nonempty(text: str) -> str:
    if not text.strip():
        raise argparse.ArgumentTypeError("expected a non-empty value")
    return text


_SEED_MAX = 2**32 - 1


MVDREAM = "mvdream_"  # argparse dest prefixes of the MVDreamEditConfig and MergeConfig options
MERGE = "merge_"


def build_parser() -> argparse.ArgumentParser:
    from . import limits
    from .config import EditConfig
    from .edit2d.mvdream.config import MVDreamEditConfig
    from .evaluate.config import EvalConfig
    from .extract.config import ExtractConfig
    from .merge.config import MODES, MergeConfig
    from .options import Opt, add_options, default_of

    common = OneLineParser(add_help=False)
    common.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help="show the traceback of an unexpected error, and the mesh loaders' warnings")
    writes = OneLineParser(add_help=False)
    writes.add_argument("--force", action="store_true",
                        help="replace output files that already exist (inputs are never replaced)")

    p = OneLineParser(
        prog="preditor3d", parents=[common],
        description="Precise, mask-guided editing of textured 3D meshes (PrEditor3D). Give a mesh, rough "
                    "masks on 4 views and either 4 edited views or a prompt pair; get back the mesh with "
                    "the intended part changed and everything else exactly as it was.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    res = _int_range(limits.MIN_RESOLUTION, limits.MAX_RESOLUTION)
    size = _int_range(limits.MIN_SIZE, limits.MAX_SIZE)

    r = sub.add_parser("render", parents=[common, writes],
                       help="render a mesh into the 4 editing views (or an orbit) as RGBA PNGs",
                       description="Render MESH into RGBA PNGs plus cameras.json. Paint your masks (and, if "
                                   "you edit in an image tool, your edits) on these views.")
    r.add_argument("mesh", help="input mesh (.glb, .gltf, .obj, .ply)")
    r.add_argument("--out", required=True, help="folder for view_*.png and cameras.json")
    r.add_argument("--rig", default="four", help="'four' for the 4 editing views (azimuth 0/90/180/270, "
                                                 "elevation 15°) or 'orbit:N' for N views around the object")
    r.add_argument("--size", type=size, default=256, help="image width and height in pixels")
    r.add_argument("--frame-of", metavar="MESH", help="render in the unit frame and rig of this other mesh "
                   "(use the original mesh here when rendering an edited version, so the views line up)")

    e = sub.add_parser("edit", parents=[common, writes], help="edit a mesh: views + masks → edited mesh",
                       description="Run the whole editing pipeline on MESH and write the edited mesh.")
    e.add_argument("mesh", help="input mesh (.glb, .gltf, .obj, .ply); it is never modified")
    e.add_argument("--out", required=True, help="output mesh (.glb, .obj or .ply), in the input's own frame; "
                   "an OBJ's material library and textures are named after it (OUT.mtl, OUT_*.png)")
    e.add_argument("--masks", help="folder with one grey PNG per view (view_0.png … view_3.png, "
                   "white = may change), or 'auto' to find them from the source prompt (needs --regions grounded)")
    where = e.add_argument_group("or say where in 3D (instead of --masks): nothing outside the region changes")
    where.add_argument("--region-mesh", metavar="REGION.glb", help="a closed mesh in the input's own frame whose "
                       "inside may change (Edit3D-Bench's 3d_edit_region.glb, VoxHammer's mask.glb)")
    where.add_argument("--faces", metavar="FILE", help="the input's faces that may change: indices one per line, "
                       "a JSON list or {\"faces\": [...]}, or {\"points\": [[x, y, z], ...]} face centroids")
    where.add_argument("--mask-dilation", type=_int_range(0, 64), default=2, metavar="PX",
                       help="grow the region's projection (the views' masks) by this many pixels")
    src = e.add_argument_group("the 2D edit: your own edited views, or prompts for MVDream")
    src.add_argument("--edited-views", metavar="DIR", help="your own 4 edited views (view_0.png … view_3.png, "
                     "same size as the renders; white or transparent background). Prompts given as well are "
                     "used only to find the changing part (--regions grounded)")
    src.add_argument("--source", type=_nonempty, help="prompt describing the input, e.g. 'a chicken riding a car'")
    src.add_argument("--target", type=_nonempty, help="prompt describing the result, e.g. 'a cat riding a car'")
    src.add_argument("--weights", help="folder with the MVDream weights (ashawkey/mvdream-sd2.1-diffusers)")
    src.add_argument("--base-weights", metavar="PATH", help="with the original MVDream .pt checkpoint: folder "
                     "of stabilityai/stable-diffusion-2-1-base for its VAE and text encoder")
    add_options(src, MVDreamEditConfig, [Opt("seed", type=_int_range(0, _SEED_MAX)),
                                         Opt("steps", type=_int_range(1, limits.MAX_STEPS)),
                                         Opt("guidance", type=_float_range(0.0, 100.0)),
                                         Opt("guidance_source", type=_float_range(0.0, 100.0)),
                                         Opt("skip", type=_int_range(0, limits.MAX_STEPS))], dest_prefix=MVDREAM)
    src.add_argument("--dtype", choices=("float32", "float16", "bfloat16"), default=None,
                     help="precision of the diffusion model (default: float16 on GPU, float32 on CPU)")
    src.add_argument("--device", default="cpu", help="torch device for learned stages: cpu, cuda, cuda:N or mps")
    e.add_argument("--regions", default="change", help="how the changed region is found in 2D: 'change' "
                   "(what differs inside your masks), 'grounded' (Grounding DINO + SAM 2 on the prompt's "
                   "changing words) or a folder of region masks named like the views (one set for what "
                   "goes and what comes, or its original/ and edited/ subfolders, as make-case writes)")
    e.add_argument("--weights-dino", metavar="PATH", help="folder with Grounding DINO weights "
                   "(IDEA-Research/grounding-dino-tiny), for --regions grounded")
    e.add_argument("--weights-sam", metavar="PATH", help="folder with SAM 2 weights in transformers format "
                   "(facebook/sam2.1-hiera-tiny), for --regions grounded")
    e.add_argument("--auto-mask-dilation", type=_int_range(-64, 64), default=8, metavar="PX",
                   help="with --masks auto: grow (or, if negative, shrink) the found masks by this many pixels")
    add_options(e, MergeConfig, [Opt("mode", flag="--merge"), Opt("dilation", type=_int_range(0, 32)),
                                 Opt("theta", type=_float_range(0.0, 1.0))], dest_prefix=MERGE)
    add_options(e, EditConfig, [Opt("resolution", type=res, metavar="A"), "reconstruct", "lift", "merge_space",
                                "keep_original", "cache"])
    add_options(e, ExtractConfig, ["patch_colors", "seamless", "simplify",
                                   Opt("patch_faces", type=_int_range(4, 10 ** 8), metavar="N")])
    _add_gtr_options(e, "--reconstruct gtr")
    e.add_argument("--json", action="store_true", help="print a JSON summary with per-stage seconds")
    e.add_argument("--quiet", action="store_true", help="no progress bar")

    d = sub.add_parser("demo", parents=[common, writes], help="run offline on a bundled mesh and ground-truth edit",
                       description="Edit a bundled real mesh with a bundled ground-truth edit; writes the "
                                   "edited GLB, before/after pictures and an HTML page.")
    d.add_argument("--out", default="preditor3d-demo", help="output folder")
    add_options(d, EditConfig, [Opt("resolution", type=res, metavar="A")])

    v = sub.add_parser("eval", parents=[common], help="score one edit: CLIP direction metrics, Chamfer, masked PSNR/SSIM",
                       description="Score EDITED against ORIGINAL on a 70-view orbit (in ORIGINAL's frame).")
    v.add_argument("original", help="the input mesh")
    v.add_argument("edited", help="the edited mesh")
    v.add_argument("--source", required=True, type=_nonempty, help="prompt of the input, e.g. 'a chicken riding a car'")
    v.add_argument("--target", required=True, type=_nonempty, help="prompt of the edit, e.g. 'a cat riding a car'")
    v.add_argument("--edit-word", help="the edited word or phrase F_TW (default: from the prompt pair)")
    v.add_argument("--generic", help="the generic text F_TG, e.g. 'object riding a car' (default: derived)")
    v.add_argument("--truth", metavar="MESH", help="a ground-truth edited mesh to score against as well")
    v.add_argument("--region", metavar="MESH", help="the true edit region as a closed mesh (in the input's "
                   "frame): adds unedited-region and edited-region scores")
    add_options(v, EvalConfig, [Opt("views", type=_int_range(1, limits.MAX_VIEWS), metavar="N")])
    v.add_argument("--clip-weights", metavar="PATH", help="folder with openai/clip-vit-base-patch32")
    v.add_argument("--no-clip", action="store_true", help="skip the CLIP metrics (no weights needed)")
    v.add_argument("--device", default="cpu", help="torch device for CLIP: cpu, cuda, cuda:N or mps")
    v.add_argument("--json", action="store_true", help="print all scores as JSON")

    b = sub.add_parser("bench", parents=[common, writes],
                       help="ground-truth benchmark: ablation, runtime and mask IoU tables",
                       description="Make ground-truth edits of the shipped meshes (and of MESH_DIR's), run "
                                   "the pipeline with every merge mode and region backend, and write "
                                   "bench.md, bench.json, plots and index.html.")
    b.add_argument("--out", default="preditor3d-bench", help="output folder")
    b.add_argument("--meshes", metavar="DIR", help="also make cases from every mesh in this folder (a mesh "
                   "that cannot be used is skipped with a note in the report)")
    b.add_argument("--resolution", type=res, nargs="+", default=[default_of(EditConfig, "resolution")],
                   metavar="A", help="grid resolution(s) (default: the edit's)")
    b.add_argument("--merge", nargs="+", default=list(MODES), choices=MODES, help="merge modes to compare")
    b.add_argument("--regions", nargs="+", default=["change", "given"], choices=("change", "given", "grounded"),
                   help="region backends: change, given (the true 2D regions: an oracle), grounded")
    b.add_argument("--clip-weights", metavar="PATH", help="CLIP weights for the direction metrics")
    b.add_argument("--quick", action="store_true", help="a small subset of cases (for a smoke run; your "
                   "--meshes are all kept)")
    b.add_argument("--reconstruct", nargs="+", default=None, choices=("carve", "fit", "gtr"),
                   help="reconstruction backends compared on the add and replace cases (default: carve and "
                   "fit, and gtr when --weights-gtr is given)")
    _add_gtr_options(b, "the gtr backend")
    b.add_argument("--device", default="cpu", help="torch device of the gtr backend: cpu, cuda, cuda:N or mps")
    b.add_argument("--shapes", action=argparse.BooleanOptionalAction, default=None,
                   help="also compare them on curved shapes added to the bundled meshes (default: unless --quick)")
    b.add_argument("--output-checks", action=argparse.BooleanOptionalAction, default=True,
                   help="also write each case with the edit's defaults into its own document, and the shipped "
                        "rigged robot, and report open edges added, patch and kept triangles, the glTF "
                        "validator and Blender's import (default: on)")

    from .blender import add_blender_addon_parser
    from .evaluate.edit3d_bench import add_edit3d_bench_parser

    add_blender_addon_parser(sub, parents=[common, writes])
    add_edit3d_bench_parser(sub, parents=[common, writes])

    c = sub.add_parser("make-case", parents=[common, writes],
                       help="make a ground-truth edit case from a mesh with named parts",
                       description="Write a case folder: original and edited meshes, the true region, "
                                   "views of both, rough user masks and case.json.")
    c.add_argument("mesh", help="input mesh with named parts (or any mesh, for 'add')")
    c.add_argument("--kind", required=True, choices=("replace", "remove", "recolour", "add"),
                   help="what the ground-truth edit does to a part")
    c.add_argument("--part", help="name of the part to edit (default: chosen by name)")
    c.add_argument("--out", required=True, help="case folder to write")
    c.add_argument("--seed", type=_int_range(0, _SEED_MAX), default=0, help="random seed for masks and disturbances")
    c.add_argument("--layout", choices=("case", "edit3d-bench"), default="case", help="'case': our case folder; "
                   "'edit3d-bench': Edit3D-Bench's layout (metadata.json, {dataset}/{obj}/source_model/model.glb, "
                   "prompt_1/3d_edit_region.glb, render/mask_XXXX.png, …) with the ground truth as prompt_1/edit.glb")

    from .app import add_serve_parser
    from .batch import add_batch_parser

    add_batch_parser(sub)
    add_serve_parser(sub, parents=(common,))
    return p


def _add_gtr_options(parser: argparse.ArgumentParser, use: str) -> None:
    """GTR's weights and texture refinement, for ``use`` (edit's ``--reconstruct gtr``, bench's backend)."""
    parser.add_argument("--weights-gtr", metavar="PATH", help="GTR's ckpt.pth (or its folder) from "
                        f"snap-research/gtr, for {use} (Snap Inc. Non-Commercial License: non-commercial research "
                        "use only)")
    parser.add_argument("--gtr-refine", action="store_true", help=f"with {use}: GTR's per-object texture "
                        "refinement (50 steps on the edited views)")


# ------------------------------------------------------------------------------------------ shared checks
def _need_file(path: str | None, what: str) -> Path | None:
    if path is None:
        return None
    p = Path(path)
    if p.is_dir():
        raise CliError(f"{what} {p} is a folder, not a file")
    if not p.is_file():
        raise CliError(f"{what} not found: {p}")
    return p


def _need_dir(path: str | None, what: str) -> Path | None:
    if path is None:
        return None
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise CliError(f"{what} {p} is a file, not a folder")
    if not p.is_dir():
        raise CliError(f"{what} not found: {p}")
    return p


def _mesh_inputs(path: Path | None) -> list[Path]:
    """A mesh file and the files it reads (an OBJ's MTL and textures, a glTF's buffers and images)."""
    from .meshfiles import companions

    return [] if path is None else [path, *companions(path)]


def _check_prompts(source: str | None, target: str | None) -> None:
    def norm(s: str) -> str:
        return " ".join(s.casefold().split()).rstrip(".")
    if source and target and norm(source) == norm(target):
        raise CliError("--source and --target are the same prompt: there is nothing to edit")


def _progress(args) -> bool:
    return not (getattr(args, "quiet", False) or getattr(args, "json", False))


# ------------------------------------------------------------------------------------------ commands
def _cmd_render(args) -> int:
    from . import limits
    from .cameras import rig_from_spec
    from .safeio import staged_folder

    mesh = _need_file(args.mesh, "mesh file")
    frame_of = _need_file(args.frame_of, "--frame-of mesh")
    n_views = 4
    if args.rig != "four":
        count = args.rig.partition(":")[2].strip()
        if args.rig.startswith("orbit:") and count.isdigit():  # the count first: orbit:10**9 builds no cameras
            limits.check_range(int(count), 1, limits.MAX_VIEWS, "--rig orbit:N (the number of views)")
        try:
            n_views = len(rig_from_spec(args.rig, 0.5, limits.MIN_SIZE))
        except ValueError as exc:
            raise CliError(f"--rig: {exc}") from None
    limits.check_render(n_views, args.size)
    out = Path(args.out)
    names = [f"view_{k}.png" if args.rig == "four" else f"view_{k:03d}.png" for k in range(n_views)]
    stage = staged_folder(out, force=args.force, names=names + ["cameras.json"],
                          inputs=[*_mesh_inputs(mesh), *_mesh_inputs(frame_of)])

    from .asset import load_asset
    from .render import render
    from .viewsio import write_views

    frame = radius = None
    if frame_of:
        ref = load_asset(frame_of)
        frame, radius = ref.frame, ref.radius
    asset = load_asset(mesh, frame=frame)
    rig = rig_from_spec(args.rig, radius if radius is not None else asset.radius, args.size)
    views = render(asset, rig)
    with stage:
        write_views(views, stage.dir, asset.frame)
    print(f"wrote {len(rig)} views to {out}")
    return 0


def _preflight_edit(args) -> None:
    """Everything about ``edit`` that can be checked without loading the mesh or a model (< 1 s)."""
    from . import limits
    from .devices import check_device

    given = [o for o, v in (("--masks", args.masks), ("--region-mesh", args.region_mesh), ("--faces", args.faces))
             if v is not None]
    if len(given) != 1:
        raise CliError("say what may change with exactly one of --masks DIR, --region-mesh FILE or --faces FILE"
                       + (f" (got {' and '.join(given)})" if given else ""))
    if args.masks == "auto":
        if args.regions != "grounded":
            raise CliError("--masks auto finds masks from the source prompt and needs --regions grounded")
        if not args.source or not args.target:
            raise CliError("--masks auto needs --source and --target prompts (the changing words are grounded)")
    if not args.edited_views and not (args.source and args.target):
        raise CliError("give the edit: --edited-views DIR (your own edited images) or --source and --target prompts")
    if bool(args.source) != bool(args.target):
        raise CliError("give both --source and --target (or neither, with --edited-views)")
    _check_prompts(args.source, args.target)
    args.device = check_device(args.device)
    limits.check_resolution(args.resolution)
    if args.merge_space == "features" and args.reconstruct != "gtr":
        raise CliError("--merge-space features merges GTR's feature grids and needs --reconstruct gtr")
    needs_mvdream = not args.edited_views
    if needs_mvdream or args.regions == "grounded" or args.reconstruct == "gtr":
        _preflight_weights(mvdream=needs_mvdream, grounded=args.regions == "grounded", args=args,
                           gtr=args.reconstruct == "gtr")


def _preflight_weights(mvdream: bool, grounded: bool, args, gtr: bool = False) -> None:
    """Find (and check the layout of) the learned stages' weights before any heavy work; no torch."""
    if gtr:
        from .reconstruct.gtr.loading import preflight as gtr_preflight

        gtr_preflight(args.weights_gtr)
    if mvdream:
        from .edit2d.mvdream.loading import preflight as mvdream_preflight

        mvdream_preflight(args.weights, args.base_weights)
    if grounded:
        from .segment.grounded import preflight as grounded_preflight

        grounded_preflight(args.weights_dino, args.weights_sam)


def _cmd_edit(args) -> int:
    from .edit2d.mvdream.config import MVDreamEditConfig
    from .options import option_values

    out = Path(args.out)
    if out.suffix.lower() not in MESH_SUFFIXES_OUT:
        raise CliError(f"--out must end in .glb, .gltf, .obj or .ply, got {out.name!r}")
    mvdream = option_values(MVDreamEditConfig, args, MVDREAM)
    if args.edited_views is None and mvdream["skip"] >= mvdream["steps"]:
        raise CliError(f"--skip must be smaller than --steps ({mvdream['steps']}), got {mvdream['skip']}")
    mesh = _need_file(args.mesh, "mesh file")
    masks_dir = None if args.masks in ("auto", None) else _need_dir(args.masks, "masks folder")
    region_mesh = _need_file(args.region_mesh, "--region-mesh file")
    faces_file = _need_file(args.faces, "--faces file")
    edited_dir = _need_dir(args.edited_views, "edited views folder")
    regions_dir = None if args.regions in ("change", "grounded") else _need_dir(args.regions, "--regions folder")
    from .safeio import iter_files, staged_file

    inputs = [*_mesh_inputs(mesh), *(p for p in (region_mesh, faces_file) if p is not None)]
    for folder in (masks_dir, edited_dir, regions_dir):
        if folder is not None:
            inputs += list(iter_files(folder))
    stage = staged_file(out, force=args.force, inputs=inputs)
    _preflight_edit(args)

    import numpy as np

    from .asset import load_asset
    from .edit2d import EDITORS, ProvidedEditor
    from .config import EditConfig
    from .merge.config import MergeConfig
    from .options import from_args
    from .pipeline import render_views, run_edit
    from .segment import DETECTORS, GivenRegions
    from .viewsio import read_masks, read_views

    asset = load_asset(mesh)
    t = time.perf_counter()
    views = render_views(asset)
    render_seconds = time.perf_counter() - t
    masks = None if masks_dir is None else read_masks(masks_dir, views.rig)
    region = None
    if region_mesh is not None or faces_file is not None:
        from .region3d import check_config, load_region, user_masks
        from .types import GridSpec

        check_config(args.keep_original, args.merge_mode)
        region = load_region(asset, GridSpec.unit(args.resolution), region_mesh=region_mesh, faces=faces_file)
        masks = user_masks(region, views, args.mask_dilation)
    edited = None if edited_dir is None else read_views(edited_dir, rig=views.rig, frame=asset.frame)
    if args.regions == "change":
        detector = DETECTORS.create("change")
    elif args.regions == "grounded":
        detector = DETECTORS.create("grounded", device=args.device, weights_dino=args.weights_dino,
                                    weights_sam=args.weights_sam)
    elif (regions_dir / "original").is_dir() and (regions_dir / "edited").is_dir():  # make-case's layout
        went, came = (read_masks(regions_dir / sub, views.rig, allow_empty=True) for sub in ("original", "edited"))
        if not (went.any() or came.any()):
            raise CliError(f"all region masks in {regions_dir} are empty: paint what goes or what comes in white")
        detector = GivenRegions(went, came)
    else:
        detector = GivenRegions(read_masks(regions_dir, views.rig))
    if masks is None and args.masks == "auto":  # ground the concept that goes away on the original views
        from .segment.concepts import changing_concepts

        concept = changing_concepts(args.source, args.target).source_concept
        masks = detector.auto_masks(views, concept, args.auto_mask_dilation)
        if not np.asarray(masks).any():
            raise CliError(f"--masks auto found no {concept!r} in the views; paint masks instead")
    if edited is not None:
        editor = ProvidedEditor(edited)
    else:
        editor = EDITORS.create("mvdream", weights=args.weights, device=args.device, dtype=args.dtype,
                                base_weights=args.base_weights, **mvdream)
    from .extract.config import ExtractConfig

    config = from_args(EditConfig, args, merge=from_args(MergeConfig, args, MERGE),
                       extract=from_args(ExtractConfig, args), progress=_progress(args))
    from .reconstruct import RECONSTRUCTORS

    options = {"weights": args.weights_gtr, "device": args.device, "dtype": args.dtype or "float32",
               "refine_texture": args.gtr_refine} if config.reconstruct == "gtr" else {}
    reconstructor = RECONSTRUCTORS.create(config.reconstruct, **options)
    result = run_edit(asset, np.asarray(masks), editor, detector, reconstructor, config=config,
                      source=args.source or "", target=args.target or "", original_views=views, region=region)
    from .document import write_result

    with stage:
        written = write_result(asset, result.meshes, stage.dir / out.name)
    summary = {
        "output": str(out),
        "files": [str(out.parent / p.name) for p in written],
        "merge": config.merge.mode,
        "resolution": config.resolution,
        "voxel_size_unit_frame": result.field_i.spec.voxel_size,
        "voxels": {"M_i": result.m_i.count, "M_e": result.m_e.count, "decoded": result.decoded_region.count},
        "faces": {k: int(len(m.faces)) for k, m in result.meshes.items()},
        "patch": getattr(result.meshes, "stats", {}),
        "seconds": {k: round(v, 3) for k, v in (result.timings | {"render": render_seconds}).items()},
        "seconds_total": round(sum(result.timings.values()) + render_seconds, 3),
    }
    if args.json:
        print(json.dumps(summary, indent=1, allow_nan=False))
    else:
        print(f"wrote {out} ({sum(summary['faces'].values())} faces) in {summary['seconds_total']:.1f} s")
    return 0


def _cmd_demo(args) -> int:
    from . import limits
    from .demo import DEMO_FILES, run_demo
    from .safeio import staged_folder

    limits.check_resolution(args.resolution)
    out = Path(args.out)
    stage = staged_folder(out, force=args.force, names=DEMO_FILES)
    with stage:
        run_demo(stage.dir, resolution=args.resolution)
    print(f"demo written: open {out / 'index.html'}")
    return 0


def _cmd_eval(args) -> int:
    from . import limits
    from .devices import check_device

    original = _need_file(args.original, "file")
    edited = _need_file(args.edited, "file")
    truth = _need_file(args.truth, "file")
    region_path = _need_file(args.region, "file")
    _check_prompts(args.source, args.target)
    args.device = check_device(args.device)
    limits.check_render(args.views, 256, copies=2)
    clip = None
    if not args.no_clip:
        from .evaluate.clip import ClipScorer, preflight as clip_preflight

        clip_preflight(args.clip_weights)  # on disk, before torch is imported
        clip = ClipScorer.from_options(args.clip_weights, device=args.device)
    region = None
    if region_path:
        import trimesh

        from .asset import load_asset

        frame = load_asset(original).frame
        region_asset = load_asset(region_path, frame=frame)
        region = trimesh.Trimesh(region_asset.vertices, region_asset.faces, process=False)
    from .evaluate import score_pair
    from .evaluate.config import EvalConfig
    from .evaluate.report import format_report
    from .options import from_args

    scores = score_pair(original, edited, args.source, args.target, clip, region=region,
                        ground_truth_mesh_path=truth, edit_word=args.edit_word, generic=args.generic,
                        config=from_args(EvalConfig, args))
    print(json.dumps(scores, indent=1, default=float) if args.json else format_report(scores))
    return 0


def _cmd_bench(args) -> int:
    from . import limits
    from .evaluate.runner import BENCH_FILES, bench_command, bench_reconstructions
    from .safeio import iter_files, staged_folder

    for a in args.resolution:
        limits.check_resolution(a)
    meshes = _need_dir(args.meshes, "--meshes folder")
    if args.clip_weights is not None:
        from .evaluate.clip import preflight as clip_preflight

        clip_preflight(args.clip_weights)  # asked for explicitly: a bad path is an error, not a note
    reconstructions = bench_reconstructions(args.reconstruct, args.weights_gtr)
    if "gtr" in reconstructions:  # as edit: the weights are found and checked before anything is written
        from .devices import check_device

        args.device = check_device(args.device)
        _preflight_weights(mvdream=False, grounded=False, args=args, gtr=True)
    out = Path(args.out)
    stage = staged_folder(out, force=args.force, names=BENCH_FILES,
                          inputs=list(iter_files(meshes)) if meshes else [])
    with stage:
        paths = bench_command(stage.dir, meshes_dir=meshes, resolutions=args.resolution, merges=args.merge,
                              regions=args.regions, clip_weights=args.clip_weights, quick=args.quick,
                              reconstructions=reconstructions, shapes=args.shapes, weights_gtr=args.weights_gtr,
                              gtr_refine=args.gtr_refine, device=args.device, output_checks=args.output_checks)
    print(f"bench written: {out / paths['markdown'].name} and {out / paths['html'].name}")
    return 0


def _cmd_make_case(args) -> int:
    from .gtedit import BUNDLED, LAYOUT
    from .safeio import staged_folder

    mesh = args.mesh if args.mesh in BUNDLED else _need_file(args.mesh, "mesh file")
    out = Path(args.out)
    if args.layout == "edit3d-bench":
        from .gtedit.edit3d import METADATA, make_bench_case

        stage = staged_folder(out, force=args.force, names=[METADATA],
                              inputs=_mesh_inputs(mesh) if isinstance(mesh, Path) else [])
        with stage:
            info = make_bench_case(mesh, args.kind, stage.dir, part=args.part, seed=args.seed)
        print(f"wrote an Edit3D-Bench case to {out}: {info.kind} of {info.part or 'a new object'} in {info.mesh}")
        return 0
    files = [v for v in LAYOUT.values() if "." in Path(v).name]
    stage = staged_folder(out, force=args.force, names=files,
                          inputs=_mesh_inputs(mesh) if isinstance(mesh, Path) else [])
    from .gtedit import make_case

    with stage:
        info = make_case(mesh, args.kind, stage.dir, part=args.part, seed=args.seed)
    print(f"wrote case to {out}: {info.kind} of {info.part or 'a new object'} in {info.mesh} "
          f"(“{info.source_prompt}” → “{info.target_prompt}”)")
    return 0


def _cmd_serve(args) -> int:
    from .app import run_serve

    return run_serve(args)


def _cmd_batch(args) -> int:
    from .batch import run_batch

    return run_batch(args)


def _cmd_blender_addon(args) -> int:
    from .blender import blender_addon_command

    return blender_addon_command(args)


def _cmd_edit3d_bench(args) -> int:
    from .evaluate.edit3d_bench import edit3d_bench_command

    return edit3d_bench_command(args)


COMMANDS = {"blender-addon": _cmd_blender_addon, "edit3d-bench": _cmd_edit3d_bench, "render": _cmd_render, "edit": _cmd_edit, "demo": _cmd_demo, "eval": _cmd_eval, "bench": _cmd_bench,
            "make-case": _cmd_make_case, "batch": _cmd_batch, "serve": _cmd_serve}


# ------------------------------------------------------------------------------------------ entry point
def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _os_error_line(exc: OSError) -> str:
    import errno

    what = exc.strerror or _first_line(exc)
    where = f" {exc.filename}" if exc.filename else ""
    if exc.errno == errno.ENOSPC:
        return "the disk is full; free some space and run again (nothing was written)"
    if exc.errno in (errno.EACCES, errno.EPERM):
        return f"permission denied:{where or ' a file'}"
    if exc.errno == errno.EROFS:
        return f"read-only file system:{where}"
    return f"{what}:{where}" if where else what


def _quiet_loaders(debug: bool) -> None:
    """The mesh loaders' warnings (trimesh's log, Python warnings) stay hidden unless --debug."""
    import logging
    import os
    import warnings

    os.environ.setdefault("HF_HUB_OFFLINE", "1")  # weights are only ever read from disk
    if not debug:  # read by transformers and diffusers when (lazily) imported: no load reports on stderr
        os.environ.setdefault("TRANSFORMERS_VERBOSITY", "error")
        os.environ.setdefault("DIFFUSERS_VERBOSITY", "error")
        os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")
    if debug:
        logging.basicConfig(level=logging.WARNING, format="%(name)s: %(levelname)s: %(message)s")
        return
    logging.getLogger("trimesh").setLevel(logging.CRITICAL + 1)
    logging.getLogger("PIL").setLevel(logging.ERROR)
    warnings.filterwarnings("ignore")


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit code (0, 2 for bad input, 130/143 when interrupted)."""
    from ._signals import interrupted_by

    debug = "--debug" in (sys.argv[1:] if argv is None else argv)
    safeio = sys.modules.get(f"{__package__}.safeio")  # outputs of earlier calls (tests) are not this run's
    n_written = len(safeio.written_outputs()) if safeio else 0
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        if not args.command:
            parser.print_help()
            return EXIT_USAGE
        _quiet_loaders(debug)
        from .safeio import check_interrupted

        code = COMMANDS[args.command](args)
        check_interrupted()
        return code
    except KeyboardInterrupt:
        return _interrupted(argv, n_written)
    except SystemExit:
        raise
    except BaseException as exc:  # noqa: BLE001 - the one place every error becomes one line
        if interrupted_by() is not None:
            # A signal that an extension's import turned into another error (numpy's C start-up reports
            # Ctrl-C as an ImportError of "datetime"): the run was interrupted, and numpy is half-loaded.
            return _interrupted(argv, n_written)
        if debug:
            import traceback

            traceback.print_exc()
        user_errors = _user_error_types()
        if isinstance(exc, user_errors):
            line = _first_line(exc)
        elif isinstance(exc, OSError):
            line = _os_error_line(exc)
        elif isinstance(exc, MemoryError):
            line = "out of memory; try a smaller --resolution or --size, or close other programs"
        elif isinstance(exc, ImportError):
            line = f"{_first_line(exc)}. Learned backends need: pip install 'preditor3d[diffusion]'"
        else:
            print(f"preditor3d: internal error: {type(exc).__name__}: {_first_line(exc)} (rerun with --debug "
                  "for the traceback, and please report it)", file=sys.stderr)
            return EXIT_INTERNAL
        print(f"preditor3d: error: {line}", file=sys.stderr)
        return EXIT_USAGE


def _interrupted(argv: list[str] | None, n_written: int) -> int:
    """The one line and exit status (130, 143 for SIGTERM) of a run a signal stopped."""
    from ._signals import exit_now, interrupted_status
    from .safeio import written_outputs

    name, code = interrupted_status()
    done = written_outputs()[n_written:]  # a signal during or after the moves: the output is there
    print(f"preditor3d: {name}; " + (f"{done[-1]} had already been written in full" if done
                                     else "nothing was written"), file=sys.stderr)
    if argv is None:  # the console command (the staging folders are gone already)
        exit_now(code)
    return code


def _user_error_types() -> tuple[type[BaseException], ...]:
    from .asset import MeshError
    from .limits import LimitError
    from .meshfiles import MeshFileError
    from .safeio import OutputError
    from .viewsio import ViewsError
    from .weights import MissingWeightsError

    return (CliError, MeshError, MeshFileError, ViewsError, MissingWeightsError, LimitError, OutputError,
            ValueError)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
