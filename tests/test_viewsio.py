"""Views and masks on disk (contract): round trips, layouts, and one-line errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from preditor3d.cameras import CONVENTION, four_view_rig, orbit_rig
from preditor3d.render import render
from preditor3d.types import Frame, Views
from preditor3d.viewsio import (ViewsError, alpha_from_white, read_cameras, read_masks, read_views, to_uint8,
                                write_masks, write_views)


@pytest.fixture(scope="module")
def views(hat_assets) -> Views:
    asset, _ = hat_assets
    return render(asset, four_view_rig(asset.radius, 64))


def one_line(e: pytest.ExceptionInfo) -> str:
    msg = str(e.value)
    assert msg and "\n" not in msg
    return msg


def test_write_read_round_trip(views, hat_assets, tmp_path):
    asset, _ = hat_assets
    folder = write_views(views, tmp_path / "views", asset.frame)
    assert sorted(p.name for p in folder.iterdir()) == ["cameras.json", "view_0.png", "view_1.png",
                                                       "view_2.png", "view_3.png"]
    for k in range(4):
        img = Image.open(folder / f"view_{k}.png")
        assert img.mode == "RGBA" and img.size == (64, 64)
        arr = np.asarray(img)
        assert (arr[..., :3][arr[..., 3] == 0] == 255).all()  # white where alpha is 0
    back = read_views(folder)
    np.testing.assert_array_equal(back.rgb, to_uint8(views.rgb) / np.float32(255))
    np.testing.assert_array_equal(back.alpha, views.alpha)
    assert back.rgb.dtype == np.float32 and back.alpha.dtype == np.float32
    assert back.depth is None and back.face_id is None
    for a, b in zip(views.rig, back.rig):
        np.testing.assert_array_equal(a.c2w, b.c2w)
        assert (a.fov, a.distance, a.width, a.height) == (b.fov, b.distance, b.width, b.height)
    rig, frame = read_cameras(folder)
    np.testing.assert_array_equal(frame.center, asset.frame.center)
    assert frame.scale == asset.frame.scale
    meta = json.loads((folder / "cameras.json").read_text())
    assert meta["convention"] == CONVENTION and meta["width"] == meta["height"] == 64
    assert [v["name"] for v in meta["views"]] == ["view_0", "view_1", "view_2", "view_3"]


def test_orbit_views_use_three_digit_names(hat_assets, tmp_path):
    asset, _ = hat_assets
    rig = orbit_rig(12, asset.radius, 16)
    v = render(asset, rig)
    folder = write_views(v, tmp_path / "orbit")
    assert (folder / "view_000.png").exists() and (folder / "view_011.png").exists()
    assert read_views(folder).count == 12
    _, frame = read_cameras(folder)
    assert frame is None  # written without a frame


def test_rgb_edited_views_get_alpha_from_white(views, tmp_path):
    """Edited images from another tool: RGB PNGs on white, no cameras.json; alpha is what is not white."""
    folder = tmp_path / "edited"
    folder.mkdir()
    for k, name in enumerate(views.rig.view_names):
        Image.fromarray(to_uint8(views.rgb[k]), "RGB").save(folder / f"{name}.png")
    with pytest.raises(ViewsError, match="no cameras.json and no rig"):
        read_views(folder)
    back = read_views(folder, rig=views.rig)
    np.testing.assert_array_equal(back.alpha, alpha_from_white(to_uint8(views.rgb) / np.float32(255)))
    # the object renders with no white pixels, so alpha from white is its silhouette
    assert (back.alpha == views.alpha).mean() > 0.999
    assert back.rig is views.rig


def test_alpha_from_white():
    rgb = np.array([[[1.0, 1.0, 1.0], [0.99, 0.99, 0.99], [0.5, 1.0, 1.0], [0.0, 0.0, 0.0]]], np.float32)
    np.testing.assert_array_equal(alpha_from_white(rgb), [[0, 0, 1, 1]])


def test_transparent_pixels_are_composited_on_white(views, tmp_path):
    folder = write_views(views, tmp_path / "v")
    rgba = np.zeros((64, 64, 4), np.uint8)
    rgba[..., :3] = [10, 20, 30]  # colour under full transparency must not leak
    rgba[:, 32:, 3] = 128
    rgba[:, 48:, 3] = 255
    Image.fromarray(rgba, "RGBA").save(folder / "view_2.png")
    back = read_views(folder)
    np.testing.assert_array_equal(back.rgb[2][:, :32], 1.0)
    colour = np.array([10, 20, 30]) / 255
    np.testing.assert_allclose(back.rgb[2][:, 48:], np.broadcast_to(colour, (64, 16, 3)), atol=1e-6)
    a = 128 / 255
    np.testing.assert_allclose(back.rgb[2][:, 32:48], np.broadcast_to(np.array([10, 20, 30]) / 255 * a + 1 - a,
                                                                    (64, 16, 3)), atol=1e-6)
    np.testing.assert_allclose(back.alpha[2][:, 32:48], a, atol=1e-6)


def test_masks_round_trip(views, tmp_path):
    rng = np.random.default_rng(0)
    masks = rng.random((4, 64, 64)) < 0.3
    folder = write_masks(masks, tmp_path / "masks", views.rig.view_names)
    assert sorted(p.name for p in folder.iterdir()) == [f"view_{k}.png" for k in range(4)]
    assert Image.open(folder / "view_0.png").mode == "L"
    back = read_masks(folder, views.rig)
    assert back.dtype == bool
    np.testing.assert_array_equal(back, masks)


def test_masks_threshold_at_127(views, tmp_path):
    folder = tmp_path / "m"
    folder.mkdir()
    for k in range(4):
        img = np.zeros((64, 64), np.uint8)
        img[:, :16], img[:, 16:32], img[:, 32:48] = 127, 128, 255
        Image.fromarray(img, "L").save(folder / f"view_{k}.png")
    m = read_masks(folder, views.rig)
    assert not m[:, :, :16].any() and m[:, :, 16:48].all() and not m[:, :, 48:].any()


def test_masks_in_rgb_or_rgba_files_are_read_as_grey(views, tmp_path):
    folder = tmp_path / "m"
    folder.mkdir()
    for k in range(4):
        rgb = np.zeros((64, 64, 3), np.uint8)
        rgb[10:20, 10:20] = 255
        Image.fromarray(rgb, "RGB").save(folder / f"view_{k}.png")
    m = read_masks(folder, views.rig)
    assert m.sum() == 4 * 100


def test_mask_count_errors(views, tmp_path):
    folder = write_masks(np.ones((3, 64, 64), bool), tmp_path / "three", views.rig.view_names[:3])
    with pytest.raises(ViewsError) as e:
        read_masks(folder, views.rig)
    msg = one_line(e)
    assert "4 masks" in msg and "view_3.png" in msg and "found 3" in msg
    # wrongly named files
    other = tmp_path / "names"
    other.mkdir()
    for k in range(4):
        Image.fromarray(np.full((64, 64), 255, np.uint8)).save(other / f"mask_{k}.png")
    with pytest.raises(ViewsError, match="missing view_0.png, view_1.png, view_2.png, view_3.png"):
        read_masks(other, views.rig)


def test_mask_size_error(views, tmp_path):
    folder = write_masks(np.ones((4, 32, 48), bool), tmp_path / "small", views.rig.view_names)
    with pytest.raises(ViewsError) as e:
        read_masks(folder, views.rig)
    msg = one_line(e)
    assert "48×32" in msg and "64×64" in msg


def test_all_empty_masks_error(views, tmp_path):
    folder = write_masks(np.zeros((4, 64, 64), bool), tmp_path / "empty", views.rig.view_names)
    with pytest.raises(ViewsError) as e:
        read_masks(folder, views.rig)
    assert "empty" in one_line(e)
    # one non-empty view is enough
    masks = np.zeros((4, 64, 64), bool)
    masks[2, 5, 5] = True
    assert read_masks(write_masks(masks, tmp_path / "one", views.rig.view_names), views.rig).sum() == 1


def test_missing_folders_and_files(views, tmp_path):
    with pytest.raises(ViewsError, match="masks folder not found"):
        read_masks(tmp_path / "nope", views.rig)
    with pytest.raises(ViewsError, match="views folder not found"):
        read_views(tmp_path / "nope")
    folder = write_views(views, tmp_path / "v")
    (folder / "view_3.png").unlink()
    with pytest.raises(ViewsError) as e:
        read_views(folder)
    assert "missing view image" in one_line(e) and "view_3.png" in one_line(e)
    with pytest.raises(ViewsError, match="no cameras.json"):
        read_cameras(tmp_path)


def test_bad_files(views, tmp_path):
    folder = write_views(views, tmp_path / "v")
    (folder / "view_1.png").write_bytes(b"not a png")
    with pytest.raises(ViewsError) as e:
        read_views(folder)
    assert "cannot read image" in one_line(e)
    folder2 = write_views(views, tmp_path / "v2")
    Image.fromarray(np.zeros((32, 64, 4), np.uint8), "RGBA").save(folder2 / "view_0.png")
    with pytest.raises(ViewsError, match="64×32, expected 64×64"):
        read_views(folder2)
    (folder2 / "cameras.json").write_text("{not json")
    with pytest.raises(ViewsError, match="cameras.json is not valid JSON .line 1, column 2"):
        read_views(folder2)
    meta = json.loads((folder / "cameras.json").read_text())
    meta["convention"] = "opencv"
    (folder / "cameras.json").write_text(json.dumps(meta))
    with pytest.raises(ViewsError, match="not a valid cameras file"):
        read_views(folder)
    del meta["views"]
    meta["convention"] = CONVENTION
    (folder / "cameras.json").write_text(json.dumps(meta))
    with pytest.raises(ViewsError, match="not a valid cameras file: missing key .views."):
        read_cameras(folder)


def test_frame_json_round_trip_through_cameras_file(views, tmp_path):
    frame = Frame(center=np.array([1.5, -2.25, 1e-3]), scale=0.123456789)
    folder = write_views(views, tmp_path / "v", frame)
    _, back = read_cameras(folder)
    np.testing.assert_array_equal(back.center, frame.center)
    assert back.scale == frame.scale
