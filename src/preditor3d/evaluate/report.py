"""Turn :func:`~preditor3d.evaluate.score_pair` results into flat rows and a readable text report."""

from __future__ import annotations

import math
import html
import json
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable

import numpy as np

from ..merge import MODES
from .clip import METRICS

if TYPE_CHECKING:
    from .runner import CaseScore, ReconScore

#: Labels of the geometry entries of ``score_pair`` (lower is better for Chamfer, higher for F-score).
GEOMETRY_LABELS = {
    "chamfer_vs_input": "Chamfer to input",
    "chamfer_vs_truth": "Chamfer to ground truth",
    "unedited_region_chamfer_vs_input": "Chamfer to input, unedited region",
    "edited_region_chamfer_vs_input": "Chamfer to input, edited region",
    "unedited_region_chamfer_vs_truth": "Chamfer to ground truth, unedited region",
    "edited_region_chamfer_vs_truth": "Chamfer to ground truth, edited region",
    "fscore_vs_input": "F-score to input",
    "fscore_vs_truth": "F-score to ground truth",
}


def flatten(scores: dict[str, Any]) -> dict[str, float]:
    """The numeric values of a ``score_pair`` result as ``section.entry[.field]`` → float (for tables)."""
    flat: dict[str, float] = {}
    for section in ("geometry", "clip", "images", "timings"):
        block = scores.get(section) or {}
        for key, value in block.items():
            if isinstance(value, dict):
                for field, v in value.items():
                    if isinstance(v, (int, float)) and not isinstance(v, bool):
                        flat[f"{section}.{key}.{field}"] = float(v)
            elif isinstance(value, (int, float)) and not isinstance(value, bool):
                flat[f"{section}.{key}"] = float(value)
    return flat


def _fmt(v: float) -> str:
    return "inf" if math.isinf(v) else "nan" if math.isnan(v) else f"{v:.4f}"


def format_report(scores: dict[str, Any]) -> str:
    """A plain-text report: every metric with its label, direction and the convention it follows."""
    lines: list[str] = []
    inp = scores.get("inputs", {})
    if inp:
        lines.append(f"{inp.get('original')} → {inp.get('edited')}")
        lines.append(f"  prompts: {inp.get('source')!r} → {inp.get('target')!r}")
    geometry = scores.get("geometry") or {}
    if geometry:
        lines.append("Geometry")
        for key, value in geometry.items():
            label = GEOMETRY_LABELS.get(key, key)
            if "chamfer" in value:
                lines.append(f"  {label:<44} ↓ {_fmt(value['chamfer'])}  (×{value['scale']:g}; "
                             f"{value['n_a']}/{value['n_b']} points)")
            elif "fscore" in value:
                lines.append(f"  {label:<44} ↑ {_fmt(value['fscore'])}  (τ = {value['tau']:g}; "
                             f"P {_fmt(value['precision'])}, R {_fmt(value['recall'])})")
    clip = scores.get("clip")
    if clip:
        lines.append("Directional CLIP (×100)")
        for key, value in clip.items():
            label, higher = METRICS.get(key, (key, True))
            lines.append(f"  {label:<44} {'↑' if higher else '↓'} {_fmt(value)}")
    images = scores.get("images")
    if images:
        where = "outside the edit region" if images.get("masked") else "all pixels"
        lines.append(f"Images ({where}, {100 * images['keep_fraction']:.1f}% of pixels)")
        lines.append(f"  {'PSNR (dB)':<44} ↑ {_fmt(images['psnr'])}")
        lines.append(f"  {'SSIM':<44} ↑ {_fmt(images['ssim'])}")
    conventions = scores.get("conventions") or {}
    if conventions:
        lines.append("Conventions")
        lines.extend(f"  {k}: {v}" for k, v in conventions.items())
    timings = scores.get("timings") or {}
    if timings:
        lines.append("Timings (s): " + ", ".join(f"{k} {v:.2f}" for k, v in timings.items()))
    return "\n".join(lines)


def mean_rows(rows: Iterable[dict[str, float]]) -> dict[str, float]:
    """Per-key mean over flattened results (finite values only), for a benchmark table's last row."""
    sums: dict[str, list[float]] = {}
    for row in rows:
        for k, v in row.items():
            if math.isfinite(v):
                sums.setdefault(k, []).append(v)
    return {k: sum(v) / len(v) for k, v in sums.items()}


# ------------------------------------------------------------------ the bench report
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
                 notes: list[str] | None = None, reconstruction: list[ReconScore] | None = None,
                 figure_rows: list[tuple[str, dict[str, np.ndarray]]] | None = None,
                 output: list[dict] | None = None) -> dict[str, Path]:
    """Markdown, JSON, PNG plots and an HTML page into ``out``; returns their paths. ``reconstruction``
    adds the reconstruction and lifting tables; ``figure_rows`` the novel-view figure; ``output`` the
    table of what an artist gets (:func:`preditor3d.evaluate.output.output_rows`)."""
    out.mkdir(parents=True, exist_ok=True)
    conv = ("Chamfer: mean of the two directed mean exact point-to-surface distances, 20,480 area-uniform "
            "samples per mesh, unit frame of the input (largest extent 1); 'outside' drops samples within "
            "dilation + 3 voxels of the true region, 'inside' keeps only those. Colour error: mean |ΔsRGB| "
            "outside. 3D mask IoU: M_i ∪ M_e against the true region voxelised with a 1-voxel margin.")
    md = (f"# {title}\n\n{conv}\n\n" + "".join(f"- {n}\n" for n in notes or []) +
          f"\n## Ablation (merge)\n\n{ablation_table(scores)}\n\n## Runtime (s)\n\n{runtime_table(scores)}\n"
          f"\n## CLIP direction metrics (×100)\n\n{clip_table(scores)}\n")
    if reconstruction is not None:
        md += (f"\n## Reconstruction (edited region, oracle regions, merge average)\n\n{RECON_CONVENTION}\n\n"
               f"{reconstruction_table(reconstruction)}\n\n## Lifting (3D-mask IoU)\n\n{LIFT_CONVENTION}\n\n"
               f"{lifting_table(reconstruction)}\n")
    if output is not None:
        from .output import OUTPUT_CONVENTION, output_table

        md += f"\n## The written output (for artists)\n\n{OUTPUT_CONVENTION}\n\n{output_table(output)}\n"
    paths = {"markdown": out / "bench.md", "json": out / "bench.json", "html": out / "index.html"}
    paths["markdown"].write_text(md)
    if output is not None:
        paths["json_output"] = out / "bench_output.json"
        paths["json_output"].write_text(json.dumps(output, indent=1))
    paths["json"].write_text(json.dumps([asdict(s) | {"seconds_merge_stage": s.seconds_merge_stage}
                                         for s in scores], indent=1))
    if reconstruction is not None:
        paths["json_reconstruction"] = out / "bench_reconstruction.json"
        paths["json_reconstruction"].write_text(json.dumps([asdict(s) for s in reconstruction], indent=1))
    plots = _plots(scores, out)
    figure = novel_view_figure(figure_rows or [], out)
    if figure is not None:
        plots["novel_views"] = figure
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


# ------------------------------------------------------------------ reconstruction and lifting
RECON_CONVENTION = ("Each add / replace case (and curved shapes added to bundled meshes) runs through the pipeline "
                    "with the true 2D regions and each reconstruction backend. CD inside: as above, against the "
                    "ground-truth edited mesh (outer surface: its samples with the truth's outside within "
                    "1.5 voxels, so faces buried in the mesh, which no view sees, are left out; the means and "
                    "ratios are of this one). IoU: pixels whose visible surface lies in the "
                    "region (dilated by 5 voxels), output vs ground truth, mean over novel views between the "
                    "editing views (azimuth 45/135/225/315°, elevation 15°) and from above (elevation 60°, "
                    "60°, 85°). Seconds: the reconstruction stage alone. Backends: carve (silhouette carving), fit "
                    "(the carving made as round as its silhouettes allow), gtr (the paper's GTR, with --weights-gtr; "
                    "its weights are loaded once before the first case, not counted in its seconds).")
LIFT_CONVENTION = ("M_i ∪ M_e against the true region voxelised with a 1-voxel margin: visibility lifting (the "
                   "pipeline's) and colour-coded lifting (regions painted in a preset colour, reconstructed "
                   "with the first backend, read back by a colour threshold; the paper's Sec. 3.3).")


def reconstruction_table(scores: list[ReconScore]) -> str:
    """Markdown: per case and backend, the in-region Chamfer to the ground truth (all of its surface, and
    its outer surface only), the region's IoU on novel views between the editing views and from above,
    and the reconstruction's seconds; then the means per backend and each backend's ratio to carve."""
    if not scores:
        return "No add or replace cases: nothing to reconstruct."
    lines = ["| case | reconstruct | CD to GT inside ×10³ | CD to GT outer surface ×10³ | IoU between views | "
             "IoU from above | seconds |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for s in scores:
        lines.append(f"| {s.case} | {s.reconstruct} | {s.chamfer_inside_gt_e3:.2f} | {s.chamfer_inside_outer_e3:.2f} | "
                     f"{s.iou_between:.3f} | {s.iou_above:.3f} | {s.seconds_reconstruct:.2f} |")
    backends = list(dict.fromkeys(s.reconstruct for s in scores))
    base = {s.case: s for s in scores if s.reconstruct == backends[0]}
    lines += ["", f"| reconstruct | mean CD to outer surface ×10³ | mean CD ratio to {backends[0]} | mean IoU between | "
                  "mean IoU above | cases with both IoUs above it | mean seconds |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
    for b in backends:
        group = [s for s in scores if s.reconstruct == b]
        ratio = [s.chamfer_inside_outer_e3 / base[s.case].chamfer_inside_outer_e3 for s in group
                 if s.case in base and base[s.case].chamfer_inside_outer_e3 > 0]
        better = sum(1 for s in group if s.case in base and s.iou_between > base[s.case].iou_between
                     and s.iou_above > base[s.case].iou_above)
        wins = "—" if b == backends[0] else f"{better}/{len(group)}"
        lines.append(f"| {b} | {np.mean([g.chamfer_inside_outer_e3 for g in group]):.2f} | "
                     f"{np.mean(ratio) if ratio else float('nan'):.2f} | {np.mean([g.iou_between for g in group]):.3f} | "
                     f"{np.mean([g.iou_above for g in group]):.3f} | {wins} | "
                     f"{np.mean([g.seconds_reconstruct for g in group]):.2f} |")
    return "\n".join(lines)


def lifting_table(scores: list[ReconScore]) -> str:
    """Markdown: per case, the 3D-mask IoU (M_i ∪ M_e against the true region) of visibility lifting and of
    colour-coded lifting."""
    rows = [s for s in scores if s.mask_iou_colour is not None]
    if not rows:
        return "No lifting comparison was run."
    lines = ["| case | reconstruct | visibility IoU | colour IoU | colour lifting seconds |",
             "| --- | --- | --- | --- | --- |"]
    for s in rows:
        lines.append(f"| {s.case} | {s.reconstruct} | {s.mask_iou_visibility:.3f} | {s.mask_iou_colour:.3f} | "
                     f"{s.seconds_lift_colour:.2f} |")
    lines.append(f"| mean | | {np.mean([s.mask_iou_visibility for s in rows]):.3f} | "
                 f"{np.mean([s.mask_iou_colour for s in rows]):.3f} | |")
    return "\n".join(lines)


def novel_view_figure(rows: list[tuple[str, dict[str, np.ndarray]]], out: Path,
                      titles: tuple[str, ...] = ("45°", "135°", "from above")) -> Path | None:
    """A grid of renders: one row per (label, {"rgb": (V,H,W,3)}) and one column per view; None without
    matplotlib or rows."""
    if not rows:
        return None
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    nv = rows[0][1]["rgb"].shape[0]
    fig, axes = plt.subplots(len(rows), nv, figsize=(2.2 * nv, 2.2 * len(rows)), squeeze=False)
    for i, (label, images) in enumerate(rows):
        for j in range(nv):
            ax = axes[i, j]
            ax.imshow(np.clip(images["rgb"][j], 0, 1))
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0 and j < len(titles):
                ax.set_title(titles[j], fontsize=9)
            if j == 0:
                ax.set_ylabel(label, fontsize=7)
    fig.tight_layout()
    path = out / "novel_views.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
