"""The whole method in one screen: mesh + user masks + (edited views | prompts) → edited mesh.

Each numbered step is one stage, callable on its own; this module only wires values between them and
times each step. It reads no files and parses no arguments (the CLI and the app do that).
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, replace

import numpy as np
import trimesh
from tqdm.auto import tqdm

from .asset import Asset
from .cameras import four_view_rig
from .edit2d import Editor
from .extract import assemble
from .fields.cache import cached_field
from .lift import grow_regions, lift, lift_region
from .lift.pieces import MeshPieces, with_pieces
from .lift.colour import lift_colour
from .config import DEFAULT_RESOLUTION, EditConfig  # noqa: F401 - re-exported
from .merge import merge
from .merge.features import merge_features
from .reconstruct import RECONSTRUCTORS, Reconstructor
from .render import render
from ._signals import check_interrupted
from .segment import ChangeDetector, RegionDetector
from .region3d import Region3D
from .types import Field, GridSpec, Mask3D, Regions2D, UserMasks, Views

@dataclass
class EditResult:
    """Everything the pipeline made, with per-stage seconds."""

    meshes: dict[str, trimesh.Trimesh]
    original_views: Views
    edited_views: Views
    regions: Regions2D
    field_i: Field
    field_e: Field
    m_i: Mask3D
    m_e: Mask3D
    merged: Field
    decoded_region: Mask3D
    timings: dict[str, float]


class _Clock:
    def __init__(self, bar) -> None:
        self.timings: dict[str, float] = {}
        self.bar = bar

    @contextmanager
    def __call__(self, name: str):
        check_interrupted()  # a Ctrl-C that something swallowed still stops the run between stages
        self.bar.set_description(name)
        t = time.perf_counter()
        yield
        self.timings[name] = time.perf_counter() - t
        self.bar.update(1)


def render_views(asset: Asset, size: int = 256) -> Views:
    """Step 1: the 4 MVDream views of the asset."""
    return render(asset, four_view_rig(asset.radius, size))


def run_edit(asset: Asset, user_masks: np.ndarray, editor: Editor, detector: RegionDetector | None = None,
             reconstructor: Reconstructor | None = None, config: EditConfig = EditConfig(),
             source: str = "", target: str = "", original_views: Views | None = None,
             region: "Region3D | None" = None) -> EditResult:
    """Run the method on ``asset`` with the user's masks (4,H,W) and an editor for the 2D step. With a 3D
    ``region`` (:mod:`preditor3d.region3d`) M_i, M_e and the merged field are clipped to it: outside it
    the output is the input's own triangles."""
    if region is not None:
        region.check_run(config)
    detector = detector or ChangeDetector()
    reconstructor = reconstructor or RECONSTRUCTORS.create(config.reconstruct)
    if config.merge_space == "features" and not hasattr(reconstructor, "reconstruct_views"):
        raise ValueError("--merge-space features needs a reconstructor with feature grids (--reconstruct gtr)")
    steps = ("render", "edit 2D", "regions 2D", "field", "reconstruct", "lift", "merge", "extract")
    # disable=None: no bar where stderr is not a terminal (logs, pipes), so errors stay one line there
    with tqdm(total=len(steps), disable=None if config.progress else True, leave=False, unit="stage") as bar:
        clock = _Clock(bar)
        # 1. Render the original into the 4 views (MVDream's rig)
        with clock("render"):
            views_i = original_views or render_views(asset, config.size)
        masks = UserMasks.of(user_masks, views_i)  # validated here, once; every stage takes it as it is
        # 2. Synchronized multi-view edit (or the user's own edited images)
        with clock("edit 2D"):
            views_e = editor.edit(views_i, masks, source, target)
            views_i.check_matches(views_e)
        # 3. Intended regions in 2D: what went away (original) and what came (edited)
        with clock("regions 2D"):
            regions = detector.detect(views_i, views_e, masks, source, target)
        # 4. The exact field of the original mesh, Field_i (from the on-disk cache when it holds it)
        with clock("field"):
            spec = GridSpec.unit(config.resolution)
            field_i = cached_field(asset, spec, use_cache=config.cache)
        # 5. The edited object's field, Field_e, told what goes away (M_i lifted on Field_i)
        with clock("reconstruct"):
            pieces = MeshPieces.of(asset, views_i) if regions.original.any() or regions.edited.any() else None
            went = lift_region(field_i, regions.original, views_i.rig, depth=views_i.depth)
            # ...and the hidden rest of the mesh pieces that go away (the far side of a replaced wheel)
            told = with_pieces(went, pieces, grow_regions(regions.original), gone_from=views_e.silhouette)
            field_e = reconstructor.reconstruct(views_e, views_i, field_i, masks, removed=told)
        # 6. Lift the 2D regions to 3D masks M_i (on Field_i) and M_e (on Field_e)
        with clock("lift"):
            if config.lift == "colour":  # the paper's: regions painted, reconstructed, read back by colour
                m_i, m_e = lift_colour(field_i, field_e, regions, views_i, views_e, reconstructor, masks)
            else:
                m_i, m_e = lift(field_i, field_e, regions, views_i.rig, depth=views_i.depth, m_i=went, pieces=pieces)
            if region is not None:
                m_i, m_e = region.clip_masks(m_i, m_e)
        # 7. Merge (Alg. 1): of the decoded fields, or of GTR's feature grids (V_i from the original views)
        with clock("merge"):
            v_i = reconstructor.reconstruct_views(views_i, spec) if config.merge_space == "features" else None
            merged, written = _merged(field_i, field_e, m_i, m_e, config, region, v_i)
        # 8. Decode the mesh; keep the original triangles where nothing changed
        with clock("extract"):
            meshes, decoded = _decoded(asset, merged, written, field_i, config)
    return EditResult(meshes, views_i, views_e, regions, field_i, field_e, m_i, m_e, merged, decoded,
                      clock.timings)


def remerge(asset: Asset, run: EditResult, config: EditConfig, region: "Region3D | None" = None) -> EditResult:
    """Steps 7 and 8 again on an earlier run's fields and masks, with ``config``'s merge (of the decoded
    fields): a comparison of merge modes without rendering, reconstructing and lifting each time. The
    earlier steps' seconds are the run's."""
    if config.merge_space != "fields":
        raise ValueError("remerge merges decoded fields; a feature-space merge needs run_edit")
    clock = _Clock(tqdm(total=2, disable=True))
    with clock("merge"):
        merged, written = _merged(run.field_i, run.field_e, run.m_i, run.m_e, config, region)
    with clock("extract"):
        meshes, decoded = _decoded(asset, merged, written, run.field_i, config)
    return replace(run, meshes=meshes, merged=merged, decoded_region=decoded, timings={**run.timings, **clock.timings})


def _merged(field_i: Field, field_e: Field, m_i: Mask3D, m_e: Mask3D, config: EditConfig,
            region: "Region3D | None", v_i=None) -> tuple[Field, Mask3D]:
    """Step 7: the merged field and the voxels it wrote (clipped to a 3D region when there is one)."""
    if v_i is not None:
        merged, written = merge_features(v_i, field_e, m_i, m_e, config.merge)
    else:
        merged, written = merge(field_i, field_e, m_i, m_e, config.merge)
    if region is not None:
        merged, written = region.clip_merged(merged, written, field_i)
    return merged, written


def _decoded(asset: Asset, merged: Field, written: Mask3D, field_i: Field, config: EditConfig):
    """Step 8: the output's meshes and the region decoded from the merged field."""
    keep = config.keep_original and config.merge.mode != "none"
    return assemble(asset, merged, field_i, keep_original=keep, where=written.data, config=config.extract)
