"""`preditor3d edit` end to end with the learned backends on tiny random-initialised models saved in the
real checkpoints' folder layouts: MVDream (issue 3) and Grounding DINO + SAM 2 (issue 4).

Random weights edit nothing meaningful; these tests check the wiring: weights found through the CLI
options, every stage runs, a valid GLB comes out, and the input stays untouched.
"""

import hashlib
import json

import numpy as np
import pytest
import trimesh

torch = pytest.importorskip("torch")
pytest.importorskip("diffusers")
pytest.importorskip("transformers")

from preditor3d.cli import main  # noqa: E402
from preditor3d.gtedit import bundled_mesh  # noqa: E402
from preditor3d.pipeline import render_views  # noqa: E402
from preditor3d.asset import load_asset  # noqa: E402
from preditor3d.viewsio import write_masks, write_views  # noqa: E402

# Builders of the tiny models live next to each backend's own tests.
from test_edit2d_mvdream_loading import write_diffusers_folder  # noqa: E402
from preditor3d.edit2d.mvdream.testing import tiny_components  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def offline(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.delenv("PREDITOR3D_WEIGHTS", raising=False)
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "empty-hf-cache"))


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """The bundled alien, its 4 views, and masks over its head."""
    root = tmp_path_factory.mktemp("scene")
    mesh = bundled_mesh("alien")
    asset = load_asset(mesh)
    views = render_views(asset)
    write_views(views, root / "views", asset.frame)
    masks = np.zeros(views.alpha.shape, bool)
    masks[:, 20:110, 70:190] = True
    write_masks(masks, root / "masks", views.rig.view_names)
    return mesh, root


def _digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_edit_with_mvdream_from_prompts_writes_a_glb(scene, tmp_path, capsys):
    mesh, root = scene
    weights = write_diffusers_folder(tmp_path / "mvdream", tiny_components(seed=2))
    before = _digest(mesh)
    out = tmp_path / "out.glb"
    rc = main(["edit", str(mesh), "--masks", str(root / "masks"), "--source", "a cartoon alien",
               "--target", "a cartoon alien with a hat", "--weights", str(weights), "--steps", "2",
               "--resolution", "64", "--out", str(out), "--json"])
    assert rc == 0, capsys.readouterr().err
    summary = json.loads(capsys.readouterr().out)
    assert summary["seconds"]["edit 2D"] > 0
    loaded = trimesh.load(out, force="scene")
    assert sum(len(g.faces) for g in loaded.geometry.values()) > 0
    assert _digest(mesh) == before


def test_edit_passes_guidance_source_and_skip_to_mvdream(scene, tmp_path, monkeypatch, capsys):
    from preditor3d.edit2d.mvdream.pipeline import MVDreamEditor

    built = []
    original = MVDreamEditor.from_options.__func__

    def spy(cls, **options):
        editor = original(cls, **options)
        built.append(editor.config)
        return editor

    monkeypatch.setattr(MVDreamEditor, "from_options", classmethod(spy))
    mesh, root = scene
    weights = write_diffusers_folder(tmp_path / "mvdream", tiny_components(seed=2))
    out = tmp_path / "out.glb"
    rc = main(["edit", str(mesh), "--masks", str(root / "masks"), "--source", "a cartoon alien",
               "--target", "a cartoon alien with a hat", "--weights", str(weights), "--steps", "3", "--skip", "1",
               "--guidance-source", "3.5", "--resolution", "64", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    (cfg,) = built
    assert (cfg.steps, cfg.skip, cfg.guidance_source, cfg.guidance) == (3, 1, 3.5, 10.0)


def test_edit_defaults_are_the_papers_and_skip_must_be_below_steps(scene, tmp_path, capsys):
    from preditor3d.cli import build_parser

    mesh, root = scene
    args = build_parser().parse_args(["edit", str(mesh), "--masks", str(root / "masks"), "--source", "a",
                                      "--target", "b", "--out", str(tmp_path / "x.glb")])
    from preditor3d.cli import MVDREAM
    from preditor3d.edit2d.mvdream.config import MVDreamEditConfig
    from preditor3d.options import option_values

    mv = option_values(MVDreamEditConfig, args, MVDREAM)
    assert (mv["guidance"], mv["guidance_source"], mv["skip"], mv["steps"]) == (10.0, 10.0, 0, 41)  # the paper's
    assert all(v == getattr(MVDreamEditConfig(), k) for k, v in mv.items())  # defaults live in the config
    out = tmp_path / "out.glb"
    rc = main(["edit", str(mesh), "--masks", str(root / "masks"), "--source", "a cat", "--target", "a dog",
               "--steps", "3", "--skip", "3", "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "--skip must be smaller than --steps (3), got 3" in err
    assert not out.exists()
    with pytest.raises(SystemExit) as usage:  # argparse refuses a NaN guidance like its neighbours
        main(["edit", str(mesh), "--masks", str(root / "masks"), "--source", "a cat", "--target", "a dog",
              "--guidance-source", "nan", "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert usage.value.code == 2 and "\n" not in err and "--guidance-source" in err


def test_edit_with_mvdream_and_missing_weights_is_one_line(scene, tmp_path, capsys):
    mesh, root = scene
    out = tmp_path / "out.glb"
    rc = main(["edit", str(mesh), "--masks", str(root / "masks"), "--source", "a", "--target", "b",
               "--weights", str(tmp_path / "nowhere"), "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "ashawkey/mvdream-sd2.1-diffusers" in err
    assert not out.exists()


@pytest.fixture(scope="module")
def grounded_weights(tmp_path_factory):
    from test_segment_grounded import MODEL, _dino, _sam_config, _tokenizer
    import transformers

    root = tmp_path_factory.mktemp("grounded")
    torch.manual_seed(0)
    processor = transformers.GroundingDinoProcessor(
        image_processor=transformers.GroundingDinoImageProcessor(size={"shortest_edge": MODEL, "longest_edge": MODEL}),
        tokenizer=_tokenizer(tmp_path_factory.mktemp("tok")))
    _dino().save_pretrained(root / "dino")
    processor.save_pretrained(root / "dino")
    transformers.Sam2VideoModel(_sam_config(video=True)).save_pretrained(root / "sam")
    (root / "sam" / "preprocessor_config.json").write_text(json.dumps(
        {"image_mean": [0.5, 0.5, 0.5], "image_std": [0.25, 0.25, 0.25], "size": {"height": MODEL, "width": MODEL}}))
    return root


def test_edit_with_grounded_regions_writes_a_valid_glb(scene, tmp_path, grounded_weights, capsys, gltf_validator):
    mesh, root = scene
    out = tmp_path / "out.glb"
    rc = main(["edit", str(mesh), "--masks", str(root / "masks"), "--edited-views", str(root / "views"),
               "--regions", "grounded", "--weights-dino", str(grounded_weights / "dino"),
               "--weights-sam", str(grounded_weights / "sam"), "--source", "a cat riding a car",
               "--target", "a chicken riding a car", "--resolution", "64", "--out", str(out), "--json"])
    assert rc == 0, capsys.readouterr().err
    summary = json.loads(capsys.readouterr().out)
    assert set(summary["seconds"]) >= {"regions 2D", "lift", "merge", "extract"}
    report = gltf_validator(out)
    assert report["issues"]["numErrors"] == 0
    assert sum(len(g.faces) for g in trimesh.load(out, force="scene").geometry.values()) > 0


def test_grounded_without_weights_is_one_line(scene, tmp_path, capsys):
    mesh, root = scene
    out = tmp_path / "out.glb"
    rc = main(["edit", str(mesh), "--masks", str(root / "masks"), "--edited-views", str(root / "views"),
               "--regions", "grounded", "--source", "a cat", "--target", "a dog", "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "grounding-dino" in err
    assert not out.exists()


@pytest.mark.parametrize("extra", [[], ["--weights-gtr", "nowhere"]], ids=["no-weights", "missing-path"])
def test_bench_with_gtr_and_missing_weights_is_one_line_and_writes_nothing(tmp_path, capsys, extra):
    out = tmp_path / "bench"
    rc = main(["bench", "--quick", "--reconstruct", "carve", "gtr", "--out", str(out), *extra])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "--weights-gtr" in err and "snap-research/gtr" in err
    assert not out.exists()


def test_bench_with_a_checkpoint_that_is_not_gtrs_fails_before_any_case(tmp_path, capsys):
    """--weights-gtr alone adds gtr to the backends; a checkpoint of another architecture (a tiny GTR)
    is refused in one line naming the file, before a case is made, and nothing is written."""
    from test_reconstruct_gtr import TINY, _save

    from preditor3d.reconstruct.gtr.loading import CKPT_FILE, build

    (tmp_path / "gtr").mkdir()
    _save(tmp_path / "gtr" / CKPT_FILE, *build(TINY))
    out = tmp_path / "bench"
    rc = main(["bench", "--quick", "--weights-gtr", str(tmp_path / "gtr"), "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and CKPT_FILE in err and "GTR's generator" in err
    assert not out.exists()


def test_bench_defaults_add_gtr_only_with_its_weights():
    from preditor3d.cli import build_parser

    assert build_parser().parse_args(["bench"]).reconstruct is None  # carve, fit (+ gtr with --weights-gtr)
    args = build_parser().parse_args(["bench", "--reconstruct", "gtr", "--weights-gtr", "w", "--gtr-refine"])
    assert args.reconstruct == ["gtr"] and args.weights_gtr == "w" and args.gtr_refine
