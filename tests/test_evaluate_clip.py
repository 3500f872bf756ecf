"""Directional CLIP metrics on embeddings built so the expected numbers are known, the CLIP wrapper on a
tiny random CLIPModel, and ``score_pair`` end to end on two small meshes."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from preditor3d.evaluate import EvalConfig, region_pixels, score_pair, surface_points
from preditor3d.evaluate import clip as C
from preditor3d.evaluate.report import flatten, format_report, mean_rows
from preditor3d.weights import DamagedWeightsError, MissingWeightsError

E = np.eye(4)
e1, e2, e3, e4 = E


def unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


# ---------------------------------------------------------------- pure-numpy metrics


def hand_case():
    """Two views. Texts: F_TI = e1, F_TE = e2, so ΔT = e2 − e1 (‖ΔT‖² = 2).
    View 0 moves e1 → e2 (ΔI = ΔT); view 1 moves e1 → e3 (ΔI = e3 − e1, <ΔI,ΔT> = 1, cos = 1/2)."""
    img_o = np.stack([e1, e1])
    img_e = np.stack([e2, e3])
    word = unit(e1 + e2)          # cos with e1, e2, e3: 1/√2, 1/√2, 0
    generic = unit(2 * e1 + e2 + e4)  # cos with e1, e2, e3: 2/√6, 1/√6, 0
    return img_o, img_e, e1, e2, word, generic


def test_directional_metrics_by_hand():
    r = C.directional_metrics(*hand_case())
    assert set(r) == set(C.METRICS)
    assert r["clip_dir"] == pytest.approx(100 * (2 + 1) / 2)            # eq. 4
    assert r["clip_dir_cos"] == pytest.approx(100 * (1 + 0.5) / 2)      # eq. 5
    # mean ΔI = (e2 + e3)/2 − e1: <·, ΔT> = 1.5, ‖·‖ = √1.5
    assert r["clip_dir_avg"] == pytest.approx(100 * 1.5)                # eq. 6
    assert r["clip_dir_avg_cos"] == pytest.approx(100 * 1.5 / (math.sqrt(1.5) * math.sqrt(2)))  # eq. 7
    # eq. 8: view 0 |1/√2 − 1/√2|_rel = 0; view 1 |1/√2 − 0| / (1/√2) = 1
    assert r["clip_diff_edit"] == pytest.approx(100 * 0.5)
    # eq. 9: view 0 |2/√6 − 1/√6| / (2/√6) = 1/2; view 1 = 1
    assert r["clip_diff_noedit"] == pytest.approx(100 * 0.75)


def test_literature_variants_and_identities():
    rng = np.random.default_rng(0)
    img_o, img_e = rng.standard_normal((70, 16)), rng.standard_normal((70, 16))
    t = rng.standard_normal((4, 16))
    r = C.directional_metrics(img_o, img_e, *t)
    assert r["voxe_dir"] == pytest.approx(r["clip_dir"], abs=1e-10)      # Vox-E's form is eq. 4
    assert r["nada_dir"] == pytest.approx(r["clip_dir_cos"], abs=1e-10)  # NADA's is eq. 5
    assert r["clip_dir_avg"] == pytest.approx(r["clip_dir"], abs=1e-10)  # linearity: eq. 6 = eq. 4
    # Embeddings are normalised inside: any positive scale per row gives the same numbers.
    scaled = C.directional_metrics(img_o * rng.uniform(0.1, 9, (70, 1)), 3 * img_e, *(t * 5))
    for k in r:
        assert scaled[k] == pytest.approx(r[k], abs=1e-10)


def test_no_change_scores_zero():
    img = np.stack([e1, e3])
    r = C.directional_metrics(img, img, e1, e2, unit(e1 + e2), e4 + e1)
    assert r["clip_dir"] == 0 and r["clip_dir_cos"] == 0 and r["clip_dir_avg_cos"] == 0
    assert r["clip_diff_edit"] == 0 and r["clip_diff_noedit"] == 0


def test_relative_difference():
    np.testing.assert_allclose(C.relative_difference([0.3, 0.2, 0.0], [0.2, 0.3, 0.0]), [1 / 3, 1 / 3, 0.0])
    # max(x, y) ≤ 0 falls back to max(|x|, |y|)
    np.testing.assert_allclose(C.relative_difference([-0.2], [-0.1]), [0.5])


def test_directional_metrics_input_errors():
    img_o, img_e, to, te, w, g = hand_case()
    with pytest.raises(ValueError, match="img_orig must be a \\(N,D\\)"):
        C.directional_metrics(img_o[0], img_e, to, te, w, g)
    with pytest.raises(ValueError, match="match view for view"):
        C.directional_metrics(img_o, img_e[:1], to, te, w, g)
    with pytest.raises(ValueError, match="text_word must have the image embeddings' width"):
        C.directional_metrics(img_o, img_e, to, te, w[:3], g)
    with pytest.raises(ValueError, match="text_generic holds a zero embedding"):
        C.directional_metrics(img_o, img_e, to, te, w, np.zeros(4))


# F_TW / F_TG come from segment.concepts, the differ that also feeds Grounding DINO: (source, target, F_TW, F_TG)
EDIT_TEXTS = [
    ("a chicken riding a bike", "cat riding a bike", "cat", "object riding a bike"),      # the paper's example
    ("a chicken riding a car", "a cat riding a car", "cat", "object riding a car"),       # swap
    ("a pink monster", "a pink monster with sunglasses", "sunglasses", "a pink monster with object"),  # insertion
    ("a sofa with a red pillow", "a sofa with no pillow", "pillow", "a sofa with object"),  # deletion, target's word
    ("a sofa with a red pillow", "a sofa", "red pillow", "a sofa with object"),           # deletion, source's words
    ("a cannon in a wooden cart", "a flamethrower in a wooden cart", "flamethrower", "object in a wooden cart"),
    ("a chicken in a racing car", "a cat with a tail in a racing car", "cat and tail",
     "object with object in a racing car"),                                                # several changes
]


@pytest.mark.parametrize("source,target,word,generic", EDIT_TEXTS, ids=[f"{p[0]}->{p[1]}" for p in EDIT_TEXTS])
def test_edit_phrases_come_from_the_concept_differ(source, target, word, generic):
    from preditor3d.segment.concepts import changing_concepts

    assert C.edit_phrases(source, target) == (word, generic)
    change = changing_concepts(source, target)
    assert (change.edit_text, change.generic_prompt) == (word, generic)
    # The edited phrase names what Grounding DINO grounds: what comes, or the head of what goes.
    grounded = change.added or change.removed
    assert all(any(p.split()[-1] in g for g in grounded) for p in change.edited)


def test_edit_phrases_refuse_pairs_with_nothing_to_score():
    with pytest.raises(ValueError, match="no edit to score"):
        C.edit_phrases("a cat", "A cat")
    with pytest.raises(ValueError, match="no changing concept.*--edit-word"):
        C.edit_phrases("a cat sitting", "a cat standing")
    with pytest.raises(ValueError, match="target prompt is empty"):
        C.edit_phrases("a cat", " ")


def test_preprocess_matches_openai_recipe():
    rng = np.random.default_rng(0)
    img = rng.random((2, 224, 224, 3))  # already 224: no resize, no crop
    x = C.clip_preprocess(img, 224)
    expected = (np.round(img * 255) / 255 - C.CLIP_MEAN) / C.CLIP_STD
    np.testing.assert_allclose(x, expected.transpose(0, 3, 1, 2), atol=1e-6)
    with pytest.raises(ValueError, match="rgb must be \\(N,H,W,3\\)"):
        C.clip_preprocess(img[0])


def test_preprocess_matches_transformers_pil_processor():
    clip_mod = pytest.importorskip("transformers.models.clip")
    proc_cls = getattr(clip_mod, "CLIPImageProcessorPil", None)
    if proc_cls is None:
        pytest.skip("this transformers has no PIL CLIP image processor")
    proc = proc_cls()
    rng = np.random.default_rng(1)
    for shape in ((256, 256), (300, 400), (400, 300)):  # even crop margins (odd ones round differently)
        img = rng.random((1, *shape, 3))
        ref = proc(images=[np.round(img[0] * 255).astype(np.uint8)], return_tensors="np")["pixel_values"]
        np.testing.assert_allclose(C.clip_preprocess(img, 224), ref, atol=1e-5)


# ---------------------------------------------------------------- tiny random CLIP model


def _bytes_to_unicode() -> list[str]:
    """GPT-2 / CLIP's byte → printable character table (so any prompt tokenises to known symbols)."""
    bs = (list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1))
          + list(range(ord("®"), ord("ÿ") + 1)))
    cs = bs[:]
    extra = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + extra)
            extra += 1
    return [chr(c) for c in cs]


def write_tiny_tokenizer(folder) -> int:
    """A character-level CLIP BPE vocabulary (512 symbols + 3 merges + 2 specials); returns its size."""
    chars = _bytes_to_unicode()
    merges = ["c a", "ca t</w>", "o b"]
    vocab = chars + [c + "</w>" for c in chars] + ["ca", "cat</w>", "ob", "<|startoftext|>", "<|endoftext|>"]
    (folder / "vocab.json").write_text(json.dumps({tok: i for i, tok in enumerate(vocab)}))
    (folder / "merges.txt").write_text("#version: 0.2\n" + "\n".join(merges) + "\n")
    return len(vocab)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    torch = pytest.importorskip("torch")
    transformers = pytest.importorskip("transformers")
    torch.set_num_threads(1)
    folder = tmp_path_factory.mktemp("tiny_clip")
    n_vocab = write_tiny_tokenizer(folder)
    tokenizer = transformers.CLIPTokenizer.from_pretrained(str(folder))
    cfg = transformers.CLIPConfig(
        text_config=dict(vocab_size=n_vocab, hidden_size=16, intermediate_size=32, num_hidden_layers=2,
                         num_attention_heads=2, max_position_embeddings=48, bos_token_id=n_vocab - 2,
                         eos_token_id=n_vocab - 1, pad_token_id=n_vocab - 1),
        vision_config=dict(image_size=32, patch_size=8, hidden_size=16, intermediate_size=32,
                           num_hidden_layers=2, num_attention_heads=2),
        projection_dim=8)
    torch.manual_seed(0)
    model = transformers.CLIPModel(cfg).eval()
    return model, tokenizer, folder


def test_tokenizer_is_the_expected_one(tiny):
    _, tok, _ = tiny
    ids = tok(["a cat"])["input_ids"][0]
    assert tok.convert_ids_to_tokens(ids) == ["<|startoftext|>", "a</w>", "cat</w>", "<|endoftext|>"]


def test_scorer_embeddings_are_the_models(tiny):
    import torch

    model, tok, _ = tiny
    scorer = C.ClipScorer(model, tok, batch_size=2)
    rgb = np.random.default_rng(0).random((5, 40, 48, 3)).astype(np.float32)
    emb = scorer.image_embeddings(rgb)
    assert emb.shape == (5, 8)
    np.testing.assert_allclose(np.linalg.norm(emb, axis=1), 1.0, atol=1e-12)
    with torch.no_grad():
        ref = model.get_image_features(pixel_values=torch.from_numpy(C.clip_preprocess(rgb, 32)))
    ref = ref if torch.is_tensor(ref) else ref.pooler_output
    ref = ref.numpy() / np.linalg.norm(ref.numpy(), axis=1, keepdims=True)
    np.testing.assert_allclose(emb, ref, atol=1e-5)
    # batching does not change the result
    np.testing.assert_allclose(C.ClipScorer(model, tok, batch_size=16).image_embeddings(rgb), emb, atol=1e-6)
    t = scorer.text_embeddings(["a chicken riding a bike", "cat riding a bike"])
    assert t.shape == (2, 8) and not np.allclose(t[0], t[1])
    enc = tok(["cat riding a bike"], padding="max_length", max_length=48, return_tensors="pt")
    with torch.no_grad():
        tref = model.get_text_features(**enc)
    tref = (tref if torch.is_tensor(tref) else tref.pooler_output).numpy()[0]
    np.testing.assert_allclose(t[1], tref / np.linalg.norm(tref), atol=1e-5)
    with pytest.raises(ValueError, match="non-empty list of strings"):
        scorer.text_embeddings("a cat")


def test_scorer_refuses_a_tokenizer_the_model_does_not_pool(tiny):
    import transformers

    model, tok, _ = tiny
    cfg = model.config.to_dict()
    cfg["text_config"]["eos_token_id"] = 7  # a model that would read every prompt at the wrong token
    other = transformers.CLIPModel(transformers.CLIPConfig(**{k: cfg[k] for k in ("text_config", "vision_config",
                                                                                 "projection_dim")}))
    with pytest.raises(ValueError, match="pools token id 7"):
        C.ClipScorer(other, tok)


def test_from_options_loads_saved_weights(tiny, tmp_path):
    model, tok, _ = tiny
    folder = tmp_path / "clip"
    model.save_pretrained(str(folder))
    tok.save_pretrained(str(folder))
    assert (folder / "model.safetensors").is_file()
    loaded = C.ClipScorer.from_options(weights=folder)
    rgb = np.random.default_rng(1).random((2, 32, 32, 3))
    np.testing.assert_allclose(loaded.image_embeddings(rgb), C.ClipScorer(model, tok).image_embeddings(rgb),
                               atol=1e-6)


def test_missing_weights_is_one_clear_error(tmp_path, monkeypatch):
    with pytest.raises(MissingWeightsError) as exc:
        C.ClipScorer.from_options(weights=tmp_path / "nowhere")
    msg = str(exc.value)
    assert "openai/clip-vit-base-patch32" in msg and "model.safetensors (or pytorch_model.bin)" in msg
    assert str(tmp_path / "nowhere") in msg and "--clip-weights" in msg and "MIT" in msg
    monkeypatch.setenv("PREDITOR3D_WEIGHTS", str(tmp_path / "weights"))
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hub"))
    with pytest.raises(MissingWeightsError, match="openai--clip-vit-base-patch32"):
        C.ClipScorer.from_options()


def test_score_on_renders_gives_finite_metrics(tiny):
    model, tok, _ = tiny
    scorer = C.ClipScorer(model, tok)
    rng = np.random.default_rng(2)
    a, b = rng.random((4, 32, 32, 3)), rng.random((4, 32, 32, 3))
    r = scorer.score(a, b, "a chicken riding a bike", "cat riding a bike")
    assert set(r) == set(C.METRICS) and all(np.isfinite(v) for v in r.values())
    same = scorer.score(a, a, "a chicken riding a bike", "cat riding a bike")
    assert same["clip_dir"] == 0 and same["clip_diff_edit"] == 0


# ---------------------------------------------------------------- score_pair end to end


def write_pair(tmp_path):
    """Original: a box (x < 0) and a sphere (x > 0); edited: the same box and a cone in the sphere's place."""
    box = trimesh.creation.box(extents=(0.4, 0.4, 0.4))
    box.apply_translation([-0.3, 0, 0])
    box.visual.vertex_colors = [200, 60, 60, 255]
    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.2)
    ball.apply_translation([0.3, 0, 0])
    ball.visual.vertex_colors = [60, 60, 200, 255]
    cone = trimesh.creation.cone(radius=0.2, height=0.4, sections=24)
    cone.apply_translation([0.3, -0.2, 0])
    cone.visual.vertex_colors = [60, 200, 60, 255]
    orig, edit = tmp_path / "orig.ply", tmp_path / "edit.ply"
    trimesh.util.concatenate([box, ball]).export(orig)
    trimesh.util.concatenate([box, cone]).export(edit)
    return orig, edit


def test_score_pair_end_to_end(tiny, tmp_path):
    pytest.importorskip("embreex")
    model, tok, _ = tiny
    orig, edit = write_pair(tmp_path)
    cfg = EvalConfig(views=6, size=32, points=3000)
    right = lambda p: p[:, 0] > 0.05  # noqa: E731 - the edit region in the original's unit frame
    res = score_pair(orig, edit, "a box and a ball", "a box and a cone", C.ClipScorer(model, tok),
                     region=right, ground_truth_mesh_path=edit, config=cfg)
    json.dumps(res)  # plain values only
    g = res["geometry"]
    assert g["chamfer_vs_input"]["chamfer"] > 0 and g["chamfer_vs_input"]["scale"] == 1e3
    assert g["chamfer_vs_truth"]["chamfer"] == 0.0 and g["fscore_vs_truth"]["fscore"] == 1.0
    # outside the region the shapes agree far better than inside it
    assert g["unedited_region_chamfer_vs_input"]["chamfer"] < 0.2 * g["edited_region_chamfer_vs_input"]["chamfer"]
    assert set(res["clip"]) == set(C.METRICS) and all(np.isfinite(v) for v in res["clip"].values())
    assert res["inputs"]["edit_word"] == "cone" and res["inputs"]["generic"] == "a box and object"
    im = res["images"]
    # Every pixel whose surface is outside the region is unchanged: PSNR is exact (+inf). SSIM stays below 1
    # only because its 11×11 window reads across the mask boundary (Edit3D-Bench's definition).
    assert im["masked"] and 0 < im["keep_fraction"] < 1 and np.isposinf(im["psnr"])
    unmasked = score_pair(orig, edit, "a box and a ball", "a box and a cone", None, config=cfg)
    assert unmasked["clip"] is None and np.isfinite(unmasked["images"]["psnr"])
    assert unmasked["images"]["ssim"] < im["ssim"] < 1.0
    text = format_report(res)
    for label in ("CLIP_dir-avg-cos (eq. 7)", "Chamfer to input, unedited region", "PSNR", "Conventions"):
        assert label in text
    flat = flatten(res)
    assert flat["clip.clip_dir"] == res["clip"]["clip_dir"] and "geometry.chamfer_vs_input.chamfer" in flat
    means = mean_rows([flat, flat])
    assert means["images.ssim"] == pytest.approx(im["ssim"]) and "images.psnr" not in means  # +inf left out


def test_score_pair_identical_meshes_with_stub_renderer(tmp_path):
    """The renderer is injectable; identical meshes score perfectly on every preservation metric."""
    pytest.importorskip("embreex")
    from preditor3d.render import render

    calls = []

    def stub(asset, rig):
        calls.append(len(rig))
        return render(asset, rig)

    orig, _ = write_pair(tmp_path)
    res = score_pair(orig, orig, "a ball", "a cone", None, region=lambda p: p[:, 0] > 0,
                     config=EvalConfig(views=3, size=24, points=1000), renderer=stub)
    assert calls == [3, 3]
    assert res["geometry"]["chamfer_vs_input"]["chamfer"] == 0.0
    assert res["geometry"]["unedited_region_chamfer_vs_input"]["chamfer"] == 0.0
    assert np.isposinf(res["images"]["psnr"]) and res["images"]["ssim"] == pytest.approx(1.0)


def test_surface_points_unproject_to_the_mesh(tmp_path):
    pytest.importorskip("embreex")
    from preditor3d.asset import load_asset
    from preditor3d.cameras import orbit_rig
    from preditor3d.render import cast, render

    orig, _ = write_pair(tmp_path)
    asset = load_asset(orig)
    rig = orbit_rig(2, radius=asset.radius, size=24)
    views = render(asset, rig)
    pts = surface_points(views)
    hit = views.face_id >= 0
    assert np.isfinite(pts[hit]).all() and np.isnan(pts[~hit]).all()
    # the unprojected depth gives back the ray-cast hit points
    rays = [cam.rays() for cam in rig]
    _, ref = cast(asset.unit_mesh(), np.concatenate([o for o, _ in rays]), np.concatenate([d for _, d in rays]))
    np.testing.assert_allclose(pts.reshape(-1, 3)[hit.reshape(-1)], ref[hit.reshape(-1)], atol=1e-5)
    right = region_pixels(views, lambda p: p[:, 0] > 0)
    assert right.any() and not right[~hit].any()


# ---------------------------------------------------------------- preflight: a damaged copy is one line naming the file
REPO = "openai/clip-vit-base-patch32"


@pytest.fixture(scope="module")
def clip_folder(tiny, tmp_path_factory):
    model, tok, _ = tiny
    folder = tmp_path_factory.mktemp("clip_weights") / "clip"
    model.save_pretrained(str(folder))
    tok.save_pretrained(str(folder))
    return folder


def test_preflight_of_a_good_folder_imports_no_learned_library(clip_folder):
    assert C.preflight(clip_folder) == clip_folder
    code = ("import sys; from preditor3d.evaluate.clip import preflight; preflight(sys.argv[1]); "
            "print(sorted(m for m in ('torch', 'transformers', 'safetensors') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code, str(clip_folder)], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def _edit_config(**changes):
    def damage(folder):
        data = json.loads((folder / "config.json").read_text())
        data.update(changes)
        (folder / "config.json").write_text(json.dumps(data))
    return damage


def _truncate(folder):
    data = (folder / "model.safetensors").read_bytes()
    (folder / "model.safetensors").write_bytes(data[:-7])


CLIP_DAMAGE = {
    "missing config": (lambda f: (f / "config.json").unlink(), "", "lacks config.json"),
    "invalid JSON config": (lambda f: (f / "config.json").write_text("{'a': 1}"), "config.json",
                            "is not valid JSON .line 1: Expecting property name"),
    "config is a list": (lambda f: (f / "config.json").write_text("[]"), "config.json", "is a JSON list"),
    "config of another model": (_edit_config(model_type="sam2_video"), "config.json",
                                "describes a 'sam2_video' model, not CLIP"),
    "no tokenizer vocabulary": (lambda f: (f / "tokenizer.json").unlink(), "vocab.json", "is missing"),
    "empty tokenizer.json": (lambda f: (f / "tokenizer.json").write_text(""), "tokenizer.json", "is not valid JSON"),
    "invalid tokenizer_config.json": (lambda f: (f / "tokenizer_config.json").write_text("{"),
                                      "tokenizer_config.json", "is not valid JSON"),
    "truncated weights": (_truncate, "model.safetensors", "is truncated: its header declares"),
    "garbage header": (lambda f: (f / "model.safetensors").write_bytes(b"PK\x03\x04" + bytes(100)),
                       "model.safetensors", "has no readable safetensors header"),
    "missing weights": (lambda f: (f / "model.safetensors").unlink(), "",
                        "lacks model.safetensors .or pytorch_model.bin."),
}


@pytest.mark.parametrize("damage", sorted(CLIP_DAMAGE))
def test_preflight_refuses_a_damaged_folder_in_one_line_naming_the_file(clip_folder, tmp_path, damage):
    how, rel, needle = CLIP_DAMAGE[damage]
    folder = shutil.copytree(clip_folder, tmp_path / "clip")
    how(folder)
    with pytest.raises(DamagedWeightsError, match=needle) as err:
        C.preflight(folder)
    msg = str(err.value)
    assert "\n" not in msg and str(folder / rel).rstrip("/") in msg and f"huggingface-cli download {REPO}" in msg
    with pytest.raises(DamagedWeightsError):
        C.ClipScorer.from_options(weights=folder)


def test_the_pickled_bin_is_accepted_when_its_archive_is_intact(clip_folder, tmp_path):
    import torch

    folder = shutil.copytree(clip_folder, tmp_path / "clip")
    from safetensors.torch import load_file

    torch.save(load_file(str(folder / "model.safetensors")), folder / "pytorch_model.bin")
    (folder / "model.safetensors").unlink()
    assert C.preflight(folder) == folder
    data = (folder / "pytorch_model.bin").read_bytes()
    (folder / "pytorch_model.bin").write_bytes(data[: len(data) // 2])
    with pytest.raises(DamagedWeightsError, match="pytorch_model.bin is not a readable torch checkpoint"):
        C.preflight(folder)


def test_loading_refuses_missing_tensors_and_bad_config_values(clip_folder, tmp_path):
    from safetensors.torch import load_file, save_file

    folder = shutil.copytree(clip_folder, tmp_path / "clip")
    state = load_file(str(folder / "model.safetensors"))
    del state["text_projection.weight"]
    save_file(state, str(folder / "model.safetensors"), metadata={"format": "pt"})
    with pytest.raises(DamagedWeightsError, match=r"model.safetensors does not hold CLIP's tensors: 1 missing "
                                                  r"\(e.g. \['text_projection.weight'\]\)"):
        C.ClipScorer.from_options(weights=folder)
    shutil.copy(clip_folder / "model.safetensors", folder / "model.safetensors")
    _edit_config(projection_dim="eight")(folder)
    with pytest.raises(DamagedWeightsError, match=r"config.json could not be loaded as CLIP's config") as err:
        C.ClipScorer.from_options(weights=folder)
    assert "\n" not in str(err.value)


def test_the_device_is_checked_before_loading(clip_folder, monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError, match="^--device cuda: no CUDA GPU is visible"):
        C.ClipScorer.from_options(weights=clip_folder, device="cuda")
    with pytest.raises(ValueError, match="must be one of cpu, cuda, cuda:N, mps"):
        C.ClipScorer.from_options(weights=clip_folder, device="gpu")
