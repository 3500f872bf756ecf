"""``preditor3d demo``: the whole core pipeline, offline, on a bundled real mesh and a ground-truth edit.

Writes ``edited.glb``, pictures of the 4 views before / edited in 2D / after (the output mesh rendered
again), the user masks, and ``index.html`` that shows them with the per-stage seconds.
"""

from __future__ import annotations

import html
import json
import time
from pathlib import Path

import numpy as np
from PIL import Image

from .asset import Part, asset_from_parts, load_asset
from .document import write_result
from .edit2d import ProvidedEditor
from .pipeline import DEFAULT_RESOLUTION, EditConfig, run_edit
from .render import render
from .viewsio import to_uint8

DEMO_MESH = "character"
DEMO_KIND = "replace"
#: What the demo writes into its folder (besides the case folder ``case/``).
DEMO_FILES = ("edited.glb", "before.png", "masks.png", "edited_views.png", "after.png", "summary.json",
              "index.html")


def strip(views_rgb: np.ndarray, overlay: np.ndarray | None = None) -> np.ndarray:
    """The 4 views side by side as one uint8 image; ``overlay`` (N,H,W) tints masked pixels red."""
    rgb = views_rgb.copy()
    if overlay is not None:
        tint = np.array([1.0, 0.2, 0.2], dtype=np.float32)
        rgb[overlay] = 0.5 * rgb[overlay] + 0.5 * tint
    return to_uint8(np.concatenate(list(rgb), axis=1))


def run_demo(out: Path, resolution: int | None = None, mesh: str = DEMO_MESH, kind: str = DEMO_KIND,
             seed: int = 0) -> Path:
    """Make the ground-truth case, edit, render before/after and write the HTML page; returns its path."""
    from .gtedit import bundled_mesh, load_case, make_case

    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)  # commands pass a staging folder (preditor3d.safeio)
    case_dir = out / "case"
    make_case(bundled_mesh(mesh), kind, case_dir, seed=seed)
    case = load_case(case_dir)
    asset = load_asset(case.original_path)
    edited_views = case.edited_views()
    original_views = render(asset, edited_views.rig)
    masks = case.user_masks()
    config = EditConfig(resolution=resolution or DEFAULT_RESOLUTION)
    result = run_edit(asset, masks, ProvidedEditor(edited_views), config=config,
                      source=case.info.source_prompt, target=case.info.target_prompt,
                      original_views=original_views)
    glb = out / "edited.glb"
    write_result(asset, result.meshes, glb)
    after = render(asset_from_parts([Part(k, m) for k, m in result.meshes.items()], frame=asset.frame),
                   original_views.rig)
    pictures = {
        "before.png": strip(original_views.rgb),
        "masks.png": strip(original_views.rgb, masks),
        "edited_views.png": strip(edited_views.rgb),
        "after.png": strip(after.rgb),
    }
    for name, img in pictures.items():
        Image.fromarray(img).save(out / name)
    total = time.perf_counter() - t0
    summary = {"case": case.info.data, "seconds": {k: round(v, 3) for k, v in result.timings.items()},
               "seconds_demo_total": round(total, 2), "resolution": config.resolution}
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    page = out / "index.html"
    page.write_text(_html(case, summary))
    return page


def _html(case, summary: dict) -> str:
    rows = "".join(f"<tr><td>{html.escape(k)}</td><td>{v:.2f} s</td></tr>" for k, v in summary["seconds"].items())
    figs = [("Before: the input mesh in the 4 editing views", "before.png"),
            ("The user's rough masks (red)", "masks.png"),
            ("The 2D edit (ground truth, with mild collateral damage inside the masks)", "edited_views.png"),
            ("After: the edited mesh, rendered again", "after.png")]
    body = "".join(f"<figure><img src='{src}' alt='{html.escape(cap)}'><figcaption>{html.escape(cap)}"
                   f"</figcaption></figure>" for cap, src in figs)
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>preditor3d demo</title>
<style>body{{font-family:system-ui,sans-serif;margin:2em;max-width:1100px}}img{{width:100%;border:1px solid #ddd}}
figure{{margin:1.5em 0}}td{{padding:2px 12px}}</style></head><body>
<h1>preditor3d demo</h1>
<p>Edit: <b>{html.escape(case.info.kind)}</b> of <b>{html.escape(str(case.info.part or 'a new object'))}</b>
 — “{html.escape(case.info.source_prompt)}” → “{html.escape(case.info.target_prompt)}”. Output: <a href="edited.glb">edited.glb</a>
 (grid {summary['resolution']}³, {summary['seconds_demo_total']:.1f} s in all).</p>
{body}
<h2>Seconds per stage</h2><table>{rows}</table>
</body></html>
"""
