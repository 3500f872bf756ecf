"""The ground-truth benchmark: run the pipeline on ground-truth cases and score it against the truth.

For each case (a folder of :mod:`preditor3d.gtedit`) and each merge mode, the edited views the case
provides go through the core pipeline; the output is scored in the original's unit frame:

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

The paper's ablation table reports Chamfer to the input for none / copy / average.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from ..asset import Asset, Part, asset_from_parts, load_asset
from ..edit2d import ProvidedEditor
from ..fields import lattice_samples, nearest_on_mesh
from ..merge import MODES, MergeConfig
from ..pipeline import EditConfig, run_edit
from ..render import render
from ..types import Mask3D

POINTS = 20480
#: Lattice spacing of the reference surfaces (unit frame): distances are certified exact.
SPACING = 0.004


@dataclass
class SurfaceRef:
    """A reference surface with what exact point-to-surface queries need."""

    asset: Asset
    tree: cKDTree
    sample_face: np.ndarray
    normals: np.ndarray

    @staticmethod
    def of(asset: Asset) -> "SurfaceRef":
        mesh = asset.unit_mesh()
        pts, face = lattice_samples(asset.vertices, asset.faces, spacing=SPACING)
        return SurfaceRef(asset, cKDTree(pts), face, np.asarray(mesh.face_normals))

    def query(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Exact distance to the surface and the sRGB colour at the closest surface point."""
        if len(points) == 0:
            return np.zeros(0), np.zeros((0, 3), np.float32)
        d, f, b, _ = nearest_on_mesh(points, self.asset.vertices, self.asset.faces, self.normals, self.tree,
                                     self.sample_face, k=8, spacing=SPACING)
        return d, self.asset.sample_color(f, b)


def surface_samples(asset: Asset, n: int = POINTS, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` area-uniform points on the asset (unit frame) and their sRGB colours."""
    mesh = asset.unit_mesh()
    if len(mesh.faces) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.float32)
    pts, face = trimesh.sample.sample_surface(mesh, n, seed=seed)
    bary = trimesh.triangles.points_to_barycentric(mesh.triangles[face], pts)
    return pts, asset.sample_color(face, np.clip(bary, 0, 1))


def _inside(mask: Mask3D, points: np.ndarray) -> np.ndarray:
    idx = mask.spec.to_index(points)
    ok = np.all((idx >= 0) & (idx < mask.spec.resolution), axis=1)
    out = np.zeros(len(points), dtype=bool)
    out[ok] = mask.data[tuple(idx[ok].T)]
    return out


def restricted_chamfer(a: tuple[SurfaceRef, np.ndarray], b: tuple[SurfaceRef, np.ndarray], region: Mask3D,
                       inside: bool) -> float:
    """Mean of the two directed mean point-to-surface distances, over samples inside/outside ``region``.

    ``a`` and ``b`` are (surface, samples) pairs. A direction with no samples is left out; none at all → 0.
    """
    terms = []
    for (src_pts, dst) in ((a[1], b[0]), (b[1], a[0])):
        keep = _inside(region, src_pts) == inside
        if keep.any():
            terms.append(float(dst.query(src_pts[keep])[0].mean()))
    return float(np.mean(terms)) if terms else 0.0


def colour_error(out_pts: np.ndarray, out_rgb: np.ndarray, ref: SurfaceRef, region: Mask3D) -> float:
    """Mean absolute sRGB difference (0–1) between output surface points outside ``region`` and the
    reference colour at their nearest reference surface point."""
    keep = ~_inside(region, out_pts)
    if not keep.any():
        return 0.0
    _, rgb = ref.query(out_pts[keep])
    return float(np.abs(out_rgb[keep] - rgb).mean())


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
    original, truth = refs["original"], refs["truth"]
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


def ablation_table(scores: list[CaseScore]) -> str:
    """Markdown: per case, Chamfer to the input outside the region for none / copy / average, colour error,
    and the inside-region Chamfer to the ground truth (output vs doing nothing)."""
    lines = ["| case | regions | A | merge | CD to input outside (voxels) | CD outside ×10³ | colour err outside | "
             "CD to GT inside ×10³ | input's CD to GT inside ×10³ | 3D mask IoU |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for s in scores:
        lines.append(f"| {s.case} | {s.regions} | {s.resolution} | {s.merge} | {s.chamfer_outside_voxels:.3f} | "
                     f"{s.chamfer_outside_e3:.3f} | {s.colour_error_outside:.4f} | {s.chamfer_inside_gt_e3:.2f} | "
                     f"{s.chamfer_inside_input_e3:.2f} | {s.mask_iou:.2f} |")
    means = {}
    for s in scores:
        means.setdefault((s.regions, s.resolution, s.merge), []).append(s)
    lines += ["", "| regions | A | merge | mean CD outside (voxels) | mean CD outside ×10³ | mean colour err | "
                  "mean CD to GT inside ×10³ | mean input CD to GT inside ×10³ | mean 3D mask IoU |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for (r, a, m), group in means.items():
        lines.append(f"| {r} | {a} | {m} | {np.mean([g.chamfer_outside_voxels for g in group]):.3f} | "
                     f"{np.mean([g.chamfer_outside_e3 for g in group]):.3f} | "
                     f"{np.mean([g.colour_error_outside for g in group]):.4f} | "
                     f"{np.mean([g.chamfer_inside_gt_e3 for g in group]):.2f} | "
                     f"{np.mean([g.chamfer_inside_input_e3 for g in group]):.2f} | "
                     f"{np.mean([g.mask_iou for g in group]):.2f} |")
    return "\n".join(lines)


def clip_table(scores: list[CaseScore]) -> str:
    """Markdown: the CLIP direction metrics (×100) of the runs that have them."""
    rows = [s for s in scores if s.clip]
    if not rows:
        return "No CLIP metrics (no CLIP weights found)."
    keys = [k for k in rows[0].clip if isinstance(rows[0].clip[k], (int, float))]
    lines = ["| case | regions | A | " + " | ".join(keys) + " |", "| --- | --- | --- |" + " --- |" * len(keys)]
    for s in rows:
        lines.append(f"| {s.case} | {s.regions} | {s.resolution} | " +
                     " | ".join(f"{float(s.clip[k]):.2f}" for k in keys) + " |")
    return "\n".join(lines)


def runtime_table(scores: list[CaseScore]) -> str:
    """Markdown: mean seconds per stage for each resolution."""
    stages: list[str] = []
    for s in scores:
        stages += [k for k in s.seconds if k not in stages]
    lines = ["| A | " + " | ".join(stages) + " | merge stage (after the edit) |",
             "| --- |" + " --- |" * (len(stages) + 1)]
    for a in sorted({s.resolution for s in scores}):
        group = [s for s in scores if s.resolution == a]
        cells = [f"{np.mean([g.seconds.get(k, 0.0) for g in group]):.2f}" for k in stages]
        lines.append(f"| {a} | " + " | ".join(cells) + f" | {np.mean([g.seconds_merge_stage for g in group]):.2f} |")
    return "\n".join(lines)


def write_report(scores: list[CaseScore], out: Path, title: str = "preditor3d bench",
                 notes: list[str] | None = None) -> dict[str, Path]:
    """Markdown, JSON, PNG plots and an HTML page into ``out``; returns their paths."""
    import html

    out.mkdir(parents=True, exist_ok=True)
    conv = ("Chamfer: mean of the two directed mean exact point-to-surface distances, 20,480 area-uniform "
            "samples per mesh, unit frame of the input (largest extent 1); 'outside' drops samples within "
            "dilation + 3 voxels of the true region, 'inside' keeps only those. Colour error: mean |ΔsRGB| "
            "outside. 3D mask IoU: M_i ∪ M_e against the true region voxelised with a 1-voxel margin.")
    md = (f"# {title}\n\n{conv}\n\n" + "".join(f"- {n}\n" for n in notes or []) +
          f"\n## Ablation (merge)\n\n{ablation_table(scores)}\n\n## Runtime (s)\n\n{runtime_table(scores)}\n"
          f"\n## CLIP direction metrics (×100)\n\n{clip_table(scores)}\n")
    paths = {"markdown": out / "bench.md", "json": out / "bench.json", "html": out / "index.html"}
    paths["markdown"].write_text(md)
    paths["json"].write_text(json.dumps([asdict(s) | {"seconds_merge_stage": s.seconds_merge_stage}
                                         for s in scores], indent=1))
    plots = _plots(scores, out)
    paths.update(plots)
    imgs = "".join(f"<img src='{p.name}' alt='{html.escape(k)}' style='max-width:100%'>" for k, p in plots.items())
    paths["html"].write_text(f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}"
                             f"</title></head><body style='font-family:sans-serif;margin:2em'>"
                             f"<pre>{html.escape(md)}</pre>{imgs}</body></html>")
    return paths


def _plots(scores: list[CaseScore], out: Path) -> dict[str, Path]:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # plots are optional: the tables say everything
        return {}
    paths = {}
    merges = [m for m in MODES if any(s.merge == m for s in scores)]
    scores = [s for s in scores if s.regions == scores[0].regions]
    cases = sorted({(s.case, s.resolution) for s in scores})
    fig, ax = plt.subplots(figsize=(max(6, 1.2 * len(cases)), 4))
    width = 0.8 / max(len(merges), 1)
    for j, m in enumerate(merges):
        vals = [next((s.chamfer_outside_voxels for s in scores if (s.case, s.resolution) == c and s.merge == m),
                     np.nan) for c in cases]
        ax.bar(np.arange(len(cases)) + j * width, vals, width, label=m)
    ax.set_xticks(np.arange(len(cases)) + width * (len(merges) - 1) / 2)
    ax.set_xticklabels([f"{c}\nA={a}" for c, a in cases], fontsize=7)
    ax.set_ylabel(f"Chamfer to input outside region (voxels), regions={scores[0].regions}")
    ax.set_yscale("symlog", linthresh=0.01)
    ax.legend()
    fig.tight_layout()
    paths["plot_ablation"] = out / "ablation.png"
    fig.savefig(paths["plot_ablation"], dpi=100)
    plt.close(fig)
    return paths
