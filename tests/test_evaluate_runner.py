"""The ground-truth benchmark: the precision claims of the core, measured on real meshes.

On ground-truth edits of real bundled meshes (replace, remove, recolour, add), with the case's edited
views (collateral damage included) and the model-free region backend:
* outside the dilated true region the output matches the input within a voxel with ``average``, and
  ``none`` (the reconstruction alone) is at least 5× worse;
* inside the region the output is closer to the ground truth than the unedited input is (by a margin:
  0.7× its distance, with the default ``fit`` reconstruction and with carving; 0.8× for ``fit`` on the
  box that replaces the character's antenna, which it rounds).
"""

import json

import pytest

from preditor3d.cli import main
from preditor3d.evaluate.geometry import SurfaceRef, restricted_chamfer, surface_samples
from preditor3d.evaluate.report import ablation_table
from preditor3d.evaluate.runner import run_bench
from preditor3d.gtedit import bundled_mesh, load_case, make_cases
from preditor3d.asset import load_asset
from preditor3d.types import GridSpec, Mask3D

import numpy as np

CASES = [("character", "replace"), ("alien", "remove"), ("robot", "recolour"), ("truck", "add")]
_CASE_OBJECTS: list = []  # the loaded cases, shared by the module's fixtures


@pytest.fixture(scope="module")
def scores(tmp_path_factory):
    """Four cases of the standard set (same seeds as ``preditor3d bench``)."""
    root = tmp_path_factory.mktemp("cases")
    # these four alone (not all 16 of their meshes × kinds), with the seeds they have in the whole set
    infos = make_cases(root, meshes=[m for m, _ in CASES], only={f"{m}-{k}" for m, k in CASES})
    cases = [load_case(i.dir) for i in infos]
    assert [c.dir.name for c in cases] == [f"{m}-{k}" for m, k in CASES]
    _CASE_OBJECTS[:] = cases
    return run_bench(cases, resolutions=(96,), merges=("none", "copy", "average"), progress=False)


def _get(scores, case, merge):
    return next(s for s in scores if s.case == case and s.merge == merge)


@pytest.mark.parametrize("mesh,kind", CASES)
def test_outside_the_region_the_output_is_the_input(scores, mesh, kind):
    avg, none = _get(scores, f"{mesh}-{kind}", "average"), _get(scores, f"{mesh}-{kind}", "none")
    assert avg.chamfer_outside_voxels <= 1.0
    assert none.chamfer_outside_voxels >= 5 * avg.chamfer_outside_voxels
    assert avg.colour_error_outside < 0.05


@pytest.fixture(scope="module")
def carve_scores(scores):
    """The same cases with carving (the visual hull) instead of the default ``fit``, merge average."""
    from preditor3d.reconstruct import CarveReconstructor

    return {s.case: s for s in run_bench(_CASE_OBJECTS, resolutions=(96,), merges=("average",), progress=False,
                                         reconstructor=CarveReconstructor())}


#: The box that replaces the character's antenna: four views cannot tell a box's slices from their
#: inscribed ellipses, so ``fit`` (the default) makes it a cylinder; carving's hull is the box.
ROUNDED_BOX = "character-replace"


@pytest.mark.parametrize("mesh,kind", [c for c in CASES if c[1] != "recolour"])
def test_inside_the_region_the_output_moves_to_the_ground_truth(scores, carve_scores, mesh, kind):
    name = f"{mesh}-{kind}"
    avg, carve = _get(scores, name, "average"), carve_scores[name]
    assert carve.chamfer_inside_gt_e3 < 0.7 * carve.chamfer_inside_input_e3
    assert avg.chamfer_inside_gt_e3 < (0.8 if name == ROUNDED_BOX else 0.7) * avg.chamfer_inside_input_e3


def test_ablation_table_lists_every_run(scores):
    table = ablation_table(scores)
    assert all(s.case in table for s in scores) and "| average |" in table


def test_score_reconstruction_fit_beats_the_hull_on_an_added_ball(tmp_path):
    """A ball added on top of the truck: fit's region is closer to the truth than carving's hull, on the
    editing grid and from novel views (45°, from above); visibility and colour lifting both find it. At
    A = 128, the bench's grid: at 64 the discs' ball is a voxel coarse and carving's box wins from above."""
    from preditor3d.evaluate.runner import run_reconstruction_bench
    from preditor3d.gtedit.shapes import make_shape_cases

    case = load_case(make_shape_cases(tmp_path, meshes=["truck"], shapes=("sphere",), size=128)[0].dir)
    recon, rows = run_reconstruction_bench([case], resolution=128, figure_cases=1)
    carve, fit = (next(r for r in recon if r.reconstruct == b) for b in ("carve", "fit"))
    assert fit.chamfer_inside_gt_e3 < carve.chamfer_inside_gt_e3
    assert fit.iou_between > carve.iou_between and fit.iou_above >= carve.iou_above
    assert carve.mask_iou_visibility > 0.5 and carve.mask_iou_colour > 0.5
    assert [label for label, _ in rows] == [f"{case.dir.name}: {x}" for x in ("truth", "carve", "fit")]


def test_restricted_chamfer_of_a_mesh_with_itself_is_zero():
    asset = load_asset(bundled_mesh("alien"))
    ref, samples = SurfaceRef.of(asset), surface_samples(asset, n=2000)
    spec = GridSpec.unit(32)
    empty = Mask3D(spec, np.zeros(spec.shape, bool))
    # float32 kernel: a few 1e-6 of the unit frame (≈ 1e-4 voxel at 32³)
    assert restricted_chamfer((ref, samples[0]), (ref, samples[0]), empty, inside=False) < 1e-5


def test_bench_command_writes_its_report(tmp_path, capsys):
    rc = main(["bench", "--quick", "--out", str(tmp_path), "--resolution", "64", "--merge", "none", "average",
               "--regions", "change"])
    assert rc == 0, capsys.readouterr().err
    for name in ("bench.md", "bench.json", "bench_reconstruction.json", "bench_output.json", "index.html", "ablation.png",
                 "novel_views.png"):
        assert (tmp_path / name).is_file()
    rows = json.loads((tmp_path / "bench.json").read_text())
    assert {r["merge"] for r in rows} == {"none", "average"}
    md = (tmp_path / "bench.md").read_text()
    assert "CLIP metrics skipped" in md
    assert "## Reconstruction" in md and "## Lifting" in md and "novel_views.png" in (tmp_path / "index.html").read_text()
    recon = json.loads((tmp_path / "bench_reconstruction.json").read_text())
    assert {r["reconstruct"] for r in recon} == {"carve", "fit"}
    assert all(0 <= r["iou_between"] <= 1 and r["chamfer_inside_gt_e3"] >= 0 for r in recon)
    assert any(r["mask_iou_colour"] is not None for r in recon)
    # what an artist gets: the rigged robot (its rig kept, Blender's import) and the quick case
    assert "## The written output (for artists)" in md
    out = json.loads((tmp_path / "bench_output.json").read_text())
    robot, case = out
    assert robot["case"].startswith("robot") and robot["skins / anims"].endswith("/ 14->14")
    assert robot["skins / anims"].startswith("4->")
    assert robot["blender"].startswith(("weighted to", "child of", "no bpy"))
    assert case["kept identical %"] > 50 and isinstance(case["added"], int)


def test_reconstruction_bench_scores_a_ready_made_gtr_on_every_case(tmp_path):
    """A tiny random GTR (the real architecture, :mod:`test_reconstruct_gtr`'s) passed in once is used for
    the case: one finite gtr score per case next to carve's, and the table has its row."""
    pytest.importorskip("torch")
    import torch
    from test_reconstruct_gtr import TINY, tiny_level

    from preditor3d.evaluate.report import reconstruction_table
    from preditor3d.evaluate.runner import run_reconstruction_bench
    from preditor3d.reconstruct.gtr import GTRReconstructor, build
    from preditor3d.reconstruct.gtr.reconstructor import GTRReconstructConfig

    infos = make_cases(tmp_path, meshes=["truck"], kinds=("add",))
    case = load_case(infos[0].dir)
    torch.manual_seed(0)
    tiny = build(TINY)
    level = tiny_level(tiny, case.edited_views(), GridSpec.unit(32))  # a surface for random weights
    gtr = GTRReconstructor(generator=tiny[0], field=tiny[1], config=GTRReconstructConfig(level=level))
    calls = []
    real = gtr.reconstruct
    gtr.reconstruct = lambda *a, **k: calls.append(1) or real(*a, **k)
    recon, rows = run_reconstruction_bench([case], ["carve", "gtr"], resolution=32, lifting=False,
                                           figure_cases=0, reconstructors={"gtr": gtr})
    assert [r.reconstruct for r in recon] == ["carve", "gtr"] and rows == []
    g = recon[1]
    assert g.case == case.dir.name and calls == [1]
    assert all(np.isfinite(v) for v in (g.chamfer_inside_gt_e3, g.chamfer_inside_outer_e3, g.iou_between,
                                        g.iou_above, g.seconds_reconstruct))
    assert 0 <= g.iou_between <= 1 and 0 <= g.iou_above <= 1 and g.chamfer_inside_gt_e3 >= 0
    assert f"| {case.dir.name} | gtr |" in reconstruction_table(recon)


def test_outer_samples_leave_out_faces_buried_in_the_truth():
    """A ball sunk halfway into a box: the samples of its buried half (and of the box's top under it) are
    no outer surface; every sample more than 2 voxels outside the other part is kept."""
    import trimesh

    from preditor3d.asset import Part, asset_from_parts
    from preditor3d.evaluate.runner import outer_samples

    box = trimesh.creation.box(extents=[0.8, 0.4, 0.8])
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.2)
    ball.apply_translation([0, 0.2, 0])  # centre on the box's top face
    truth = asset_from_parts([Part("box", box), Part("ball", ball)])
    pts = surface_samples(truth, n=6000, seed=0)[0]
    spec = GridSpec.unit(64)
    kept = outer_samples({"truth": truth, "s_t": (pts, None)}, spec)
    h = spec.voxel_size
    centre, rim = truth.frame.to_unit(np.array([[0, 0.2, 0], [0.2, 0.2, 0]]))
    top, r_ball = centre[1], np.linalg.norm(rim - centre)
    in_box = pts[:, 1] < top - 2 * h
    on_ball = np.abs(np.linalg.norm(pts - centre, axis=1) - r_ball) < 0.3 * h
    buried = on_ball & in_box
    under_ball = (np.abs(pts[:, 1] - top) < 1e-6) & (np.linalg.norm(pts - centre, axis=1) < r_ball - 2 * h)
    assert buried.sum() > 100 and under_ball.sum() > 20
    kept_set = {tuple(p) for p in kept}
    flags = np.array([tuple(p) in kept_set for p in pts])
    assert not flags[buried].any() and not flags[under_ball].any()
    clear = (on_ball & (pts[:, 1] > top + 2 * h)) | (~on_ball & (np.linalg.norm(pts - centre, axis=1) > r_ball + 2 * h))
    assert flags[clear].all()
