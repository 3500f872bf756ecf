"""``preditor3d.weights``: where weights are looked for, and the torch-free checks of a checkpoint on disk.

Everything here is built by hand (JSON, text, safetensors bytes written with ``struct``), so these tests
need neither torch nor transformers; the backends' own tests damage copies of real tiny checkpoints."""

import json
import os
import struct
import subprocess
import sys
import zipfile

import pytest

from preditor3d.weights import (Checkpoint, DamagedWeightsError, MissingWeightsError, WeightsSpec, one_line,
                                resolve, safetensors_header)

SPEC = WeightsSpec(repo_id="org/model", licence="MIT", layout=("config.json", "model.safetensors"), option="--w")
REPO = "org/model"


@pytest.fixture(autouse=True)
def no_weight_locations(tmp_path, monkeypatch):
    monkeypatch.delenv("PREDITOR3D_WEIGHTS", raising=False)
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "empty-hf-cache"))


def write_safetensors(path, tensors=None, extra=b"", cut=0, header=None):
    """A safetensors file by hand: F32 tensors of the given shapes; ``extra`` bytes appended, ``cut`` bytes
    removed from the end, or a raw ``header`` in place of the JSON one."""
    tensors = {"w": [2, 3], "b": [3]} if tensors is None else tensors
    entries, data, off = {}, b"", 0
    for name, shape in tensors.items():
        n = 4
        for d in shape:
            n *= d
        entries[name] = {"dtype": "F32", "shape": shape, "data_offsets": [off, off + n]}
        data += bytes(n)
        off += n
    raw = json.dumps({"__metadata__": {"format": "pt"}, **entries}).encode() if header is None else header
    blob = struct.pack("<Q", len(raw)) + raw + data + extra
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(blob[:len(blob) - cut] if cut else blob)
    return path


def make_folder(folder):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "config.json").write_text(json.dumps({"model_type": "clip"}))
    write_safetensors(folder / "model.safetensors")
    return folder


# ------------------------------------------------------------------------------------------- search order
def test_explicit_path_wins_and_a_wrong_one_does_not_fall_back(tmp_path, monkeypatch):
    good = make_folder(tmp_path / "env" / "org--model")
    monkeypatch.setenv("PREDITOR3D_WEIGHTS", str(tmp_path / "env"))
    explicit = make_folder(tmp_path / "mine")
    assert resolve(SPEC, explicit) == explicit
    assert resolve(SPEC) == good
    with pytest.raises(MissingWeightsError) as err:  # a wrong explicit path: no silent fall-back to $ENV
        resolve(SPEC, tmp_path / "nowhere")
    assert f"Looked in: {tmp_path / 'nowhere'}. Get them" in str(err.value)  # only there
    assert not isinstance(err.value, DamagedWeightsError)


def test_explicit_half_copied_folder_is_damaged_and_names_what_it_lacks(tmp_path):
    half = make_folder(tmp_path / "half")
    (half / "model.safetensors").unlink()
    with pytest.raises(DamagedWeightsError, match=r"half lacks model\.safetensors.*huggingface-cli download org/model"):
        resolve(SPEC, half)
    unrelated = tmp_path / "unrelated"
    unrelated.mkdir()  # holds nothing of the layout: a wrong folder, not a damaged one
    with pytest.raises(MissingWeightsError) as err:
        resolve(SPEC, unrelated)
    assert not isinstance(err.value, DamagedWeightsError) and "lacks config.json, model.safetensors" in str(err.value)


def test_env_var_comes_before_the_hf_cache_and_both_spellings_work(tmp_path, monkeypatch):
    snap = make_folder(tmp_path / "hub" / "models--org--model" / "snapshots" / "abc")
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hub"))
    assert resolve(SPEC) == snap
    slash = make_folder(tmp_path / "env" / "org" / "model")
    monkeypatch.setenv("PREDITOR3D_WEIGHTS", str(tmp_path / "env"))
    assert resolve(SPEC) == slash
    dashed = make_folder(tmp_path / "env" / "org--model")
    assert resolve(SPEC) == dashed  # org--model before org/model


def test_newest_complete_snapshot_wins_and_skipped_ones_are_named(tmp_path, monkeypatch):
    snaps = tmp_path / "hub" / "models--org--model" / "snapshots"
    old, new, half = (make_folder(snaps / name) for name in ("old", "new", "half"))
    os.utime(old, (1_000_000, 1_000_000))
    os.utime(new, (2_000_000, 2_000_000))
    (half / "model.safetensors").unlink()
    os.utime(half, (3_000_000, 3_000_000))  # newest, but incomplete: skipped
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hub"))
    assert resolve(SPEC) == new
    for snap in (old, new):
        (snap / "model.safetensors").unlink()
    with pytest.raises(MissingWeightsError) as err:
        resolve(SPEC)
    msg = str(err.value)
    assert "\n" not in msg and f"{half} (lacks model.safetensors)" in msg and "huggingface-cli download org/model" in msg


def test_hf_cache_location_follows_the_environment(tmp_path, monkeypatch):
    from preditor3d.weights import hf_cache_dir

    monkeypatch.delenv("HF_HUB_CACHE")
    monkeypatch.setenv("HF_HOME", str(tmp_path / "home"))
    assert hf_cache_dir() == tmp_path / "home" / "hub"
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "cache"))
    assert hf_cache_dir() == tmp_path / "cache"


# ------------------------------------------------------------------------------------------- JSON configs
def test_config_checks_name_the_file_and_the_problem(tmp_path):
    ck = Checkpoint(make_folder(tmp_path / "m"), REPO)
    assert ck.json_object("config.json") == {"model_type": "clip"}
    assert ck.json_object("absent.json", required=False) is None
    with pytest.raises(DamagedWeightsError, match=r"/m/absent\.json is missing; get a good copy with "
                                                  r"`huggingface-cli download org/model absent\.json`"):
        ck.json_object("absent.json")
    (tmp_path / "m" / "config.json").write_text('{\n  "a": 1\n  "b": 2\n}')
    with pytest.raises(DamagedWeightsError) as err:
        ck.json_object("config.json")
    assert str(err.value) == (f"{tmp_path / 'm' / 'config.json'} is not valid JSON (line 3: Expecting ',' delimiter); "
                              "get a good copy with `huggingface-cli download org/model config.json`")
    (tmp_path / "m" / "config.json").write_text("[1, 2]")
    with pytest.raises(DamagedWeightsError, match="config.json is a JSON list, not the JSON object a config is"):
        ck.json_object("config.json")
    (tmp_path / "m" / "config.json").write_bytes(b"\xff\xfe{}")
    with pytest.raises(DamagedWeightsError, match="not valid JSON"):
        ck.json_object("config.json")
    (tmp_path / "m" / "config.json").write_text(json.dumps({"model_type": "sam2_video"}))
    with pytest.raises(DamagedWeightsError, match="describes a 'sam2_video' model, not CLIP .'clip'.: is it the right"):
        ck.json_object("config.json", model_types=("clip",), what="CLIP")


# ------------------------------------------------------------------------------------------- weight files
def test_a_good_safetensors_header_is_read_without_torch(tmp_path):
    path = write_safetensors(tmp_path / "model.safetensors")
    header = safetensors_header(path)
    assert header["w"]["shape"] == [2, 3] and header["b"]["data_offsets"] == [24, 36]
    assert Checkpoint(tmp_path, REPO).weight_file("", ("model.safetensors",)) == path
    empty = write_safetensors(tmp_path / "empty.safetensors", tensors={})
    assert safetensors_header(empty) == {"__metadata__": {"format": "pt"}}


@pytest.mark.parametrize("damage, needle", [
    (dict(cut=5), r"is truncated: its header declares 36 bytes of tensor data but the file holds 31; re-download it"),
    (dict(cut=40), r"is truncated: its header alone needs"),
    (dict(extra=b"xx"), r"holds 2 bytes after the 36 bytes of tensor data"),
    (dict(header=b"\x00garbage{"), r"has no readable safetensors header \(it does not start with a JSON object"),
    (dict(header=b"[1, 2]"), r"has no readable safetensors header \(it does not start with a JSON object"),
    (dict(header=b'{"w": '), r"has no readable safetensors header \(line 1: Expecting value\)"),
    (dict(header=json.dumps({"w": {"dtype": "F32", "shape": [2], "data_offsets": [0, 12]}}).encode()),
     r"tensor 'w': F32 \[2\] needs 8 bytes, its offsets give 12"),
    (dict(header=json.dumps({"w": {"dtype": "F32"}}).encode()), r"damaged safetensors header \(entry 'w'"),
])
def test_damaged_safetensors_files_are_refused_naming_the_file(tmp_path, damage, needle):
    path = write_safetensors(tmp_path / "sub" / "model.safetensors", **damage)
    with pytest.raises(DamagedWeightsError, match=needle) as err:
        Checkpoint(tmp_path, REPO).weight_file("sub", ("model.safetensors",))
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(str(path))
    assert msg.endswith("with `huggingface-cli download org/model sub/model.safetensors`")


def test_garbage_length_and_tiny_files_are_refused(tmp_path):
    path = tmp_path / "model.safetensors"
    path.write_bytes(struct.pack("<Q", 2 ** 60) + b"{}")
    with pytest.raises(DamagedWeightsError, match="no readable safetensors header .it declares a header of"):
        safetensors_header(path)
    path.write_bytes(b"abc")
    with pytest.raises(DamagedWeightsError, match="3 bytes, shorter than its 8-byte header length"):
        safetensors_header(path)
    path.write_bytes(b"")
    with pytest.raises(DamagedWeightsError, match="0 bytes"):
        safetensors_header(path)


def test_missing_weight_files_name_every_accepted_name(tmp_path):
    (tmp_path / "unet").mkdir()
    names = ("diffusion_pytorch_model.safetensors", "diffusion_pytorch_model.fp16.safetensors")
    with pytest.raises(DamagedWeightsError) as err:
        Checkpoint(tmp_path, REPO).weight_file("unet", names)
    msg = str(err.value)
    assert "is missing (expected diffusion_pytorch_model.safetensors or diffusion_pytorch_model.fp16.safetensors" in msg
    fp16 = write_safetensors(tmp_path / "unet" / names[1])
    assert Checkpoint(tmp_path, REPO).weight_file("unet", names) == fp16  # the fp16 variant is accepted alone


def test_sharded_checkpoints_check_the_index_and_every_shard(tmp_path):
    write_safetensors(tmp_path / "model-00001-of-00002.safetensors", {"a": [2]})
    write_safetensors(tmp_path / "model-00002-of-00002.safetensors", {"b": [2]}, cut=1)
    (tmp_path / "model.safetensors.index.json").write_text(json.dumps(
        {"weight_map": {"a": "model-00001-of-00002.safetensors", "b": "model-00002-of-00002.safetensors"}}))
    with pytest.raises(DamagedWeightsError, match="model-00002-of-00002.safetensors is truncated"):
        Checkpoint(tmp_path, REPO).weight_file("", ("model.safetensors",))
    (tmp_path / "model-00002-of-00002.safetensors").unlink()
    with pytest.raises(DamagedWeightsError, match="00002-of-00002.safetensors is missing .a shard listed in"):
        Checkpoint(tmp_path, REPO).weight_file("", ("model.safetensors",))


def test_torch_files_are_checked_as_zip_archives(tmp_path):
    path = tmp_path / "ckpt.pt"
    with zipfile.ZipFile(path, "w") as z:  # the layout torch.save writes
        z.writestr("ckpt/data.pkl", b"\x80\x02}q\x00.")
        z.writestr("ckpt/data/0", bytes(64))
    ck = Checkpoint(tmp_path, REPO)
    ck.check_weights(path)
    blob = path.read_bytes()
    path.write_bytes(blob[: len(blob) // 2])
    with pytest.raises(DamagedWeightsError, match="ckpt.pt is not a readable torch checkpoint .*re-download it"):
        ck.check_weights(path)
    path.write_bytes(b"")
    with pytest.raises(DamagedWeightsError, match="ckpt.pt is empty"):
        ck.check_weights(path)
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("readme.txt", "hello")
    with pytest.raises(DamagedWeightsError, match="holds no data.pkl"):
        ck.check_weights(path)


# ------------------------------------------------------------------------------------------- tokenizers
def write_bpe(folder, fast=True, slow=True):
    folder.mkdir(parents=True, exist_ok=True)
    vocab = {"a": 0, "b": 1, "ab</w>": 2, "<|startoftext|>": 3, "<|endoftext|>": 4}
    (folder / "tokenizer_config.json").write_text(json.dumps({"tokenizer_class": "CLIPTokenizer"}))
    if slow:
        (folder / "vocab.json").write_text(json.dumps(vocab))
        (folder / "merges.txt").write_text("#version: 0.2\na b</w>\n")
    if fast:
        (folder / "tokenizer.json").write_text(json.dumps(
            {"model": {"type": "BPE", "vocab": vocab, "merges": ["a b</w>"]},
             "added_tokens": [{"id": 5, "content": "<pad>"}]}))
    return folder


def test_complete_tokenizers_pass_and_report_their_size(tmp_path):
    ck = Checkpoint(tmp_path, REPO)
    write_bpe(tmp_path / "both")
    assert ck.tokenizer("both", "bpe") == 6  # largest id (an added token) + 1
    write_bpe(tmp_path / "slow", fast=False)
    assert ck.tokenizer("slow", "bpe", vocab_size=5) == 5
    write_bpe(tmp_path / "fast", slow=False)
    assert ck.tokenizer("fast", "bpe") == 6
    (tmp_path / "bert").mkdir()
    (tmp_path / "bert" / "vocab.txt").write_text("[PAD]\n[UNK]\ncat\n")
    assert ck.tokenizer("bert", "wordpiece", vocab_size=3) == 3


def _slow(folder):
    return write_bpe(folder, fast=False)


def _fast(folder):
    return write_bpe(folder, slow=False)


#: damage name → (how to build the folder, the file to blame, what the message says)
TOKENIZER_DAMAGE = {
    "empty folder": (lambda f: None, "vocab.json",
                     "is missing .the tokenizer needs tokenizer.json, or vocab.json with merges.txt"),
    "config only": (lambda f: (f / "tokenizer_config.json").write_text("{}"), "vocab.json", "is missing"),
    "no merges.txt": (lambda f: (_slow(f) / "merges.txt").unlink(), "merges.txt", "is missing"),
    "empty tokenizer.json": (lambda f: (_fast(f) / "tokenizer.json").write_text(""), "tokenizer.json",
                             r"is not valid JSON \(line 1: Expecting value\)"),
    "invalid tokenizer.json": (lambda f: (_fast(f) / "tokenizer.json").write_text('{"model": '), "tokenizer.json",
                               "is not valid JSON"),
    "tokenizer.json without vocab": (
        lambda f: (_fast(f) / "tokenizer.json").write_text(json.dumps({"model": {"type": "BPE", "vocab": {}}})),
        "tokenizer.json", r"holds no vocabulary \(model.vocab is missing or empty\)"),
    "tokenizer.json without merges": (
        lambda f: (_fast(f) / "tokenizer.json").write_text(
            json.dumps({"model": {"type": "BPE", "vocab": {"a": 0}, "merges": []}})),
        "tokenizer.json", "holds no BPE merges"),
    "empty vocab.json": (lambda f: (_slow(f) / "vocab.json").write_text("{}"), "vocab.json", "holds no vocabulary"),
    "empty merges.txt": (lambda f: (_slow(f) / "merges.txt").write_text(""), "merges.txt", "holds no merges"),
    "header-only merges.txt": (lambda f: (_slow(f) / "merges.txt").write_text("#version: 0.2\n"), "merges.txt",
                               "holds no merges"),
    "bad merges.txt": (lambda f: (_slow(f) / "merges.txt").write_text("a b c\n"), "merges.txt",
                       "a line that is not a pair of symbols"),
    "damaged vocab.json beside a good tokenizer.json": (
        lambda f: (write_bpe(f) / "vocab.json").write_text("garbage"), "vocab.json", "is not valid JSON"),
    "invalid tokenizer_config.json": (lambda f: (_slow(f) / "tokenizer_config.json").write_text("{,}"),
                                      "tokenizer_config.json", "is not valid JSON"),
    "list special_tokens_map.json": (lambda f: (_slow(f) / "special_tokens_map.json").write_text("[]"),
                                     "special_tokens_map.json", "is a JSON list"),
}


@pytest.mark.parametrize("damage", sorted(TOKENIZER_DAMAGE))
def test_damaged_bpe_tokenizers_are_refused_naming_the_file(tmp_path, damage):
    build, file, needle = TOKENIZER_DAMAGE[damage]
    folder = tmp_path / "tokenizer"
    folder.mkdir()
    build(folder)
    with pytest.raises(DamagedWeightsError, match=needle) as err:
        Checkpoint(tmp_path, REPO).tokenizer("tokenizer", "bpe")
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(str(folder / file)) and f"org/model tokenizer/{file}`" in msg


def test_wordpiece_tokenizer_needs_a_vocabulary(tmp_path):
    ck = Checkpoint(tmp_path, REPO)
    (tmp_path / "tokenizer_config.json").write_text("{}")
    with pytest.raises(DamagedWeightsError, match="vocab.txt is missing .the tokenizer needs tokenizer.json or vocab.txt"):
        ck.tokenizer("", "wordpiece")
    (tmp_path / "vocab.txt").write_text("\n\n")
    with pytest.raises(DamagedWeightsError, match="vocab.txt holds no vocabulary"):
        ck.tokenizer("", "wordpiece")


def test_a_tokenizer_larger_than_the_text_model_is_refused(tmp_path):
    write_bpe(tmp_path / "tok")
    with pytest.raises(DamagedWeightsError, match="tokenizer of 6 tokens but the text model has only 4 embeddings"):
        Checkpoint(tmp_path, REPO).tokenizer("tok", "bpe", vocab_size=4)


def test_one_line_folds_whitespace():
    assert one_line("a\n  b\tc \r\n") == "a b c"


def test_the_checks_import_no_learned_library(tmp_path):
    folder = make_folder(tmp_path / "m")
    write_bpe(folder)
    code = ("import sys; from preditor3d.weights import Checkpoint; ck = Checkpoint(__import__('pathlib').Path(sys.argv[1]),"
            " 'org/model'); ck.json_object('config.json'); ck.weight_file('', ('model.safetensors',)); "
            "ck.tokenizer('', 'bpe'); print(sorted(m for m in ('torch', 'transformers', 'diffusers', 'safetensors') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code, str(folder)], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
