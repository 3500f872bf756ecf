"""The ``preditor3d`` command: help, render, edit, and one-line errors that leave no output behind."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy import ndimage

from conftest import CHARACTER, console_script
from preditor3d.asset import load_asset, write_scene
from preditor3d.cli import build_parser, main
from preditor3d.pipeline import render_views
from preditor3d.viewsio import read_cameras, read_views, write_masks

STAGES = ["render", "edit 2D", "regions 2D", "field", "reconstruct", "lift", "merge", "extract"]
SUBCOMMANDS = ["render", "edit", "demo", "eval", "bench", "make-case", "batch", "serve"]


def digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def case(tmp_path_factory) -> dict[str, Path]:
    """A user's folder: the character mesh, its masks around the antenna, and edited views rendered from
    the character without its antenna (the 256-px views the CLI's edit command works on)."""
    root = tmp_path_factory.mktemp("case")
    mesh = root / "character.glb"
    shutil.copy(CHARACTER, mesh)
    shutil.copytree(CHARACTER.parent / "Textures", root / "Textures")  # the GLB's texture is an external file
    asset = load_asset(mesh)
    gt = root / "no-antenna.glb"
    write_scene({p.name: p.mesh for p in asset.parts if p.name != "antenna"}, gt)
    assert main(["render", str(gt), "--frame-of", str(mesh), "--out", str(root / "edited")]) == 0
    views = render_views(asset)
    antenna = np.isin(views.face_id, np.flatnonzero(asset.face_part == asset.part_names.index("antenna")))
    masks = ndimage.binary_dilation(antenna, np.ones((1, 3, 3), bool), iterations=6)
    write_masks(masks, root / "masks", views.rig.view_names)
    return {"root": root, "mesh": mesh, "masks": root / "masks", "edited": root / "edited"}


def run_main(argv, capsys) -> tuple[int, str, str]:
    try:
        code = main([str(a) for a in argv])
    except SystemExit as e:  # argparse: --help, usage errors
        code = e.code
    out = capsys.readouterr()
    return code, out.out, out.err


# ----------------------------------------------------------------------------------------------- help
def test_help(capsys):
    code, out, _ = run_main(["--help"], capsys)
    assert code == 0 and "usage: preditor3d" in out
    for name in SUBCOMMANDS:
        assert name in out


@pytest.mark.parametrize("sub", SUBCOMMANDS)
def test_subcommand_help(sub, capsys):
    code, out, _ = run_main([sub, "--help"], capsys)
    assert code == 0 and f"usage: preditor3d {sub}" in out
    assert "--out" in out or sub in ("eval", "serve")


def test_no_command_prints_help_and_fails(capsys):
    code, out, _ = run_main([], capsys)
    assert code == 2 and "usage: preditor3d" in out


def test_a_signal_that_an_import_turned_into_an_error_is_an_interrupt(capsys, monkeypatch):
    """Ctrl-C while numpy's C part loads comes out as an ImportError (of "datetime"); the run was
    interrupted all the same: status 130 and the one line, not an import error or a traceback."""
    import signal

    import preditor3d.cli as cli
    from preditor3d import _signals

    def broken():
        raise ImportError('PyCapsule_Import could not import module "datetime"')

    monkeypatch.setattr(_signals, "_received", [signal.SIGINT])
    monkeypatch.setattr(cli, "build_parser", broken)
    code, out, err = run_main(["edit"], capsys)
    assert code == 130 and out == "" and err == "preditor3d: interrupted; nothing was written\n"


def test_edit_help_lists_every_option(capsys):
    _, out, _ = run_main(["edit", "--help"], capsys)
    for flag in ("--masks", "--edited-views", "--source", "--target", "--merge", "--resolution", "--dilation",
                 "--theta", "--no-keep-original", "--json", "--regions", "--weights"):
        assert flag in out


def test_edit_defaults_are_the_stage_configs():
    """No default is written twice: what `edit` does without options is what the configs say."""
    from preditor3d.edit2d.mvdream.config import MVDreamEditConfig
    from preditor3d.evaluate.config import EvalConfig
    from preditor3d.options import option_values

    args = build_parser().parse_args(["edit", "m.glb", "--out", "o.glb", "--masks", "m"])
    assert option_values(MVDreamEditConfig, args, "mvdream_") == {
        k: getattr(MVDreamEditConfig(), k) for k in ("seed", "steps", "guidance", "guidance_source", "skip")}
    args = build_parser().parse_args(["eval", "a.glb", "b.glb", "--source", "a", "--target", "b"])
    assert args.views == EvalConfig().views


# ----------------------------------------------------------------------------------------------- render
def test_render_writes_pngs_and_cameras(case, tmp_path, capsys):
    out = tmp_path / "views"
    before = digest(case["root"])
    code, stdout, err = run_main(["render", case["mesh"], "--out", out, "--size", 64], capsys)
    assert code == 0 and err == "" and "4 views" in stdout
    assert sorted(p.name for p in out.iterdir()) == ["cameras.json"] + [f"view_{k}.png" for k in range(4)]
    img = Image.open(out / "view_0.png")
    assert img.mode == "RGBA" and img.size == (64, 64)
    rig, frame = read_cameras(out)
    asset = load_asset(case["mesh"])
    np.testing.assert_allclose(frame.center, asset.frame.center)
    assert frame.scale == pytest.approx(asset.frame.scale)
    assert [c.azimuth for c in rig] == [0, 90, 180, 270] and rig.size == (64, 64)
    assert digest(case["root"]) == before  # the input is only read


def test_render_orbit_and_frame_of(case, tmp_path, capsys):
    out = tmp_path / "orbit"
    code, _, _ = run_main(["render", case["root"] / "no-antenna.glb", "--frame-of", case["mesh"], "--out", out,
                           "--rig", "orbit:6", "--size", 32], capsys)
    assert code == 0
    views = read_views(out)
    assert views.count == 6
    _, frame = read_cameras(out)
    ref = load_asset(case["mesh"]).frame
    np.testing.assert_allclose(frame.center, ref.center)  # rendered in the original's frame
    ref_rig, _ = read_cameras(case["edited"])
    assert views.rig[0].distance == pytest.approx(ref_rig[0].distance)


# ----------------------------------------------------------------------------------------------- edit
def test_edit_writes_a_glb_and_prints_seconds(case, tmp_path, capsys):
    out = tmp_path / "out" / "edited.glb"
    before = digest(case["root"])
    code, stdout, err = run_main(["edit", case["mesh"], "--masks", case["masks"], "--edited-views", case["edited"],
                                  "--out", out, "--resolution", 64, "--json"], capsys)
    assert code == 0, err
    summary = json.loads(stdout)
    assert list(summary["seconds"]) == STAGES
    assert all(isinstance(v, (int, float)) and v >= 0 for v in summary["seconds"].values())
    assert summary["seconds_total"] == pytest.approx(sum(summary["seconds"].values()), abs=0.01)
    assert summary["output"] == str(out) and summary["resolution"] == 64 and summary["merge"] == "average"
    assert summary["voxels"]["M_i"] > 0
    assert summary["faces"].get("antenna", 0) < 10 and "torso" in summary["faces"]  # (120 before)
    assert out.is_file() and sorted(p.name for p in out.parent.iterdir()) == ["edited.glb"]
    back = load_asset(out)
    assert {"arm-left", "arm-right", "preditor3d_edited_region"} <= set(back.part_names)  # the patch node
    if "antenna" in back.part_names:  # only faces hidden inside the torso may remain (its base cap)
        ref = load_asset(case["mesh"])
        torso = ref.parts[ref.part_names.index("torso")].mesh
        left = back.parts[back.part_names.index("antenna")].mesh.vertices
        assert np.all((left >= torso.bounds[0]) & (left <= torso.bounds[1]))
    assert sum(summary["faces"].values()) == len(back.faces)
    assert digest(case["root"]) == before


def test_edit_plain_output_and_merge_modes(case, tmp_path, capsys):
    for mode in ("copy", "none"):
        out = tmp_path / f"{mode}.ply"
        code, stdout, err = run_main(["edit", case["mesh"], "--masks", case["masks"], "--edited-views",
                                      case["edited"], "--out", out, "--resolution", 32, "--merge", mode,
                                      "--quiet"], capsys)
        assert code == 0, err
        assert stdout.startswith(f"wrote {out}") and out.is_file()


def test_edit_reads_make_case_region_folders(case, tmp_path, capsys):
    """``--regions DIR`` takes one set of region masks (for what goes and what comes alike), or DIR's
    ``original/`` and ``edited/`` sets, as ``make-case`` writes them: nothing came here, so M_e is empty."""
    both = tmp_path / "regions"
    shutil.copytree(case["masks"], both / "original")
    (both / "edited").mkdir()
    for png in case["masks"].glob("view_*.png"):
        Image.fromarray(np.zeros(np.asarray(Image.open(png)).shape[:2], np.uint8)).save(both / "edited" / png.name)
    voxels = {}
    for name, regions in (("one", case["masks"]), ("two", both)):
        out = tmp_path / f"{name}.glb"
        code, stdout, err = run_main(["edit", case["mesh"], "--masks", case["masks"], "--edited-views",
                                      case["edited"], "--regions", regions, "--resolution", 32, "--json",
                                      "--out", out], capsys)
        assert code == 0, err
        voxels[name] = json.loads(stdout)["voxels"]
    assert voxels["one"]["M_e"] > 0 and voxels["two"]["M_e"] == 0
    assert voxels["two"]["M_i"] == voxels["one"]["M_i"] > 0
    for png in (both / "edited").glob("*.png"):  # both sets empty: nothing to edit
        shutil.copy(png, both / "original" / png.name)
    expect_error(["edit", case["mesh"], "--masks", case["masks"], "--edited-views", case["edited"], "--regions",
                  both, "--out", tmp_path / "none.glb"], capsys, tmp_path / "none.glb", tmp_path,
                 "all region masks in")


# ----------------------------------------------------------------------------------------------- errors
def masks_folder(folder: Path, kind: str) -> Path:
    m = folder / f"masks-{kind}"
    if kind == "missing":
        return m
    m.mkdir()
    size, count, value = {"small": (128, 4, 255), "three": (256, 3, 255), "empty": (256, 4, 0),
                          "nonpng": (256, 0, 255)}[kind]
    for k in range(count):
        img = np.zeros((size, size), np.uint8)
        img[size // 4:size // 2, size // 4:size // 2] = value
        Image.fromarray(img).save(m / f"view_{k}.png")
    if kind == "nonpng":
        for k in range(4):
            (m / f"view_{k}.png").write_bytes(b"not an image")
    return m


def expect_error(argv, capsys, out: Path, inputs: Path, match: str):
    before = digest(inputs)
    code, stdout, err = run_main(argv, capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("preditor3d: error: "), err
    assert match in lines[0], lines[0]
    assert "Traceback" not in err
    assert not out.exists() and not any(out.parent.glob(f".{out.name}*"))  # nothing written, no partial
    assert digest(inputs) == before  # inputs untouched


@pytest.mark.parametrize("kind, match", [("small", "128×128, expected 256×256"), ("three", "missing view_3.png"),
                                         ("empty", "all masks"), ("missing", "masks folder not found"),
                                         ("nonpng", "cannot read image")])
def test_edit_bad_masks(case, tmp_path, capsys, kind, match):
    masks = masks_folder(tmp_path, kind)
    out = tmp_path / "out.glb"
    expect_error(["edit", case["mesh"], "--masks", masks, "--edited-views", case["edited"], "--out", out,
                  "--resolution", 32], capsys, out, case["root"], match)


def test_edit_bad_edited_views(case, tmp_path, capsys):
    out = tmp_path / "out.glb"
    expect_error(["edit", case["mesh"], "--masks", case["masks"], "--edited-views", tmp_path / "nope", "--out", out],
                 capsys, out, case["root"], "views folder not found")
    small = tmp_path / "small"
    small.mkdir()
    for k in range(4):
        Image.fromarray(np.full((64, 64, 3), 255, np.uint8)).save(small / f"view_{k}.png")
    expect_error(["edit", case["mesh"], "--masks", case["masks"], "--edited-views", small, "--out", out],
                 capsys, out, case["root"], "64×64, expected 256×256")
    three = tmp_path / "three"
    three.mkdir()
    for k in range(3):
        Image.fromarray(np.full((256, 256, 3), 255, np.uint8)).save(three / f"view_{k}.png")
    expect_error(["edit", case["mesh"], "--masks", case["masks"], "--edited-views", three, "--out", out],
                 capsys, out, case["root"], "missing view image")


def test_edit_bad_options(case, tmp_path, capsys):
    out = tmp_path / "out.glb"
    base = ["edit", case["mesh"], "--masks", case["masks"]]
    expect_error(base + ["--out", out], capsys, out, case["root"], "give the edit")
    expect_error(base + ["--edited-views", case["edited"], "--out", tmp_path / "out.fbx"], capsys,
                 tmp_path / "out.fbx", case["root"], "--out must end in .glb, .gltf, .obj or .ply")
    expect_error(["edit", case["mesh"], "--masks", "auto", "--edited-views", case["edited"], "--out", out],
                 capsys, out, case["root"], "--regions grounded")
    expect_error(base + ["--edited-views", case["edited"], "--out", case["mesh"]], capsys,
                 tmp_path / "never.glb", case["root"], "would overwrite the input")


@pytest.mark.parametrize("argv", [["--theta", "2"], ["--resolution", "0"], ["--dilation", "-1"],
                                  ["--merge", "blend"]])
def test_edit_bad_values_are_usage_errors(case, tmp_path, capsys, argv):
    out = tmp_path / "out.glb"
    code, _, err = run_main(["edit", case["mesh"], "--masks", case["masks"], "--edited-views", case["edited"],
                             "--out", out] + argv, capsys)
    assert code == 2 and "error" in err and not out.exists()


def test_render_errors(case, tmp_path, capsys):
    out = tmp_path / "views"
    expect_error(["render", case["mesh"], "--out", out, "--rig", "six"], capsys, out, case["root"],
                 "rig must be 'four' or 'orbit:N'")
    corrupt = tmp_path / "corrupt.glb"  # damaged meshes of every kind: test_cli_adversarial.py
    corrupt.write_bytes(b"glTF\x02\x00\x00\x00" + b"\x13garbage" * 40)
    expect_error(["render", corrupt, "--out", out], capsys, out, tmp_path, "is truncated")


# ----------------------------------------------------------------------------------------------- console script
def test_console_script(case, tmp_path, gltf_validator):
    exe = console_script()
    done = subprocess.run([exe, "--help"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and "usage: preditor3d" in done.stdout
    out = tmp_path / "edited.glb"
    done = subprocess.run([exe, "edit", str(case["mesh"]), "--masks", str(case["masks"]), "--edited-views",
                           str(case["edited"]), "--out", str(out), "--resolution", "48", "--json"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert list(json.loads(done.stdout)["seconds"]) == STAGES
    report = gltf_validator(out)
    assert report["issues"]["numErrors"] == 0, report["issues"]["messages"]
    bad = subprocess.run([exe, "edit", str(case["mesh"]), "--masks", str(tmp_path / "nope"), "--edited-views",
                          str(case["edited"]), "--out", str(tmp_path / "x.glb")],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and bad.stderr.startswith("preditor3d: error: ") and bad.stderr.count("\n") == 1


def test_eval_scores_a_pair_without_clip(case, tmp_path, capsys):
    """`eval` on the input against an edited version: geometry and image scores, conventions stated."""
    out = tmp_path / "edited.glb"
    assert main(["edit", str(case["mesh"]), "--masks", str(case["masks"]), "--edited-views", str(case["edited"]),
                 "--resolution", "64", "--out", str(out), "--quiet"]) == 0
    capsys.readouterr()
    rc = main(["eval", str(case["mesh"]), str(out), "--source", "a robot", "--target", "a robot without antenna",
               "--no-clip", "--views", "6", "--json"])
    assert rc == 0, capsys.readouterr().err
    scores = json.loads(capsys.readouterr().out)
    assert scores["clip"] is None and "conventions" in scores
    assert np.isfinite(scores["geometry"]["chamfer_vs_input"]["chamfer"])
    assert "convention" in scores["geometry"]["chamfer_vs_input"]


def test_eval_without_clip_weights_is_one_line(case, tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("PREDITOR3D_WEIGHTS", raising=False)
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "empty"))
    rc = main(["eval", str(case["mesh"]), str(case["mesh"]), "--source", "a", "--target", "b"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "openai/clip-vit-base-patch32" in err


def test_eval_missing_file_is_one_line(case, tmp_path, capsys):
    rc = main(["eval", str(case["mesh"]), str(tmp_path / "nope.glb"), "--source", "a", "--target", "b", "--no-clip"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith("preditor3d: error:") and "nope.glb" in err


# ----------------------------------------------------------------------------------------------- demo
def test_demo_runs_offline_and_never_overwrites(tmp_path, capsys, gltf_validator):
    """The README's first command: the demo writes its page and a valid GLB; run again into the same
    folder it refuses (its files exist), and with --force it replaces them."""
    from preditor3d.demo import DEMO_FILES

    out = tmp_path / "demo"
    code, stdout, err = run_main(["demo", "--out", out, "--resolution", 48], capsys)
    assert code == 0, err
    assert stdout.strip() == f"demo written: open {out / 'index.html'}"
    assert set(DEMO_FILES) <= {p.name for p in out.iterdir()} and (out / "case" / "case.json").is_file()
    report = gltf_validator(out / "edited.glb")
    assert report["issues"]["numErrors"] == 0, report["issues"]["messages"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["resolution"] == 48 and set(summary["seconds"]) == set(STAGES)
    page = (out / "index.html").read_text()
    assert all(name in page for name in ("before.png", "masks.png", "edited_views.png", "after.png", "edited.glb"))
    before = digest(out)
    code, _, err = run_main(["demo", "--out", out, "--resolution", 48], capsys)
    assert code == 2 and "already exists; pass --force" in err and digest(out) == before
    code, _, err = run_main(["demo", "--out", out, "--resolution", 48, "--force"], capsys)
    assert code == 0, err
    assert set(digest(out)) == set(before)  # the same files, replaced; nothing left beside them


@pytest.fixture
def full_disk(tmp_path):
    """A 24 kB file system (tmpfs), where an edit's output cannot fit."""
    where = tmp_path / "full"
    where.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=24k", "tmpfs", str(where)],
                      capture_output=True).returncode != 0:
        pytest.skip("cannot mount a small tmpfs here (needs root)")
    yield where
    subprocess.run(["umount", str(where)], capture_output=True)


def test_full_disk_is_one_line_and_leaves_nothing(case, full_disk, capsys):
    out = full_disk / "edited.obj"
    expect_error(["edit", case["mesh"], "--masks", case["masks"], "--edited-views", case["edited"], "--out", out,
                  "--resolution", 32], capsys, out, case["root"], "the disk is full")
    assert list(full_disk.iterdir()) == []
