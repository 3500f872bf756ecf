"""Loading real-format weights (diffusers port folder, original checkpoint), the missing-weights error, and
the torch-free preflight that refuses a damaged copy in one line naming the file."""

import json
import shutil
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("diffusers")
pytest.importorskip("transformers")
safetensors_torch = pytest.importorskip("safetensors.torch")

from preditor3d.edit2d import EDITORS  # noqa: E402
from preditor3d.edit2d.mvdream.loading import ORIGINAL_FILE, load_unet  # noqa: E402
from preditor3d.edit2d.mvdream.pipeline import MVDreamEditor  # noqa: E402
from preditor3d.edit2d.mvdream.testing import TINY_UNET, box_masks, synthetic_views, tiny_components  # noqa: E402
from preditor3d.weights import DamagedWeightsError, MissingWeightsError  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def empty_weight_locations(tmp_path, monkeypatch):
    monkeypatch.delenv("PREDITOR3D_WEIGHTS", raising=False)
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "empty-hf-cache"))


@pytest.fixture(scope="module")
def comp():
    return tiny_components(seed=4)


def write_parts(folder, comp):
    """vae/, text_encoder/, tokenizer/, scheduler/ as the releases lay them out."""
    comp["vae"].save_pretrained(folder / "vae")
    comp["text_encoder"].save_pretrained(folder / "text_encoder")
    comp["tokenizer"].save_pretrained(folder / "tokenizer")
    (folder / "scheduler").mkdir(parents=True)
    (folder / "scheduler" / "scheduler_config.json").write_text(json.dumps(comp["scheduler"]))


def write_diffusers_folder(folder, comp, unet_file="diffusion_pytorch_model.safetensors"):
    (folder / "unet").mkdir(parents=True)
    config = {"_class_name": "MultiViewUNetModel", **TINY_UNET.to_dict()}
    (folder / "unet" / "config.json").write_text(json.dumps(config))
    state = {k: v.half().contiguous() for k, v in comp["unet"].state_dict().items()}  # the port ships fp16
    safetensors_torch.save_file(state, str(folder / "unet" / unet_file))
    write_parts(folder, comp)
    return folder


def test_missing_weights_fail_at_once_with_one_clear_message():
    with pytest.raises(MissingWeightsError) as err:
        MVDreamEditor.from_options()
    msg = str(err.value)
    for needle in ("ashawkey/mvdream-sd2.1-diffusers", "MVDream/MVDream", "unet/config.json", ORIGINAL_FILE,
                   "--weights", "PREDITOR3D_WEIGHTS"):
        assert needle in msg
    with pytest.raises(MissingWeightsError, match="ashawkey/mvdream-sd2.1-diffusers"):
        EDITORS.create("mvdream", device="cpu")  # the registry path the CLI takes


def test_wrong_or_half_copied_folder_is_an_error(tmp_path, comp):
    with pytest.raises(MissingWeightsError, match=str(tmp_path / "nowhere")):
        MVDreamEditor.from_options(weights=str(tmp_path / "nowhere"))
    folder = write_diffusers_folder(tmp_path / "half", comp)
    (folder / "unet" / "diffusion_pytorch_model.safetensors").unlink()
    with pytest.raises(MissingWeightsError, match="diffusion_pytorch_model.fp16.safetensors"):
        MVDreamEditor.from_options(weights=str(folder))


@pytest.mark.parametrize("unet_file", ["diffusion_pytorch_model.safetensors",
                                       "diffusion_pytorch_model.fp16.safetensors"])
def test_diffusers_port_folder_loads_strictly(tmp_path, comp, unet_file):
    folder = write_diffusers_folder(tmp_path / "mvdream", comp, unet_file)
    ed = MVDreamEditor.from_options(weights=str(folder), steps=2, resolution=64)
    for k, v in comp["unet"].state_dict().items():
        assert torch.equal(ed.unet.state_dict()[k], v.half().float()), k
    assert ed.latent_scale == pytest.approx(0.18215)
    out = ed.edit(synthetic_views(64), box_masks(64), "a red cat", "a blue cat")
    assert out.rgb.shape == (4, 64, 64, 3)


def test_hf_cache_snapshot_is_found(tmp_path, comp, monkeypatch):
    snap = tmp_path / "hub" / "models--ashawkey--mvdream-sd2.1-diffusers" / "snapshots" / "abc123"
    write_diffusers_folder(snap, comp)
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hub"))
    ed = MVDreamEditor.from_options(steps=2, resolution=64, guidance=5.0, seed=3)
    assert ed.config.guidance == 5.0 and ed.config.seed == 3


def test_original_checkpoint_loads_with_sd21_parts(tmp_path, comp):
    ckpt = tmp_path / "MVDream" / ORIGINAL_FILE
    ckpt.parent.mkdir()
    state = {"model.diffusion_model." + k: v for k, v in comp["unet"].state_dict().items()}
    state["first_stage_model.encoder.conv_in.weight"] = torch.zeros(1)  # other parts of the LDM checkpoint
    state["betas"] = torch.zeros(1000)
    torch.save(state, ckpt)
    base = tmp_path / "sd21"
    write_parts(base, comp)
    from preditor3d.edit2d.mvdream import loading

    # The original checkpoint has no config (it is the full-size model): give the tiny one explicitly.
    unet = load_unet(ckpt, config=TINY_UNET)
    for k, v in comp["unet"].state_dict().items():
        assert torch.equal(unet.state_dict()[k], v), k
    with pytest.raises(MissingWeightsError, match="stabilityai/stable-diffusion-2-1-base"):
        loading.resolve_sources(str(ckpt))  # the SD 2.1 parts are needed too
    src = loading.resolve_sources(str(ckpt.parent), base_weights=str(base))
    assert src == {"unet": ckpt, "parts": base}


def test_full_size_original_layout_is_what_load_unet_expects(tmp_path):
    """A state dict with other names (e.g. diffusers' UNet2DConditionModel) is refused with the reason."""
    bad = tmp_path / "unet"
    bad.mkdir()
    (bad / "config.json").write_text(json.dumps(TINY_UNET.to_dict()))
    safetensors_torch.save_file({"conv_in.weight": torch.zeros(16, 4, 3, 3)},
                                str(bad / "diffusion_pytorch_model.safetensors"))
    with pytest.raises(DamagedWeightsError, match="diffusion_pytorch_model.safetensors does not hold MVDream's UNet "
                                                  r"layout: \d+ missing .*1 unexpected \(e.g. \['conv_in.weight'\]\)"):
        load_unet(bad)
    empty = tmp_path / "unet-empty"
    empty.mkdir()
    with pytest.raises(MissingWeightsError, match="diffusion_pytorch_model.safetensors"):
        load_unet(empty)


def test_options_are_checked(tmp_path, comp):
    with pytest.raises(ValueError, match="unknown mvdream option"):
        MVDreamEditor.from_options(weights=str(tmp_path), colour="red")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA"):
            MVDreamEditor.from_options(device="cuda")
    with pytest.raises(ValueError, match="dtype"):
        MVDreamEditor(**comp, dtype="int8")


# ---------------------------------------------------------------------------------------------- preflight
REPO = "ashawkey/mvdream-sd2.1-diffusers"


@pytest.fixture(scope="module")
def valid_folder(tmp_path_factory, comp):
    return write_diffusers_folder(tmp_path_factory.mktemp("valid") / "mvdream", comp)


def damaged_copy(valid_folder, tmp_path):
    return Path(shutil.copytree(valid_folder, tmp_path / "mvdream"))


def test_preflight_of_a_good_folder_finds_what_loading_loads(valid_folder, tmp_path):
    from preditor3d.edit2d.mvdream.loading import preflight, resolve_sources

    assert preflight(str(valid_folder)) == resolve_sources(str(valid_folder)) == {
        "unet": valid_folder / "unet", "parts": valid_folder}
    fp16 = damaged_copy(valid_folder, tmp_path)
    (fp16 / "unet" / "diffusion_pytorch_model.safetensors").rename(
        fp16 / "unet" / "diffusion_pytorch_model.fp16.safetensors")
    assert preflight(fp16)["unet"] == fp16 / "unet"


def test_preflight_imports_no_learned_library_and_is_fast(valid_folder):
    code = ("import sys, time; t = time.perf_counter(); from preditor3d.edit2d.mvdream.loading import preflight; "
            "preflight(sys.argv[1]); print(time.perf_counter() - t, sorted(m for m in "
            "('torch', 'diffusers', 'transformers', 'safetensors') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code, str(valid_folder)], capture_output=True, text=True, check=True)
    seconds, modules = out.stdout.split(maxsplit=1)
    assert modules.strip() == "[]"
    assert float(seconds) < 5.0  # about 0.1 s; generous for a loaded CI machine


def _write(rel, text):
    return lambda f: (f / rel).write_text(text)


def _unlink(*rels):
    def damage(f):
        for rel in rels:
            (f / rel).unlink()
    return damage


def _truncate(rel, keep):
    def damage(f):
        data = (f / rel).read_bytes()
        (f / rel).write_bytes(data[:keep] if keep >= 0 else data[:keep])
    return damage


def _empty_tokenizer(f):
    shutil.rmtree(f / "tokenizer")
    (f / "tokenizer").mkdir()


def _edit_json(rel, **changes):
    def damage(f):
        data = json.loads((f / rel).read_text())
        data.update(changes)
        (f / rel).write_text(json.dumps(data))
    return damage


#: damage → (how, the file the message names, what it says); every case is also one line naming the repo.
DAMAGE = {
    "missing unet config": (_unlink("unet/config.json"), "", "lacks unet/config.json"),
    "invalid JSON vae config": (_write("vae/config.json", '{\n "a": 1\n "b": 2}'), "vae/config.json",
                                r"is not valid JSON \(line 3: Expecting ',' delimiter\)"),
    "text encoder config is a list": (_write("text_encoder/config.json", "[1, 2]"), "text_encoder/config.json",
                                      "is a JSON list, not the JSON object a config is"),
    "scheduler config is not JSON": (_write("scheduler/scheduler_config.json", "beta_start=1"),
                                     "scheduler/scheduler_config.json", "is not valid JSON"),
    "empty tokenizer folder": (_empty_tokenizer, "tokenizer/vocab.json", "is missing .the tokenizer needs"),
    "empty tokenizer.json": (_write("tokenizer/tokenizer.json", ""), "tokenizer/tokenizer.json",
                             "is not valid JSON"),
    "invalid tokenizer.json": (_write("tokenizer/tokenizer.json", '{"model": {"vocab": '), "tokenizer/tokenizer.json",
                               "is not valid JSON"),
    "empty tokenizer_config.json": (_write("tokenizer/tokenizer_config.json", ""), "tokenizer/tokenizer_config.json",
                                    "is not valid JSON"),
    "tokenizer larger than the text encoder": (_edit_json("text_encoder/config.json", vocab_size=10), "tokenizer",
                                               "holds a tokenizer of .* tokens but the text model has only 10"),
    "truncated unet weights": (_truncate("unet/diffusion_pytorch_model.safetensors", -100),
                               "unet/diffusion_pytorch_model.safetensors", "is truncated: its header declares"),
    "garbage text encoder header": (lambda f: (f / "text_encoder" / "model.safetensors").write_bytes(
        b"\x10\x00\x00\x00\x00\x00\x00\x00not a json head!" + bytes(64)), "text_encoder/model.safetensors",
        "has no readable safetensors header"),
    "missing vae weights": (_unlink("vae/diffusion_pytorch_model.safetensors"),
                            "vae/diffusion_pytorch_model.safetensors", "is missing .expected diffusion_pytorch_model"),
    "missing fp16 and non-fp16 unet": (_unlink("unet/diffusion_pytorch_model.safetensors"), "unet",
                                       "expected diffusion_pytorch_model.safetensors or diffusion_pytorch_model.fp16"),
    "text encoder of another model": (_edit_json("text_encoder/config.json", model_type="bert"),
                                      "text_encoder/config.json", "describes a 'bert' model, not a CLIP text encoder"),
    "text encoder narrower than the unet context": (_edit_json("unet/config.json", context_dim=32),
                                                    "text_encoder/config.json", "width 16 but the UNet reads context"),
}


@pytest.mark.parametrize("damage", sorted(DAMAGE))
def test_preflight_refuses_a_damaged_folder_in_one_line_naming_the_file(valid_folder, tmp_path, damage):
    from preditor3d.edit2d.mvdream.loading import preflight

    how, rel, needle = DAMAGE[damage]
    folder = damaged_copy(valid_folder, tmp_path)
    how(folder)
    with pytest.raises(DamagedWeightsError, match=needle) as err:
        preflight(str(folder))
    msg = str(err.value)
    assert "\n" not in msg and str(folder / rel).rstrip("/") in msg and f"huggingface-cli download {REPO}" in msg
    with pytest.raises(DamagedWeightsError):  # the editor runs the same checks before building anything
        MVDreamEditor.from_options(weights=str(folder))


def test_preflight_of_the_original_checkpoint(tmp_path, comp):
    from preditor3d.edit2d.mvdream.loading import preflight

    ckpt = tmp_path / "MVDream" / ORIGINAL_FILE
    ckpt.parent.mkdir()
    torch.save({"model.diffusion_model." + k: v for k, v in comp["unet"].state_dict().items()}, ckpt)
    base = write_parts_only(tmp_path / "sd21", comp)
    assert preflight(ckpt, base) == {"unet": ckpt, "parts": base}
    data = ckpt.read_bytes()
    ckpt.write_bytes(data[: len(data) - 200])
    with pytest.raises(DamagedWeightsError, match=f"{ckpt} is not a readable torch checkpoint.*download MVDream/MVDream"):
        preflight(ckpt, base)
    (base / "vae" / "config.json").write_text("")
    torch.save({"x": torch.zeros(1)}, ckpt)
    with pytest.raises(DamagedWeightsError, match="sd21/vae/config.json is not valid JSON.*stabilityai/stable-diffusion"):
        preflight(ckpt, base)


def write_parts_only(folder, comp):
    folder.mkdir(parents=True)
    write_parts(folder, comp)
    return folder


# ---------------------------------------------------------------------------------------------- loading errors
def test_a_unet_config_with_wrong_types_names_the_file(valid_folder, tmp_path):
    folder = damaged_copy(valid_folder, tmp_path)
    _edit_json("unet/config.json", model_channels="wide")(folder)
    with pytest.raises(DamagedWeightsError, match=r"unet/config.json (does not describe|could not be loaded as) MVDream"):
        MVDreamEditor.from_options(weights=str(folder))
    _edit_json("unet/config.json", model_channels=16, channel_mult="ab")(folder)
    with pytest.raises(DamagedWeightsError, match=r"unet/config.json .*MVDream's UNet") as err:
        MVDreamEditor.from_options(weights=str(folder))
    assert "\n" not in str(err.value)


def test_a_vae_missing_a_tensor_is_refused_not_initialised_at_random(valid_folder, tmp_path):
    folder = damaged_copy(valid_folder, tmp_path)
    path = folder / "vae" / "diffusion_pytorch_model.safetensors"
    state = safetensors_torch.load_file(str(path))
    del state["decoder.conv_out.weight"]
    safetensors_torch.save_file(state, str(path))
    with pytest.raises(DamagedWeightsError, match=r"vae/diffusion_pytorch_model.safetensors does not hold diffusers' "
                                                  r"AutoencoderKL's tensors: 1 missing \(e.g. \['decoder.conv_out"):
        MVDreamEditor.from_options(weights=str(folder))


def test_a_text_encoder_of_other_shapes_is_refused(valid_folder, tmp_path):
    folder = damaged_copy(valid_folder, tmp_path)
    _edit_json("text_encoder/config.json", intermediate_size=48)(folder)
    with pytest.raises(DamagedWeightsError, match=r"text_encoder/model.safetensors does not hold a CLIPTextModel's "
                                                  r"tensors: 0 missing .*[1-9]\d* with other shapes"):
        MVDreamEditor.from_options(weights=str(folder))


def test_a_scheduler_of_another_kind_names_its_config(valid_folder, tmp_path):
    folder = damaged_copy(valid_folder, tmp_path)
    _edit_json("scheduler/scheduler_config.json", prediction_type="v_prediction")(folder)
    with pytest.raises(DamagedWeightsError, match=r"scheduler_config.json could not be loaded as MVDream's noise "
                                                  r"schedule \(ValueError: scheduler prediction_type must be 'epsilon'"):
        MVDreamEditor.from_options(weights=str(folder))


def test_a_corrupt_original_checkpoint_names_the_file(tmp_path, comp):
    ckpt = tmp_path / ORIGINAL_FILE
    with zipfile.ZipFile(ckpt, "w") as z:  # an intact archive holding a damaged pickle
        z.writestr("archive/data.pkl", b"\x80\x02garbage")
    with pytest.raises(DamagedWeightsError, match=f"{ckpt} could not be loaded as tensors .*download MVDream/MVDream"):
        load_unet(ckpt, config=TINY_UNET)
    torch.save([1, 2, 3], ckpt)
    with pytest.raises(DamagedWeightsError, match="holds a list, not a state dict of tensors"):
        load_unet(ckpt, config=TINY_UNET)


def test_fp16_only_parts_load(valid_folder, tmp_path):
    folder = damaged_copy(valid_folder, tmp_path)
    for rel, new in (("vae/diffusion_pytorch_model.safetensors", "vae/diffusion_pytorch_model.fp16.safetensors"),
                     ("text_encoder/model.safetensors", "text_encoder/model.fp16.safetensors")):
        (folder / rel).rename(folder / new)
    ed = MVDreamEditor.from_options(weights=str(folder), steps=2, resolution=64)
    assert ed.vae is not None and ed.text_encoder is not None


def test_device_is_checked_before_any_weights_are_read(valid_folder, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    start = time.perf_counter()
    with pytest.raises(ValueError, match="^--device cuda: no CUDA GPU is visible to torch"):
        MVDreamEditor.from_options(weights=str(valid_folder), device="cuda")
    with pytest.raises(ValueError, match="must be one of cpu, cuda, cuda:N, mps"):
        MVDreamEditor.from_options(weights=str(valid_folder), device="gpu")
    assert time.perf_counter() - start < 5.0
