"""Where model weights come from: one place for every learned backend.

Order: an explicit path option → ``$PREDITOR3D_WEIGHTS/<repo id with / replaced by -->`` (or
``$PREDITOR3D_WEIGHTS/<repo id>``) → the Hugging Face cache (``$HF_HUB_CACHE``, ``$HF_HOME/hub`` or
``~/.cache/huggingface/hub``). Nothing is ever downloaded here: a missing checkpoint fails at once with
a :class:`MissingWeightsError` that names the repository, the licence, the expected layout and how to
fetch it.

A checkpoint that is on disk but incomplete or damaged (a config that does not parse, an empty tokenizer, a
truncated ``.safetensors`` file) raises :class:`DamagedWeightsError` naming the file, what is wrong with it
and how to get a good copy. :class:`Checkpoint` holds the checks every backend's ``preflight`` runs; they
read only JSON, text and file headers, so they need neither torch nor transformers and take milliseconds.
"""

from __future__ import annotations

import json
import math
import os
import zipfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

ENV_VAR = "PREDITOR3D_WEIGHTS"


class MissingWeightsError(RuntimeError):
    """Raised when a learned backend's checkpoint is not on disk."""


class DamagedWeightsError(MissingWeightsError):
    """Raised when a checkpoint is on disk but incomplete or damaged: a file missing from its layout, a
    config that is not a JSON object, an empty tokenizer, a truncated weight file, tensors that do not fit
    the model. A subclass of :class:`MissingWeightsError`, so code that handles absent weights handles
    these too; the message is one line naming the file, what is wrong and how to get a good copy."""


@dataclass(frozen=True)
class WeightsSpec:
    """What a backend needs on disk: a Hugging Face repository id and files that prove the layout."""

    repo_id: str
    licence: str
    layout: tuple[str, ...]
    option: str  # the CLI option that points to a local copy, e.g. "--weights"

    def message(self, tried: list[str]) -> str:
        return (
            f"missing model weights for {self.repo_id} (licence: {self.licence}). Expected a folder holding "
            f"{', '.join(self.layout)}. Looked in: {'; '.join(tried) or 'nowhere'}. Get them with "
            f"`huggingface-cli download {self.repo_id}` on a machine with internet and copy the folder here, "
            f"then pass it with {self.option} PATH or set ${ENV_VAR} to a folder that contains "
            f"{self.repo_id.replace('/', '--')}/."
        )


def hf_cache_dir() -> Path:
    if os.environ.get("HF_HUB_CACHE"):
        return Path(os.environ["HF_HUB_CACHE"])
    if os.environ.get("HF_HOME"):
        return Path(os.environ["HF_HOME"]) / "hub"
    return Path.home() / ".cache" / "huggingface" / "hub"


def _has_layout(folder: Path, layout: tuple[str, ...]) -> bool:
    return folder.is_dir() and all((folder / rel).exists() for rel in layout)


def _looked_in(folder: Path, layout: tuple[str, ...]) -> str:
    """``folder`` for the "looked in" list, with what it lacks when it exists (so a half-copied snapshot
    that was skipped is visible in the message)."""
    if not folder.is_dir():
        return str(folder)
    lacking = [rel for rel in layout if not (folder / rel).exists()]
    return f"{folder} (lacks {', '.join(lacking)})" if lacking else str(folder)


def resolve(spec: WeightsSpec, explicit: str | os.PathLike | None = None) -> Path:
    """The folder holding ``spec``'s weights, or :class:`MissingWeightsError`. Never downloads.

    An explicit path that is wrong is an error on its own (no fall-back); an explicit folder holding part
    of the layout raises :class:`DamagedWeightsError` naming what it lacks. Otherwise
    ``$PREDITOR3D_WEIGHTS/<repo with / as -->`` then ``$PREDITOR3D_WEIGHTS/<repo>``, then the Hugging Face
    cache's snapshots, newest first; folders lacking part of the layout are skipped (and named)."""
    tried: list[str] = []
    if explicit is not None:
        p = Path(explicit).expanduser()
        if _has_layout(p, spec.layout):
            return p
        if p.is_dir():
            lacking = [rel for rel in spec.layout if not (p / rel).exists()]
            if len(lacking) < len(spec.layout):  # part of the layout is there: a half-copied folder
                raise DamagedWeightsError(
                    f"incomplete weights folder for {spec.repo_id}: {p} lacks {', '.join(lacking)}; get a good "
                    f"copy with `huggingface-cli download {spec.repo_id}` and pass it with {spec.option} PATH")
        tried.append(_looked_in(p, spec.layout))
        # An explicit path that is wrong is an error on its own: do not fall back silently.
        raise MissingWeightsError(spec.message(tried))
    root = os.environ.get(ENV_VAR)
    if root:
        for name in (spec.repo_id.replace("/", "--"), spec.repo_id):
            p = Path(root).expanduser() / name
            if _has_layout(p, spec.layout):
                return p
            tried.append(_looked_in(p, spec.layout))
    snapshots = hf_cache_dir() / f"models--{spec.repo_id.replace('/', '--')}" / "snapshots"
    tried.append(str(snapshots))
    if snapshots.is_dir():
        for snap in sorted(snapshots.iterdir(), key=lambda q: q.stat().st_mtime, reverse=True):
            if _has_layout(snap, spec.layout):
                return snap
            tried.append(_looked_in(snap, spec.layout))
    raise MissingWeightsError(spec.message(tried))


# ------------------------------------------------------------------------------------------------ preflight
def one_line(text: str) -> str:
    """``text`` with every run of whitespace (newlines included) folded to one space."""
    return " ".join(str(text).split())


#: Bytes per element of each safetensors dtype (for checking the header against itself).
SAFETENSORS_DTYPES = {"F64": 8, "I64": 8, "U64": 8, "F32": 4, "I32": 4, "U32": 4, "F16": 2, "BF16": 2, "I16": 2,
                      "U16": 2, "I8": 1, "U8": 1, "BOOL": 1, "F8_E4M3": 1, "F8_E5M2": 1, "F8_E8M0": 1}
#: The largest header the safetensors library accepts (100 MB); a bigger length is garbage.
SAFETENSORS_MAX_HEADER = 100_000_000
#: ``pickle.dump(torch's legacy magic number, protocol=2)``: the first bytes of a pre-1.6 ``torch.save`` file.
_TORCH_LEGACY_MAGIC = b"\x80\x02\x8a\x0a\x6c\xfc\x9c\x46\xf9\x20\x6a\xa8\x50\x19"


class _Problem(Exception):
    """What is wrong with one file (internal: :class:`Checkpoint` turns it into a DamagedWeightsError)."""

    def __init__(self, problem: str, fix: str = "get a good copy") -> None:
        super().__init__(problem)
        self.problem, self.fix = problem, fix


def safetensors_header(path: str | os.PathLike) -> dict[str, Any]:
    """The JSON header of a ``.safetensors`` file (tensor name → dtype, shape, data_offsets), read without
    torch, after checking the file holds exactly the tensor data the header declares. Raises
    :class:`DamagedWeightsError` (a truncated file, a garbage header, an inconsistent tensor entry)."""
    path = Path(path)
    try:
        return _safetensors_header(path)
    except _Problem as why:
        raise DamagedWeightsError(one_line(f"{path} {why.problem}; {why.fix}")) from None


def _safetensors_header(path: Path) -> dict[str, Any]:
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(8)
        if len(head) < 8:
            raise _Problem(f"is not a safetensors file ({size} bytes, shorter than its 8-byte header length); "
                           "it is empty or truncated", "re-download it")
        n = int.from_bytes(head, "little")
        if n < 2 or n > SAFETENSORS_MAX_HEADER:
            raise _Problem(f"has no readable safetensors header (it declares a header of {n} bytes)")
        raw = f.read(n)
    if not raw.startswith(b"{"):  # a header is a JSON object: anything else is not a safetensors file
        raise _Problem(f"has no readable safetensors header (it does not start with a JSON object: {raw[:12]!r})")
    if n > size - 8:
        raise _Problem(f"is truncated: its header alone needs {n} bytes but the file holds {size - 8} after "
                       "the length", "re-download it")
    try:
        header = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise _Problem(f"has no readable safetensors header ({_json_reason(exc)})") from None
    if not isinstance(header, dict):
        raise _Problem(f"has no readable safetensors header (a JSON {type(header).__name__}, not an object)")
    end = 0
    for name, entry in header.items():
        if name == "__metadata__":
            continue
        try:
            dtype, shape, (lo, hi) = entry["dtype"], entry["shape"], entry["data_offsets"]
            ok = (isinstance(dtype, str) and all(isinstance(d, int) and d >= 0 for d in shape)
                  and isinstance(lo, int) and isinstance(hi, int) and 0 <= lo <= hi)
        except (TypeError, KeyError, ValueError):
            ok = False
        if not ok:
            raise _Problem(f"has a damaged safetensors header (entry {name!r}: {str(entry)[:80]})")
        itemsize = SAFETENSORS_DTYPES.get(dtype)
        if itemsize is not None and hi - lo != math.prod(shape) * itemsize:
            raise _Problem(f"has a damaged safetensors header (tensor {name!r}: {dtype} {list(shape)} needs "
                           f"{math.prod(shape) * itemsize} bytes, its offsets give {hi - lo})")
        end = max(end, hi)
    data = size - 8 - n
    if data < end:
        raise _Problem(f"is truncated: its header declares {end} bytes of tensor data but the file holds {data}",
                       "re-download it")
    if data > end:
        raise _Problem(f"holds {data - end} bytes after the {end} bytes of tensor data its header declares "
                       "(not a clean copy)", "re-download it")
    return header


def _check_torch_file(path: Path) -> None:
    """A ``torch.save`` file (``.pt``/``.bin``): a readable zip archive whose members lie inside the file and
    which holds a ``data.pkl``; or the legacy (pre-1.6) pickle format, recognised by its magic number."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        start = f.read(len(_TORCH_LEGACY_MAGIC))
    if start == _TORCH_LEGACY_MAGIC:
        return
    if size == 0:
        raise _Problem("is empty", "re-download it")
    try:
        with zipfile.ZipFile(path) as z:
            infos = z.infolist()
    except (zipfile.BadZipFile, OSError, ValueError):
        raise _Problem("is not a readable torch checkpoint (no intact zip archive: truncated or damaged)",
                       "re-download it") from None
    if not any(i.filename.endswith("data.pkl") for i in infos):
        raise _Problem("is a zip archive but not a torch checkpoint (it holds no data.pkl)")
    for i in infos:
        if i.header_offset + 30 + len(i.filename.encode()) + i.compress_size > size:
            raise _Problem(f"is truncated: its member {i.filename} ends past the end of the file", "re-download it")


def _json_reason(exc: Exception) -> str:
    if isinstance(exc, json.JSONDecodeError):
        return f"line {exc.lineno}: {exc.msg}"
    if isinstance(exc, UnicodeDecodeError):
        return "not UTF-8 text"
    return one_line(str(exc))


@dataclass(frozen=True)
class Checkpoint:
    """The checks a backend's preflight runs on one resolved checkpoint folder (torch-free, milliseconds).

    Every failure is a one-line :class:`DamagedWeightsError` naming the file, what is wrong and the
    ``huggingface-cli download REPO FILE`` command that fetches a good copy of it."""

    root: Path
    repo_id: str

    def damaged(self, path: Path, problem: str, fix: str = "get a good copy") -> DamagedWeightsError:
        try:
            rel = " " + Path(path).relative_to(self.root).as_posix()
        except ValueError:
            rel = ""
        if rel == " .":
            rel = ""
        return DamagedWeightsError(one_line(
            f"{path} {problem}; {fix} with `huggingface-cli download {self.repo_id}{rel}`"))

    def check_state_dict(self, path: Path, what: str, state: dict[str, Any], expected: dict[str, Any]) -> None:
        """Refuse ``state`` unless it has exactly ``expected``'s tensor names and shapes (a model built on
        the meta device gives them): one line counting what is missing, unexpected or of another shape."""
        missing = [k for k in expected if k not in state]
        unexpected = [k for k in state if k not in expected]
        wrong = [k for k in expected if k in state and tuple(getattr(state[k], "shape", ())) != tuple(expected[k].shape)]
        if missing or unexpected or wrong:
            raise self.damaged(path, f"does not hold {what}: {len(missing)} missing (e.g. {missing[:3]}), "
                               f"{len(unexpected)} unexpected (e.g. {unexpected[:3]}), {len(wrong)} with other "
                               f"shapes (e.g. {wrong[:3]})")

    def _raise(self, path: Path, why: _Problem) -> DamagedWeightsError:
        return self.damaged(path, why.problem, why.fix)

    # -- JSON configs ------------------------------------------------------------------------------------
    def json_object(self, rel: str, required: bool = True, model_types: Sequence[str] = (),
                    what: str = "") -> dict[str, Any] | None:
        """The JSON object in ``root/rel``; None when absent and not ``required``. ``model_types``: the
        ``model_type`` values (transformers) a config may declare, checked when it declares one."""
        path = self.root / rel
        if not path.is_file():
            if not required:
                return None
            raise self.damaged(path, "is missing")
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise self.damaged(path, f"is not valid JSON ({_json_reason(exc)})") from None
        if not isinstance(data, dict):
            raise self.damaged(path, f"is a JSON {type(data).__name__}, not the JSON object a config is")
        found = data.get("model_type")
        if model_types and isinstance(found, str) and found not in model_types:
            want = " or ".join(map(repr, model_types))
            raise self.damaged(path, f"describes a {found!r} model, not {what + ' (' + want + ')' if what else want}: "
                               "is it the right folder?", "point to the right folder, or get one")
        return data

    # -- weight files ------------------------------------------------------------------------------------
    def weight_file(self, folder: str, names: Sequence[str]) -> Path:
        """The first of ``names`` (in ``root/folder``) that exists, after checking it: a safetensors file's
        header and data length, a sharded checkpoint's index and every shard, a torch file's archive."""
        base = self.root / folder if folder else self.root
        for name in names:
            path = base / name
            index = base / f"{name}.index.json"
            if path.is_file():
                self.check_weights(path)
                return path
            if index.is_file():
                self.check_index(index)
                return index
        shown = " or ".join(names)
        raise self.damaged(base / names[0], f"is missing (expected {shown} in {base})")

    def check_weights(self, path: Path) -> None:
        try:
            if path.suffix == ".safetensors":
                _safetensors_header(path)
            else:
                _check_torch_file(path)
        except _Problem as why:
            raise self._raise(path, why) from None

    def check_index(self, index: Path) -> None:
        data = self.json_object(index.relative_to(self.root).as_posix())
        weight_map = data.get("weight_map") if data else None
        if not isinstance(weight_map, dict) or not weight_map:
            raise self.damaged(index, "has no weight_map of tensors to shard files")
        for shard in sorted(set(map(str, weight_map.values()))):
            path = index.parent / shard
            if not path.is_file():
                raise self.damaged(path, f"is missing (a shard listed in {index.name})")
            self.check_weights(path)

    # -- tokenizers --------------------------------------------------------------------------------------
    def tokenizer(self, folder: str, kind: str, vocab_size: int | None = None) -> int:
        """Check the tokenizer files in ``root/folder`` and return the vocabulary's size (largest id + 1).

        ``kind`` "bpe" (CLIP: ``tokenizer.json``, or ``vocab.json`` + ``merges.txt``) or "wordpiece" (BERT:
        ``tokenizer.json`` or ``vocab.txt``). Every tokenizer file present must parse and be non-empty (an
        empty folder would load as a tokenizer of special tokens only that ignores the prompt); at least
        one complete set must be there; ``vocab_size`` (the text model's) bounds the token ids."""
        if kind not in ("bpe", "wordpiece"):
            raise ValueError(f"tokenizer kind must be 'bpe' or 'wordpiece', got {kind!r}")
        base = self.root / folder if folder else self.root
        prefix = f"{folder}/" if folder else ""
        for name in ("tokenizer_config.json", "special_tokens_map.json", "added_tokens.json"):
            self.json_object(prefix + name, required=False)
        sizes: list[int] = []
        fast = self.json_object(prefix + "tokenizer.json", required=False)
        if fast is not None:
            sizes.append(self._fast_vocab(base / "tokenizer.json", fast, kind))
        if kind == "bpe":
            vocab = self.json_object(prefix + "vocab.json", required=False)
            merges = base / "merges.txt"
            if vocab is not None:
                if not vocab or not all(isinstance(v, int) for v in vocab.values()):
                    raise self.damaged(base / "vocab.json", "holds no vocabulary (an object of token → id)")
                sizes.append(max(vocab.values()) + 1)
            if merges.is_file():
                lines = [ln for ln in _text(self, merges).splitlines() if ln.strip() and not ln.startswith("#version")]
                if not lines:
                    raise self.damaged(merges, "holds no merges (the tokenizer would split every word into letters)")
                bad = next((ln for ln in lines if len(ln.split()) != 2), None)
                if bad is not None:
                    raise self.damaged(merges, f"has a line that is not a pair of symbols: {bad[:40]!r}")
            if fast is None and (vocab is None or not merges.is_file()):
                missing = "vocab.json" if vocab is None else "merges.txt"
                raise self.damaged(base / missing, "is missing (the tokenizer needs tokenizer.json, or vocab.json "
                                   "with merges.txt; without them it would ignore the prompts)")
        else:
            vocab_txt = base / "vocab.txt"
            if vocab_txt.is_file():
                words = [ln for ln in _text(self, vocab_txt).splitlines() if ln.strip()]
                if not words:
                    raise self.damaged(vocab_txt, "holds no vocabulary")
                sizes.append(len(_text(self, vocab_txt).splitlines()))
            elif fast is None:
                raise self.damaged(vocab_txt, "is missing (the tokenizer needs tokenizer.json or vocab.txt; "
                                   "without them it would ignore the prompts)")
        size = max(sizes)
        if vocab_size is not None and size > int(vocab_size):
            raise self.damaged(base, f"holds a tokenizer of {size} tokens but the text model has only "
                               f"{vocab_size} embeddings: tokenizer and model are from different checkpoints")
        return size

    def _fast_vocab(self, path: Path, data: dict[str, Any], kind: str) -> int:
        model = data.get("model")
        vocab = model.get("vocab") if isinstance(model, dict) else None
        if not isinstance(vocab, dict) or not vocab or not all(isinstance(v, int) for v in vocab.values()):
            raise self.damaged(path, "holds no vocabulary (model.vocab is missing or empty)")
        if kind == "bpe" and not model.get("merges"):
            raise self.damaged(path, "holds no BPE merges (the tokenizer would split every word into letters)")
        ids = list(vocab.values()) + [t.get("id", 0) for t in data.get("added_tokens") or () if isinstance(t, dict)]
        return max(int(i) for i in ids) + 1

    # -- loading (after the preflight, with the learned libraries imported) ------------------------------
    @contextmanager
    def loading(self, rel: str, what: str) -> Iterator[None]:
        """Turn any failure of a library loading ``root/rel`` as ``what`` into one DamagedWeightsError line
        naming the file or folder (ImportError, MemoryError and our own errors pass through)."""
        path = self.root / rel if rel else self.root
        try:
            yield
        except (ImportError, MemoryError, MissingWeightsError):
            raise
        except Exception as exc:  # the libraries raise OSError, ValueError, TypeError, RuntimeError, ...
            reason = one_line(str(exc))
            reason = reason if len(reason) <= 240 else reason[:237] + "..."
            raise self.damaged(path, f"could not be loaded as {what} ({type(exc).__name__}: {reason})") from exc

    def load_config(self, rel: str, what: str) -> Any:
        """transformers' ``AutoConfig`` of ``root/rel`` (a folder), so a config with wrong keys or types is
        named as ``rel/config.json`` rather than as the folder some later loader read it from."""
        from transformers import AutoConfig

        with self.loading(f"{rel}/config.json" if rel else "config.json", f"{what}'s config"):
            return AutoConfig.from_pretrained(str(self.root / rel if rel else self.root), local_files_only=True)

    def load_pretrained(self, cls: Any, rel: str, what: str, weights: str | None = None, **kwargs: Any) -> Any:
        """``cls.from_pretrained(root/rel)`` that refuses a checkpoint whose tensors do not all fit the model:
        transformers and diffusers would otherwise initialise missing tensors at random (a warning only) —
        a model that runs and is silently wrong. ``weights``: the weight file (under ``rel``) to name."""
        path = self.root / rel if rel else self.root
        with self.loading(rel, what):
            model, info = cls.from_pretrained(str(path), output_loading_info=True, **kwargs)
        missing = list(info.get("missing_keys") or ())
        mismatched = [k[0] if isinstance(k, (tuple, list)) else k for k in info.get("mismatched_keys") or ()]
        errors = [one_line(e) for e in info.get("error_msgs") or ()]
        if missing or mismatched or errors:
            named = path / weights if weights else path
            raise self.damaged(named, f"does not hold {what}'s tensors: {len(missing)} missing "
                               f"(e.g. {missing[:3]}), {len(mismatched)} with other shapes (e.g. {mismatched[:3]})"
                               + (f", {errors[0][:120]}" if errors else "") + ": a damaged or different checkpoint")
        return model


def _text(checkpoint: Checkpoint, path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise checkpoint.damaged(path, "is not UTF-8 text") from None


def first_existing(folder: Path, names: Iterable[str]) -> str | None:
    """The first of ``names`` that is a file (or a sharded index) in ``folder``."""
    for name in names:
        if (folder / name).is_file() or (folder / f"{name}.index.json").is_file():
            return name
    return None
