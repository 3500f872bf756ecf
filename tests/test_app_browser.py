"""The web app in a real browser: Playwright drives Debian's chromium (headless, never a downloaded browser).

One walk through the app as a user: upload a shipped mesh, brush a mask on each of the 4 views, upload 4
edited views (a ground-truth case's), run at resolution 64, get a valid GLB back, edit the result again
(this time with a 2×2 sheet), download the recipe, and go back to step 0. Screenshots of each step are
taken with ``PREDITOR3D_SCREENSHOTS=docs`` into docs/app-*.png (the README shows them: a test run never
rewrites files of the checkout otherwise), or with ``PREDITOR3D_SCREENSHOTS=<folder>`` into that folder.
Skips only where chromium or Playwright cannot run here.
"""

from __future__ import annotations

import io
import json
import os
import re
import shutil
import struct
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

pytest.importorskip("gradio", reason="the web app needs Gradio: pip install 'preditor3d[app]'")
sync_api = pytest.importorskip("playwright.sync_api", reason="the browser test needs Playwright: "
                               "pip install 'preditor3d[app]'")

from conftest import CHARACTER, served_app

pytestmark = pytest.mark.filterwarnings("ignore::Warning:gradio.queueing")  # Gradio's own pandas notices
SHOTS = os.environ.get("PREDITOR3D_SCREENSHOTS")  # "docs": the README's pictures; a folder: there
DOCS = Path(__file__).resolve().parent.parent / "docs" if SHOTS == "docs" else Path(SHOTS) if SHOTS else None
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run"]
ZOOM = 0.9  # the image editor shows the 256² view at 90 % in the middle of its canvas


def chromium_path() -> str:
    for name in ("chromium", "chromium-browser"):
        found = shutil.which(name)
        if found:
            return found
    pytest.skip("Debian's chromium is not installed (apt-get install -y chromium); the browser test never "
                "downloads a browser")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with served_app(tmp_path_factory.mktemp("app") / "work", max_upload_mb=50) as (url, work, _):
        yield url, work


@pytest.fixture(scope="module")
def browser():
    exe = chromium_path()
    try:
        pw = sync_api.sync_playwright().start()
    except Exception as exc:  # noqa: BLE001 - Playwright's driver cannot start on this machine
        pytest.skip(f"Playwright cannot start here: {exc}".splitlines()[0])
    try:
        b = pw.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS, headless=True)
    except Exception as exc:  # noqa: BLE001
        pw.stop()
        pytest.skip(f"chromium cannot start headless here: {exc}".splitlines()[0])
    yield b
    b.close()
    pw.stop()


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    from preditor3d.gtedit import load_case, make_case

    folder = tmp_path_factory.mktemp("case")
    make_case("character", "replace", folder)
    return load_case(folder)


def status_text(page) -> str:
    return page.inner_text("#status")


def wait_status(page, text: str, timeout: float = 45) -> str:
    """Wait until the status line says ``text``; fail at once (with the line) on an error."""
    t = time.monotonic()
    while time.monotonic() - t < timeout:
        s = status_text(page)
        if text in s:
            return s
        assert "Error" not in s, s
        page.wait_for_timeout(150)
    pytest.fail(f"the status never said {text!r}; it says {status_text(page)!r}")


def canvas_pixels(page, k: int) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(page.locator(f"#mask-{k} .pixi-target canvas").screenshot())))[..., :3]


def brush(page, k: int, mask: np.ndarray, tries: int = 8) -> None:
    """Brush over ``mask`` on view k until the strokes show on its canvas (an editor that has just been
    given new views by the server takes a moment before it draws)."""
    for _ in range(tries):
        before = canvas_pixels(page, k).astype(int)
        strokes(page, k, mask)
        changed = (np.abs(canvas_pixels(page, k).astype(int) - before).sum(-1) > 60).sum()
        if changed > 100:
            return
        page.wait_for_timeout(700)
    pytest.fail(f"brush strokes never showed on view {k}")


def strokes(page, k: int, mask: np.ndarray, spacing: int = 26) -> None:
    """One zigzag stroke of the brush over ``mask`` (H,W) on view k's canvas: across each band of
    ``spacing`` rows, from the band's leftmost to its rightmost masked pixel (few mouse events: each one
    redraws the canvas, slow on a software GL)."""
    canvas = page.locator(f"#mask-{k} .pixi-target canvas")
    box = canvas.bounding_box()
    h, w = mask.shape
    ys, xs = np.nonzero(mask)
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2

    def at(u: float, v: float) -> tuple[float, float]:
        return cx + (u - w / 2) * ZOOM, cy + (v - h / 2) * ZOOM

    points = []
    for n, v in enumerate(range(int(ys.min()) + 8, int(ys.max()) - 7, spacing)):
        band = xs[(ys >= v - spacing // 2) & (ys < v + spacing // 2)]
        ends = [band.min() + 8, band.max() - 8]
        points += [(u, v) for u in (ends if n % 2 == 0 else ends[::-1])]
    page.mouse.move(*at(*points[0]))
    page.mouse.down()
    for p in points[1:]:
        page.mouse.move(*at(*p))  # the brush draws the segment between two events
    page.mouse.up()


def check_glb(data: bytes) -> None:
    """A complete glTF 2.0 binary holding triangles (header, declared length, JSON chunk, a mesh)."""
    import trimesh

    assert data[:4] == b"glTF", data[:16]
    version, length = struct.unpack_from("<II", data, 4)
    assert version == 2 and length == len(data)
    chunk_len, chunk_type = struct.unpack_from("<II", data, 12)
    assert chunk_type == 0x4E4F534A
    doc = json.loads(data[20:20 + chunk_len])
    assert doc["meshes"], doc.keys()
    scene = trimesh.load(io.BytesIO(data), file_type="glb", force="scene")
    assert sum(len(g.faces) for g in scene.geometry.values()) > 100


def downloaded(page, elem: str) -> bytes:
    link = page.locator(f"#{elem} a").first
    link.wait_for(timeout=10000)
    resp = page.request.get(link.get_attribute("href"))
    assert resp.ok, resp.status
    return resp.body()


def drawn(page, selector: str, timeout_ms: int = 8000) -> None:
    """Wait (at most ``timeout_ms``) until the 3D viewer has drawn the mesh: many non-white pixels."""
    t = time.monotonic()
    while (time.monotonic() - t) * 1000 < timeout_ms:
        img = np.asarray(Image.open(io.BytesIO(page.locator(selector).screenshot())))[..., :3]
        if (img.min(-1) < 200).sum() > 2000:
            return
        page.wait_for_timeout(300)


T0 = [time.monotonic()]


def shot(page, name: str, top: str, bottom: str, below: float = 0) -> None:
    """Screenshot docs/app-<name>.png of the page from element ``top`` to element ``bottom`` (and ``below``
    pixels more)."""
    print(f"{time.monotonic() - T0[0]:6.1f} s  app-{name}.png")
    if DOCS is None:  # a plain test run takes none (each costs seconds on a software GL)
        return
    DOCS.mkdir(parents=True, exist_ok=True)
    a, b = page.locator(top).bounding_box(), page.locator(bottom).bounding_box()
    y0 = max(0.0, a["y"] - 8 + page.evaluate("window.scrollY"))
    y1 = b["y"] + b["height"] + 8 + below + page.evaluate("window.scrollY")
    width = page.viewport_size["width"]
    page.screenshot(path=str(DOCS / f"app-{name}.png"), clip={"x": 0, "y": y0, "width": width, "height": y1 - y0},
                    full_page=True)


def test_browser_walkthrough(server, browser, case, tmp_path):
    url, work = server
    page = browser.new_page(viewport={"width": 1280, "height": 900})
    page.set_default_timeout(20000)
    T0[0] = time.monotonic()
    page.goto(url)
    page.wait_for_selector("#mesh-upload input[type=file]", state="attached")

    # 1. upload a shipped mesh (a zip: this GLB keeps its texture beside it): the 4 views render into the
    # mask editors, the mesh into the 3D viewer
    upload = tmp_path / "character.zip"
    with zipfile.ZipFile(upload, "w") as zf:
        zf.write(CHARACTER, CHARACTER.name)
        zf.write(CHARACTER.parent / "Textures" / "colormap.png", "Textures/colormap.png")
    page.set_input_files("#mesh-upload input[type=file]", str(upload))
    wait_status(page, "Loaded")
    drawn(page, "#before-3d")
    shot(page, "1-upload", "h1", "#mask-3")

    # 2. brush a mask on each view, over the ground-truth case's rough masks
    masks = case.user_masks()
    for k in range(4):
        brush(page, k, masks[k])
    shot(page, "2-masks", "#mask-0", "#clear-masks")

    # 3. upload the case's 4 edited views (checked against the renders' size)
    edited = [str(case.path("views_edited") / f"view_{k}.png") for k in range(4)]
    page.set_input_files("#edited-upload input[type=file]", edited)
    wait_status(page, "Edited views checked")

    # 4. options (resolution 64, copy merge) and run
    page.locator("#resolution input").click()
    page.get_by_role("option", name="64", exact=True).click()
    page.locator("#merge label", has_text="copy").click()
    page.click("#run")
    wait_status(page, "Step 1 done", timeout=60)
    drawn(page, "#after-3d")
    shot(page, "3-compare", "#status", "#after-3d")
    shot(page, "4-result", "#edited-picture", "#download")
    first = downloaded(page, "download")
    check_glb(first)

    # the brushed masks reached the app where they were painted: each overlaps the case's rough mask
    sess_dirs = list((work / "sessions").iterdir())
    assert len(sess_dirs) == 1
    for k in range(4):
        got = np.asarray(Image.open(sess_dirs[0] / "step_1" / "masks" / f"view_{k}.png")) > 127
        assert got.sum() > 200, f"view {k}: the brushed mask is almost empty ({got.sum()} px)"
        inside = (got & masks[k]).sum() / got.sum()
        assert inside > 0.45, f"view {k}: only {inside:.0%} of the brushed mask lies on the case's mask"
        shift = np.abs(np.argwhere(got).mean(0) - np.argwhere(masks[k]).mean(0)).max()
        assert shift < 15, f"view {k}: the brushed mask is {shift:.0f} px off the place it was brushed on"

    # 5. edit the result again without uploading a mesh: brush, upload a 2×2 sheet of recoloured views
    from preditor3d.asset import load_asset
    from preditor3d.pipeline import render_views
    from preditor3d.viewsio import to_uint8

    out = tmp_path / "first.glb"
    out.write_bytes(first)
    views = render_views(load_asset(out))
    region = np.zeros(views.alpha.shape, dtype=bool)
    region[:, 40:100, 100:156] = True  # the top of the head, where the new box sits
    region &= views.alpha > 0.5
    rgb = views.rgb.copy()
    rgb[region] = rgb[region][:, [2, 0, 1]]  # a visible colour change inside the region only
    tiles = to_uint8(rgb)
    sheet = np.concatenate([np.concatenate(tiles[:2], axis=1), np.concatenate(tiles[2:], axis=1)], axis=0)
    Image.fromarray(sheet).save(tmp_path / "sheet.png")
    for k in (0, 1):  # masks on two views are enough for this edit (and brushing is slow on a software GL)
        brush(page, k, region[k])
    page.set_input_files("#edited-upload input[type=file]", str(tmp_path / "sheet.png"))
    wait_status(page, "Edited views checked")
    page.click("#run")
    wait_status(page, "Step 2 done", timeout=60)
    drawn(page, "#after-3d")
    shot(page, "5-second-edit", "#status", "#mask-3")
    second = downloaded(page, "download")
    check_glb(second)
    assert second != first

    # 6. the recipe: the last edit at the root, the first under history/, in the CLI's layout
    page.click("#recipe")
    wait_status(page, "Recipe ready")
    with zipfile.ZipFile(io.BytesIO(downloaded(page, "recipe-file"))) as zf:
        names = set(zf.namelist())
        recipe = json.loads(zf.read("recipe.json"))
    assert {f"masks/view_{k}.png" for k in range(4)} <= names
    assert {f"edited_views/view_{k}.png" for k in range(4)} <= names
    assert "history/step_1/recipe.json" in names
    assert recipe["options"] == {"resolution": 64, "merge": "copy", "regions": "change"}
    assert recipe["mesh"] in names

    # 7. back to step 0: the history lists every step; going back drops the later ones
    page.locator("#history input").click()
    steps = [t.replace("✓", "").strip() for t in page.get_by_role("option").all_inner_texts()]
    assert steps == ["0: character.glb (upload)", "1: edit (copy, 64³)", "2: edit (copy, 64³)"], steps
    shot(page, "6-history", "#download", "#history", below=160)
    page.get_by_role("option", name=re.compile(r"^0: ")).click()
    page.click("#undo")
    wait_status(page, "Back at step 0")
    assert page.locator("#history input").input_value().startswith("0: ")
    page.close()
