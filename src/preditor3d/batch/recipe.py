"""JOBS.jsonl recipes: parse and check each line, give it an id, and turn it into an ``edit`` command line.

A line is one JSON object (keys in :data:`KEYS`), or a recipe folder (the web app's "recipe" download:
``recipe.json`` beside ``masks/`` and ``edited_views/``) given as a JSON string or ``{"recipe": DIR}``.
Paths are relative to the JOBS file (a recipe folder's own paths to that folder). ``options`` are the
``edit`` command's long options without the dashes, checked by the real ``edit`` parser, so a typo fails
that job with the same one line ``edit`` would print.

The id is a hash of everything that decides the result: the bytes of every file the recipe names (a
mesh's MTL, textures and buffers too), the prompts, the output name and every ``edit`` option after
parsing (defaults included: ``{"resolution": "64"}`` and ``{"resolution": 64}`` are one recipe, and a
release that changes a default changes the id). Model weights are identified by their files' names,
sizes and first and last MiB (hashing gigabytes per job would dominate a batch). Where and on which
device a job runs is not part of it.
"""

from __future__ import annotations

import argparse
import contextlib
import difflib
import hashlib
import io
import json
import os
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path, PurePosixPath
from typing import Any

RECIPE_FORMAT = 1
ID_LENGTH = 16  # hex digits of the sha256 (64 bits: collisions are negligible for any library)
MESH_SUFFIXES_OUT = (".glb", ".gltf", ".obj", ".ply")  # as edit --out
#: Keys of a recipe line.
KEYS = ("mesh", "masks", "region_mesh", "faces", "edited_views", "source", "target", "out", "options")
#: Keys a recipe may carry that do not change the job (the app's bookkeeping, comments).
IGNORED_KEYS = ("format", "version", "comment", "name", "created", "app")
#: ``edit`` options that are recipe keys of their own, or that the runner sets for every job.
OWN_KEYS = {"out": "out", "masks": "masks", "edited-views": "edited_views", "source": "source",
            "target": "target", "region-mesh": "region_mesh", "faces": "faces"}
RUNNER_OPTIONS = {"json": "the runner reads every job's JSON summary itself",
                  "quiet": "jobs never show a progress bar",
                  "force": "give preditor3d batch --force instead",
                  "debug": "give preditor3d batch --debug instead",
                  "device": "the runner picks the device: give preditor3d batch --device",
                  "help": "not an option of a job"}
#: ``edit`` options whose value is a path (resolved against the JOBS file like the recipe's own paths).
PATH_OPTIONS = ("weights", "base_weights", "weights_dino", "weights_sam", "regions")
WEIGHT_OPTIONS = ("weights", "base_weights", "weights_dino", "weights_sam")
REGION_BACKENDS = ("change", "grounded")
#: Top-level names inside ``--out`` that belong to the runner.
RESERVED = ("manifest", "logs", "summary.md", "summary.json")


class RecipeError(ValueError):
    """A JOBS line that cannot become a job, with a one-line reason."""


# ----------------------------------------------------------------------------------------- the edit parser
@lru_cache(maxsize=1)
def _edit_parser() -> argparse.ArgumentParser:
    from ..cli import build_parser

    top = build_parser()
    for action in top._actions:  # noqa: SLF001 - argparse keeps subparsers there
        if isinstance(action, argparse._SubParsersAction):  # noqa: SLF001
            return action.choices["edit"]
    raise RuntimeError("the preditor3d parser has no edit command")


@lru_cache(maxsize=1)
def _edit_flags() -> dict[str, argparse.Action]:
    """``{long option without dashes: action}`` of the ``edit`` command."""
    flags = {}
    for action in _edit_parser()._actions:  # noqa: SLF001
        for s in action.option_strings:
            if s.startswith("--"):
                flags[s[2:]] = action
    return flags


def edit_supports(option: str) -> bool:
    """Whether this release's ``edit`` has ``--option`` (``region-mesh`` and ``faces`` come with issue 13)."""
    return option in _edit_flags()


def parse_edit_argv(argv: list[str]) -> argparse.Namespace:
    """Parse ``edit`` arguments with the real parser; its one-line error becomes a :class:`RecipeError`."""
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            return _edit_parser().parse_args(argv)
    except SystemExit:
        line = err.getvalue().strip().splitlines()[-1] if err.getvalue().strip() else "invalid edit options"
        line = line.removeprefix("preditor3d: error: ").removeprefix("edit: ")
        line = line.split(" (see preditor3d edit --help)")[0]
        raise RecipeError(line) from None


def options_argv(options: Any) -> list[str]:
    """``{"resolution": 64, "merge": "copy", "no_cache": true}`` → ``--resolution 64 --merge copy --no-cache``;
    names and value types are checked here, values by the ``edit`` parser."""
    if options is None:
        return []
    if not isinstance(options, dict):
        raise RecipeError(f"'options' must be a JSON object of edit options, got {type(options).__name__}")
    flags = _edit_flags()
    argv: list[str] = []
    for key, value in options.items():
        name = str(key).strip().lstrip("-").replace("_", "-")
        if name in OWN_KEYS:
            raise RecipeError(f"options: '{key}' is a recipe key of its own: write \"{OWN_KEYS[name]}\": … "
                              "beside \"options\"")
        if name in RUNNER_OPTIONS:
            raise RecipeError(f"options: '{key}' cannot be set per job ({RUNNER_OPTIONS[name]})")
        action = flags.get(name)
        if action is None:
            near = difflib.get_close_matches(name, [f for f in flags if f not in OWN_KEYS and f not in RUNNER_OPTIONS],
                                             n=1)
            hint = f" (did you mean '{near[0].replace('-', '_')}'?)" if near else ""
            raise RecipeError(f"options: unknown edit option '{key}'{hint}")
        flag = "--" + name
        if action.nargs == 0:  # a switch such as --no-cache
            if not isinstance(value, bool):
                raise RecipeError(f"options: '{key}' is a switch: give true or false, got {json.dumps(value)}")
            if value:
                argv.append(flag)
            continue
        if isinstance(value, bool) or value is None or isinstance(value, (list, dict)):
            raise RecipeError(f"options: '{key}' needs a number or a text value, got {json.dumps(value)}")
        argv += [flag, str(value)]
    return argv


# ------------------------------------------------------------------------------------------------ hashing
def sha256_file(path: Path) -> str:
    """Hex sha256 of a file's bytes, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _weights_fingerprint(folder: Path) -> list[list[Any]]:
    """Names, sizes and the first and last MiB of each file of a weights folder (or file)."""
    files = [folder] if folder.is_file() else sorted(p for p in folder.rglob("*") if p.is_file())
    out = []
    for p in files:
        size = p.stat().st_size
        h = hashlib.sha256()
        with open(p, "rb") as f:
            h.update(f.read(1 << 20))
            if size > 2 << 20:
                f.seek(-(1 << 20), os.SEEK_END)
                h.update(f.read(1 << 20))
        out.append([p.relative_to(folder).as_posix() if p != folder else p.name, size, h.hexdigest()])
    return out


# --------------------------------------------------------------------------------------------- the recipe
@dataclass(frozen=True)
class InputFiles:
    """One input of a job: the files under ``root`` (relative POSIX paths) and the path the command
    names, relative to ``root`` (``""``: the folder itself)."""

    slot: str
    root: Path
    files: tuple[str, ...]
    named: str

    def digest(self) -> list[list[str]]:
        """``[name, sha256]`` per file; a named file counts by its suffix only (a mesh renamed is the same
        mesh) and the others by their path relative to it (an OBJ's textures)."""
        out = []
        for rel in self.files:
            p = self.root / rel
            if self.named:
                name = ("<named>" + PurePosixPath(rel).suffix.lower() if rel == self.named else
                        os.path.relpath(p, (self.root / self.named).parent).replace(os.sep, "/"))
            else:
                name = rel
            out.append([name, sha256_file(p) if p.is_file() else "missing"])
        return sorted(out)


@dataclass(frozen=True)
class Job:
    """A checked recipe line: what to run and how to name it.

    ``argv`` are the ``edit`` arguments without ``--out``, ``--json``, ``--quiet`` and ``--device``; an
    item ``("input", slot)`` stands for the path of input ``slot`` (a worker on another machine puts
    the shipped files elsewhere). ``learned``: whether a learned stage runs (MVDream, grounding), so the
    job needs the GPU.
    """

    id: str
    line: int
    out: str
    argv: tuple[Any, ...]
    inputs: tuple[InputFiles, ...]
    learned: bool
    recipe: dict[str, Any]
    error: str | None = None  # set for a line that has an id but cannot run (recorded in the manifest)

    def input_paths(self) -> list[Path]:
        return [i.root / rel for i in self.inputs for rel in i.files]

    def command(self, out: str = "OUT") -> str:
        """The equivalent ``preditor3d edit`` command line (for the job's log)."""
        import shlex

        words = ["preditor3d", "edit", *(str(self.resolve(a)) for a in self.argv), "--out", out]
        return " ".join(shlex.quote(w) for w in words)

    def resolve(self, item: Any, roots: dict[str, Path] | None = None) -> str:
        if isinstance(item, tuple):
            inp = next(i for i in self.inputs if i.slot == item[1])
            root = roots[inp.slot] if roots else inp.root
            return str(root / inp.named) if inp.named else str(root)
        return item


@dataclass
class LineError:
    """A JOBS line that could not become a job at all (no id): bad JSON, missing files, …"""

    line: int
    error: str
    recipe: Any = field(default=None)


def _folder_files(folder: Path) -> tuple[str, ...]:
    return tuple(sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()))


def _mesh_input(path: Path) -> InputFiles:
    from ..meshfiles import companions

    files = [path.resolve(), *(c.resolve() for c in companions(path))]
    root = Path(os.path.commonpath([str(f.parent) for f in files]))
    rels = [f.relative_to(root).as_posix() for f in files]
    return InputFiles("mesh", root, tuple(dict.fromkeys(rels)), rels[0])


def _need(base: Path, value: Any, key: str, kind: str) -> Path:
    if not isinstance(value, str) or not value.strip():
        raise RecipeError(f"'{key}' must be a path (text), got {json.dumps(value)}")
    p = Path(value).expanduser()
    p = p if p.is_absolute() else base / p
    if kind == "file":
        if p.is_dir():
            raise RecipeError(f"'{key}' {p} is a folder, not a file")
        if not p.is_file():
            raise RecipeError(f"'{key}' not found: {p}")
    else:
        if p.exists() and not p.is_dir():
            raise RecipeError(f"'{key}' {p} is a file, not a folder")
        if not p.is_dir():
            raise RecipeError(f"'{key}' folder not found: {p}")
    return p


def _check_out(value: Any) -> str:
    if not isinstance(value, str) or not value.strip():
        raise RecipeError(f"'out' must be a file name, got {json.dumps(value)}")
    p = PurePosixPath(value.replace("\\", "/"))
    if p.is_absolute() or ".." in p.parts or not p.parts:
        raise RecipeError(f"'out' must be a file name inside --out (no absolute path, no '..'), got {value!r}")
    if p.suffix.lower() not in MESH_SUFFIXES_OUT:
        raise RecipeError(f"'out' must end in .glb, .gltf, .obj or .ply, got {value!r}")
    if p.parts[0] in RESERVED or p.parts[0].startswith("."):
        raise RecipeError(f"'out' {value!r} is a name the runner keeps for itself ({', '.join(RESERVED)}, "
                          "hidden names)")
    return p.as_posix()


def read_recipe_folder(folder: Path) -> dict[str, Any]:
    """The recipe object of a recipe folder's ``recipe.json`` (its paths are relative to that folder)."""
    meta = folder / "recipe.json" if folder.is_dir() else folder
    if not meta.is_file():
        raise RecipeError(f"recipe folder {folder} has no recipe.json")
    try:
        data = json.loads(meta.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RecipeError(f"{meta} is not a JSON recipe: {str(exc).splitlines()[0]}") from None
    if not isinstance(data, dict):
        raise RecipeError(f"{meta} must hold one JSON object, got {type(data).__name__}")
    if "recipe" in data:
        raise RecipeError(f"{meta} must not point at another recipe")
    return data


def make_job(obj: Any, base: Path, line: int) -> Job:
    """Check one parsed JOBS line (paths relative to ``base``) and make its job; raises RecipeError
    for a line that has no id, returns a Job with ``error`` set for one that has an id but cannot run."""
    if isinstance(obj, str):  # a recipe folder, as a bare JSON string
        obj = {"recipe": obj}
    if not isinstance(obj, dict):
        raise RecipeError(f"a line must be a JSON object (a recipe) or a recipe folder, got {type(obj).__name__}")
    if "recipe" in obj:
        extra = set(obj) - {"recipe", "out", *IGNORED_KEYS}
        if extra:
            raise RecipeError(f"a recipe-folder line takes only 'recipe' and 'out', got {', '.join(sorted(extra))}")
        folder = _need(base, obj["recipe"], "recipe", "folder" if not str(obj["recipe"]).endswith(".json") else "file")
        inner = read_recipe_folder(folder)
        if "out" in obj:
            inner["out"] = obj["out"]
        elif isinstance(inner.get("out"), str) and inner["out"].strip():  # the app names every output alike
            name = folder.name if folder.is_dir() else folder.parent.name
            inner["out"] = f"{name}/{inner['out']}"
        obj, base = inner, (folder if folder.is_dir() else folder.parent)
    unknown = [k for k in obj if k not in KEYS and k not in IGNORED_KEYS and not str(k).startswith("_")]
    if unknown:
        near = difflib.get_close_matches(str(unknown[0]), KEYS, n=1)
        hint = f" (did you mean '{near[0]}'?)" if near else ""
        raise RecipeError(f"unknown key '{unknown[0]}'{hint}; a recipe has {', '.join(KEYS)}")
    if "mesh" not in obj:
        raise RecipeError("a recipe needs 'mesh' (the input mesh file)")
    where = [k for k in ("masks", "region_mesh", "faces") if k in obj]
    if len(where) != 1:
        raise RecipeError("give exactly one of 'masks' (a folder, or \"auto\"), 'region_mesh' or 'faces'"
                          + (f"; got {', '.join(where)}" if where else ""))
    for k in ("source", "target"):
        if k in obj and (not isinstance(obj[k], str) or not obj[k].strip()):
            raise RecipeError(f"'{k}' must be a non-empty prompt, got {json.dumps(obj[k])}")
    if ("source" in obj) != ("target" in obj):
        raise RecipeError("give both 'source' and 'target' prompts, or neither (with 'edited_views')")
    if "edited_views" not in obj and "source" not in obj:
        raise RecipeError("give the edit: 'edited_views' (a folder) or 'source' and 'target' prompts")
    out = _check_out(obj["out"]) if obj.get("out") is not None else None

    inputs = [_mesh_input(_need(base, obj["mesh"], "mesh", "file"))]
    argv: list[Any] = [("input", "mesh")]
    if "masks" in obj and obj["masks"] == "auto":
        argv += ["--masks", "auto"]
    for key, kind in (("masks", "folder"), ("edited_views", "folder"), ("region_mesh", "file"), ("faces", "file")):
        if key not in obj or obj[key] == "auto" and key == "masks":
            continue
        p = _need(base, obj[key], key, kind)
        inputs.append(InputFiles(key, p, _folder_files(p), "") if kind == "folder"
                      else InputFiles(key, p.parent, (p.name,), p.name))
        argv += ["--" + key.replace("_", "-"), ("input", key)]
    for k in ("source", "target"):
        if k in obj:
            argv += ["--" + k, obj[k]]
    opts = obj.get("options") or {}
    if not isinstance(opts, dict):
        raise RecipeError(f"'options' must be a JSON object of edit options, got {type(opts).__name__}")
    opts = dict(opts)
    weights: dict[str, Any] = {}
    for name in PATH_OPTIONS:  # resolve path options against the JOBS file; folders' bytes are hashed
        key = next((k for k in opts if str(k).lstrip("-").replace("-", "_") == name), None)
        if key is None or not isinstance(opts[key], str):
            continue
        if name == "regions" and opts[key] in REGION_BACKENDS:
            continue
        p = Path(opts.pop(key)).expanduser()
        p = p if p.is_absolute() else base / p
        if name == "regions":
            p = _need(base, str(p), "options.regions", "folder")
            inputs.append(InputFiles("regions", p, _folder_files(p), ""))
            argv += ["--regions", ("input", "regions")]
        else:  # weights stay where they are (gigabytes are not shipped); named by absolute path
            weights[name] = _weights_fingerprint(p) if p.exists() else "missing"
            argv += ["--" + name.replace("_", "-"), str(p.resolve())]

    content: dict[str, Any] = {
        "format": RECIPE_FORMAT,
        "inputs": {i.slot: i.digest() for i in inputs},
        "masks": obj.get("masks") if obj.get("masks") == "auto" else None,
        "source": obj.get("source"), "target": obj.get("target"), "out": out, "weights": weights,
    }
    recipe = {k: v for k, v in obj.items() if k in KEYS}
    error = None
    try:
        argv += options_argv(opts)
        unsupported = [k for k in ("region_mesh", "faces") if k in obj and not edit_supports(k.replace("_", "-"))]
        if unsupported:
            raise RecipeError(f"'{unsupported[0]}' input is not supported yet (it comes with issue 13, "
                              "edit --region-mesh / --faces); give 'masks' instead")
        ns = parse_edit_argv([a if isinstance(a, str) else "IN" for a in argv] + ["--out", "o.glb"])
        drop = {"command", "mesh", "out", *OWN_KEYS.values(), *RUNNER_OPTIONS, *PATH_OPTIONS}
        content["options"] = {k: v for k, v in sorted(vars(ns).items()) if k not in drop}
        if ns.regions not in REGION_BACKENDS and "regions" not in (i.slot for i in inputs):
            raise RecipeError(f"options: regions {ns.regions!r} is not a folder (give a folder, "
                              f"or one of {', '.join(REGION_BACKENDS)})")
        learned = "edited_views" not in obj or obj.get("masks") == "auto" or ns.regions == "grounded"
    except RecipeError as exc:  # an id still: the content as written, so a fixed line is a new job
        content["options_as_written"] = obj.get("options")
        error, learned = str(exc), False
    blob = json.dumps(content, sort_keys=True, separators=(",", ":"), default=str).encode()
    job_id = hashlib.sha256(blob).hexdigest()[:ID_LENGTH]
    if out is None:
        out = f"{Path(inputs[0].named).stem}-{job_id[:10]}.glb"
    return Job(job_id, line, out, tuple(argv), tuple(inputs), learned, recipe, error)


def load_jobs(jobs_file: Path) -> tuple[list[Job], list[LineError]]:
    """Every line of a JOBS file as a Job, or a LineError saying why it cannot be one (blank lines and
    lines starting with ``#`` are skipped)."""
    jobs_file = Path(jobs_file)
    if jobs_file.is_dir():
        raise RecipeError(f"jobs file {jobs_file} is a folder, not a file")
    if not jobs_file.is_file():
        raise RecipeError(f"jobs file not found: {jobs_file}")
    try:
        text = jobs_file.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise RecipeError(f"jobs file {jobs_file} is not UTF-8 text (one JSON recipe per line)") from None
    base = jobs_file.resolve().parent
    jobs: list[Job] = []
    errors: list[LineError] = []
    for n, raw in enumerate(text.splitlines(), start=1):
        s = raw.strip()
        if not s or s.startswith("#"):
            continue
        try:
            obj = json.loads(s)
        except json.JSONDecodeError as exc:
            errors.append(LineError(n, f"not valid JSON ({exc.msg} at column {exc.colno})"))
            continue
        try:
            jobs.append(make_job(obj, base, n))
        except RecipeError as exc:
            errors.append(LineError(n, str(exc), obj))
        except OSError as exc:
            where = f": {exc.filename}" if exc.filename else ""
            errors.append(LineError(n, f"cannot read an input: {exc.strerror or exc}{where}", obj))
    if not jobs and not errors:
        raise RecipeError(f"jobs file {jobs_file} has no recipes (one JSON object per line)")
    return jobs, errors
