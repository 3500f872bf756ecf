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
from ..extract.config import RAW, ExtractConfig
from ..merge import MODES, MergeConfig
from ..pipeline import EditConfig, remerge, run_edit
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


def _cached(refs: dict[Any, Any], key: Any, make: Callable[[], Any]) -> Any:
    """``refs[key]``, made once: a case's true regions are the same for every merge mode and backend."""
    if key not in refs:
        refs[key] = make()
    return refs[key]


def score_case(case, merge: str = "average", resolution: int = 128, dilation: int = 2, theta: float = 0.5,
               regions: str = "change", detector=None, seed: int = 0, output: Path | None = None,
               refs: dict[str, Any] | None = None, reconstructor=None, extract: ExtractConfig = RAW,
               reuse: bool = False) -> CaseScore:
    """Run the pipeline on one ground-truth case with the case's (disturbed) edited views; score it.
    ``output`` (a .glb path) keeps the edited mesh; ``refs`` are the case's :func:`references`.
    ``extract``: the patch's settings; by default the raw patch, since the scores are of the merge (the
    artist's patch, the edit's default, is measured by :mod:`.output`). ``reuse``: the last run of the
    same case, regions, resolution and reconstructor, kept in ``refs`` by the call before, is merged again
    (:func:`~preditor3d.pipeline.remerge`) instead of run anew; its earlier stages' seconds are that run's."""
    from ..asset import write_scene
    from ..gtedit import region_mask

    detector = detector or make_detector(case, regions)
    refs = refs or references(case, seed)
    original = refs["original"]
    config = EditConfig(resolution=resolution, merge=MergeConfig(merge, dilation, theta), progress=False,
                        extract=extract)
    key = (regions, resolution, id(reconstructor), extract)
    last = refs.get("last run")
    if reuse and last is not None and last[0] == key:
        result = remerge(original, last[1], config)
    else:
        views_e = case.edited_views()
        result = run_edit(original, case.user_masks(), ProvidedEditor(views_e), detector, reconstructor,
                          config=config, source=case.info.source_prompt, target=case.info.target_prompt,
                          original_views=render(original, views_e.rig))
    if reuse:
        refs["last run"] = (key, result)  # only the last: a run holds two fields of the grid
    if output is not None:
        write_scene(result.meshes, output)
    output = asset_from_parts([Part(k, m) for k, m in result.meshes.items()], frame=original.frame)
    spec = result.field_i.spec
    h = spec.voxel_size
    region = _cached(refs, ("region", spec, dilation + 3), lambda: region_mask(case, spec, margin_voxels=dilation + 3))
    true_region = _cached(refs, ("region", spec, 1), lambda: region_mask(case, spec, margin_voxels=1))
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
                              reuse=True, **options))
    return out


# ------------------------------------------------------------------ reconstruction and lifting scores
#: Novel views (azimuth, elevation in degrees) for the reconstruction scores: between the four editing
#: views, and from above.
BETWEEN_VIEWS: tuple[tuple[float, float], ...] = ((45, 15), (135, 15), (225, 15), (315, 15))
ABOVE_VIEWS: tuple[tuple[float, float], ...] = ((45, 60), (225, 60), (0, 85))
#: The views of the bench's figure (45°, 135°, from above).
FIGURE_VIEWS: tuple[tuple[float, float], ...] = ((45, 15), (135, 15), (45, 70))
#: How :func:`score_reconstruction` decodes the output: cut and stitched along one line (the edit's
#: default), not simplified (up to half a voxel of noise in a comparison of reconstructions), vertex
#: colours. Not :data:`~preditor3d.extract.config.RAW`: beside the raw patch a coarse input loses whole
#: faces that reach into the region (the character's flat top opens a pit of the mask's size, whatever
#: the reconstruction: the truth's own field scored 1.21 there with it, 0.29 with the cut).
RECON_EXTRACT = ExtractConfig(patch_colors="vertex", simplify=False)
#: Reconstruction backends ``bench`` compares by default (``gtr`` joins them when its weights are given).
RECONSTRUCTIONS = ("carve", "fit")
#: Every reconstruction backend ``bench`` can compare.
RECONSTRUCTION_CHOICES = ("carve", "fit", "gtr")


def view_rig(views: Iterable[tuple[float, float]], radius: float, size: int = 256) -> "Rig":
    """Cameras at the given (azimuth, elevation) pairs, framed to a sphere of ``radius`` like the rig."""
    from ..cameras import DEFAULT_FOV, Camera, Rig, fit_distance

    d = fit_distance(radius, DEFAULT_FOV)
    return Rig("novel", tuple(Camera.orbit(a, e, DEFAULT_FOV, d, size, size) for a, e in views))


def region_view_iou(out_views: Views, truth_views: Views, region: Region) -> np.ndarray:
    """Per view, the IoU of the pixels whose visible surface lies in ``region`` in the output's render and
    in the ground truth's (1 where neither shows the region)."""
    a, b = region_pixels(out_views, region), region_pixels(truth_views, region)
    inter, union = (a & b).sum(axis=(1, 2)), (a | b).sum(axis=(1, 2))
    return np.where(union > 0, inter / np.maximum(union, 1), 1.0)


#: Offsets (unit vectors: the 6 axes and the 8 diagonals) along which :func:`outer_samples` looks for
#: the outside of the ground truth.
_OUTER_DIRECTIONS = np.concatenate([np.eye(3), -np.eye(3), np.array(np.meshgrid(*[[-1, 1]] * 3)).reshape(3, -1).T
                                    / np.sqrt(3)])


def outer_samples(refs: dict[str, Any], spec, reach: float = 1.5) -> np.ndarray:
    """The ground truth's surface samples that lie on its outer surface: those with the outside of the
    truth (its field more than a quarter voxel out) within ``reach`` voxels in one of 14 directions.
    Faces buried in the mesh (a part's base sunk into the body it is added to, a replaced part's inner
    shell) are left out: no view sees them and no field can hold them, so they are no reconstruction's
    error. (A test on the field's value alone keeps them: its magnitude is the distance to the nearest
    face, buried or not.)"""
    from ..fields.cache import cached_field
    from ..fields.grid import trilinear

    key = ("outer", spec.resolution)
    if key not in refs:
        gt = cached_field(refs["truth"], spec)
        pts = refs["s_t"][0]
        probe = pts[:, None, :] + reach * spec.voxel_size * _OUTER_DIRECTIONS[None]
        # clearly outside (a probe that slides along a face reads ±0)
        outside = trilinear(gt.sdf, spec, probe.reshape(-1, 3)).reshape(len(pts), -1) > 0.25 * spec.voxel_size
        refs[key] = pts[outside.any(axis=1)]
    return refs[key]


@dataclass
class ReconScore:
    """One case run with one reconstruction backend: the in-region Chamfer to the ground truth (×10³,
    as :class:`CaseScore`'s, and against the truth's outer surface only), the region's IoU on novel
    views (between the editing views, and from above), the reconstruction's seconds and, if asked, the
    3D-mask IoU of visibility and colour-coded lifting."""

    case: str
    kind: str
    reconstruct: str
    regions: str
    resolution: int
    merge: str
    chamfer_inside_gt_e3: float
    chamfer_inside_outer_e3: float
    iou_between: float
    iou_above: float
    seconds_reconstruct: float
    mask_iou_visibility: float | None = None
    mask_iou_colour: float | None = None
    seconds_lift_colour: float | None = None


def score_reconstruction(case, reconstruct: str = "carve", resolution: int = 128, regions: str = "given",
                         detector=None, refs: dict[str, Any] | None = None, lifting: bool = False,
                         figure: bool = False, merge: str = "average", seed: int = 0, reconstructor=None
                         ) -> tuple[ReconScore, dict[str, np.ndarray]]:
    """Run the pipeline on a case with reconstruction backend ``reconstruct``; score its edited region.
    ``reconstructor``: the backend's object, built by the caller (a learned one, its weights loaded once
    for a whole bench); by default one is made from the name (model-free backends only need the name).
    The output is extracted with :data:`RECON_EXTRACT` (the seamless cut, unsimplified): the scores are of
    the reconstruction, not of the patch's simplification nor of the raw patch's gaps.
    ``lifting`` also lifts the regions by colour coding (:func:`preditor3d.lift.colour.lift_colour`, with
    the same reconstructor). Returns the score and, with ``figure``, renders (rgb, alpha) of the output
    from :data:`FIGURE_VIEWS`."""
    from ..gtedit import region_mask
    from ..reconstruct import RECONSTRUCTORS
    from ..reconstruct.fit import FitReconstructor

    detector = detector or make_detector(case, regions)
    refs = refs or references(case, seed)
    original = refs["original"]
    views_e = case.edited_views()
    views_i = render(original, views_e.rig)
    if reconstructor is None:
        reconstructor = FitReconstructor() if reconstruct == "fit" and "fit" not in RECONSTRUCTORS.names \
            else RECONSTRUCTORS.create(reconstruct)
    config = EditConfig(resolution=resolution, merge=MergeConfig(merge), progress=False, extract=RECON_EXTRACT)
    masks = case.user_masks()
    result = run_edit(original, masks, ProvidedEditor(views_e), detector, reconstructor, config=config,
                      source=case.info.source_prompt, target=case.info.target_prompt, original_views=views_i)
    output = asset_from_parts([Part(k, m) for k, m in result.meshes.items()], frame=original.frame)
    spec = result.field_i.spec
    region = region_mask(case, spec, margin_voxels=3 + 2)
    ref_o, s_o = SurfaceRef.of(output), surface_samples(output, seed=seed + 2)
    inside_gt = restricted_chamfer((ref_o, s_o[0]), (refs["ref_t"], refs["s_t"][0]), region, inside=True)
    inside_outer = restricted_chamfer((ref_o, s_o[0]), (refs["ref_t"], outer_samples(refs, spec)), region,
                                      inside=True)
    radius = max(original.radius, refs["truth"].radius)
    ious = {}
    for name, views in (("between", BETWEEN_VIEWS), ("above", ABOVE_VIEWS)):
        rig = view_rig(views, radius)
        key = ("novel", name)
        if key not in refs:
            refs[key] = render(refs["truth"], rig)
        ious[name] = float(region_view_iou(render(output, rig), refs[key], region).mean())
    score = ReconScore(case=case.dir.name, kind=case.info.kind, reconstruct=reconstruct, regions=regions,
                       resolution=resolution, merge=merge, chamfer_inside_gt_e3=inside_gt * 1e3,
                       chamfer_inside_outer_e3=inside_outer * 1e3, iou_between=ious["between"],
                       iou_above=ious["above"], seconds_reconstruct=round(result.timings["reconstruct"], 3))
    if lifting:
        from ..lift.colour import lift_colour

        true_region = region_mask(case, spec, margin_voxels=1).data
        t = time.perf_counter()
        m_i, m_e = lift_colour(result.field_i, result.field_e, result.regions, views_i, views_e, reconstructor,
                               masks)
        score.seconds_lift_colour = round(time.perf_counter() - t, 3)
        score.mask_iou_visibility = _iou(result.m_i.data | result.m_e.data, true_region)
        score.mask_iou_colour = _iou(m_i.data | m_e.data, true_region)
    images: dict[str, np.ndarray] = {}
    if figure:
        fig_rig = view_rig(FIGURE_VIEWS, radius)
        v = render(output, fig_rig)
        images = {"rgb": v.rgb, "alpha": v.alpha}
        if ("figure", "truth") not in refs:
            t = render(refs["truth"], fig_rig)
            refs[("figure", "truth")] = {"rgb": t.rgb, "alpha": t.alpha}
        images["truth_rgb"] = refs[("figure", "truth")]["rgb"]
    return score, images


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    union = (a | b).sum()
    return float((a & b).sum() / union) if union else 1.0


def run_reconstruction_bench(cases: Iterable, reconstructions: Iterable[str] = RECONSTRUCTIONS,
                             resolution: int = 128, regions: str = "given", lifting: bool = True,
                             figure_cases: int = 3, progress: bool = False, merge: str = "average",
                             reconstructors: dict[str, Any] | None = None
                             ) -> tuple[list[ReconScore], list[tuple[str, dict[str, np.ndarray]]]]:
    """Score every add / replace case (others are skipped: nothing new to reconstruct) with every
    reconstruction backend; colour-coded lifting on the first backend. ``reconstructors``: backend objects
    by name, used for every case (``gtr`` with its weights loaded once); the other names are made per
    case. Returns the scores and, for the first ``figure_cases`` cases, the figure's renders as
    (label, images) rows: truth, then each backend."""
    from tqdm.auto import tqdm

    cases = [c for c in cases if c.info.kind in ("add", "replace")]
    reconstructions = list(reconstructions)
    reconstructors = reconstructors or {}
    scores: list[ReconScore] = []
    rows: list[tuple[str, dict[str, np.ndarray]]] = []
    for n, case in enumerate(tqdm(cases, disable=not progress, desc="reconstruct", unit="case")):
        refs = {"dir": case.dir, **references(case)}
        detector = make_detector(case, regions)
        for j, r in enumerate(reconstructions):
            score, images = score_reconstruction(case, r, resolution, regions, detector, refs,
                                                 lifting=lifting and j == 0, figure=n < figure_cases,
                                                 merge=merge, reconstructor=reconstructors.get(r))
            scores.append(score)
            if images:
                if j == 0:
                    rows.append((f"{case.dir.name}: truth", {"rgb": images["truth_rgb"]}))
                rows.append((f"{case.dir.name}: {r}", images))
    return scores, rows


#: What ``bench`` writes into its folder (besides ``cases/`` and ``outputs/``).
BENCH_FILES = ("bench.md", "bench.json", "bench_reconstruction.json", "bench_output.json", "index.html", "ablation.png", "novel_views.png")
#: Bundled meshes of ``--quick``.
QUICK_MESHES = 2
#: Bundled meshes that get the curved-shape add cases (:mod:`preditor3d.gtedit.shapes`) in a full bench.
SHAPE_MESHES = ("truck", "cow", "duck")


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


def bench_reconstructions(reconstructions: Iterable[str] | None, weights_gtr: str | Path | None) -> list[str]:
    """The backends ``bench`` compares: those asked for (each once), else :data:`RECONSTRUCTIONS` plus
    ``gtr`` when its weights are given."""
    if reconstructions is None:
        reconstructions = RECONSTRUCTIONS + (("gtr",) if weights_gtr is not None else ())
    return list(dict.fromkeys(reconstructions))


def gtr_reconstructor(weights: str | Path | None = None, device: str = "cpu", refine_texture: bool = False):
    """The ``gtr`` backend with its weights loaded now (once for a whole bench, so that no case's seconds
    include the loading). Raises :class:`~preditor3d.weights.MissingWeightsError` or
    :class:`~preditor3d.weights.DamagedWeightsError` (one line) when the checkpoint is missing or wrong."""
    from ..reconstruct.gtr.loading import load_gtr
    from ..reconstruct.gtr.reconstructor import GTRReconstructConfig, GTRReconstructor

    config = GTRReconstructConfig(device=device, refine_texture=refine_texture)
    generator, field = load_gtr(weights, device=device)
    return GTRReconstructor(weights, config, generator=generator, field=field)


def bench_command(out: Path, meshes_dir: str | Path | None = None, resolutions: Iterable[int] = (128,),
                  merges: Iterable[str] = MODES, regions: Iterable[str] = ("change", "given"),
                  clip_weights: str | None = None, quick: bool = False,
                  reconstructions: Iterable[str] | None = None, shapes: bool | None = None,
                  weights_gtr: str | Path | None = None, gtr_refine: bool = False, device: str = "cpu",
                  reconstructors: dict[str, Any] | None = None, output_checks: bool = True) -> dict[str, Path]:
    """``preditor3d bench``: make the cases, run and score them, add CLIP metrics where weights exist,
    compare the reconstruction backends and the two liftings on the add / replace cases (and, with
    ``shapes``, on curved shapes added to bundled meshes; default: unless ``quick``), write the report.
    Every option is checked before the first case is made; a user mesh that cannot be used, and a region
    backend whose weights are missing, are skipped with a note in the report. ``quick``: the first bundled
    meshes and every one of the user's, a third of the case kinds, one reconstruction case.
    ``reconstructions`` (default: carve and fit, and gtr when ``weights_gtr`` is given): ``gtr`` is built
    once with its weights loaded before the first case (``reconstructors`` may hold it ready-made).
    ``output_checks``: what an artist gets (:mod:`.output`: open edges the edit added, patch triangles,
    kept triangles, validator, Blender) on every case and the rigged robot, at the first resolution
    (``quick``: one case, Blender on the robot only)."""
    from ..gtedit import DEFAULT_MESHES, case_plan, load_case, make_cases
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
    from ..reconstruct import RECONSTRUCTORS

    reconstructions = bench_reconstructions(reconstructions, weights_gtr)
    known = tuple(dict.fromkeys(RECONSTRUCTORS.names + RECONSTRUCTION_CHOICES))
    for r in reconstructions:
        if r not in known:
            raise ValueError(f"reconstruction must be one of {', '.join(known)}, got {r!r}")
    reconstructors = dict(reconstructors or {})
    if "gtr" in reconstructions and "gtr" not in reconstructors:
        reconstructors["gtr"] = gtr_reconstructor(weights_gtr, device, gtr_refine)  # a bad checkpoint fails here
    notes: list[str] = []
    bundled: list = list(DEFAULT_MESHES[:QUICK_MESHES] if quick else DEFAULT_MESHES)
    user: list[Path] = []
    if meshes_dir:
        folder = Path(meshes_dir)
        if not folder.is_dir():
            raise ValueError(f"meshes folder not found: {folder}")
        user, skipped = usable_meshes(folder)
        notes += skipped
    # quick: a third of the bundled cases (every third of the set, so each kind comes up), made alone
    only = {name for k, (_, name, _, _) in enumerate(case_plan(bundled)) if k % 3 == 0} if quick else None
    infos = make_cases(out / "cases", meshes=bundled, only=only)
    for j, mesh in enumerate(user):  # seeds as if all meshes were one list (make_cases: seed + 100·m + i)
        try:
            infos += make_cases(out / "cases", meshes=[mesh], seed=100 * (len(bundled) + j))
        except ValueError as exc:
            notes.append(f"mesh {mesh.name} skipped: {str(exc).splitlines()[0]}")
            for d in (out / "cases").glob(f"{mesh.stem}-*"):
                if d.is_dir() and all(i.dir != d for i in infos):
                    shutil.rmtree(d)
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
    recon, rows = [], []
    if reconstructions:
        recon_cases = [c for c in cases if c.info.kind in ("add", "replace")]
        if shapes if shapes is not None else not quick:
            from ..gtedit.shapes import make_shape_cases

            # curved shapes first: the figure shows the first cases, and they show the hull best
            recon_cases = [load_case(i.dir) for i in make_shape_cases(out / "cases", meshes=SHAPE_MESHES)] + recon_cases
        recon, rows = run_reconstruction_bench(recon_cases[:1] if quick else recon_cases, reconstructions,
                                               resolution=max(resolutions), regions="given",
                                               figure_cases=1 if quick else 3, reconstructors=reconstructors)
    artist = None
    if output_checks:
        from .output import output_rows

        artist = output_rows(cases[:1] if quick else cases, outputs / "artist", resolutions[0],
                             blender_cases=not quick)
    return write_report(scores, out, notes=notes, reconstruction=recon, figure_rows=rows, output=artist)
