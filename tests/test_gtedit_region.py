"""The true region as a Mask3D (preditor3d.gtedit.region)."""

import numpy as np
import pytest
import trimesh

from preditor3d.asset import write_scene
from preditor3d.gtedit.region import lattice_samples, mesh_region_mask, region_mask
from preditor3d.types import Frame, GridSpec


def test_lattice_samples_cover_every_surface_point():
    rng = np.random.default_rng(0)
    v = rng.uniform(-0.5, 0.5, size=(30, 3))
    f = rng.integers(0, 30, size=(20, 3))
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    pts = lattice_samples(v, f, 0.02)
    m = trimesh.Trimesh(v, f, process=False)
    probe = trimesh.sample.sample_surface(m, 3000, seed=1)[0]
    from scipy.spatial import cKDTree
    assert cKDTree(pts).query(probe)[0].max() <= 0.02
    with pytest.raises(ValueError, match="spacing must be positive"):
        lattice_samples(v, f, 0.0)


def test_sphere_mask_is_filled_and_tight():
    spec = GridSpec.unit(48)
    h = spec.voxel_size
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.2)
    sphere.apply_translation([0.1, -0.05, 0.0])
    for margin in (0, 1, 2):
        mask = mesh_region_mask(sphere, spec, margin_voxels=margin)
        c = spec.flat_centers(np.arange(spec.resolution ** 3)).reshape(spec.shape + (3,))
        r = np.linalg.norm(c - [0.1, -0.05, 0.0], axis=-1)
        assert mask.data[r < 0.2 - 0.01].all()  # the whole inside, not just the shell
        outside_reach = r > 0.2 + (margin + np.sqrt(3) / 2 + 0.5) * h + 0.005
        assert not mask.data[outside_reach].any()
        # Every surface sample lies in a masked voxel.
        pts = trimesh.sample.sample_surface(sphere, 5000, seed=0)[0]
        i = spec.to_index(pts)
        assert mask.data[i[:, 0], i[:, 1], i[:, 2]].all()
    assert mesh_region_mask(sphere, spec, 2).count > mesh_region_mask(sphere, spec, 0).count


def test_shell_is_exactly_the_centres_within_reach_of_a_sample():
    """The distance-transform shortcut settles most voxels without the KD-tree: the shell must still be
    exactly its definition (every centre within reach of a lattice sample), also for a mesh that leaves
    the grid (its box clipped: the shortcut's bound does not hold there)."""
    from scipy.spatial import cKDTree

    from preditor3d.gtedit.region import _near_samples

    spec = GridSpec.unit(40)
    h = spec.voxel_size
    for shift in (0.0, 0.45):  # inside the grid; then half out of it
        torus = trimesh.creation.torus(0.25, 0.07)
        torus.apply_translation([shift, 0.03, -0.02])
        for margin in (0, 1, 3):
            reach = (margin + np.sqrt(3) / 2) * h + 0.5 * h
            pts = lattice_samples(torus.vertices, torus.faces, 0.5 * h)
            pad = int(np.ceil(reach / h)) + 1
            lo = np.clip(spec.to_index(pts.min(0)) - pad, 0, spec.resolution)
            hi = np.clip(spec.to_index(pts.max(0)) + pad + 1, 0, spec.resolution)
            got = _near_samples(pts, spec, lo, hi, reach)
            box = np.argwhere(np.ones(tuple(hi - lo), dtype=bool))
            want = (cKDTree(pts).query(spec.centers(box + lo))[0] <= reach).reshape(got.shape)
            assert np.array_equal(got, want), (shift, margin)


def test_open_surface_keeps_only_its_shell():
    spec = GridSpec.unit(32)
    quad = trimesh.Trimesh([[-0.2, 0, -0.2], [0.2, 0, -0.2], [0.2, 0, 0.2], [-0.2, 0, 0.2]], [[0, 1, 2], [0, 2, 3]])
    m = mesh_region_mask(quad, spec, margin_voxels=0)
    assert 0 < m.count < 0.05 * spec.resolution ** 3
    y = spec.centers(np.argwhere(m.data))[:, 1]
    assert np.abs(y).max() <= (np.sqrt(3) / 2 + 0.5) * spec.voxel_size + 1e-9


def test_region_mask_from_file_uses_the_frame(tmp_path):
    box = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    box.apply_translation([10.0, 0.0, 0.0])
    write_scene({"old:box": box}, tmp_path / "region.glb")
    frame = Frame(center=np.array([10.0, 0.0, 0.0]), scale=0.1)  # the box becomes [-0.1, 0.1]³
    spec = GridSpec.unit(40)
    m = region_mask(tmp_path / "region.glb", spec, frame, margin_voxels=0)
    pts = spec.centers(np.argwhere(m.data))
    assert np.abs(pts).max() <= 0.1 + spec.voxel_size
    i, j, k = spec.to_index(np.zeros((1, 3)))[0]
    assert m.data[i, j, k]  # the inside is filled
    with pytest.raises(ValueError, match="frame is required"):
        region_mask(tmp_path / "region.glb", spec)
    with pytest.raises(ValueError, match="does not exist"):
        region_mask(tmp_path / "nothing.glb", spec, frame)
    with pytest.raises(ValueError, match="margin_voxels"):
        mesh_region_mask(box, spec, margin_voxels=-1)
