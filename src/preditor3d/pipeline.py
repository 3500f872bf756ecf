"""The whole method in one screen: mesh + user masks + (edited views | prompts) → edited mesh.

Each numbered step is one stage, callable on its own; this module only wires values between them and
times each step. It reads no files and parses no arguments (the CLI and the app do that).
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import trimesh
from tqdm.auto import tqdm

from .asset import Asset
from .cameras import four_view_rig
from .edit2d import Editor
from .extract import assemble
from .fields import from_mesh
from .lift import lift, lift_geometry_change
from .merge import MergeConfig, merge, written
from .reconstruct import CarveReconstructor, Reconstructor
from .render import render
from ._signals import check_interrupted
from .segment import ChangeDetector, RegionDetector
from .segment.change import check_masks
from .types import Field, GridSpec, Mask3D, Regions2D, Views

DEFAULT_RESOLUTION = 128


@dataclass(frozen=True)
class EditConfig:
    """Options of the core pipeline (the CLI's ``edit`` flags map onto these)."""

    resolution: int = DEFAULT_RESOLUTION
    """A: voxels per side of the grid that holds the fields (64, 128 or 256)."""
    merge: MergeConfig = field(default_factory=MergeConfig)
    """Alg. 1's mode, dilation d and θ."""
    keep_original: bool = True
    """Keep the input's own triangles, exactly, wherever the merged field equals the original."""
    size: int = 256
    """Pixels per side of the 4 views."""
    progress: bool = True
    """Show a progress bar over the stages."""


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
             source: str = "", target: str = "", original_views: Views | None = None) -> EditResult:
    """Run the method on ``asset`` with the user's masks (4,H,W) and an editor for the 2D step."""
    detector = detector or ChangeDetector()
    reconstructor = reconstructor or CarveReconstructor()
    steps = ("render", "edit 2D", "regions 2D", "field", "reconstruct", "lift", "merge", "extract")
    # disable=None: no bar where stderr is not a terminal (logs, pipes), so errors stay one line there
    with tqdm(total=len(steps), disable=None if config.progress else True, leave=False, unit="stage") as bar:
        clock = _Clock(bar)
        # 1. Render the original into the 4 views (MVDream's rig)
        with clock("render"):
            views_i = original_views or render_views(asset, config.size)
        masks = check_masks(user_masks, views_i, "user masks")
        if not masks.any():
            raise ValueError("all user masks are empty: paint the region to edit")
        # 2. Synchronized multi-view edit (or the user's own edited images)
        with clock("edit 2D"):
            views_e = editor.edit(views_i, masks, source, target)
        # 3. Intended regions in 2D: what went away (original) and what came (edited)
        with clock("regions 2D"):
            regions = detector.detect(views_i, views_e, masks, source, target)
        # 4. The exact field of the original mesh, Field_i
        with clock("field"):
            spec = GridSpec.unit(config.resolution)
            field_i = from_mesh(asset, spec)
        # 5. The edited object's field, Field_e
        with clock("reconstruct"):
            field_e = reconstructor.reconstruct(views_e, views_i, field_i, masks)
        # 6. Lift the 2D regions to 3D masks M_i (on Field_i) and M_e (on Field_e)
        with clock("lift"):
            m_i = lift(field_i, regions.original, views_i.rig, depth=views_i.depth)
            m_e = lift(field_e, regions.edited, views_i.rig, depth=views_i.depth if field_e is field_i else None)
            m_i, m_e = lift_geometry_change(field_i, field_e, regions.original, regions.edited, views_i.rig,
                                            m_i, m_e)
        # 7. Merge (Alg. 1)
        with clock("merge"):
            merged = merge(field_i, field_e, m_i, m_e, config.merge)
        # 8. Decode the mesh; keep the original triangles where nothing changed
        with clock("extract"):
            keep = config.keep_original and config.merge.mode != "none"
            meshes, decoded = assemble(asset, merged, field_i, keep_original=keep,
                                       where=written(m_i, m_e, config.merge))
    return EditResult(meshes, views_i, views_e, regions, field_i, field_e, m_i, m_e, merged, decoded,
                      clock.timings)
