"""The web app without a browser: its security defaults, checked uploads, isolated sessions, failures that
leave it working, queued edits, and recipes the command line reruns to the same mesh.

The HTTP tests start the real server (Gradio, on a free loopback port) and speak to it with plain
requests and Gradio's own Python client, as a browser would.
"""

from __future__ import annotations

import argparse
import json
import sys
import urllib.error
import urllib.request
import zipfile
from pathlib import Path

import numpy as np
import pytest
from conftest import CHARACTER, COW, served_app
from PIL import Image

from preditor3d.app import APP_EXTRA_HINT, ServeError, add_serve_parser, run_serve
from preditor3d.app.files import (
    MARKER,
    UploadError,
    WorkFolderError,
    prepare_work_folder,
    refused_reason,
    unpack_upload,
)
from preditor3d.app.server import bind_warning
from preditor3d.app.session import DEMO_EXAMPLE, EditOptions, Session, SessionError, edited_view_images, recipe_argv

MB = 2**20
pytestmark = pytest.mark.filterwarnings("ignore::Warning:gradio.queueing")  # Gradio's own pandas notices


def serve_args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="preditor3d")
    add_serve_parser(parser.add_subparsers(dest="command"))
    return parser.parse_args(["serve", *argv])


# ------------------------------------------------------------------------------------ the command
def test_defaults_bind_loopback_and_limit_uploads():
    args = serve_args()
    assert (args.host, args.port, args.max_upload_mb, args.work) == ("127.0.0.1", 7860, 200, None)
    for host in ("127.0.0.1", "localhost", "::1", "127.0.0.2"):
        assert bind_warning(host) is None
    warning = bind_warning("0.0.0.0")
    assert warning.startswith("preditor3d: warning: serving on 0.0.0.0") and "no login" in warning
    assert "\n" not in warning


def test_serve_warns_on_other_addresses_and_uses_its_work_folder(tmp_path, monkeypatch, capsys):
    pytest.importorskip("gradio")
    from preditor3d.app import server

    seen = {}
    monkeypatch.setattr(server, "launch", lambda settings, work, block: seen.update(settings=settings, work=work))
    assert run_serve(serve_args("--host", "0.0.0.0", "--port", "7999", "--work", str(tmp_path / "w"),
                                "--max-upload-mb", "3")) == 0
    err = capsys.readouterr().err
    assert "warning: serving on 0.0.0.0" in err
    assert seen["work"] == (tmp_path / "w").resolve() and (seen["work"] / MARKER).is_file()
    assert seen["settings"].max_upload_bytes == 3 * MB and seen["settings"].port == 7999
    run_serve(serve_args("--work", str(tmp_path / "w")))  # loopback: no warning
    assert "warning" not in capsys.readouterr().err


def test_serve_without_gradio_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "gradio", None)  # import gradio → ImportError
    with pytest.raises(ServeError) as err:
        run_serve(serve_args())
    assert str(err.value) == APP_EXTRA_HINT and "pip install 'preditor3d[app]'" in str(err.value)


def test_cli_serve_without_gradio_is_one_line_exit_2(monkeypatch, capsys):
    from preditor3d import cli

    if "serve" not in cli.COMMANDS:
        pytest.skip("cli.py does not register `serve` yet (add_serve_parser / run_serve)")
    monkeypatch.setitem(sys.modules, "gradio", None)
    assert cli.main(["serve"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"preditor3d: error: {APP_EXTRA_HINT}"


@pytest.mark.parametrize("argv, words", [(["--port", "0"], "port from 1 to 65535"),
                                         (["--max-upload-mb", "0"], "megabytes from 1")])
def test_bad_serve_options_are_refused(argv, words, capsys):
    with pytest.raises(SystemExit):
        serve_args(*argv)
    assert words in capsys.readouterr().err


def test_work_folder_must_be_the_apps_own(tmp_path):
    foreign = tmp_path / "home"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("private")
    with pytest.raises(WorkFolderError, match="already holds files the app did not make"):
        prepare_work_folder(foreign)
    with pytest.raises(WorkFolderError, match="is a file"):
        prepare_work_folder(foreign / "notes.txt")
    work = prepare_work_folder(tmp_path / "new")
    (work / "sessions" / "x").mkdir()
    assert prepare_work_folder(work) == work  # made by the app: reused


# ------------------------------------------------------------------------------------ uploads
def test_uploads_are_checked_like_the_cli_and_stay_in_their_folder(tmp_path):
    dest = tmp_path / "dest"
    big = tmp_path / "big.glb"
    big.write_bytes(b"glTF" + bytes(2 * MB))
    with pytest.raises(UploadError, match=r"big.glb is 2.0 MB; the limit is 1 MB"):
        unpack_upload(big, dest, 1 * MB)
    with pytest.raises(UploadError, match="upload a mesh"):
        unpack_upload(tmp_path / "notes.txt", dest, MB)

    def zipped(name: str, members: dict[str, bytes]) -> Path:
        path = tmp_path / name
        with zipfile.ZipFile(path, "w") as zf:
            for n, data in members.items():
                zf.writestr(n, data)
        return path

    for member in ("../evil.obj", "/abs/evil.obj", "a/../../evil.obj"):
        with pytest.raises(UploadError, match="points outside the zip's folder"):
            unpack_upload(zipped("t.zip", {member: b"v 0 0 0\n"}), dest, MB)
    assert not (tmp_path / "evil.obj").exists()
    bomb = tmp_path / "bomb.zip"
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("m.obj", b"\0" * (3 * MB))  # compresses to a few kB
    assert bomb.stat().st_size < MB
    with pytest.raises(UploadError, match="unpacks to 3.0 MB; the limit is 1 MB"):
        unpack_upload(bomb, dest, MB)
    link = tmp_path / "link.zip"
    with zipfile.ZipFile(link, "w") as zf:
        info = zipfile.ZipInfo("m.obj")
        info.external_attr = (0o120777 << 16)
        zf.writestr(info, "/etc/passwd")
    with pytest.raises(UploadError, match="symbolic link"):
        unpack_upload(link, dest, MB)
    with pytest.raises(UploadError, match="exactly one mesh file"):
        unpack_upload(zipped("two.zip", {"a.obj": b"", "b.ply": b""}), dest, MB)
    # an OBJ whose material library lies outside the upload's folder is refused, not read
    (tmp_path / "secret.mtl").write_text("newmtl m\n")
    outside = tmp_path / "outside.obj"
    outside.write_text("mtllib ../secret.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(UploadError, match="outside its own folder"):
        unpack_upload(outside, tmp_path / "d2" / "sub", MB)
    # a zip of an OBJ with its MTL and texture loads
    zpath = tmp_path / "cow.zip"
    with zipfile.ZipFile(zpath, "w") as zf:
        for f in ("cow.obj", "cow.mtl", "cow_texture.png"):
            zf.write(COW.parent / f, f"cow/{f}")
    mesh = unpack_upload(zpath, tmp_path / "d3", 50 * MB)
    assert mesh == tmp_path / "d3" / "cow" / "cow.obj" and (mesh.parent / "cow_texture.png").is_file()


def test_refused_requests():
    roots = (Path("/srv/work/cache"), Path("/srv/work/sessions"))
    assert refused_reason("/gradio_api/file=/srv/work/cache/abc/view.png", roots) is None
    assert refused_reason("/gradio_api/queue/join", roots) is None
    for path in ("/gradio_api/file=/etc/passwd", "/gradio_api/file=/srv/work/cache/../../etc/passwd",
                 "/gradio_api/file=%2e%2e/%2e%2e/etc/passwd", "/gradio_api/file=%252e%252e/x",
                 "/static/../../etc/passwd", "/gradio_api/file=https://example.org/x",
                 "/gradio_api/proxy=https://example.org/", "/gradio_api/file=/srv/work/other/x"):
        assert refused_reason(path, roots), path


def test_edited_views_one_each_or_a_checked_sheet(tmp_path):
    names = ("view_0", "view_1", "view_2", "view_3")
    tiles = [np.full((8, 6, 3), 60 * k, np.uint8) for k in range(4)]
    files = []
    for k in (2, 0, 3, 1):  # given out of order: the names decide
        files.append(tmp_path / f"my_view_{k}.png")
        Image.fromarray(tiles[k]).save(files[-1])
    got = edited_view_images(files, (8, 6), names)
    assert [int(np.asarray(g)[0, 0, 0]) for g in got] == [0, 60, 120, 180]
    sheet = np.concatenate([np.concatenate(tiles[:2], 1), np.concatenate(tiles[2:], 1)], 0)
    Image.fromarray(sheet).save(tmp_path / "sheet.png")
    got = edited_view_images([tmp_path / "sheet.png"], (8, 6), names)
    assert all(np.array_equal(np.asarray(g), t) for g, t in zip(got, tiles))
    with pytest.raises(SessionError, match=r"a 2×2 sheet must be 12×16 .* sheet.png is 6×8"):
        Image.fromarray(tiles[0]).save(tmp_path / "sheet.png")
        edited_view_images([tmp_path / "sheet.png"], (8, 6), names)
    with pytest.raises(SessionError, match=r"got 2 file\(s\)"):
        edited_view_images(files[:2], (8, 6), names)
    with pytest.raises(SessionError, match="my_view_2.png is 6×8; the views are 7×8"):
        edited_view_images(files, (8, 7), names)
    (tmp_path / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 30)
    with pytest.raises(SessionError, match="cannot read image broken.png"):
        edited_view_images([tmp_path / "broken.png"], (8, 6), names)


# ------------------------------------------------------------------------------------ sessions
@pytest.fixture()
def work(tmp_path):
    return prepare_work_folder(tmp_path / "work")


def test_sessions_are_isolated(work):
    a, b = Session(work / "sessions", 50 * MB), Session(work / "sessions", 50 * MB)
    assert a.id != b.id and len(a.id) == 32 and a.root.parent == b.root.parent == work / "sessions"
    a.load_example("duck")
    assert b.history() == [] and a.history() == ["0: duck (example)"]
    assert all(p.is_relative_to(a.root) for p in a.root.rglob("*"))
    assert not any(b.root.iterdir())
    with pytest.raises(SessionError, match="upload a mesh or pick an example first"):
        b.recipe()
    with pytest.raises(SessionError, match="upload a mesh or pick an example first"):
        b.undo_to(0)
    a.close()
    assert not a.root.exists() and b.root.exists()


def test_failed_edit_changes_nothing_and_the_next_one_works(work, tmp_path):
    s = Session(work / "sessions", 50 * MB)
    s.load_example(DEMO_EXAMPLE)
    masks = s.preset_masks
    with pytest.raises(ValueError, match="all masks .* are empty"):
        s.edit(np.zeros_like(masks), EditOptions(resolution=32, merge="copy"))
    with pytest.raises(ValueError, match="resolution must be between 16 and 1024"):
        s.edit(masks, EditOptions(resolution=4))
    assert len(s.steps) == 1 and not (s.root / "step_1").exists()
    (tmp_path / "empty.ply").write_bytes(b"")
    with pytest.raises(ValueError, match="empty.ply is empty"):
        s.load_upload(tmp_path / "empty.ply")  # a failed upload keeps the mesh the session had
    assert s.history() == ["0: character (demo case)"] and s.current.mesh.is_file()
    step = s.edit(masks, EditOptions(resolution=32, merge="copy"))
    assert step.index == 1 and step.mesh.is_file() and set(step.timings) >= {"field", "merge", "extract", "total"}
    # the result can be edited again, and undo goes back to any earlier step
    s.set_edited_views([step.views_dir / f"view_{k}.png" for k in range(4)])
    again = s.edit(masks, EditOptions(resolution=32, merge="copy"))
    assert again.index == 2 and s.history()[-1].startswith("2: ")
    back = s.undo_to(0)
    assert back.index == 0 and len(s.steps) == 1 and not (s.root / "step_1").exists()


def test_mvdream_without_weights_says_how_to_get_them(work, monkeypatch, tmp_path):
    monkeypatch.setenv("PREDITOR3D_WEIGHTS", str(tmp_path / "none"))
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "none"))
    s = Session(work / "sessions", 50 * MB)
    s.load_example("duck")
    masks = np.ones((4, *s.views.rig.size), dtype=bool)
    from preditor3d.weights import MissingWeightsError

    with pytest.raises(MissingWeightsError, match="mvdream"):
        s.edit(masks, EditOptions(resolution=64), "a rubber duck", "a golden rubber duck")
    with pytest.raises(MissingWeightsError, match="grounding-dino"):
        s.auto_masks("a rubber duck", "a golden rubber duck")
    assert len(s.steps) == 1


@pytest.mark.slow  # torch and diffusers are imported for it
def test_mvdream_from_prompts_when_its_weights_exist(work, tmp_path, monkeypatch):
    """The MVDream path end to end on a tiny random-initialised model in the real folder layout (its edit
    means nothing; the wiring is checked), and its recipe names the prompts and the diffusion options."""
    pytest.importorskip("torch")
    pytest.importorskip("diffusers")
    from test_edit2d_mvdream_loading import write_diffusers_folder

    from preditor3d.app.session import WeightsSettings
    from preditor3d.edit2d.mvdream.testing import tiny_components

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    weights = write_diffusers_folder(tmp_path / "mvdream", tiny_components(seed=2))
    settings = WeightsSettings(weights=str(weights))
    pytest.importorskip("gradio")
    from preditor3d.app.ui import availability

    assert availability(settings)["mvdream"] is None
    s = Session(work / "sessions", 50 * MB, settings)
    s.load_example("alien")
    masks = np.zeros((4, *s.views.rig.size), dtype=bool)
    masks[:, 20:110, 70:190] = True
    step = s.edit(masks, EditOptions(resolution=32, merge="copy", steps=2, seed=3, guidance=5.0), "a green car",
                  "a red car")
    assert step.timings["edit 2D"] > 0 and step.mesh.is_file()
    with zipfile.ZipFile(s.recipe()) as zf:
        recipe = json.loads(zf.read("recipe.json"))
        assert not any(n.startswith("edited_views/") for n in zf.namelist())
    assert recipe["source"] == "a green car" and recipe["target"] == "a red car" and "edited_views" not in recipe
    assert recipe["options"] == {"resolution": 32, "merge": "copy", "regions": "change", "seed": 3, "steps": 2,
                                 "guidance": 5.0}


def test_recipe_reruns_through_the_cli_to_the_same_mesh(work, tmp_path):
    import trimesh

    from preditor3d import cli

    s = Session(work / "sessions", 50 * MB)
    s.load_example(DEMO_EXAMPLE)
    step = s.edit(s.preset_masks, EditOptions(resolution=32, merge="copy"))
    with zipfile.ZipFile(s.recipe()) as zf:
        zf.extractall(tmp_path / "recipe")
    recipe = json.loads((tmp_path / "recipe" / "recipe.json").read_text())
    assert recipe == {"mesh": "mesh/original.glb", "masks": "masks", "edited_views": "edited_views",
                      "out": "edited.glb", "options": {"resolution": 32, "merge": "copy", "regions": "change"}}
    out = tmp_path / "rerun.glb"
    assert cli.main(recipe_argv(tmp_path / "recipe" / "recipe.json", out=out)) == 0
    a = trimesh.load(step.mesh, force="mesh", process=False)
    b = trimesh.load(out, force="mesh", process=False)
    assert np.array_equal(a.faces, b.faces) and np.allclose(a.vertices, b.vertices, atol=0)


# ------------------------------------------------------------------------------------ over HTTP
@pytest.fixture(scope="module")
def served(tmp_path_factory):
    pytest.importorskip("gradio")
    with served_app(tmp_path_factory.mktemp("served") / "work", max_upload_mb=1) as app:
        yield app


def http(url: str, data: bytes | None = None, headers: dict | None = None) -> tuple[int, bytes]:
    req = urllib.request.Request(url, data=data, headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as err:
        return err.code, err.read()


def test_http_serves_only_the_work_folder(served, tmp_path):
    url, work, _ = served
    inside = work / "sessions" / "probe.txt"
    inside.write_text("mine")
    outside = tmp_path / "secret.txt"
    outside.write_text("secret")
    (work / "sessions" / "link.txt").symlink_to(outside)
    assert http(f"{url}gradio_api/file={inside}") == (200, b"mine")
    for path in (f"gradio_api/file={outside}", "gradio_api/file=/etc/passwd",
                 f"gradio_api/file={work}/sessions/../../secret.txt", "gradio_api/file=%2e%2e/%2e%2e/etc/passwd",
                 f"gradio_api/file={work}/sessions/link.txt", "gradio_api/file=http://127.0.0.1:1/x",
                 f"gradio_api/file={CHARACTER}"):
        code, body = http(url + path)
        assert code == 403 and b"secret" not in body and b"root:" not in body, (path, code, body[:80])


def test_http_upload_limit(served):
    url, _, _ = served

    def upload(n: int) -> int:
        boundary = "x" * 16
        body = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"files\"; filename=\"m.ply\"\r\n"
                "Content-Type: application/octet-stream\r\n\r\n").encode()
        body += b"p" * n + f"\r\n--{boundary}--\r\n".encode()
        return http(f"{url}gradio_api/upload", body, {"Content-Type": f"multipart/form-data; boundary={boundary}"})[0]

    assert upload(1000) == 200
    assert upload(2 * MB) == 413


def test_http_sessions_isolated_failures_shown_and_edits_queued(served):
    from gradio_client import Client

    url, work, blocks = served
    a, b = Client(url, verbose=False, download_files=False), Client(url, verbose=False, download_files=False)
    loaded = a.predict(DEMO_EXAMPLE, api_name="/example")
    assert loaded[0].startswith("Loaded the example")
    status, _ = b.predict(api_name="/recipe")
    assert status == "**Error:** upload a mesh or pick an example first"  # b sees nothing of a's
    # a failed edit: its one line in the status, the rest unchanged; the app keeps working
    options = ["", "", "change", "copy", 32, "carve", 0, 41, 10]
    failed = a.predict(None, None, None, None, *options, api_name="/run")
    assert failed[0].startswith("**Error:** all masks") and "\n" not in failed[0]
    assert str(work) not in failed[0]  # no server paths in the page
    loaded_b = b.predict(DEMO_EXAMPLE, api_name="/example")
    assert b.predict(api_name="/clear_masks")[0] == "Masks cleared."
    # two users' edits at once: both done, one after the other (queued, never mixed)
    job_a = a.submit(*loaded[-4:], *options, api_name="/run")  # the demo's rough masks, as the page holds them
    job_b = b.submit(*loaded_b[-4:], *options, api_name="/run")
    for job in (job_a, job_b):
        assert job.result(timeout=120)[0].startswith("**Done:** Step 1 done")
    spans = []
    for p in (work / "sessions").iterdir():
        if (p / "step_1").is_dir():  # start: the masks are written; end: the result's views are rendered
            spans.append(((p / "step_1/masks/view_0.png").stat().st_mtime,
                          (p / "step_1/views/cameras.json").stat().st_mtime))
    assert len(spans) == 2
    (_, e1), (s2, _) = sorted(spans)
    assert e1 <= s2, f"the two edits overlapped: {spans}"
    heavy = [d for d in blocks.fns.values() if d.concurrency_id == "pipeline"]
    assert {d.api_name for d in heavy} >= {"upload", "example", "run", "undo", "recipe"}
    assert all(d.concurrency_limit == 1 for d in heavy)
