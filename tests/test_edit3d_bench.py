"""Edit3D-Bench offline: our ground-truth case and VoxHammer's doll written in the benchmark's layout,
the runner editing them (our pipeline, masks from the region mesh) and scoring them, ``--eval-only`` on
submissions whose scores are known (the source itself, a shifted copy), the learned metrics' code paths
on tiny random models of the real architectures, and missing weights as notes."""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh

from preditor3d.evaluate import edit3d_bench as eb
from preditor3d.gtedit.edit3d import (
    BENCH_FOV,
    bench_rig,
    make_bench_case,
    write_doll_case,
)
from preditor3d.region3d import read_region_mesh

SIZE = 96  # bench renders in the tests (the benchmark's 512 in real runs)


@pytest.fixture(scope="module")
def bench(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("edit3d") / "data"
    make_bench_case("character", "recolour", root, seed=3, size=96, bench_size=SIZE)
    write_doll_case(root, size=SIZE)
    return root


def test_layout_is_the_benchmarks(bench):
    meta = json.loads((bench / "metadata.json").read_text())
    assert [(m["dataset"], m["source_model"]) for m in meta] == [("preditor3d-gtedit", "character-recolour"),
                                                                 ("VoxHammer", "doll")]
    assert meta[1]["prompt_1"] == "A dog." and meta[0]["source_prompt"] == "a cartoon character"
    for ds, obj in (("preditor3d-gtedit", "character-recolour"), ("VoxHammer", "doll")):
        d = bench / ds / obj
        assert (d / "source_model" / "model.glb").is_file()
        assert sorted(p.name for p in (d / "source_model" / "render").iterdir()) == \
            [f"render_{k:04d}.png" for k in range(16)]
        p = d / "prompt_1"
        assert sorted(q.name for q in (p / "render").iterdir()) == [f"mask_{k:04d}.png" for k in range(16)]
        for name in ("3d_edit_region.glb", "2d_render.png", "2d_edit.png", "2d_mask.png"):
            assert (p / name).is_file(), name
        read_region_mesh(p / "3d_edit_region.glb")  # closed
    model = trimesh.load(bench / "preditor3d-gtedit/character-recolour/source_model/model.glb", force="mesh")
    assert np.ptp(model.vertices, axis=0).max() == pytest.approx(1.0, abs=1e-6)  # normalised like the bench
    assert np.abs(model.bounds.mean(axis=0)).max() < 1e-6
    # the doll keeps VoxHammer's own 2D files, bit for bit
    doll = Path(eb.__file__).resolve().parent.parent / "assets" / "meshes" / "doll"
    assert (bench / "VoxHammer/doll/prompt_1/2d_edit.png").read_bytes() == (doll / "2d_edit.png").read_bytes()


def test_bench_cameras():
    rig = bench_rig(64)
    assert len(rig) == 16 and BENCH_FOV == pytest.approx(39.5978, abs=1e-3)
    pos = np.array([c.position for c in rig])
    assert np.allclose(np.linalg.norm(pos, axis=1), 1.8)
    assert np.allclose(np.degrees(np.arcsin(pos[:, 1] / 1.8)), [15] * 8 + [30] * 8)
    # Blender azimuth -90° (view 0) is the glTF front, +z; Blender 0° (view 2) is +x
    assert pos[0, 2] > 1.7 and abs(pos[0, 0]) < 1e-9 and pos[2, 0] > 1.7
    # the runner's light copies of the layout's constants (its import must not load the renderer)
    from preditor3d.evaluate.geometry import EDIT3D_VOXEL
    from preditor3d.gtedit import edit3d

    assert (eb.BENCH_SIZE, eb.EDIT3D_VOXEL, eb.METADATA) == (edit3d.BENCH_SIZE, EDIT3D_VOXEL, edit3d.METADATA)


def _out_with(root: Path, out: Path, case: eb.BenchCase, mesh_path: Path) -> Path:
    dst = case.out_path(out)
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(mesh_path, dst)
    return dst


def test_eval_only_scores_known_submissions(bench, tmp_path):
    cases, _ = eb.read_cases(bench)
    case = cases[0]
    src = tmp_path / "same"
    _out_with(bench, src, case, case.model_path)  # submitting the source itself
    rep = eb.run_bench(bench, src, cases=1, eval_only=True, size=SIZE, log=lambda s: None)
    row = rep["cases"][0]
    assert row["chamfer"] == 0.0  # same mesh, same samples
    assert np.isnan(row["psnr"]).all() and row["psnr_exact_views"] == 16  # zero error: left out, as theirs
    assert "| ∞ (∞×16) |" in rep["markdown"]
    assert np.allclose(row["ssim"], 1.0)
    assert rep["summary"]["psnr"]["count"] == 0 and rep["summary"]["chamfer"]["mean"] == 0.0
    # a copy shifted by 0.02 is worse on every metric; its Chamfer is about the shift
    shifted = trimesh.load(case.model_path, force="scene")
    shifted.apply_translation([0.02, 0, 0])
    (tmp_path / "shifted.glb").write_bytes(shifted.export(file_type="glb"))
    moved = tmp_path / "moved"
    _out_with(bench, moved, case, tmp_path / "shifted.glb")
    row = eb.run_bench(bench, moved, cases=1, eval_only=True, size=SIZE, log=lambda s: None)["cases"][0]
    assert 10 < np.nanmean(row["psnr"]) < 40 and np.mean(row["ssim"]) < 0.99
    assert 0.01 < row["chamfer"] < 0.03


def test_runner_edits_offline_and_scores(bench, tmp_path):
    """Our pipeline on the ground-truth case (its edited views, masks from the region mesh): the edit is
    written in the layout and scores near the ideal submission outside the region; the doll has no
    edited views and no MVDream weights here, so it is skipped with a note."""
    out = tmp_path / "ours"
    rep = eb.run_bench(bench, out, resolution=64, size=SIZE, log=lambda s: None)
    assert [r["case"] for r in rep["cases"]] == ["preditor3d-gtedit/character-recolour/prompt_1"]
    assert (out / "preditor3d-gtedit/character-recolour/prompt_1/edit.glb").is_file()
    assert any("VoxHammer/doll/prompt_1" in n and "MVDream" in n for n in rep["notes"])
    row = rep["cases"][0]
    assert np.mean(row["ssim"]) > 0.97 and row["chamfer"] < 0.01
    assert "| **all** |" in rep["markdown"] and "PSNR ↑" in rep["markdown"]
    # the case's own ground-truth edit (the ideal submission) as another method, scored by the same code
    cases, _ = eb.read_cases(bench)
    ideal = tmp_path / "ideal"
    _out_with(bench, ideal, cases[0], cases[0].prompt_dir / "edit.glb")
    best = eb.run_bench(bench, ideal, cases=1, eval_only=True, size=SIZE, log=lambda s: None)["cases"][0]
    assert best["chamfer"] <= row["chamfer"] + 1e-9


def test_command_writes_reports_and_refuses_bad_folders(bench, tmp_path, capsys):
    sub = argparse.ArgumentParser().add_subparsers(dest="command")
    p = eb.add_edit3d_bench_parser(sub)
    cases, _ = eb.read_cases(bench)
    out = tmp_path / "peer"
    _out_with(bench, out, cases[1], cases[1].model_path)  # a "method" that returns the doll unchanged
    args = p.parse_args([str(bench.parent), "--out", str(out), "--eval-only", "--lpips-weights", str(tmp_path / "no"),
                         "--dino-weights", str(tmp_path / "no"), "--clip-weights", str(tmp_path / "no"),
                         "--inception-weights", str(tmp_path / "no"), "--size", str(SIZE)])
    args.force = False
    assert eb.edit3d_bench_command(args) == 0
    report = json.loads((out / "edit3d_bench.json").read_text())
    notes = " ".join(report["notes"])
    for label in ("LPIPS skipped", "DINO-I skipped", "CLIP-T skipped", "FID skipped"):
        assert label in notes
    assert [r["case"] for r in report["cases"]] == ["VoxHammer/doll/prompt_1"]
    assert (out / "edit3d_bench.md").read_text().startswith("# Edit3D-Bench")
    with pytest.raises(eb.BenchError, match="is not an Edit3D-Bench folder: no metadata.json"):
        eb.find_root(tmp_path)
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "metadata.json").write_text('{"dataset": 1}')
    with pytest.raises(eb.BenchError, match="must be a JSON list"):
        eb.read_cases(tmp_path / "bad")


# ------------------------------------------------------------------------------------------ learned metrics
def test_lpips_code_path_with_random_weights(tmp_path):
    """The real AlexNet-LPIPS architecture, random weights saved under the real checkpoints' names and
    loaded back through the loader; identical images score 0, the masked mean reads kept pixels only."""
    torch = pytest.importorskip("torch")
    torch.manual_seed(0)
    model = eb.build_lpips()
    sd = model.state_dict()
    torch.save({k: v for k, v in sd.items() if k.startswith("features.")}, tmp_path / eb.LPIPS_ALEXNET)
    torch.save({k: v.abs() for k, v in sd.items() if k.startswith("lin")}, tmp_path / eb.LPIPS_LINEAR)
    loaded = eb.load_lpips(tmp_path)
    rng = np.random.default_rng(0)
    a = rng.random((2, 64, 64, 3)).astype(np.float32)
    b = np.clip(a + 0.2 * rng.standard_normal(a.shape), 0, 1).astype(np.float32)
    keep = np.ones((2, 64, 64), bool)
    keep[1] = False
    same = eb.lpips_masked(loaded, a, a, keep)
    diff = eb.lpips_masked(loaded, a, b, keep)
    assert same[0] == pytest.approx(0.0, abs=1e-7) and diff[0] > 0 and np.isnan(diff[1])
    with pytest.raises(eb.MissingWeightsError, match="alexnet-owt-7be5be79.pth"):
        eb.resolve_lpips(tmp_path / "missing")


def test_dino_code_path_with_a_tiny_model(tmp_path):
    transformers = pytest.importorskip("transformers")
    cfg = transformers.Dinov2Config(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64,
                                    patch_size=14, image_size=224)
    transformers.Dinov2Model(cfg).save_pretrained(tmp_path)
    scorer = eb.DinoScorer.from_options(tmp_path)
    rng = np.random.default_rng(1)
    a = rng.random((2, 80, 80, 3)).astype(np.float32)
    sim = scorer.similarity(a, a)
    assert np.allclose(sim, 1.0, atol=1e-6)
    assert scorer.similarity(a, a[::-1]).min() < 1.0


def test_frechet_distance():
    rng = np.random.default_rng(2)
    x = rng.standard_normal((400, 4))
    assert eb.frechet_distance(x, x) == pytest.approx(0.0, abs=1e-8)
    assert eb.frechet_distance(x, x + [3, 0, 0, 0]) == pytest.approx(9.0, rel=1e-6)
    with pytest.raises(ValueError, match="at least 2 images"):
        eb.frechet_distance(x[:1], x)
