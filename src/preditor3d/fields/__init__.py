"""Stage 4a: the exact field of the original mesh, Field_i (truncated signed distance + colour).

Three layers, each usable on its own:

* :mod:`.queries` — exact queries on a triangle mesh (closest points, ray-crossing counts);
* :mod:`.grid` — grid helpers (bounding boxes, local dilation, border components, trilinear sampling);
* :mod:`.mesh` — the field of a mesh, computed on the narrow band only (:func:`band_field`, sparse) and
  expanded for the later stages (:func:`from_mesh`); :mod:`.cache` keeps it on disk per mesh and grid.
"""

from __future__ import annotations

from .grid import bounding_box, dilate_cube, dilate_local, exterior_of, trilinear
from .mesh import DEFAULT_TRUNC_VOXELS, BandField, band_field, enclosed_outside, from_mesh
from .queries import (MeshQuery, SurfaceSamples, closest_on_mesh, closest_point_on_triangles, crossing_counts,
                      face_normals, lattice_samples, surface_samples, winding_numbers)

__all__ = ["DEFAULT_TRUNC_VOXELS", "BandField", "MeshQuery", "SurfaceSamples", "band_field", "bounding_box",
           "closest_on_mesh", "closest_point_on_triangles", "crossing_counts", "dilate_cube", "dilate_local",
           "enclosed_outside", "exterior_of", "face_normals", "from_mesh", "lattice_samples", "surface_samples",
           "trilinear", "winding_numbers"]
