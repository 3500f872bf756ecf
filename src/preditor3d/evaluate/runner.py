"""Running evaluations: :func:`score_pair` scores one (original, edited) mesh pair, as ``preditor3d
eval`` does; :func:`run_bench` and :func:`bench_command` run the pipeline on ground-truth cases and score
it against the truth, as ``preditor3d bench`` does. The metrics are in :mod:`.geometry`, :mod:`.images`
and :mod:`.clip`; the tables and pages in :mod:`.report`.

For each ground-truth case and each merge mode, the edited views the case provides go through the core
pipeline; the output is scored in the original's unit frame:

* **outside** — the unedited region: Chamfer from output to input restricted to points outside the true
  region dilated by ``dilation + 3`` voxels (both directions, exact point-to-surface distances from
  20,480 surface samples per mesh, so an output identical to the input scores 0, not the sampling noise
  of point-to-point Chamfer), in voxels and ×10³ unit-frame units; and the colour error there (mean
  absolute sRGB difference between an output surface point and the input's colour at its nearest
  surface point).
* **inside** — the edited region: the same Chamfer restricted to points inside the dilated region,
  against the ground-truth edited mesh, and the same number for the unedited input (what doing nothing
  scores).
* **mask IoU** — M_i ∪ M_e against the true region voxelised on the run's grid.
"""

from __future__ import annotations

import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable

import numpy as np

from ..asset import Part, asset_from_parts, load_asset
from ..cameras import orbit_rig
from ..edit2d import ProvidedEditor
from ..merge import MODES, MergeConfig
from ..pipeline import EditConfig, run_edit
from ..render import render
from ..types import Views
from .clip import edit_phrases
from .config import EvalConfig
from .geometry import (Region, SurfaceRef, chamfer, colour_error, fscore,
                       region_chamfer, region_contains, restricted_chamfer, sample_surface, surface_samples)
from .images import masked_psnr, masked_ssim
from .report import write_report

if TYPE_CHECKING:  # only for hints: importing them must not pull torch
    from ..asset import Asset
    from ..cameras import Rig
    from .clip import ClipScorer


def _hit_points(views: Views) -> tuple[np.ndarray, np.ndarray]:
    """Flat indices (K,) of the pixels that see the surface, and the unit-frame points (K,3) they see.

    Pixel (i, j) of a camera looks along (x, y, −1) in camera axes with x = (j + ½ − W/2)/f and
    y = −(i + ½ − H/2)/f (cameras.py's convention); times the depth z this is the camera-space point.
    """
    if views.depth is None:
        raise ValueError("views carry no depth (rendered views are needed to locate pixels in 3D)")
    n, h, w = views.alpha.shape
    z = views.depth.reshape(-1).astype(np.float64)
    flat = np.flatnonzero(np.isfinite(z))
    z = z[flat]
    view, rest = np.divmod(flat, h * w)
    i, j = np.divmod(rest, w)
    focal = np.array([cam.focal for cam in views.rig])[view]
    c2w = np.stack([np.asarray(cam.c2w, dtype=np.float64) for cam in views.rig])
    cam = (z * (j + 0.5 - w / 2.0) / focal, -z * (i + 0.5 - h / 2.0) / focal, -z)  # camera space
    world = np.stack([c2w[view, r, 0] * cam[0] + c2w[view, r, 1] * cam[1] + c2w[view, r, 2] * cam[2]
                      + c2w[view, r, 3] for r in range(3)], axis=1)
    return flat, world


def surface_points(views: Views) -> np.ndarray:
    """(N,H,W,3) unit-frame point seen at each pixel (NaN on background), from the depth along the axis."""
    flat, world = _hit_points(views)
    out = np.full((views.alpha.size, 3), np.nan)
    out[flat] = world
    return out.reshape(views.alpha.shape + (3,))


def region_pixels(views: Views, region: Region) -> np.ndarray:
    """(N,H,W) bool: pixels whose visible surface point lies inside the 3D ``region``."""
    flat, world = _hit_points(views)
    out = np.zeros(views.alpha.size, dtype=bool)
    out[flat] = region_contains(region, world)
    return out.reshape(views.alpha.shape)


def _timed(timings: dict[str, float], name: str, t0: float) -> float:
    t1 = time.perf_counter()
    timings[name] = round(t1 - t0, 4)
    return t1


def score_pair(original_mesh_path: str | Path, edited_mesh_path: str | Path, source: str, target: str,
               clip: "ClipScorer | None" = None, *, region: Region | None = None,
               ground_truth_mesh_path: str | Path | None = None, edit_word: str | None = None,
               generic: str | None = None, config: EvalConfig | None = None,
               renderer: Callable[["Asset", "Rig"], Views] | None = None,
               loader: Callable[..., "Asset"] | None = None) -> dict[str, Any]:
    """Score one edit. Returns plain values (JSON-ready) grouped as ``inputs``, ``conventions``,
    ``geometry``, ``clip`` (None without a scorer), ``images`` and ``timings`` (seconds).

    1. Load the original, and the edited mesh (and a ground truth) **in the original's unit frame**.
    2. Geometry: Chamfer and F-score of the edited mesh against the input (paper Tab. 5) and the ground
       truth; with a ``region``, the unedited-region and edited-region variants against each.
    3. Render both on one ``config.views``-view orbit framed to fit both meshes.
    4. CLIP (if ``clip``): the directional metrics, F_TW / F_TG from :func:`edit_phrases` unless given.
    5. Images: PSNR / SSIM over pixels whose surface lies outside ``region`` in both renders (all
       pixels, background included as in Edit3D-Bench, when no region is given).

    ``renderer`` (default :func:`preditor3d.render.render`) and ``loader`` (default
    :func:`preditor3d.asset.load_asset`, called as ``loader(path, frame=...)``) can be replaced.
    """
    cfg = config or EvalConfig()
    if renderer is None:
        from ..render import render as renderer
    if loader is None:
        from ..asset import load_asset as loader
    timings: dict[str, float] = {}
    t = time.perf_counter()

    # 1. Both meshes in the original's unit frame.
    original = loader(original_mesh_path)
    edited = loader(edited_mesh_path, frame=original.frame)
    truth = loader(ground_truth_mesh_path, frame=original.frame) if ground_truth_mesh_path is not None else None
    t = _timed(timings, "load", t)

    # 2. Geometry.
    m_orig, m_edit = original.unit_mesh(), edited.unit_mesh()
    p_orig = sample_surface(m_orig, cfg.points, cfg.seed)
    p_edit = sample_surface(m_edit, cfg.points, cfg.seed)
    s = cfg.chamfer_scale
    geometry: dict[str, Any] = {
        "chamfer_vs_input": chamfer(p_edit, p_orig, cfg.squared).to_dict(s),
        "fscore_vs_input": fscore(p_edit, p_orig, cfg.tau).to_dict(),
    }
    references = [("input", m_orig)]
    if truth is not None:
        m_truth = truth.unit_mesh()
        p_truth = sample_surface(m_truth, cfg.points, cfg.seed)
        geometry["chamfer_vs_truth"] = chamfer(p_edit, p_truth, cfg.squared).to_dict(s)
        geometry["fscore_vs_truth"] = fscore(p_edit, p_truth, cfg.tau).to_dict()
        references.append(("truth", m_truth))
    if region is not None:
        for ref_name, ref_mesh in references:
            for inside, side in ((False, "unedited"), (True, "edited")):
                geometry[f"{side}_region_chamfer_vs_{ref_name}"] = region_chamfer(
                    m_edit, ref_mesh, region, inside=inside, n=cfg.points, seed=cfg.seed,
                    squared=cfg.squared, voxel_size=cfg.voxel_size).to_dict(s)
    t = _timed(timings, "geometry", t)

    # 3. One orbit for both, framed to the larger of the two.
    rig = orbit_rig(cfg.views, radius=max(original.radius, edited.radius), size=cfg.size,
                    elevation=cfg.elevation)
    v_orig, v_edit = renderer(original, rig), renderer(edited, rig)
    t = _timed(timings, "render", t)

    # 4. Directional CLIP.
    clip_scores = None
    if clip is not None:
        if edit_word is None or generic is None:
            w, g = edit_phrases(source, target)
            edit_word = w if edit_word is None else edit_word
            generic = g if generic is None else generic
        clip_scores = clip.score(v_orig.rgb, v_edit.rgb, source, target, edit_word, generic)
        t = _timed(timings, "clip", t)

    # 5. Image metrics outside the edit region.
    if region is not None:
        keep = ~(region_pixels(v_orig, region) | region_pixels(v_edit, region))
    else:
        keep = np.ones(v_orig.alpha.shape, dtype=bool)
    images = {"psnr": masked_psnr(v_edit.rgb, v_orig.rgb, keep), "ssim": masked_ssim(v_edit.rgb, v_orig.rgb, keep),
              "keep_fraction": float(keep.mean()), "masked": region is not None}
    _timed(timings, "images", t)

    conventions = {
        "frame": "unit frame of the original mesh (bounding box centred, largest extent 1); the edited mesh "
                 "mapped by the same frame",
        "chamfer": f"{'squared ' if cfg.squared else ''}L2, mean of the two directed mean nearest-neighbour "
                   f"distances, {cfg.points} surface samples per mesh (seed {cfg.seed}), reported ×{s:g}"
                   + (f"; region variants voxel-down-sampled at {cfg.voxel_size}" if cfg.voxel_size else ""),
        "fscore": f"F-score at tau = {cfg.tau} (unit frame) on the same samples",
        "clip": f"PrEditor3D supp. eqs. 4–9 ×100 over {cfg.views} orbit views (OpenAI ViT-B/32); voxe_dir = "
                "Vox-E's raw dot of un-renormalised differences, nada_dir = StyleGAN-NADA's cosine",
        "images": "PSNR/SSIM over pixels outside the edit region (Edit3D-Bench: SSIM 11×11 Gaussian σ 1.5, "
                  "zero padding; mean over views)" if region is not None else
                  "PSNR/SSIM over all pixels (no edit region given)",
    }
    inputs = {"original": str(original_mesh_path), "edited": str(edited_mesh_path),
              "ground_truth": None if ground_truth_mesh_path is None else str(ground_truth_mesh_path),
              "source": source, "target": target, "edit_word": edit_word, "generic": generic,
              "config": asdict(cfg)}
    return {"inputs": inputs, "conventions": conventions, "geometry": geometry, "clip": clip_scores,
            "images": images, "timings": timings}


# ------------------------------------------------------------------ the ground-truth bench
@dataclass
class CaseScore:
    case: str
    kind: str
    mesh: str
    regions: str
    merge: str
    resolution: int
    voxel_size: float
    chamfer_outside_voxels: float
    chamfer_outside_e3: float
    colour_error_outside: float
    chamfer_inside_gt_e3: float
    chamfer_inside_input_e3: float
    mask_iou: float
    seconds: dict[str, float] = field(default_factory=dict)
    clip: dict[str, float] | None = None

    @property
    def seconds_merge_stage(self) -> float:
        """Everything after the edited views exist."""
        return sum(v for k, v in self.seconds.items() if k not in ("render", "edit 2D"))


def make_detector(case, regions: str, **options: Any):
    """The region backend for a case: ``change``, ``given`` (the case's true 2D regions, an oracle) or
    ``grounded`` (needs its weights)."""
    from ..segment import DETECTORS, GivenRegions

    if regions == "given":
        true = case.regions()
        return GivenRegions(true.original, true.edited)
    return DETECTORS.create(regions, **options)


def references(case, seed: int = 0) -> dict[str, Any]:
    """Input and ground truth of a case with their surface samples (made once per case by run_bench)."""
    original = load_asset(case.original_path)
    truth = load_asset(case.edited_path, frame=original.frame)
    return {"original": original, "truth": truth, "ref_i": SurfaceRef.of(original), "ref_t": SurfaceRef.of(truth),
            "s_i": surface_samples(original, seed=seed), "s_t": surface_samples(truth, seed=seed + 1)}


def score_case(case, merge: str = "average", resolution: int = 128, dilation: int = 2, theta: float = 0.5,
               regions: str = "change", detector=None, seed: int = 0, output: Path | None = None,
               refs: dict[str, Any] | None = None) -> CaseScore:
    """Run the pipeline on one ground-truth case with the case's (disturbed) edited views; score it.
    ``output`` (a .glb path) keeps the edited mesh; ``refs`` are the case's :func:`references`."""
    from ..asset import write_scene
    from ..gtedit import region_mask

    detector = detector or make_detector(case, regions)
    refs = refs or references(case, seed)
    original = refs["original"]
    views_e = case.edited_views()
    views_i = render(original, views_e.rig)
    config = EditConfig(resolution=resolution, merge=MergeConfig(merge, dilation, theta), progress=False)
    result = run_edit(original, case.user_masks(), ProvidedEditor(views_e), detector, config=config,
                      source=case.info.source_prompt, target=case.info.target_prompt, original_views=views_i)
    if output is not None:
        write_scene(result.meshes, output)
    output = asset_from_parts([Part(k, m) for k, m in result.meshes.items()], frame=original.frame)
    spec = result.field_i.spec
    h = spec.voxel_size
    region = region_mask(case, spec, margin_voxels=dilation + 3)
    true_region = region_mask(case, spec, margin_voxels=1)
    ref_i, ref_t, ref_o = refs["ref_i"], refs["ref_t"], SurfaceRef.of(output)
    s_i, s_t = refs["s_i"], refs["s_t"]
    s_o = surface_samples(output, seed=seed + 2)
    outside = restricted_chamfer((ref_o, s_o[0]), (ref_i, s_i[0]), region, inside=False)
    inside_gt = restricted_chamfer((ref_o, s_o[0]), (ref_t, s_t[0]), region, inside=True)
    inside_input = restricted_chamfer((ref_i, s_i[0]), (ref_t, s_t[0]), region, inside=True)
    lifted = result.m_i.data | result.m_e.data
    union = (lifted | true_region.data).sum()
    iou = float((lifted & true_region.data).sum() / union) if union else 1.0
    return CaseScore(case=case.dir.name, kind=case.info.kind, mesh=case.info.mesh, regions=regions, merge=merge,
                     resolution=resolution, voxel_size=h, chamfer_outside_voxels=outside / h,
                     chamfer_outside_e3=outside * 1e3, colour_error_outside=colour_error(*s_o, ref_i, region),
                     chamfer_inside_gt_e3=inside_gt * 1e3, chamfer_inside_input_e3=inside_input * 1e3,
                     mask_iou=iou, seconds={k: round(v, 3) for k, v in result.timings.items()})


def run_bench(cases: Iterable, resolutions: Iterable[int] = (128,), merges: Iterable[str] = MODES,
              regions: Iterable[str] = ("change",), progress: bool = True, outputs: Path | None = None,
              detectors: dict[str, Any] | None = None, **options: Any) -> list[CaseScore]:
    """Score every case × region backend × resolution × merge mode (outputs kept as GLBs if asked).

    Backends other than ``given`` (which is per case) are built once — a learned one loads its weights
    once for the whole run — unless ``detectors`` already holds them by name."""
    from tqdm.auto import tqdm

    cases = list(cases)
    jobs = [(c, r, a, m) for c in cases for r in regions for a in resolutions for m in merges]
    out: list[CaseScore] = []
    refs: dict[str, Any] = {}
    shared = dict(detectors or {})
    for case, r, a, m in tqdm(jobs, disable=not progress, desc="bench", unit="run"):
        if refs.get("dir") != case.dir:  # jobs are grouped by case: keep one case's references at a time
            refs = {"dir": case.dir, **references(case)}
        if r != "given" and r not in shared:
            shared[r] = make_detector(case, r)
        detector = make_detector(case, r) if r == "given" else shared[r]
        glb = None if outputs is None else outputs / f"{case.dir.name}-{r}-{m}-{a}.glb"
        out.append(score_case(case, merge=m, resolution=a, regions=r, detector=detector, output=glb, refs=refs,
                              **options))
    return out


#: What ``bench`` writes into its folder (besides ``cases/`` and ``outputs/``).
BENCH_FILES = ("bench.md", "bench.json", "index.html", "ablation.png")
#: Bundled meshes of ``--quick``.
QUICK_MESHES = 2


def usable_meshes(folder: Path) -> tuple[list[Path], list[str]]:
    """The meshes of a user's folder that load, and a note for each that does not (with its reason)."""
    from ..asset import SUPPORTED_SUFFIXES, MeshError

    found = sorted(p for p in Path(folder).iterdir() if p.is_file() and p.suffix.lower() in SUPPORTED_SUFFIXES)
    if not found:
        raise ValueError(f"no meshes ({', '.join(SUPPORTED_SUFFIXES)}) in {folder}")
    ok, notes = [], []
    for p in found:
        try:
            load_asset(p)
            ok.append(p)
        except MeshError as exc:
            notes.append(f"mesh {p.name} skipped: {str(exc).splitlines()[0]}")
    return ok, notes


def bench_command(out: Path, meshes_dir: str | Path | None = None, resolutions: Iterable[int] = (128,),
                  merges: Iterable[str] = MODES, regions: Iterable[str] = ("change", "given"),
                  clip_weights: str | None = None, quick: bool = False) -> dict[str, Path]:
    """``preditor3d bench``: make the cases, run and score them, add CLIP metrics where weights exist,
    write the report. Every option is checked before the first case is made; a user mesh that cannot be
    used, and a region backend whose weights are missing, are skipped with a note in the report.
    ``quick``: the first bundled meshes and every one of the user's, a third of the case kinds."""
    from ..gtedit import DEFAULT_MESHES, load_case, make_cases
    from ..segment import DETECTORS
    from ..weights import MissingWeightsError

    merges, regions, resolutions = list(merges), list(regions), list(resolutions)
    for m in merges:
        if m not in MODES:
            raise ValueError(f"merge mode must be one of {', '.join(MODES)}, got {m!r}")
    known = ("given",) + DETECTORS.names
    for r in regions:
        if r not in known:
            raise ValueError(f"region backend must be one of {', '.join(dict.fromkeys(known))}, got {r!r}")
    for a in resolutions:
        if not isinstance(a, int) or a < 16:
            raise ValueError(f"resolution must be a whole number ≥ 16, got {a!r}")
    notes: list[str] = []
    bundled: list = list(DEFAULT_MESHES[:QUICK_MESHES] if quick else DEFAULT_MESHES)
    user: list[Path] = []
    if meshes_dir:
        folder = Path(meshes_dir)
        if not folder.is_dir():
            raise ValueError(f"meshes folder not found: {folder}")
        user, skipped = usable_meshes(folder)
        notes += skipped
    infos = make_cases(out / "cases", meshes=bundled)
    for j, mesh in enumerate(user):  # seeds as if all meshes were one list (make_cases: seed + 100·m + i)
        try:
            infos += make_cases(out / "cases", meshes=[mesh], seed=100 * (len(bundled) + j))
        except ValueError as exc:
            notes.append(f"mesh {mesh.name} skipped: {str(exc).splitlines()[0]}")
            for d in (out / "cases").glob(f"{mesh.stem}-*"):
                if d.is_dir() and all(i.dir != d for i in infos):
                    shutil.rmtree(d)
    if quick:  # a third of the bundled cases, all of the user's
        names = {p.stem for p in user}
        infos = [i for k, i in enumerate(infos) if k % 3 == 0 or i.dir.name.rsplit("-", 1)[0] in names]
    cases = [load_case(i.dir) for i in infos]
    usable, detectors = [], {}
    for r in regions:
        try:
            detector = make_detector(cases[0], r)
        except MissingWeightsError as exc:
            notes.append(f"region backend {r!r} skipped: {str(exc).splitlines()[0]}")
            continue
        usable.append(r)
        if r != "given":
            detectors[r] = detector  # built (and its weights loaded) once for the whole run
    outputs = out / "outputs"
    outputs.mkdir(parents=True, exist_ok=True)
    scores = run_bench(cases, resolutions, merges, usable, outputs=outputs, detectors=detectors)
    clip = None
    try:
        from .clip import ClipScorer

        clip = ClipScorer.from_options(clip_weights)
    except (MissingWeightsError, ImportError) as exc:
        notes.append(f"CLIP metrics skipped: {str(exc).splitlines()[0]}")
    if clip is not None:
        from . import EvalConfig, score_pair

        for s in scores:
            if s.merge == "average":
                case = next(c for c in cases if c.dir.name == s.case)
                glb = outputs / f"{s.case}-{s.regions}-{s.merge}-{s.resolution}.glb"
                scored = score_pair(case.original_path, glb, case.info.source_prompt, case.info.target_prompt,
                                    clip, config=EvalConfig())
                s.clip = scored.get("clip")
    return write_report(scores, out, notes=notes)
