"""Nothing lost, nothing leaked (issue 8): adversarial input to the ``preditor3d`` command.

The promises under test (README, "Bad input"; :mod:`preditor3d.cli`, :mod:`preditor3d.safeio`):

* every failure exits 2 with exactly one stderr line ``preditor3d: error: …`` (what is wrong, what to do),
  no traceback, nothing on stdout;
* the user's files keep their bytes, and no file appears anywhere in the user's folder or at/next to
  ``--out`` (no partial output, no temp file, no ``.preditor3d-*.partial`` staging folder) — every test
  hashes the whole temporary tree before and after;
* an existing output is replaced only with ``--force``, an input never;
* Ctrl-C (SIGINT) at any moment exits 130 with one line ``preditor3d: interrupted…``, SIGTERM 143 with
  ``preditor3d: terminated…``, and leaves nothing behind.

Most cases run in-process through :func:`preditor3d.cli.main`; those about what Python itself prints
(tracebacks) or about signals run the real console script in a subprocess. No timing is asserted.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from conftest import COW, console_script
from preditor3d.cli import main
from preditor3d.safeio import STAGE_PREFIX, STAGE_SUFFIX

COW_FILES = ("cow.obj", "cow.mtl", "cow_texture.png")
VIEWS = [f"view_{k}.png" for k in range(4)]
FAST = ["--resolution", "32", "--quiet"]
MVDREAM = "ashawkey/mvdream-sd2.1-diffusers"
DINO = "IDEA-Research/grounding-dino-tiny"


# ================================================================================================ helpers
def snapshot(folder: Path) -> dict[str, str]:
    """Every entry under ``folder`` (hidden ones included): files by hash, folders and links by kind."""
    out: dict[str, str] = {}
    if not folder.exists():
        return out
    for p in sorted(folder.rglob("*")):
        rel = str(p.relative_to(folder))
        if p.is_symlink():
            out[rel] = f"link -> {os.readlink(p)}"
        elif p.is_fifo():
            out[rel] = "fifo"
        elif p.is_dir():
            out[rel] = "folder"
        else:
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def staging_left(folder: Path) -> list[Path]:
    return [p for p in folder.rglob(f"{STAGE_PREFIX}*") if p.name.endswith(STAGE_SUFFIX) or p.is_dir()]


def run_main(argv, capsys) -> tuple[int, str, str]:
    try:
        code = main([str(a) for a in argv])
    except SystemExit as e:  # argparse
        code = e.code
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def assert_one_line(code, out: str, err: str, *matches: str, status: int = 2,
                    prefix: str = "preditor3d: error: ") -> str:
    assert code == status, f"exit code {code} (expected {status}); stderr: {err!r}"
    assert "Traceback" not in err and "Traceback" not in out, err
    assert out == "", f"stdout should be empty, got {out!r}"
    assert err.endswith("\n") and err.count("\n") == 1, f"stderr is not exactly one line: {err!r}"
    line = err[:-1]
    assert line.startswith(prefix), line
    for m in matches:
        assert m in line, f"{m!r} not in {line!r}"
    return line


def expect_error(argv, capsys, watch: Path, *matches: str) -> str:
    """Run ``argv`` in-process: one clean error line, and ``watch`` (the whole test tree) unchanged."""
    before = snapshot(watch)
    code, out, err = run_main(argv, capsys)
    line = assert_one_line(code, out, err, *matches)
    assert snapshot(watch) == before, "files were added, changed or removed by a failing run"
    return line


def quiet_env(tmp: Path) -> dict[str, str]:
    """The environment of a subprocess: no weights anywhere (an empty PREDITOR3D_WEIGHTS and HF cache,
    made beside the test's tree, not in it)."""
    env = dict(os.environ)
    home = tmp.parent / f"{tmp.name}-env"
    (home / "no-weights").mkdir(parents=True, exist_ok=True)
    (home / "no-hf-cache").mkdir(exist_ok=True)
    env.update(PREDITOR3D_WEIGHTS=str(home / "no-weights"), HF_HUB_CACHE=str(home / "no-hf-cache"),
               HF_HOME=str(home / "no-hf-cache"), HF_HUB_OFFLINE="1", PYTHONDONTWRITEBYTECODE="1")
    return env


def dead_pid() -> int:
    """The pid of a process that has finished."""
    done = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, timeout=60, check=True)
    return int(done.stdout)


# ------------------------------------------------------------------------------------------ GLB by hand
def glb_bytes(doc: dict | None, bin_chunk: bytes | None = None, *, magic: bytes = b"glTF", version: int = 2,
              length_delta: int = 0, json_text: bytes | None = None) -> bytes:
    """A GLB container: 12-byte header, a JSON chunk padded with spaces, an optional BIN chunk."""
    js = json_text if json_text is not None else json.dumps(doc).encode("utf-8")
    js += b" " * (-len(js) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js
    if bin_chunk is not None:
        bin_chunk += b"\0" * (-len(bin_chunk) % 4)
        body += struct.pack("<II", len(bin_chunk), 0x004E4942) + bin_chunk
    return magic + struct.pack("<II", version, 12 + len(body) + length_delta) + body


def tetra_gltf(extension: str | None = None, *, required: bool = False, count: int | None = None,
               uri: str | None = None) -> tuple[dict, bytes]:
    """A valid tetrahedron (4 vertices, 4 triangles) as glTF JSON + binary buffer; ``extension`` marks
    the primitive as compressed with it (listed in extensionsUsed, or extensionsRequired)."""
    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    idx = np.array([0, 2, 1, 0, 1, 3, 0, 3, 2, 1, 2, 3], np.uint16)
    data = pos.tobytes() + idx.tobytes()
    prim = {"attributes": {"POSITION": 0}, "indices": 1}
    doc = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
           "meshes": [{"primitives": [prim]}],
           "buffers": [{"byteLength": len(data)} | ({"uri": uri} if uri else {})],
           "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": 48},
                           {"buffer": 0, "byteOffset": 48, "byteLength": 24}],
           "accessors": [{"bufferView": 0, "componentType": 5126, "count": count or 4, "type": "VEC3",
                          "min": [0, 0, 0], "max": [1, 1, 1]},
                         {"bufferView": 1, "componentType": 5123, "count": 12, "type": "SCALAR"}]}
    if extension:
        prim["extensions"] = {extension: {"bufferView": 0, "attributes": {"POSITION": 0}}}
        doc["extensionsRequired" if required else "extensionsUsed"] = [extension]
    return doc, data


# ================================================================================================ fixtures
@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    """A user's folder, built once: the bundled cow (OBJ + MTL + texture), masks on a patch of it,
    edited views (that patch painted red) with and without cameras.json, and the same masks as 16-bit
    PNGs."""
    from preditor3d.asset import load_asset
    from preditor3d.pipeline import render_views
    from preditor3d.types import Views
    from preditor3d.viewsio import write_masks, write_views

    root = tmp_path_factory.mktemp("user")
    for name in COW_FILES:
        shutil.copy(COW.parent / name, root / name)
    asset = load_asset(root / "cow.obj")
    views = render_views(asset)
    masks = np.zeros(views.alpha.shape, bool)
    masks[:, 96:160, 96:160] = True
    masks &= views.alpha > 0.5
    assert masks.any(axis=(1, 2)).all()
    write_masks(masks, root / "masks", views.rig.view_names)
    rgb = views.rgb.copy()
    rgb[masks] = [0.9, 0.1, 0.1]
    write_views(Views(rgb=rgb, alpha=views.alpha, rig=views.rig), root / "edited", asset.frame)
    (root / "edited-nocam").mkdir()
    for v in VIEWS:
        shutil.copy(root / "edited" / v, root / "edited-nocam" / v)
    (root / "masks16").mkdir()
    for k, m in enumerate(masks):  # 16-bit greys: 50000 inside, 20000 outside (both > 255)
        Image.fromarray(np.where(m, 50000, 20000).astype(np.uint16)).save(root / "masks16" / VIEWS[k])
    assert Image.open(root / "masks16" / VIEWS[0]).mode.startswith("I")
    return root


@dataclass
class User:
    tmp: Path  # everything the test touches lies under here (and is hashed)
    root: Path  # the user's folder
    cow: Path
    masks: Path
    edited: Path
    nocam: Path
    masks16: Path

    def edit(self, out, *extra, mesh=None, masks=None, edited=None) -> list:
        return ["edit", mesh or self.cow, "--masks", masks or self.masks, "--edited-views", edited or self.edited,
                "--out", out, *extra]


@pytest.fixture
def u(base, tmp_path) -> User:
    root = tmp_path / "user"
    shutil.copytree(base, root)
    return User(tmp=tmp_path, root=root, cow=root / "cow.obj", masks=root / "masks", edited=root / "edited",
                nocam=root / "edited-nocam", masks16=root / "masks16")


# ================================================================================================ options
# (argv after the command's positional arguments, what the line must name)
OPTION_CASES = {
    "guidance-nan": (["--guidance", "nan"], ["--guidance", "from 0 to 100", "'nan'"]),
    "guidance-inf": (["--guidance", "inf"], ["--guidance", "from 0 to 100"]),
    "theta-inf": (["--theta", "inf"], ["--theta", "from 0 to 1"]),
    "theta-negative": (["--theta", "-0.1"], ["--theta", "from 0 to 1"]),
    "theta-text": (["--theta", "half"], ["--theta", "expected a number"]),
    "resolution-100000": (["--resolution", "100000"], ["--resolution", "from 16 to 1024"]),
    "resolution-text": (["--resolution", "high"], ["--resolution", "whole number"]),
    "dilation-99": (["--dilation", "99"], ["--dilation", "from 0 to 32"]),
    "steps-0": (["--steps", "0"], ["--steps", "from 1 to 1000"]),
    "seed-negative": (["--seed", "-1"], ["--seed", "from 0 to"]),
    "auto-mask-dilation": (["--auto-mask-dilation", "1000"], ["--auto-mask-dilation", "from -64 to 64"]),
    "merge-blend": (["--merge", "blend"], ["--merge", "'average'", "'copy'", "'none'"]),
    "dtype-float8": (["--dtype", "float8"], ["--dtype", "'float32'", "'float16'", "'bfloat16'"]),
    "source-blank": (["--source", "  "], ["--source", "non-empty"]),
    "unknown-option": (["--frobnicate"], ["--frobnicate"]),
}


@pytest.mark.parametrize("extra, matches", list(OPTION_CASES.values()), ids=list(OPTION_CASES))
def test_edit_option_errors_name_the_option(u, capsys, extra, matches):
    expect_error(u.edit(u.tmp / "out.glb", *extra), capsys, u.tmp, *matches)


OTHER_OPTION_CASES = {
    "render-size-100000": (lambda u: ["render", u.cow, "--out", u.tmp / "v", "--size", "100000"],
                           ["--size", "from 32 to 4096"]),
    "render-size-8": (lambda u: ["render", u.cow, "--out", u.tmp / "v", "--size", "8"], ["--size"]),
    "render-rig-six": (lambda u: ["render", u.cow, "--out", u.tmp / "v", "--rig", "six"], ["--rig", "orbit:N"]),
    "render-orbit-10**12": (lambda u: ["render", u.cow, "--out", u.tmp / "v", "--rig", "orbit:1000000000000"],
                            ["--rig", "720"]),  # checked before a single camera is built
    "eval-views-100000": (lambda u: ["eval", u.cow, u.cow, "--source", "a", "--target", "b", "--views", "100000",
                                     "--no-clip"], ["--views", "from 1 to 720"]),
    "eval-device-gpu": (lambda u: ["eval", u.cow, u.cow, "--source", "a", "--target", "b", "--no-clip",
                                   "--device", "gpu"], ["--device", "cpu", "cuda", "mps", "'gpu'"]),
    "bench-resolution-5": (lambda u: ["bench", "--out", u.tmp / "b", "--resolution", "5"],
                           ["--resolution", "from 16 to 1024"]),
    "bench-merge-blend": (lambda u: ["bench", "--out", u.tmp / "b", "--merge", "blend"],
                          ["--merge", "'none'", "'copy'", "'average'"]),
    "bench-regions-magic": (lambda u: ["bench", "--out", u.tmp / "b", "--regions", "magic"],
                            ["--regions", "'change'", "'given'", "'grounded'"]),
    "make-case-kind": (lambda u: ["make-case", u.cow, "--kind", "explode", "--out", u.tmp / "c"],
                       ["--kind", "'replace'", "'remove'", "'recolour'", "'add'"]),
    "make-case-no-out": (lambda u: ["make-case", u.cow, "--kind", "add"], ["--out"]),
    "demo-resolution": (lambda u: ["demo", "--out", u.tmp / "d", "--resolution", "3"], ["--resolution"]),
    "unknown-command": (lambda u: ["frobnicate"], ["'frobnicate'", "'render'", "'edit'"]),
    "render-orbit-0": (lambda u: ["render", u.cow, "--out", u.tmp / "v", "--rig", "orbit:0"], ["orbit"]),
    "render-orbit-text": (lambda u: ["render", u.cow, "--out", u.tmp / "v", "--rig", "orbit:many"], ["orbit"]),
    "render-frame-of-folder": (lambda u: ["render", u.cow, "--out", u.tmp / "v", "--frame-of", u.masks],
                               ["--frame-of", "is a folder"]),
    "make-case-unknown-mesh": (lambda u: ["make-case", "charactr", "--kind", "add", "--out", u.tmp / "c"],
                               ["not found", "charactr"]),
    "make-case-add-with-part": (lambda u: ["make-case", "character", "--kind", "add", "--part", "head",
                                           "--out", u.tmp / "c"], ["part"]),
    "bench-clip-weights-missing": (lambda u: ["bench", "--out", u.tmp / "b", "--quick", "--clip-weights",
                                              u.tmp / "nope"], ["nope"]),
    "eval-truth-missing": (lambda u: ["eval", u.cow, u.cow, "--source", "a", "--target", "b", "--no-clip",
                                      "--truth", u.tmp / "truth.glb"], ["truth.glb"]),
}


@pytest.mark.parametrize("argv, matches", list(OTHER_OPTION_CASES.values()), ids=list(OTHER_OPTION_CASES))
def test_other_option_errors_name_the_option(u, capsys, argv, matches):
    expect_error(argv(u), capsys, u.tmp, *matches)


# ------------------------------------------------------------------------------------------ edit checks
EDIT_CHECKS = {
    "device-gpu": (["--device", "gpu"], ["--device", "cpu", "cuda:N", "'gpu'"]),
    "device-cuda-x": (["--device", "cuda:x"], ["--device", "cpu", "cuda:N", "'cuda:x'"]),
    "same-prompts": (["--source", "A cow", "--target", "a  cow."], ["--source and --target are the same"]),
    "source-without-target": (["--source", "a cow"], ["--source and --target"]),
    "target-without-source": (["--target", "a cow"], ["--source and --target"]),
    "regions-folder-missing": (["--regions", "no-such-regions"], ["--regions folder not found"]),
}


@pytest.mark.parametrize("extra, matches", list(EDIT_CHECKS.values()), ids=list(EDIT_CHECKS))
def test_edit_checks(u, capsys, extra, matches):
    expect_error(u.edit(u.tmp / "out.glb", *FAST, *extra), capsys, u.tmp, *matches)


def test_masks_auto_needs_grounded_regions(u, capsys):
    argv = ["edit", u.cow, "--masks", "auto", "--edited-views", u.edited, "--out", u.tmp / "out.glb",
            "--source", "a cow", "--target", "a red cow"]
    expect_error(argv, capsys, u.tmp, "--masks auto", "--regions grounded")


def test_resolution_beyond_memory_names_the_gigabytes(u, capsys, monkeypatch):
    from preditor3d import limits

    needed = 1024 ** 3 * limits.BYTES_PER_VOXEL
    avail = limits.available_memory()
    if avail is None or avail >= needed:  # a machine this big: pretend it has 8 GB free
        monkeypatch.setattr(limits, "available_memory", lambda: 8 * 10**9)
    line = expect_error(u.edit(u.tmp / "out.glb", "--resolution", "1024"), capsys, u.tmp, "--resolution 1024",
                        "needs about", "GB")
    assert f"{needed / 1e9:.1f} GB" in line


def test_demo_resolution_beyond_memory(u, capsys, monkeypatch):
    from preditor3d import limits

    monkeypatch.setattr(limits, "available_memory", lambda: 10**9)
    expect_error(["demo", "--out", u.tmp / "demo", "--resolution", "1024"], capsys, u.tmp, "needs about", "GB")


# ================================================================================================ outputs
OUT_CASES = {
    "existing-folder": (lambda u: (u.tmp / "folder.glb").mkdir() or u.tmp / "folder.glb", ["is a folder"]),
    "under-a-file": (lambda u: u.cow / "sub" / "out.glb", ["cow.obj", "is a file, not a folder"]),
    "wrong-suffix": (lambda u: u.tmp / "out.fbx", ["--out must end in .glb, .gltf, .obj or .ply", "out.fbx"]),
    "no-suffix": (lambda u: u.tmp / "out", ["--out must end in"]),
    "mask-name": (lambda u: u.masks / "view_0.png", ["--out must end in"]),
    "the-input": (lambda u: u.cow, ["would overwrite the input", "cow.obj", "not even with --force"]),
    "the-input-dotted": (lambda u: u.root / ".." / "user" / "cow.obj", ["would overwrite the input"]),
}


@pytest.mark.parametrize("force", [False, True], ids=["", "force"])
@pytest.mark.parametrize("out, matches", list(OUT_CASES.values()), ids=list(OUT_CASES))
def test_edit_refuses_bad_out(u, capsys, out, matches, force):
    expect_error(u.edit(out(u), *FAST, *(["--force"] if force else [])), capsys, u.tmp, *matches)


def test_edit_refuses_a_link_to_the_input(u, capsys):
    (u.root / "link.obj").symlink_to("cow.obj")
    expect_error(u.edit(u.root / "link.obj", *FAST, "--force"), capsys, u.tmp, "would overwrite the input")


def test_edit_refuses_an_existing_output_without_force(u, capsys):
    out = u.tmp / "out.glb"
    out.write_bytes(b"the user's own file")
    expect_error(u.edit(out, *FAST), capsys, u.tmp, "already exists", "--force")


def test_edit_refuses_a_dangling_link_without_force(u, capsys):
    """A symlink is the user's file even when what it points to is gone."""
    out = u.tmp / "out.glb"
    out.symlink_to(u.tmp / "gone" / "x.glb")
    expect_error(u.edit(out, *FAST), capsys, u.tmp, "already exists")


def test_edit_refuses_an_existing_companion_without_force(u, capsys):
    """`--out new.obj` also writes new.mtl: an existing new.mtl is refused (after the work, at commit)."""
    (u.tmp / "new.mtl").write_text("newmtl mine\n")
    expect_error(u.edit(u.tmp / "new.obj", *FAST), capsys, u.tmp, "new.mtl", "already exists")


def test_edit_never_overwrites_an_input_companion_even_with_force(u, capsys):
    """spot.obj reads cow.mtl; `--out cow.obj` would write cow.mtl over it."""
    shutil.copy(u.cow, u.root / "spot.obj")
    (u.root / "cow.obj").unlink()
    expect_error(u.edit(u.root / "cow.obj", *FAST, "--force", mesh=u.root / "spot.obj"), capsys, u.tmp,
                 "would overwrite the input", "cow.mtl")


def test_failed_edit_leaves_no_new_folders(u, capsys):
    """`--out` in folders that do not exist yet: a failure (here at the write) makes none of them."""
    expect_error(u.edit(u.tmp / "new" / "deeper" / "far.glb", *FAST, mesh=far_obj(u), edited=u.nocam), capsys,
                 u.tmp, "32-bit")


def test_obj_output_of_a_material_named_like_a_path(u, capsys, tmp_path):
    """Texture files are named after materials; a material called 'wood/oak ../x' must not become a path."""
    import trimesh

    box = trimesh.creation.box()
    uv = np.random.default_rng(0).random((len(box.vertices), 2))
    mat = trimesh.visual.material.PBRMaterial(name="wood/oak ../x",
                                              baseColorTexture=Image.fromarray(np.full((8, 8, 3), 90, np.uint8)))
    box.visual = trimesh.visual.TextureVisuals(uv=uv, material=mat)
    scene = trimesh.Scene()
    scene.add_geometry(box, geom_name="a/b", node_name="a/b")
    mesh = u.root / "slash.glb"
    scene.export(mesh)
    before = snapshot(u.root)
    out = u.tmp / "out" / "boxed.obj"
    code, _, err = run_main(u.edit(out, *FAST, mesh=mesh, edited=u.nocam), capsys)
    assert code == 0, err
    assert snapshot(u.root) == before
    files = sorted(p.relative_to(out.parent) for p in out.parent.rglob("*"))
    assert all(len(f.parts) == 1 and f.name.startswith("boxed") for f in files), files
    code, _, err = run_main(["render", out, "--out", u.tmp / "again", "--size", "32"], capsys)
    assert code == 0, err


def test_obj_output_with_a_space_in_its_name_reads_back(u, capsys):
    """`--out 'my cow.obj'` writes 'mtllib my cow.mtl'; preditor3d must read its own output again."""
    from preditor3d.asset import load_asset

    out = u.tmp / "my cow.obj"
    code, _, err = run_main(u.edit(out, *FAST), capsys)
    assert code == 0, err
    back = load_asset(out)
    assert len(back.textures) >= 1  # the texture was found, not dropped to grey
    code, _, err = run_main(["render", out, "--out", u.tmp / "again", "--size", "32"], capsys)
    assert code == 0, err


def test_edit_out_in_a_blocked_place(u, capsys):
    expect_error(u.edit(Path("/proc/preditor3d-no-such-dir/out.glb"), *FAST), capsys, u.tmp, "/proc")


def test_edit_replaces_an_existing_output_with_force(u, capsys):
    out = u.tmp / "out.glb"
    out.write_bytes(b"old")
    before = snapshot(u.root)
    code, stdout, err = run_main(u.edit(out, *FAST, "--force"), capsys)
    assert code == 0, err
    assert out.read_bytes()[:4] == b"glTF" and snapshot(u.root) == before
    assert sorted(p.name for p in u.tmp.iterdir()) == ["out.glb", "user"]


def test_obj_output_is_named_after_its_stem(u, capsys):
    before = snapshot(u.root)
    out = u.root / "cow-edited.obj"
    code, stdout, err = run_main(u.edit(out, "--resolution", "32", "--json"), capsys)
    assert code == 0, err
    files = [Path(f).name for f in json.loads(stdout)["files"]]
    new = sorted(set(snapshot(u.root)) - set(before))
    assert sorted(files) == new
    assert "cow-edited.obj" in new and "cow-edited.mtl" in new
    assert all(n == "cow-edited.obj" or n == "cow-edited.mtl" or (n.startswith("cow-edited_") and n.endswith(".png"))
               for n in new), new
    after = snapshot(u.root)
    assert {k: after[k] for k in before} == before  # cow.obj, cow.mtl, cow_texture.png untouched
    text = out.read_text()
    assert "mtllib cow-edited.mtl" in text
    maps = [ln.split()[-1] for ln in (u.root / "cow-edited.mtl").read_text().splitlines() if ln.startswith("map_")]
    assert maps and all(m.startswith("cow-edited_") and (u.root / m).is_file() for m in maps)


# ================================================================================================ meshes
def bad_mesh(folder: Path, kind: str) -> Path:
    doc, data = tetra_gltf()
    if kind == "truncated-glb":
        p = folder / "truncated.glb"
        full = glb_bytes(doc, data)
        p.write_bytes(full[: len(full) - 20])
    elif kind == "length-too-big":
        p = folder / "long.glb"
        p.write_bytes(glb_bytes(doc, data, length_delta=4096))
    elif kind == "bad-magic":
        p = folder / "magic.glb"
        p.write_bytes(glb_bytes(doc, data, magic=b"glTX"))
    elif kind == "glb-version-1":
        p = folder / "v1.glb"
        p.write_bytes(glb_bytes(doc, data, version=1))
    elif kind == "invalid-json-chunk":
        p = folder / "json.glb"
        p.write_bytes(glb_bytes(None, data, json_text=b'{"asset": {"version": "2.0"}, "meshes": [}'))
    elif kind == "json-not-object":
        p = folder / "list.glb"
        p.write_bytes(glb_bytes([1, 2, 3], data))
    elif kind == "json-not-utf8":
        p = folder / "latin.glb"
        p.write_bytes(glb_bytes(None, data, json_text=b'{"asset": {"version": "2.0", "copyright": "\xe9"}}'))
    elif kind == "gltf-version-1":
        p = folder / "old.glb"
        doc["asset"]["version"] = "1.0"
        p.write_bytes(glb_bytes(doc, data))
    elif kind == "accessor-overrun":
        p = folder / "overrun.glb"
        doc, data = tetra_gltf(count=100000)
        p.write_bytes(glb_bytes(doc, data))
    elif kind == "gltf-missing-bin":
        p = folder / "scene.gltf"
        doc, _ = tetra_gltf(uri="scene.bin")
        p.write_text(json.dumps(doc))
    elif kind == "gltf-missing-image":
        p = folder / "textured.gltf"
        doc, data = tetra_gltf(uri="textured.bin")
        (folder / "textured.bin").write_bytes(data)
        doc["images"] = [{"uri": "albedo.png"}]
        p.write_text(json.dumps(doc))
    elif kind == "obj-missing-mtllib":
        (folder / "nomtl").mkdir()
        p = folder / "nomtl" / "nomtl.obj"
        shutil.copy(COW, p)  # names cow.mtl, which is not in this folder
    elif kind == "obj-missing-texture":
        sub = folder / "notex"
        sub.mkdir()
        shutil.copy(COW, sub / "cow.obj")
        shutil.copy(COW.parent / "cow.mtl", sub / "cow.mtl")
        p = sub / "cow.obj"
    elif kind == "ply-no-header":
        p = folder / "headless.ply"
        p.write_text("format ascii 1.0\nelement vertex 3\nend_header\n0 0 0\n1 0 0\n0 1 0\n")
    elif kind == "ply-truncated":
        p = folder / "short.ply"
        p.write_text("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
                     "property float z\nelement face 2\nproperty list uchar int vertex_indices\nend_header\n"
                     "0 0 0\n1 0 0\n")
    elif kind in ("empty-glb", "empty-obj", "empty-ply", "empty-gltf"):
        p = folder / f"empty.{kind.split('-')[1]}"
        p.write_bytes(b"")
    elif kind == "garbage-obj":
        p = folder / "garbage.obj"
        p.write_bytes(np.random.default_rng(8).bytes(8192))
    elif kind == "garbage-glb":
        p = folder / "garbage.glb"
        p.write_bytes(b"glTF" + np.random.default_rng(8).bytes(8192))
    elif kind == "obj-inf":
        p = folder / "inf.obj"
        p.write_text("v 0 0 0\nv inf 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 3 4\n")
    elif kind == "obj-no-faces":
        p = folder / "points.obj"
        p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    elif kind == "obj-flat-point":
        p = folder / "point.obj"
        p.write_text("v 0 0 0\nv 0 0 0\nv 0 0 0\nf 1 2 3\n")
    elif kind == "obj-index-out-of-range":
        p = folder / "index.obj"
        p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 3 99\n")
    elif kind == "fifo":
        p = folder / "fifo.obj"
        os.mkfifo(p)  # opening it would wait for a writer forever
    elif kind == "mtllib-is-a-folder":
        (folder / "mtlfolder").mkdir()
        (folder / "mtlfolder" / "cow.mtl").mkdir()
        p = folder / "mtlfolder" / "cow.obj"
        shutil.copy(COW, p)
    elif kind == "folder":
        p = folder / "folder.glb"
        p.mkdir()
    elif kind == "under-a-file":
        p = folder / "cow.obj" / "x.obj"
    elif kind == "unsupported":
        p = folder / "model.stl.txt"
        p.write_text("solid x\nendsolid x\n")
    else:
        raise AssertionError(kind)
    return p


BAD_MESHES = {
    "truncated-glb": "truncated.glb is truncated",
    "length-too-big": "long.glb is truncated",
    "bad-magic": "magic.glb is not a GLB file",
    "glb-version-1": "glTF 1 file",
    "invalid-json-chunk": "json.glb is damaged: its glTF JSON does not parse",
    "json-not-object": "list.glb is damaged",
    "json-not-utf8": "latin.glb is damaged",
    "gltf-version-1": "not a glTF 2.0 document",
    "accessor-overrun": "overrun.glb",
    "gltf-missing-bin": "refers to buffer 'scene.bin'",
    "gltf-missing-image": "refers to image 'albedo.png'",
    "obj-missing-mtllib": "names the material library 'cow.mtl'",
    "obj-missing-texture": "names the texture 'cow_texture.png'",
    "ply-no-header": "headless.ply is not a PLY file",
    "ply-truncated": "short.ply",
    "empty-glb": "empty.glb is empty (0 bytes)",
    "empty-obj": "empty.obj is empty (0 bytes)",
    "empty-ply": "empty.ply is empty (0 bytes)",
    "empty-gltf": "empty.gltf is empty (0 bytes)",
    "garbage-obj": "garbage.obj",
    "garbage-glb": "garbage.glb",
    "obj-inf": "NaN or infinite",
    "obj-no-faces": "points.obj holds no triangles",
    "obj-flat-point": "point.obj",
    "obj-index-out-of-range": "index.obj",
    "fifo": "fifo.obj",
    "mtllib-is-a-folder": "names the material library 'cow.mtl'",
    "folder": "is a folder",
    "under-a-file": "not found",
    "unsupported": "unsupported mesh format",
}


@pytest.mark.parametrize("kind, match", list(BAD_MESHES.items()), ids=list(BAD_MESHES))
def test_edit_refuses_a_damaged_mesh(u, capsys, kind, match):
    mesh = bad_mesh(u.root, kind)
    expect_error(u.edit(u.tmp / "out.glb", *FAST, mesh=mesh), capsys, u.tmp, match)


@pytest.mark.parametrize("kind", ["truncated-glb", "obj-missing-mtllib", "garbage-obj"])
def test_render_refuses_a_damaged_mesh(u, capsys, kind):
    mesh = bad_mesh(u.root, kind)
    expect_error(["render", mesh, "--out", u.tmp / "views", "--size", "32"], capsys, u.tmp, BAD_MESHES[kind])


def test_render_refuses_a_damaged_frame_of(u, capsys):
    mesh = bad_mesh(u.root, "bad-magic")
    expect_error(["render", u.cow, "--frame-of", mesh, "--out", u.tmp / "views", "--size", "32"], capsys, u.tmp,
                 BAD_MESHES["bad-magic"])


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads a file whatever its mode bits")
def test_edit_refuses_an_unreadable_mesh(u, capsys):
    u.cow.chmod(0)
    try:
        expect_error(u.edit(u.tmp / "out.glb", *FAST), capsys, u.tmp, "permission denied")
    finally:
        u.cow.chmod(0o644)


COMPRESSED = {
    "draco-used": ("KHR_draco_mesh_compression", False, "Draco"),
    "draco-required": ("KHR_draco_mesh_compression", True, "Draco"),
    "meshopt-ext": ("EXT_meshopt_compression", False, "meshoptimizer"),
    "meshopt-khr": ("KHR_meshopt_compression", False, "meshoptimizer"),
    "basisu": ("KHR_texture_basisu", False, "KTX2"),
}


@pytest.mark.parametrize("ext, required, what", list(COMPRESSED.values()), ids=list(COMPRESSED))
def test_compressed_gltf_is_refused_naming_the_extension(u, capsys, ext, required, what):
    doc, data = tetra_gltf(ext, required=required)
    mesh = u.root / "packed.glb"
    mesh.write_bytes(glb_bytes(doc, data))
    expect_error(u.edit(u.tmp / "out.glb", *FAST, mesh=mesh), capsys, u.tmp, "packed.glb", ext, what)


def test_handmade_glb_without_compression_is_read(u, capsys):
    """The control of the cases above: the same hand-built GLB without the extension renders."""
    doc, data = tetra_gltf()
    mesh = u.root / "plain.glb"
    mesh.write_bytes(glb_bytes(doc, data))
    code, _, err = run_main(["render", mesh, "--out", u.tmp / "views", "--size", "32"], capsys)
    assert code == 0, err
    assert sorted(p.name for p in (u.tmp / "views").iterdir()) == ["cameras.json", *VIEWS]


# ------------------------------------------------------------------------------------------ 32-bit floats
def far_obj(u: User) -> Path:
    """The cow plus one triangle at x = 1e300 (beyond float32, fine in float64 and OBJ text)."""
    text = u.cow.read_text()
    n = sum(1 for ln in text.splitlines() if ln.startswith("v "))
    far = u.root / "far.obj"
    far.write_text(text + f"\nv 1e300 0 0\nv 1e300 1 0\nv 1e300 0 1\nf {n + 1} {n + 2} {n + 3}\n")
    return far


@pytest.mark.parametrize("suffix", [".glb", ".ply"])
def test_far_vertex_to_float32_format_is_refused(u, capsys, suffix):
    far = far_obj(u)
    expect_error(u.edit(u.tmp / f"far{suffix}", *FAST, mesh=far, edited=u.nocam), capsys, u.tmp,
                 "beyond the 32-bit floats", "1e+300", "write .obj instead")


def test_far_vertex_to_obj_writes_no_inf_or_nan(u, capsys):
    far = far_obj(u)
    out = u.tmp / "far-edited.obj"
    code, _, err = run_main(u.edit(out, *FAST, mesh=far, edited=u.nocam), capsys)
    if code != 0:  # refusing is allowed, but then as one clean line and with nothing written
        assert_one_line(code, "", err)
        assert not out.exists()
        return
    tokens = out.read_text().lower().split()
    assert not any(t in ("inf", "-inf", "+inf", "nan", "infinity") for t in tokens)
    assert not [t for t in tokens if "inf" in t or "nan" in t]
    xs = [float(ln.split()[1]) for ln in out.read_text().splitlines() if ln.startswith("v ")]
    assert np.isfinite(xs).all() and max(xs) == pytest.approx(1e300)


# ================================================================================================ masks
def write_mask_set(folder: Path, kind: str) -> Path:
    m = folder / f"masks-{kind}"
    m.mkdir()
    size, names, value = 256, VIEWS, 255
    if kind == "small":
        size = 128
    elif kind == "three":
        names = VIEWS[:3]
    elif kind == "empty":
        value = 0
    elif kind == "orbit-names":
        names = [f"view_{k:03d}.png" for k in range(4)]
    for n in names:
        img = np.zeros((size, size), np.uint8)
        img[100:150, 100:150] = value
        Image.fromarray(img).save(m / n)
    if kind == "bomb":  # a PNG header claiming 30000×30000 pixels (a decompression bomb), no data
        import zlib

        def chunk(t: bytes, d: bytes) -> bytes:
            return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d))

        header = chunk(b"IHDR", struct.pack(">IIBBBBB", 30000, 30000, 8, 0, 0, 0, 0))
        (m / VIEWS[0]).write_bytes(b"\x89PNG\r\n\x1a\n" + header + chunk(b"IDAT", zlib.compress(b"\0" * 100))
                                   + chunk(b"IEND", b""))
    elif kind == "truncated-png":
        data = (m / VIEWS[1]).read_bytes()
        (m / VIEWS[1]).write_bytes(data[: len(data) // 2])
    elif kind == "folder-named-like-a-mask":
        (m / VIEWS[3]).unlink()
        (m / VIEWS[3]).mkdir()
    elif kind == "fifo-named-like-a-mask":
        (m / VIEWS[3]).unlink()
        os.mkfifo(m / VIEWS[3])
    elif kind == "one-small":
        Image.fromarray(np.full((255, 256), 255, np.uint8)).save(m / VIEWS[2])
    elif kind == "not-png":
        (m / VIEWS[1]).write_bytes(b"\x89PNG\r\n\x1a\n this is not a picture")
    elif kind == "transparent-nothing":
        for n in names:
            Image.fromarray(np.zeros((size, size, 4), np.uint8), "RGBA").save(m / n)
    return m


MASK_ERRORS = {
    "small": "128×128, expected 256×256",
    "three": "missing view_3.png",
    "orbit-names": "missing view_0.png",
    "empty": "all masks",
    "one-small": "view_2.png is 256×255",
    "not-png": "cannot read image",
    "transparent-nothing": "all masks",
    "bomb": "cannot read image",
    "truncated-png": "cannot read image",
    "folder-named-like-a-mask": "view_3.png",
    "fifo-named-like-a-mask": "view_3.png",
}


@pytest.mark.parametrize("kind, match", list(MASK_ERRORS.items()), ids=list(MASK_ERRORS))
def test_edit_refuses_bad_masks(u, capsys, kind, match):
    masks = write_mask_set(u.root, kind)
    expect_error(u.edit(u.tmp / "out.glb", *FAST, masks=masks), capsys, u.tmp, match)


def test_edit_refuses_bad_region_masks(u, capsys):
    regions = write_mask_set(u.root, "small")
    expect_error(u.edit(u.tmp / "out.glb", *FAST, "--regions", regions), capsys, u.tmp, "128×128")


def test_edit_refuses_masks_that_are_a_file(u, capsys):
    expect_error(u.edit(u.tmp / "out.glb", *FAST, masks=u.cow), capsys, u.tmp, "is a file, not a folder")


def _mask_images(kind: str) -> tuple[Image.Image | bytes, np.ndarray]:
    """A mask image painted the way some tool writes it, and the mask the painter meant (64×64)."""
    meant = np.zeros((64, 64), bool)
    meant[10:30, 20:50] = True
    if kind == "16-bit":  # 0..65535: inside 40000 (61 %), outside 20000 (31 %); clipping to 255 would fill all
        img = Image.fromarray(np.where(meant, 40000, 20000).astype(np.uint16))
    elif kind == "16-bit-rgb":  # 48-bit RGB PNG (Pillow writes none, so by hand): grey 45000 in, 25000 out
        grey = np.where(meant, 45000, 25000).astype(">u2")
        img = png_by_hand(np.repeat(grey[..., None], 3, axis=-1), colour_type=2)
    elif kind == "16-bit-grey-alpha":  # 16-bit grey + 16-bit alpha, opaque everywhere
        la = np.stack([np.where(meant, 65535, 0), np.full(meant.shape, 65535)], axis=-1).astype(">u2")
        img = png_by_hand(la, colour_type=4)
    elif kind == "palette":  # index 1 is white, index 0 is black
        img = Image.fromarray(meant.astype(np.uint8), "P")
        img.putpalette([0, 0, 0, 255, 255, 255] + [0] * 762)
    elif kind == "palette-inverted-indices":  # index 0 is white: the index is not the grey
        img = Image.fromarray((~meant).astype(np.uint8), "P")
        img.putpalette([255, 255, 255, 0, 0, 0] + [0] * 762)
    elif kind == "alpha-layer-red":  # red strokes on a transparent layer (red is dark as grey)
        rgba = np.zeros((64, 64, 4), np.uint8)
        rgba[meant] = [255, 0, 0, 255]
        img = Image.fromarray(rgba, "RGBA")
    elif kind == "alpha-layer-black":  # black strokes on a transparent layer
        rgba = np.zeros((64, 64, 4), np.uint8)
        rgba[..., :3] = 255
        rgba[meant] = [0, 0, 0, 255]
        img = Image.fromarray(rgba, "RGBA")
    elif kind == "grey-alpha":
        la = np.zeros((64, 64, 2), np.uint8)
        la[meant] = [255, 255]
        img = Image.fromarray(la, "LA")
    elif kind == "rgb-white":
        rgb = np.zeros((64, 64, 3), np.uint8)
        rgb[meant] = 255
        img = Image.fromarray(rgb, "RGB")
    elif kind == "one-bit":
        img = Image.fromarray(meant).convert("1")
    else:
        raise AssertionError(kind)
    return img, meant


def png_by_hand(pixels: np.ndarray, colour_type: int) -> bytes:
    """A 16-bit PNG file (big-endian samples), written chunk by chunk."""
    import zlib

    h, w = pixels.shape[:2]
    raw = b"".join(b"\x00" + pixels[y].astype(">u2").tobytes() for y in range(h))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    data = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 16, colour_type, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))
    return data


MASK_KINDS = ["16-bit", "16-bit-rgb", "16-bit-grey-alpha", "palette", "palette-inverted-indices", "alpha-layer-red",
              "alpha-layer-black", "grey-alpha", "rgb-white", "one-bit"]


@pytest.mark.parametrize("kind", MASK_KINDS)
def test_masks_are_read_as_meant(tmp_path, kind):
    from preditor3d.cameras import four_view_rig
    from preditor3d.viewsio import read_masks

    img, meant = _mask_images(kind)
    for k in range(4):
        if isinstance(img, bytes):
            (tmp_path / VIEWS[k]).write_bytes(img)
        else:
            img.save(tmp_path / VIEWS[k])
    masks = read_masks(tmp_path, four_view_rig(size=64))
    assert masks.shape == (4, 64, 64)
    for m in masks:
        np.testing.assert_array_equal(m, meant)


def test_edit_with_16_bit_masks(u, capsys):
    before = snapshot(u.root)
    code, _, err = run_main(u.edit(u.tmp / "out.ply", *FAST, masks=u.masks16), capsys)
    assert code == 0, err
    assert snapshot(u.root) == before and (u.tmp / "out.ply").is_file()


# ================================================================================================ edited views
def edited_variant(u: User, kind: str, capsys) -> Path:
    d = u.root / f"edited-{kind}"
    if kind in ("size-128", "orbit", "frame-of-other"):
        extra = {"size-128": ["--size", "128"], "orbit": ["--rig", "orbit:4"],
                 "frame-of-other": ["--frame-of", far_obj(u)]}[kind]
        assert main(["render", str(u.cow), "--out", str(d), *map(str, extra)]) == 0
        capsys.readouterr()
        return d
    shutil.copytree(u.edited, d)
    cams = d / "cameras.json"
    meta = json.loads(cams.read_text())
    if kind == "malformed-json":
        cams.write_text(cams.read_text()[:-40])
    elif kind == "json-list":
        cams.write_text("[]")
    elif kind == "missing-key":
        meta.pop("views", None)
        meta.pop("cameras", None)
        meta.pop("fov", None)
        cams.write_text(json.dumps(meta))
    elif kind == "frame-shifted":
        meta["frame"]["center"] = [c + 0.5 for c in meta["frame"]["center"]]
        cams.write_text(json.dumps(meta))
    elif kind == "nan-camera":
        meta["views"][1]["c2w"][0][3] = float("nan")  # Python's json writes (and reads) NaN
        cams.write_text(json.dumps(meta))
    elif kind == "zero-size":
        for v in meta["views"]:
            v["width"] = v["height"] = 0
        cams.write_text(json.dumps(meta))
    elif kind == "other-convention":
        meta["convention"] = "blender-v0"
        cams.write_text(json.dumps(meta))
    elif kind == "binary":
        cams.write_bytes(b"\xff\xfe\x00garbage")
    elif kind == "view-not-png":
        (d / VIEWS[3]).write_bytes(b"not a png")
    else:
        raise AssertionError(kind)
    return d


EDITED_ERRORS = {
    "size-128": ["cameras.json", "128×128"],
    "orbit": ["cameras.json", "view_000"],
    "frame-of-other": ["cameras.json"],
    "malformed-json": ["cameras.json is not valid JSON"],
    "json-list": ["cameras.json is not a valid cameras file"],
    "missing-key": ["cameras.json is not a valid cameras file"],
    "frame-shifted": ["cameras.json", "another frame"],
    "binary": ["cameras.json"],
    "nan-camera": ["cameras.json", "non-finite"],
    "zero-size": ["cameras.json"],
    "other-convention": ["cameras.json", "convention"],
    "view-not-png": ["cannot read image", "view_3.png"],
}


@pytest.mark.parametrize("kind, matches", list(EDITED_ERRORS.items()), ids=list(EDITED_ERRORS))
def test_edit_refuses_edited_views_of_another_rig(u, capsys, kind, matches):
    edited = edited_variant(u, kind, capsys)
    expect_error(u.edit(u.tmp / "out.glb", *FAST, edited=edited), capsys, u.tmp, *matches)


def test_edited_views_without_cameras_json_are_accepted(u, capsys):
    before = snapshot(u.root)
    code, stdout, err = run_main(u.edit(u.tmp / "out.glb", *FAST, edited=u.nocam), capsys)
    assert code == 0, err
    assert stdout.startswith("wrote ") and (u.tmp / "out.glb").is_file() and snapshot(u.root) == before


# ================================================================================================ weights
@pytest.fixture
def no_weights(tmp_path, monkeypatch):
    (tmp_path / "weights").mkdir()
    (tmp_path / "hf").mkdir()
    monkeypatch.setenv("PREDITOR3D_WEIGHTS", str(tmp_path / "weights"))
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hf"))
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))


def test_missing_mvdream_weights_name_the_repository(u, capsys, no_weights):
    argv = ["edit", u.cow, "--masks", u.masks, "--source", "a cow", "--target", "a red cow",
            "--out", u.tmp / "out.glb"]
    expect_error(argv, capsys, u.tmp, MVDREAM)


def test_mvdream_weights_option_naming_nothing(u, capsys, no_weights):
    argv = ["edit", u.cow, "--masks", u.masks, "--source", "a cow", "--target", "a red cow",
            "--weights", u.tmp / "nope", "--out", u.tmp / "out.glb"]
    expect_error(argv, capsys, u.tmp, "nope")


def test_missing_grounding_weights_name_the_repository(u, capsys, no_weights):
    argv = u.edit(u.tmp / "out.glb", "--regions", "grounded", "--source", "a cow", "--target", "a red cow")
    expect_error(argv, capsys, u.tmp, DINO)


# ============================================================================================ make-case, render, bench
def test_failed_make_case_leaves_nothing(u, capsys):
    import trimesh

    box = u.root / "box.glb"
    trimesh.creation.box().export(box)
    expect_error(["make-case", box, "--kind", "replace", "--out", u.tmp / "case"], capsys, u.tmp,
                 "single part")


def test_make_case_unknown_part_leaves_nothing(u, capsys):
    expect_error(["make-case", "character", "--kind", "remove", "--part", "tail", "--out", u.tmp / "case"], capsys,
                 u.tmp, "tail")


def test_make_case_twice_and_never_over_its_input(u, capsys):
    case = u.tmp / "case"
    code, _, err = run_main(["make-case", "character", "--kind", "recolour", "--out", case], capsys)
    assert code == 0, err
    expect_error(["make-case", "character", "--kind", "recolour", "--out", case], capsys, u.tmp,
                 "already exists", "--force")
    expect_error(["make-case", case / "original.glb", "--kind", "recolour", "--out", case, "--force"], capsys,
                 u.tmp, "would overwrite the input", "original.glb")
    first = snapshot(case)
    code, _, err = run_main(["make-case", "character", "--kind", "recolour", "--out", case, "--force",
                             "--seed", "3"], capsys)
    assert code == 0, err
    again = snapshot(case)
    assert set(again) == set(first) and again != first  # replaced in place, nothing else left
    assert not staging_left(u.tmp)


def test_render_twice(u, capsys):
    out = u.tmp / "views"
    code, _, err = run_main(["render", u.cow, "--out", out, "--size", "32"], capsys)
    assert code == 0, err
    expect_error(["render", u.cow, "--out", out, "--size", "32"], capsys, u.tmp, "already exists", "--force")
    code, _, err = run_main(["render", u.cow, "--out", out, "--size", "48", "--force"], capsys)
    assert code == 0, err
    assert Image.open(out / VIEWS[0]).size == (48, 48)
    assert sorted(p.name for p in out.iterdir()) == ["cameras.json", *VIEWS]


def test_render_into_the_masks_folder_needs_force(u, capsys):
    expect_error(["render", u.cow, "--out", u.masks, "--size", "32"], capsys, u.tmp, "view_0.png", "already exists")


def test_render_never_overwrites_a_texture_it_reads(u, capsys):
    """A texture named like a view: `render --out` its own folder, with --force, would replace it."""
    (u.root / "cow_texture.png").rename(u.root / "view_0.png")
    mtl = u.root / "cow.mtl"
    mtl.write_text(mtl.read_text().replace("cow_texture.png", "view_0.png"))
    expect_error(["render", u.cow, "--out", u.root, "--size", "32", "--force"], capsys, u.tmp,
                 "would overwrite the input", "view_0.png")


def test_render_out_is_a_file(u, capsys):
    expect_error(["render", u.cow, "--out", u.cow], capsys, u.tmp, "is a file, not a folder")


def test_demo_out_is_a_file(u, capsys):
    expect_error(["demo", "--out", u.cow], capsys, u.tmp, "is a file, not a folder")


def test_bench_meshes_folder_missing(u, capsys):
    expect_error(["bench", "--out", u.tmp / "bench", "--meshes", u.tmp / "nope", "--quick"], capsys, u.tmp,
                 "--meshes folder not found")


def test_bench_meshes_is_a_file(u, capsys):
    expect_error(["bench", "--out", u.tmp / "bench", "--meshes", u.cow, "--quick"], capsys, u.tmp,
                 "is a file, not a folder")


def test_bench_skips_a_broken_mesh_beside_a_good_one(u):
    """(A whole `bench --quick` run takes ~25 s on 2 cores; the choice it makes is tested directly.)"""
    from preditor3d.evaluate.runner import usable_meshes

    folder = u.tmp / "meshes"
    folder.mkdir()
    for n in COW_FILES:
        shutil.copy(COW.parent / n, folder / n)
    bad_mesh(folder, "truncated-glb")
    (folder / "notes.txt").write_text("not a mesh")
    before = snapshot(folder)
    ok, notes = usable_meshes(folder)
    assert [p.name for p in ok] == ["cow.obj"]
    assert len(notes) == 1 and "truncated.glb skipped" in notes[0] and "truncated" in notes[0]
    assert "\n" not in notes[0] and snapshot(folder) == before


def test_bench_meshes_folder_without_meshes(u, capsys):
    folder = u.tmp / "meshes"
    folder.mkdir()
    (folder / "readme.txt").write_text("nothing here")
    expect_error(["bench", "--out", u.tmp / "bench", "--meshes", folder, "--quick", "--resolution", "32",
                  "--merge", "copy", "--regions", "given"], capsys, u.tmp, "no meshes")


def test_eval_missing_edited_mesh(u, capsys):
    expect_error(["eval", u.cow, u.tmp / "nope.glb", "--source", "a", "--target", "b", "--no-clip"], capsys,
                 u.tmp, "not found", "nope.glb")


def test_eval_damaged_edited_mesh(u, capsys):
    bad = bad_mesh(u.root, "bad-magic")
    expect_error(["eval", u.cow, bad, "--source", "a", "--target", "b", "--no-clip", "--views", "2"], capsys,
                 u.tmp, "magic.glb")


# ================================================================================================ stale staging
@pytest.mark.parametrize("command", ["render", "edit"])
def test_stale_staging_folder_is_removed_by_the_next_run(u, capsys, command):
    out_dir = u.tmp / "out"
    out_dir.mkdir()
    stale = out_dir / f"{STAGE_PREFIX}{dead_pid()}-abcd{STAGE_SUFFIX}"
    stale.mkdir()
    (stale / "half-written.glb").write_bytes(b"")
    alive = out_dir / f"{STAGE_PREFIX}{os.getppid()}-beef{STAGE_SUFFIX}"  # a live process's: not ours to remove
    alive.mkdir()
    if command == "render":
        argv = ["render", u.cow, "--out", out_dir, "--size", "32", "--force"]
    else:
        argv = u.edit(out_dir / "edited.glb", *FAST)
    code, _, err = run_main(argv, capsys)
    assert code == 0, err
    assert not stale.exists() and alive.is_dir()
    left = sorted(p.name for p in out_dir.iterdir())
    assert left == sorted([alive.name] + (["cameras.json", *VIEWS] if command == "render" else ["edited.glb"]))


# ================================================================================================ real process
def test_console_script_errors_are_one_line(u):
    """Only a real process shows what Python itself prints: each of these is one line, no traceback."""
    exe = console_script()
    env = quiet_env(u.tmp)
    magic = bad_mesh(u.root, "bad-magic")
    doc, data = tetra_gltf("KHR_draco_mesh_compression")
    draco = u.root / "draco.glb"
    draco.write_bytes(glb_bytes(doc, data))
    runs = {
        "guidance": (u.edit(u.tmp / "o.glb", "--guidance", "nan"), "--guidance"),
        "magic": (u.edit(u.tmp / "o.glb", mesh=magic), "magic.glb"),
        "draco": (u.edit(u.tmp / "o.glb", mesh=draco), "KHR_draco_mesh_compression"),
        "masks": (u.edit(u.tmp / "o.glb", masks=u.tmp / "nope"), "masks folder not found"),
        "input": (u.edit(u.cow, "--force"), "would overwrite the input"),
        "device": (u.edit(u.tmp / "o.glb", "--device", "cuda:x"), "--device"),
    }
    before = snapshot(u.tmp)
    for name, (argv, match) in runs.items():
        done = subprocess.run([exe, *map(str, argv)], capture_output=True, text=True, timeout=120, env=env)
        assert_one_line(done.returncode, done.stdout, done.stderr, match)
        assert snapshot(u.tmp) == before, name


def test_console_script_missing_weights_is_one_line(u):
    exe = console_script()
    env = quiet_env(u.tmp)
    before = snapshot(u.tmp)
    done = subprocess.run([exe, "edit", str(u.cow), "--masks", str(u.masks), "--source", "a cow", "--target",
                           "a red cow", "--out", str(u.tmp / "o.glb")], capture_output=True, text=True,
                          timeout=120, env=env)
    assert_one_line(done.returncode, done.stdout, done.stderr, MVDREAM)
    assert snapshot(u.tmp) == before


# ------------------------------------------------------------------------------------------ signals
def _assert_interrupted(proc_rc: int, out: str, err: str, status: int = 130, word: str = "interrupted"):
    assert proc_rc == status, f"exit code {proc_rc} (expected {status}); stderr: {err!r}"
    assert "Traceback" not in err, err
    assert out == "", out
    assert err.endswith("\n") and err.count("\n") == 1, f"stderr is not one line: {err!r}"
    assert err.startswith(f"preditor3d: {word}"), err


def _spawn_edit(u: User, out: Path, *extra: str) -> subprocess.Popen:
    argv = [console_script(), *map(str, u.edit(out, "--quiet", *extra))]
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=quiet_env(u.tmp))


def _signal_after(proc: subprocess.Popen, seconds: float, signum: int) -> tuple[int, str, str]:
    time.sleep(seconds)
    assert proc.poll() is None, f"the run ended before the signal: {proc.communicate()}"
    proc.send_signal(signum)
    out, err = proc.communicate(timeout=120)
    return proc.returncode, out, err


_HANDLERS_AT: list[float] = []


def _handlers_installed_after() -> float:
    """Seconds from spawning Python to its having run our signal handlers' module, here and now (the
    slowest of 3). Before that Python's own handler answers Ctrl-C (a traceback), a window no code of
    ours can close; it is about 0.05 s on a quiet machine, more on a loaded one."""
    if not _HANDLERS_AT:
        runs = []
        for _ in range(3):
            t = time.monotonic()
            subprocess.run([sys.executable, "-c", "import preditor3d._signals"], check=True)
            runs.append(time.monotonic() - t)
        _HANDLERS_AT.append(max(runs))
    return _HANDLERS_AT[0]


@pytest.mark.parametrize("delay", [0.1, 0.2, 0.3, 0.4])
def test_ctrl_c_at_start_up(u, delay):
    """SIGINT while the process imports (trimesh's import used to swallow it and the run went on; a
    signal during the CLI's own imports escaped the console script as a traceback). The earliest signal
    comes once the handlers can be in place, whatever this machine's load."""
    before = snapshot(u.tmp)
    out = u.tmp / "out.glb"
    delay = max(delay, 1.5 * _handlers_installed_after())
    rc, stdout, err = _signal_after(_spawn_edit(u, out, "--resolution", "32"), delay, signal.SIGINT)
    _assert_interrupted(rc, stdout, err)
    assert snapshot(u.tmp) == before


@pytest.mark.parametrize("delay", [1.5, 3.0])
def test_ctrl_c_mid_stage(u, delay):
    before = snapshot(u.tmp)
    rc, stdout, err = _signal_after(_spawn_edit(u, u.tmp / "out.glb", "--resolution", "256"), delay, signal.SIGINT)
    _assert_interrupted(rc, stdout, err)
    assert snapshot(u.tmp) == before


def test_ctrl_c_pressed_again_and_again(u):
    """An impatient user keeps pressing Ctrl-C while the first one is being handled (the clean-up, the
    message, the exit): still one line, 130, nothing left."""
    before = snapshot(u.tmp)
    proc = _spawn_edit(u, u.tmp / "out.glb", "--resolution", "256")
    time.sleep(2.0)
    assert proc.poll() is None, "the run ended before the signal"
    deadline = time.monotonic() + 10
    while proc.poll() is None and time.monotonic() < deadline:
        proc.send_signal(signal.SIGINT)
        time.sleep(0.002)
    stdout, err = proc.communicate(timeout=120)
    _assert_interrupted(proc.returncode, stdout, err)
    assert snapshot(u.tmp) == before


@pytest.mark.parametrize("delay", [0.15, 0.3])
def test_sigterm_at_start_up(u, delay):
    before = snapshot(u.tmp)
    rc, stdout, err = _signal_after(_spawn_edit(u, u.tmp / "out.glb", "--resolution", "32"), delay, signal.SIGTERM)
    _assert_interrupted(rc, stdout, err, status=143, word="terminated")
    assert snapshot(u.tmp) == before


def test_ctrl_c_during_render(u):
    """A folder output (render of a 60-view orbit): interrupted mid-run, no folder appears."""
    before = snapshot(u.tmp)
    argv = [console_script(), "render", str(u.cow), "--out", str(u.tmp / "orbit"), "--rig", "orbit:60",
            "--size", "512"]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=quiet_env(u.tmp))
    rc, stdout, err = _signal_after(proc, 2.0, signal.SIGINT)
    _assert_interrupted(rc, stdout, err)
    assert snapshot(u.tmp) == before


def test_sigterm_mid_stage(u):
    before = snapshot(u.tmp)
    rc, stdout, err = _signal_after(_spawn_edit(u, u.tmp / "out.glb", "--resolution", "256"), 2.0, signal.SIGTERM)
    _assert_interrupted(rc, stdout, err, status=143, word="terminated")
    assert snapshot(u.tmp) == before


# A run of main() that sends itself SIGINT at one exact moment of writing the output.
_SELF_INTERRUPT = r"""
import os, pathlib, signal, sys
import preditor3d.cli as cli
import preditor3d.safeio as safeio
moment = sys.argv[1]
state = {"n": 0}
def fire():
    state["n"] += 1
    if state["n"] == 1:
        os.kill(os.getpid(), signal.SIGINT)
if moment in ("first-file-written", "first-file-renamed"):
    real = pathlib.Path.write_bytes if moment == "first-file-written" else pathlib.Path.replace
    name = "write_bytes" if moment == "first-file-written" else "replace"
    def hooked(self, *a, **k):
        r = real(self, *a, **k)
        if safeio.STAGE_PREFIX in str(self):
            fire()
        return r
    setattr(pathlib.Path, name, hooked)
elif moment == "before-commit":
    real_commit = safeio.StagedOutput.commit
    def commit(self):
        fire()
        return real_commit(self)
    safeio.StagedOutput.commit = commit
elif moment == "during-commit":
    real_replace = os.replace
    def replace(a, b):
        r = real_replace(a, b)
        if safeio.STAGE_PREFIX in str(a) and safeio.STAGE_PREFIX not in str(b):  # out of the staging folder
            fire()
        return r
    safeio.os.replace = replace
sys.exit(cli.main(sys.argv[2:]))
"""


@pytest.mark.parametrize("moment", ["first-file-written", "first-file-renamed", "before-commit", "during-commit"])
def test_ctrl_c_while_writing(u, moment):
    """Deterministic: the OBJ output is 4 files; SIGINT arrives after the first is written / renamed in
    the staging folder, just before the commit, or between the moves of the commit."""
    out_dir = u.tmp / "out"
    out_dir.mkdir()
    (out_dir / "keep.txt").write_text("the user's")  # an existing folder: the commit moves file by file
    out = out_dir / "edited.obj"
    before = snapshot(u.tmp)
    argv = [sys.executable, "-c", _SELF_INTERRUPT, moment, *map(str, u.edit(out, *FAST))]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=300, env=quiet_env(u.tmp))
    assert done.returncode == 130, done.stderr
    assert "Traceback" not in done.stderr and done.stdout == ""
    assert done.stderr.count("\n") == 1 and done.stderr.startswith("preditor3d: interrupted"), done.stderr
    assert not staging_left(u.tmp)
    after = snapshot(u.tmp)
    assert {k: after.get(k) for k in before} == before  # nothing the user had changed
    new = sorted(set(after) - set(before))
    if moment != "during-commit":
        assert new == [], new
    else:  # the moves had begun: the output must be whole, and the line must not say nothing was written
        names = [Path(n).name for n in new]
        assert new == [] or ("edited.obj" in names and "edited.mtl" in names), new
        if new:
            assert "nothing was written" not in done.stderr, done.stderr
