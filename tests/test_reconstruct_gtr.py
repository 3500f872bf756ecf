"""GTR: the official layout (meta device), our rig → GTR's cameras, views → triplanes → grid → Field on a tiny
random GTR of the real architecture, the missing-weights error and a damaged checkpoint."""

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from preditor3d.cameras import four_view_rig  # noqa: E402
from preditor3d.reconstruct.gtr import GTRReconstructor  # noqa: E402
from preditor3d.reconstruct.gtr.cameras import GTR_CAMERA_DISTANCE, MAX_SCALE, gtr_cameras, gtr_inputs  # noqa: E402
from preditor3d.reconstruct.gtr.loading import CKPT_FILE, build, load_gtr, preflight  # noqa: E402
from preditor3d.reconstruct.gtr.model import GTRConfig  # noqa: E402
from preditor3d.reconstruct.gtr.reconstructor import (GTRField, GTRReconstructConfig, TriplaneVolume,  # noqa: E402
                                                      density_to_sdf, field_from_volume)
from preditor3d.types import Field, GridSpec, Views  # noqa: E402
from preditor3d.weights import DamagedWeightsError, MissingWeightsError  # noqa: E402

torch.set_num_threads(1)
MANIFEST = Path(__file__).parent / "data" / "gtr-generator-and-field.json"
TINY = GTRConfig(plane_resolution=4, out_channels=8, model_channels=32, num_layers=2, num_heads=2, head_channels=16,
                 upsample_factor=4, field_width=16, image_size=64)


@pytest.fixture(autouse=True)
def empty_weight_locations(tmp_path, monkeypatch):
    monkeypatch.delenv("PREDITOR3D_WEIGHTS", raising=False)
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "empty-hf-cache"))


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return build(TINY)


@pytest.fixture(scope="module")
def views():
    rng = np.random.default_rng(1)
    rig = four_view_rig(size=32)
    yy, xx = np.mgrid[:32, :32]
    disc = ((yy - 16) ** 2 + (xx - 16) ** 2 < 100).astype(np.float32)
    rgb = np.where(disc[None, ..., None] > 0, rng.random((4, 32, 32, 3), dtype=np.float32), 1.0)
    return Views(rgb=rgb.astype(np.float32), alpha=np.repeat(disc[None], 4, axis=0), rig=rig)


def tiny_level(tiny, views, spec):
    """A density level at which the tiny random GTR has a surface on ``spec`` (its median density)."""
    rec = GTRReconstructor(generator=tiny[0], field=tiny[1])
    vol, _ = rec.volume(views)
    box = tuple(slice(0, spec.resolution) for _ in range(3))
    pts = vol.points(spec, box)
    rho = vol.decode(vol.features_at(pts), pts, "density")
    return float(np.median(rho[rho > 0]))  # (0 outside GTR's box)


def test_full_size_state_dicts_are_the_official_layout():
    generator, field = build(device="meta")
    official = json.loads(MANIFEST.read_text())
    gen = {k: list(v.shape) for k, v in generator.state_dict().items()}
    fld = {k: list(v.shape) for k, v in field.state_dict().items()}
    assert list(gen) == list(official["generator"]) and gen == official["generator"]  # names, order, shapes
    assert list(fld) == list(official["fields"]) and fld == official["fields"]
    assert len(gen) == 320 and len(fld) == 15
    assert sum(p.numel() for p in generator.parameters()) == 411_392_512


def test_cameras_sit_at_gtr_distance_in_opencv_axes_and_rays_hit_projected_points():
    rig = four_view_rig(size=48)
    cams = gtr_cameras(rig, size=512)
    np.testing.assert_allclose(np.linalg.norm(cams.poses[:, :3, 3], axis=1), GTR_CAMERA_DISTANCE)
    close = four_view_rig(radius=0.4, size=48)  # a small object framed closely: the cube stays in GTR's box
    assert gtr_cameras(close).scale == MAX_SCALE and 0.5 * MAX_SCALE < 1.0
    # +Z (OpenCV forward) looks at the origin, +Y points down the image (against world up)
    fwd = cams.poses[:, :3, 2]
    np.testing.assert_allclose(fwd, -cams.poses[:, :3, 3] / GTR_CAMERA_DISTANCE, atol=1e-12)
    assert np.all(cams.poses[:, 1, 1] < 0)
    np.testing.assert_allclose(cams.intrinsics[:, 2:], 256.0)
    # a world point our camera sees at pixel (i, j) of 48² lies on GTR's ray through the same spot of 512²
    o, d = cams.rays()
    cam = rig.cameras[1]
    p = np.array([[0.2, -0.1, 0.3]])
    (u, v), = cam.project(p)[0]
    i, j = int(v * 512 / 48), int(u * 512 / 48)
    q = p[0] * cams.scale
    ray_o, ray_d = o[1, i, j], d[1, i, j]
    off = (q - ray_o) - ((q - ray_o) @ ray_d) * ray_d
    assert np.linalg.norm(off) < 2 * np.linalg.norm(q - ray_o) * (1.0 / cams.intrinsics[1, 0])  # within a pixel


def test_input_is_rgb_direction_moment_mask(views):
    x, cams = gtr_inputs(views, size=64)
    assert x.shape == (4, 10, 64, 64) and x.dtype == np.float32
    d, m = x[:, 3:6], x[:, 6:9]
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose((d * m).sum(axis=1), 0.0, atol=1e-5)  # the moment is orthogonal to the ray
    o = cams.poses[:, :3, 3][:, :, None, None]
    np.testing.assert_allclose(m, np.cross(d, np.broadcast_to(o, d.shape), axis=1), atol=1e-5)  # d × o
    np.testing.assert_allclose(x[:, 9] * 255, np.rint(x[:, 9] * 255), atol=1e-3)  # 8-bit, as GTR's loader
    assert x[:, 9].max() == 1.0 and x[:, 9].min() == 0.0
    assert np.all(x[:, :3][:, :, 0, 0] == 1.0)  # the corner is background: white


def test_views_to_triplanes_to_grid_to_field(tiny, views):
    spec = GridSpec.unit(20)
    level = tiny_level(tiny, views, spec)
    rec = GTRReconstructor(generator=tiny[0], field=tiny[1], config=GTRReconstructConfig(level=level))
    planes, _ = rec.triplanes(views)
    assert planes.shape == (3, TINY.out_channels, TINY.plane_size, TINY.plane_size)
    fld = rec.reconstruct_views(views, spec)
    assert isinstance(fld, GTRField) and isinstance(fld, Field) and fld.sdf.shape == spec.shape
    assert np.all(np.abs(fld.sdf) <= fld.trunc) and 0.2 < (fld.sdf < 0).mean() < 0.8
    band = np.abs(fld.sdf) < fld.trunc
    assert band.any() and np.all((fld.color[band] >= 0) & (fld.color[band] <= 1))
    # V sampled from the triplanes: 3 planes × C channels per voxel, any box equals the whole grid's
    box = (slice(3, 9), slice(0, 20), slice(11, 14))
    sub = fld.features_in(box)
    assert sub.shape == (6, 20, 3, 3 * TINY.out_channels)
    np.testing.assert_array_equal(sub, fld.features[box])
    # decoding V reproduces the field: inside exactly where GTR's density exceeds the level
    pts = fld.volume.points(spec, box)
    rho = fld.volume.decode(sub.reshape(len(pts), -1), pts, "density").reshape(sub.shape[:3])
    np.testing.assert_array_equal(fld.sdf[box] < 0, rho > level)
    # and a box decodes as the whole grid does
    s, c = fld.volume.decode_box(spec, box, fld.trunc)
    np.testing.assert_allclose(s, fld.sdf[box], atol=1e-6)


def test_protocol_reconstructs_the_edited_views_on_the_originals_grid(tiny, views):
    spec = GridSpec.unit(16)
    original = Field(spec, np.full(spec.shape, 0.1, np.float32), np.ones(spec.shape + (3,), np.float32), 0.1)
    rec = GTRReconstructor(generator=tiny[0], field=tiny[1])
    out = rec.reconstruct(views, views, original, np.zeros((4, 32, 32), bool))
    assert out.spec == spec
    with pytest.raises(ValueError, match="edited views are"):
        small = Views(views.rgb[:, :16, :16], views.alpha[:, :16, :16], four_view_rig(size=16))
        rec.reconstruct(small, views, original, np.zeros((4, 32, 32), bool))


def test_density_to_sdf_is_a_distance_near_a_planar_level_set():
    h = 0.05
    x = (np.arange(20) + 0.5) * h
    rho = np.broadcast_to((4.0 * x)[:, None, None], (20, 20, 20))  # level 2 at x = 0.5, |∇ρ| = 4
    sdf = density_to_sdf(rho, 2.0, h, trunc=0.1)
    np.testing.assert_allclose(sdf[8:12, 5, 5], np.clip(0.5 - x[8:12], -0.1, 0.1), atol=1e-6)
    assert sdf.max() == np.float32(0.1) and sdf.min() == np.float32(-0.1)


def test_missing_weights_name_repository_licence_and_flag_in_one_line(views):
    with pytest.raises(MissingWeightsError) as err:
        GTRReconstructor().reconstruct_views(views, GridSpec.unit(16))
    msg = str(err.value)
    assert "\n" not in msg and "snap-research/gtr" in msg and "non-commercial" in msg and "--weights-gtr" in msg
    with pytest.raises(MissingWeightsError, match="nowhere"):
        preflight("/nowhere/ckpt-folder")
    with pytest.raises(MissingWeightsError, match="--weights-gtr"):
        GTRReconstructor.from_options(device="cpu")  # checked when built, before any work


def _save(path, generator, field, wrap=True):
    state = {"generator": generator.state_dict(), "field": field.state_dict()}
    torch.save({"pipeline": state, "scalers": {"scale": 2048.0}} if wrap else state, path)


def test_released_layout_loads_strictly_and_reproduces_the_model(tiny, views, tmp_path):
    folder = tmp_path / "gtr"
    folder.mkdir()
    _save(folder / CKPT_FILE, *tiny)
    assert preflight(folder) == folder / CKPT_FILE
    generator, field = load_gtr(folder, config=TINY)
    a = GTRReconstructor(generator=tiny[0], field=tiny[1]).triplanes(views)[0]
    b = GTRReconstructor(generator=generator, field=field).triplanes(views)[0]
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    flat = tmp_path / "flat.pth"
    _save(flat, *tiny, wrap=False)  # generator/field at the top level are read too
    load_gtr(flat, config=TINY)


def test_damaged_checkpoints_fail_in_one_line_naming_the_file(tiny, tmp_path):
    good = tmp_path / "good.pth"
    _save(good, *tiny)
    cut = tmp_path / "cut" / CKPT_FILE
    cut.parent.mkdir()
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(DamagedWeightsError) as err:
        preflight(cut.parent)
    assert str(cut) in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(DamagedWeightsError, match="does not hold GTR's generator"):
        load_gtr(good)  # the tiny file is not the release's architecture
    other = tmp_path / "other.pth"
    torch.save({"model": {"w": torch.zeros(2)}}, other)
    with pytest.raises(DamagedWeightsError, match="not GTR's checkpoint"):
        load_gtr(other, config=TINY)
    g, f = build(replace(TINY, field_width=8))
    wrong = tmp_path / "wrong.pth"
    _save(wrong, tiny[0], f)
    with pytest.raises(DamagedWeightsError, match=r"field \(BaseNeRF\).*other shapes"):
        load_gtr(wrong, config=TINY)


def test_preflight_imports_no_torch(tiny, tmp_path):
    _save(tmp_path / CKPT_FILE, *tiny)
    code = ("import sys; from preditor3d.reconstruct.gtr.loading import preflight; preflight(sys.argv[1]); "
            "import preditor3d.reconstruct.gtr; print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_volume_outside_gtr_box_is_empty(tiny, views):
    rec = GTRReconstructor(generator=tiny[0], field=tiny[1])
    vol, _ = rec.volume(views)
    assert isinstance(vol, TriplaneVolume)
    pts = np.array([[1.5, 0, 0], [0, -1.01, 0], [0.2, 0.1, 0.0]], np.float32)
    rho = vol.decode(vol.features_at(pts), pts, "density")
    assert rho[0] == 0 and rho[1] == 0 and rho[2] > 0
    spec = GridSpec.unit(12)  # its padding reaches past ±1 once scaled: still decodes, empty there
    fld = field_from_volume(replace(vol, level=1e-3), spec, trunc=0.1)
    assert fld.sdf[0, 0, 0] > 0


def test_texture_refinement_fits_the_views_and_keeps_the_geometry(tiny, views):
    from preditor3d.reconstruct.gtr.refine import refine_planes, refine_texture, surface_points

    spec = GridSpec.unit(20)
    level = tiny_level(tiny, views, spec)
    rec = GTRReconstructor(generator=tiny[0], field=tiny[1], config=GTRReconstructConfig(level=level))
    fld = rec.reconstruct_views(views, spec)
    pts, hit = surface_points(fld, views)
    assert hit.any() and np.all(np.isnan(pts[~hit]))
    # a texture the planes can reach: GTR's colours of perturbed planes at the surface points, white elsewhere
    g = torch.Generator().manual_seed(3)
    other = fld.volume.planes + 0.5 * torch.randn(fld.volume.planes.shape, generator=g)
    target = np.ones(views.rgb.shape, np.float32)
    with torch.no_grad():
        p = torch.from_numpy((pts[hit] * fld.volume.scale).astype(np.float32))
        target[hit] = tiny[1].field.color(tiny[1].sample(other, p)).numpy()
    _, losses = refine_planes(fld.volume, pts, hit, target, steps=20)
    assert losses[-1] < 0.5 * losses[0]
    assert all(p.requires_grad for p in tiny[1].parameters())  # the decoders are left as they were
    out = refine_texture(fld, views, steps=5)
    np.testing.assert_array_equal(out.sdf, fld.sdf)
    band = np.abs(fld.sdf) < fld.trunc
    np.testing.assert_array_equal(out.color[~band], fld.color[~band])
    assert not np.array_equal(out.color[band], fld.color[band])
    refined = GTRReconstructor(generator=tiny[0], field=tiny[1],
                               config=GTRReconstructConfig(level=level, refine_texture=True, refine_steps=3))
    assert "texture_planes" in refined.reconstruct_views(views, spec).cache


def test_runs_as_the_pipelines_reconstructor(tiny):
    """The real pipeline with the tiny GTR as Field_e's reconstructor: a mesh comes out, in seconds."""
    from conftest import DUCK
    from preditor3d.asset import load_asset
    from preditor3d.edit2d import ProvidedEditor
    from preditor3d.pipeline import EditConfig, render_views, run_edit

    asset = load_asset(DUCK)
    views = render_views(asset, 32)
    masks = np.zeros((4, 32, 32), bool)
    masks[:, 4:14, 10:22] = True
    spec = GridSpec.unit(24)
    level = tiny_level(tiny, views, spec)
    rec = GTRReconstructor(generator=tiny[0], field=tiny[1], config=GTRReconstructConfig(level=level))
    out = run_edit(asset, masks, ProvidedEditor(views), reconstructor=rec, original_views=views,
                   config=EditConfig(resolution=24, size=32, progress=False, cache=False))
    assert isinstance(out.field_e, GTRField) and out.field_e.spec == spec
    assert sum(len(m.faces) for m in out.meshes.values()) > 0
