"""Ground-truth edits on real meshes with named parts, for tests and ``bench``.

:func:`make_case` takes a mesh whose scene graph names its parts and makes an edit whose changed region
is known exactly — *replace* a part by a flat-coloured primitive, *remove* a part, *recolour* a part,
or *add* a small object touching the mesh — then renders both meshes in the original's frame with the
original's rig, brushes rough user masks, and disturbs the edited views the way a diffusion model does
outside the true region. :func:`region_mask` voxelises the true region for 3D scoring; :func:`load_case`
reads a case back; :func:`make_cases` writes the standard set over the bundled meshes.

Case folder layout (contract; ``LAYOUT`` in :mod:`.cases`)::

    case.json              format "preditor3d-gtedit-v1"; kind; mesh (source file name); subject;
                           part (the edited group, null for add); old_parts / new_parts (node names of the
                           region's parts in original.glb / edited.glb); source_prompt, target_prompt,
                           instruction; seed; size; rig; views; frame (the original's Frame: unit =
                           (x − center)·scale); edit (kind-specific: shape, colour name and stored sRGB,
                           colour gap, silhouette IoU, placement); region (bbox_unit [lo, hi] in the unit
                           frame, faces, visible pixels per view); masks (dilation per view); disturbance
                           (amplitude, σ, speckles per view, clearance); files (this layout)
    original.glb           the input as a GLB of its flattened parts, in the input's own frame (node
                           names = part names); everything is scored against this file
    edited.glb             the ground-truth edited mesh, same frame; untouched parts bit-identical
    region.glb             the true region as meshes, same frame: nodes "old:<name>" (removed, replaced
                           or recoloured geometry) and "new:<name>" (replacement or added geometry)
    views/original/        renders of original.glb (views-folder contract: view_k.png + cameras.json
                           with the original's frame), four-view rig framed to the original
    views/edited/          renders of edited.glb in the ORIGINAL's frame and rig, with collateral damage
                           (what a 2D editor would return); alpha untouched
    views/edited_clean/    the same renders without damage
    masks/                 rough user masks, one grey PNG per view (> 127 inside); empty only where the
                           region is invisible in that view
    regions/original/      exact 2D true region on the original views (pixels showing old_parts)
    regions/edited/        exact 2D true region on the edited views (pixels showing new_parts; all
                           empty for a remove)

Pixels outside regions/original ∪ regions/edited are the same in views/original and
views/edited_clean (same untouched triangles, same rays); views/edited differs from views/edited_clean
only inside masks, on the object, farther than 3 px from that union.
"""

from __future__ import annotations

from .cases import (BUNDLED, DEFAULT_MESHES, KINDS, LAYOUT, Case, CaseInfo, bundled_mesh, case_plan, load_case,
                    make_case, make_cases, region_mask)

__all__ = ["make_case", "make_cases", "case_plan", "load_case", "region_mask", "bundled_mesh", "Case", "CaseInfo",
           "BUNDLED", "DEFAULT_MESHES", "KINDS", "LAYOUT"]
