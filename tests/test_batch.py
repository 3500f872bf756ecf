"""``preditor3d batch``: recipe lines and ids, a resumable local run, a run killed with SIGKILL and
restarted, failing and repeated jobs, and a run on a local Ray runtime.

Every job is a real edit (the bundled character at resolution 64, edited views of a ground-truth case).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from preditor3d.asset import load_asset
from preditor3d.batch import add_batch_parser
from preditor3d.batch.__main__ import main as batch_main
from preditor3d.batch.recipe import load_jobs
from preditor3d.batch.runner import EXIT_FAILED, BatchOptions, run_batch_options
from preditor3d.cli import OneLineParser
from preditor3d.cli import main as cli_main
from preditor3d.gtedit.cases import make_case

RES = {"resolution": 64}


def sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def lib(tmp_path_factory) -> Path:
    """An asset library: a ground-truth case of the bundled character (its antenna removed; distinct
    recipes differ in their options) and a copy of its edited views with a view missing (a job that fails)."""
    root = tmp_path_factory.mktemp("lib")
    make_case("character", "remove", root / "remove", seed=0)
    shutil.copytree(root / "remove" / "views" / "edited", root / "broken_views")
    (root / "broken_views" / "view_3.png").unlink()
    return root


def recipe(case: str, **kw) -> dict:
    r = {"mesh": f"{case}/original.glb", "masks": f"{case}/masks", "edited_views": f"{case}/views/edited",
         "options": dict(RES)}
    r.update(kw)
    return r


def write_jobs(path: Path, lines: list) -> Path:
    path.write_text("\n".join(x if isinstance(x, str) else json.dumps(x) for x in lines) + "\n")
    return path


def run(jobs: Path, out: Path, **kw) -> tuple[int, dict]:
    code = run_batch_options(BatchOptions(jobs_file=jobs, out=out, progress=False, **{"workers": 2, **kw}))
    return code, json.loads((out / "summary.json").read_text())


def manifest(out: Path) -> dict[str, dict]:
    return {p.stem: json.loads(p.read_text()) for p in (out / "manifest").glob("*.json")}


# ------------------------------------------------------------------------------------ recipe lines
def test_bad_lines_give_one_line_errors(lib):
    jobs = write_jobs(lib / "bad.jsonl", [
        '{"mesh": "remove/original.glb", "masks": ',                                    # 1 not JSON
        "[1, 2]",                                                                          # 2 not an object
        {"mesh": "nope.glb", "masks": "remove/masks", "edited_views": "remove/views/edited"},  # 3
        recipe("remove", mask="x"),                                                        # 4 unknown key
        {"mesh": "remove/original.glb", "edited_views": "remove/views/edited"},           # 5 no masks
        recipe("remove", faces="remove/case.json"),                                        # 6 two regions
        recipe("remove", source="a cat"),                                                  # 7 source only
        recipe("remove", out="../escape.glb"),                                            # 8
        recipe("remove", out="notes.md"),                                                  # 9 bad suffix
        recipe("remove", masks="remove/original.glb"),                                     # 10 file, not folder
        "",                                                                                # blank: skipped
        "# a comment",                                                                     # skipped
    ])
    good, errors = load_jobs(jobs)
    assert good == []
    got = {e.line: e.error for e in errors}
    expect = {1: "not valid JSON (Expecting value at column",
              2: "a line must be a JSON object (a recipe) or a recipe folder, got list",
              3: "'mesh' not found: ", 4: "unknown key 'mask' (did you mean 'masks'?)",
              5: "give exactly one of 'masks'", 6: "give exactly one of 'masks' (a folder, or \"auto\"), "
              "'region_mesh' or 'faces'; got masks, faces", 7: "give both 'source' and 'target' prompts",
              8: "'out' must be a file name inside --out", 9: "'out' must end in .glb, .gltf, .obj or .ply",
              10: "'masks' " + str(lib / "remove" / "original.glb") + " is a file, not a folder"}
    assert sorted(got) == sorted(expect)
    for n, text in expect.items():
        assert got[n].startswith(text), (n, got[n])
        assert "\n" not in got[n]


def test_options_are_checked_by_the_edit_parser(lib):
    cases = {
        "resolutoin": ({"resolutoin": 64}, "options: unknown edit option 'resolutoin' (did you mean 'resolution'?)"),
        "range": ({"resolution": 8}, "argument --resolution: expected a whole number from 16 to 1024, got 8"),
        "choice": ({"merge": "blend"}, "argument --merge: invalid choice: 'blend' (allowed:"),
        "switch": ({"no_cache": 1}, "options: 'no_cache' is a switch: give true or false, got 1"),
        "own key": ({"masks": "x"}, "options: 'masks' is a recipe key of its own"),
        "runner": ({"device": "cuda"}, "options: 'device' cannot be set per job"),
        "type": ({"theta": [1]}, "options: 'theta' needs a number or a text value, got [1]"),
    }
    jobs = write_jobs(lib / "opts.jsonl", [recipe("remove", options=o) for o, _ in cases.values()])
    good, errors = load_jobs(jobs)
    assert errors == [] and len(good) == len(cases)  # each has an id: it is recorded in the manifest
    for job, (name, (_, text)) in zip(good, cases.items(), strict=True):
        assert job.error is not None and job.error.startswith(text), (name, job.error)
    ok, _ = load_jobs(write_jobs(lib / "ok.jsonl", [recipe("remove", options={"no_cache": True, "merge": "copy",
                                                                                "theta": 0.4, **RES})]))
    assert ok[0].error is None
    assert list(ok[0].argv[-7:]) == ["--no-cache", "--merge", "copy", "--theta", "0.4", "--resolution", "64"]


def test_recipe_id_is_the_content_including_file_bytes(lib, tmp_path):
    base = recipe("remove")
    same = [base, {**base, "options": {"resolution": "64"}},                       # parsed, not as typed
            {**base, "options": {**RES, "merge": "average"}},                       # a default, written out
            dict(reversed(list(base.items())))]                                      # key order
    differ = [{**base, "out": "x.glb"}, {**base, "options": {**RES, "merge": "copy"}},
              {**base, "edited_views": "broken_views"}]
    good, errors = load_jobs(write_jobs(lib / "ids.jsonl", same + differ))
    assert errors == []
    ids = [j.id for j in good]
    assert len(set(ids[:len(same)])) == 1
    assert len(set(ids)) == 1 + len(differ)
    # the same files elsewhere: the same id; one mask byte changed: another
    copy = tmp_path / "moved"
    shutil.copytree(lib / "remove", copy / "remove")
    moved, _ = load_jobs(write_jobs(copy / "jobs.jsonl", [base]))
    assert moved[0].id == ids[0]
    mask = copy / "remove" / "masks" / "view_0.png"
    mask.write_bytes(mask.read_bytes() + b"\0")
    changed, _ = load_jobs(copy / "jobs.jsonl")
    assert changed[0].id != ids[0]
    # a mesh's external files are part of it: the texture of a glTF with an external image
    assert len(good[0].inputs[0].files) >= 1 and good[0].inputs[0].named.endswith("original.glb")


def test_recipe_folder_lines(lib, tmp_path):
    """The web app's recipe download: recipe.json beside masks/ and edited_views/ (paths relative to it)."""
    folder = tmp_path / "recipes" / "antenna"
    shutil.copytree(lib / "remove" / "masks", folder / "masks")
    shutil.copytree(lib / "remove" / "views" / "edited", folder / "edited_views")
    shutil.copy(lib / "remove" / "original.glb", folder / "mesh.glb")
    (folder / "recipe.json").write_text(json.dumps({"format": "preditor3d-recipe-v1", "mesh": "mesh.glb",
                                                    "masks": "masks", "edited_views": "edited_views",
                                                    "options": RES}))
    direct = write_jobs(lib / "direct.jsonl", [recipe("remove")])
    via = write_jobs(tmp_path / "jobs.jsonl", ['"recipes/antenna"', {"recipe": "recipes/antenna"},
                                               {"recipe": "recipes/antenna", "out": "a.glb"},
                                               {"recipe": "recipes/none"}])
    good, errors = load_jobs(via)
    assert good[0].id == good[1].id == load_jobs(direct)[0][0].id and good[2].id != good[0].id
    assert good[2].out == "a.glb"
    assert [e.line for e in errors] == [4] and errors[0].error.startswith("'recipe' folder not found")
    # the app writes "out": "edited.glb" in every recipe: outputs go under the folder's name
    data = json.loads((folder / "recipe.json").read_text())
    (folder / "recipe.json").write_text(json.dumps(data | {"out": "edited.glb"}))
    assert load_jobs(via)[0][0].out == "antenna/edited.glb"


def test_parser_and_command_errors(tmp_path, capsys):
    p = OneLineParser(prog="preditor3d")
    add_batch_parser(p.add_subparsers(dest="command", parser_class=OneLineParser))
    args = p.parse_args(["batch", "j.jsonl", "--out", "o", "--workers", "3", "--ray", "auto", "--retry-failed"])
    assert (args.workers, args.ray, args.retry_failed, args.device) == (3, "auto", True, "cpu")
    with pytest.raises(SystemExit) as e:
        p.parse_args(["batch", "j.jsonl", "--out", "o", "--workers", "0"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1 and "--workers: expected a whole number from 1" in err
    assert batch_main([str(tmp_path / "none.jsonl"), "--out", str(tmp_path / "o")]) == 2
    assert capsys.readouterr().err == f"preditor3d: error: jobs file not found: {tmp_path / 'none.jsonl'}\n"
    (tmp_path / "o").mkdir()
    (tmp_path / "o" / "summary.md").write_text("mine")
    (tmp_path / "j.jsonl").write_text("{}\n")
    assert batch_main([str(tmp_path / "j.jsonl"), "--out", str(tmp_path / "o")]) == 2
    assert "already has summary.md, not written by preditor3d batch" in capsys.readouterr().err
    assert (tmp_path / "o" / "summary.md").read_text() == "mine"


def test_out_inside_an_input_folder_is_refused(lib, capsys):
    jobs = write_jobs(lib / "inside.jsonl", [recipe("remove")])
    assert batch_main([str(jobs), "--out", str(lib / "remove" / "masks" / "out")]) == 2
    assert "is inside the input folder" in capsys.readouterr().err
    assert not (lib / "remove" / "masks" / "out").exists()


# ------------------------------------------------------------------------------------ local runs
def test_local_batch_failures_duplicates_and_resume(lib, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "user.glb").write_bytes(b"the user's own file")
    lines = [recipe("remove"),                                                    # 1 runs
             recipe("remove", options={**RES, "merge": "copy"}, out="copy.obj"),  # 2 runs (OBJ + MTL + PNG)
             recipe("remove"),                                                    # 3 = line 1: runs once
             recipe("remove", edited_views="broken_views", out="broken.glb"),     # 4 fails in the edit
             recipe("remove", options={"resolutoin": 64}),                        # 5 fails its check
             {"mesh": "remove/original.glb", "region_mesh": "remove/region.glb",
              "edited_views": "remove/views/edited", "options": RES},              # 6 runs (edit --region-mesh)
             recipe("remove", options={**RES, "merge": "none"}, out="user.glb"),  # 7 would replace a user file
             "not json",                                                          # 8
             {"mesh": "remove/original.glb", "masks": "remove/masks", "source": "a cartoon character",
              "target": "a cartoon character with a hat", "options": {**RES, "weights": "no_weights"}}]  # 9
    (lib / "no_weights").mkdir(exist_ok=True)  # MVDream (the learned worker) finds no weights there
    jobs = write_jobs(lib / "batch.jsonl", lines)
    code, s = run(jobs, out)
    assert code == EXIT_FAILED
    assert s["counts"] == {"done": 3, "skipped": 0, "failed": 4, "failed_earlier": 0, "invalid_lines": 1,
                           "duplicates": 1}
    assert s["duplicates"] == [{"line": 3, "same_as_line": 1, "id": s["results"][0]["id"]}]
    errors = {f["line"]: f["error"] for f in s["failures"]}
    assert errors[4].startswith("missing view image") and "view_3.png" in errors[4]
    assert errors[5] == "options: unknown edit option 'resolutoin' (did you mean 'resolution'?)"
    assert errors[7].endswith("already exists and was not written by this batch; pass --force to replace it")
    assert errors[8].startswith("not valid JSON") and all("\n" not in e for e in errors.values())
    assert errors[9].startswith("missing model weights for ashawkey/mvdream-sd2.1-diffusers")
    assert (out / "user.glb").read_bytes() == b"the user's own file"
    # done jobs: outputs in place, hashes in the manifest, per-stage seconds, a log
    m = manifest(out)
    done = {e["line"]: e for e in m.values() if e["status"] == "done"}
    assert sorted(done) == [1, 2, 6] and {e["line"] for e in m.values() if e["status"] == "failed"} == {4, 5, 9}
    assert [e["learned"] for e in m.values() if e["line"] == 9] == [True]  # ran in the learned-stage worker
    for e in done.values():
        for rel, info in e["outputs"].items():
            assert sha(out / rel) == info["sha256"]
        assert set(e["seconds"]) >= {"field", "reconstruct", "merge", "extract"}
        assert (out / "logs" / f"{e['id']}.log").read_text().count("\"seconds\"") == 1
    assert sorted(done[2]["outputs"])[0:2] == ["copy.mtl", "copy.obj"]
    assert s["stages"]["field"]["count"] == 3 and s["stages"]["field"]["p95"] >= s["stages"]["field"]["p50"] > 0
    assert "| done | skipped" in (out / "summary.md").read_text()
    assert not list(out.glob(".preditor3d-*"))  # no staging folder left
    # the batch output is what `preditor3d edit` writes for the same recipe
    ref = tmp_path / "ref.glb"
    assert cli_main(["edit", str(lib / "remove/original.glb"), "--masks", str(lib / "remove/masks"),
                     "--edited-views", str(lib / "remove/views/edited"), "--out", str(ref), "--resolution",
                     "64", "--quiet"]) == 0
    a, b = load_asset(ref), load_asset(out / done[1]["out"])
    assert len(a.faces) == len(b.faces) and np.allclose(a.vertices, b.vertices)

    # again: nothing runs (no worker starts); failed jobs are not retried
    stamp = {p: p.stat().st_mtime_ns for p in out.iterdir() if p.is_file() and p.suffix not in (".json", ".md")}
    code, s2 = run(jobs, out)
    # failed now: the check (the typo: made each run) and the folder conflict (never recorded)
    assert s2["counts"] == {"done": 0, "skipped": 3, "failed": 2, "failed_earlier": 2, "invalid_lines": 1,
                            "duplicates": 1}
    assert s2["engine"] == "none" and s2["stages"]["field"]["count"] == 3  # the batch's, over both runs
    assert {p: p.stat().st_mtime_ns for p in stamp} == stamp
    # a damaged output (as if half-written) is made again; --retry-failed runs the failed job again;
    # --force replaces the user's file
    glb = out / done[1]["out"]
    glb.write_bytes(glb.read_bytes()[:100])
    code, s3 = run(jobs, out, retry_failed=True, force=True)
    assert s3["counts"] == {"done": 2, "skipped": 2, "failed": 3, "failed_earlier": 0, "invalid_lines": 1,
                            "duplicates": 1}
    assert sha(glb) == manifest(out)[done[1]["id"]]["outputs"][done[1]["out"]]["sha256"]
    assert len(load_asset(out / "user.glb").faces) > 0 and manifest(out)[s3["results"][5]["id"]]["status"] == "done"


def test_batch_killed_midway_resumes_without_loss(lib, tmp_path):
    """SIGKILL the runner after its first finished job; the rerun finishes each job exactly once."""
    jobs = write_jobs(lib / "kill.jsonl", [recipe("remove", options={**RES, "merge": m}, out=f"{m}.glb")
                                           for m in ("average", "copy", "none")])
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "preditor3d.batch", str(jobs), "--out", str(out), "--workers", "1", "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 60
    while time.time() < deadline and proc.poll() is None:
        if any(json.loads(p.read_text()).get("status") == "done" for p in (out / "manifest").glob("*.json")):
            break
        time.sleep(0.02)
    assert proc.poll() is None, proc.stderr.read().decode()
    workers = children(proc.pid)
    assert workers  # the runner's worker process (and multiprocessing's helpers)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    before = {k: v for k, v in manifest(out).items() if v["status"] == "done"}
    assert 1 <= len(before) < 3
    deadline = time.time() + 10  # the worker follows its runner (PR_SET_PDEATHSIG): no orphan goes on
    while time.time() < deadline and any(alive(p) for p in workers):
        time.sleep(0.05)
    assert not any(alive(p) for p in workers)
    # what a runner killed while staging an output leaves: a half-written file in its staging folder
    stale = out / f".preditor3d-{proc.pid}-0badc0de.partial"
    stale.mkdir(exist_ok=True)
    (stale / "copy.glb").write_bytes(b"glTF half")
    code, s = run(jobs, out, workers=2)
    assert code == 0 and s["complete"]
    assert s["counts"]["skipped"] == len(before) and s["counts"]["done"] == 3 - len(before)
    after = manifest(out)
    assert len(after) == 3 and all(e["status"] == "done" for e in after.values())
    for k, e in before.items():
        assert after[k] == e  # finished before the kill: not run again
    for e in after.values():
        (rel, info), = e["outputs"].items()
        assert sha(out / rel) == info["sha256"] and len(load_asset(out / rel).faces) > 0
    assert sorted(p.name for p in out.iterdir()) == ["average.glb", "copy.glb", "logs", "manifest", "none.glb",
                                                     "summary.json", "summary.md"]
    assert not list((out / "manifest").glob("*.pending")) and not list((out / "manifest").glob(".*.tmp"))


def test_a_pending_note_left_beside_a_done_entry_goes_on_resume(lib, tmp_path):
    """A runner killed between writing a job's done entry and dropping its pending note (the kill test's
    window) leaves both; the next run skips the job and drops the note."""
    jobs = write_jobs(lib / "pending.jsonl", [recipe("remove", out="p.glb")])
    out = tmp_path / "out"
    code, s = run(jobs, out)
    assert code == 0 and s["counts"]["done"] == 1
    (job_id,) = manifest(out)
    (out / "manifest" / f"{job_id}.pending").write_text(json.dumps({"id": job_id, "status": "pending",
                                                                    "outputs": {"p.glb": {}}}))
    code, s = run(jobs, out)
    assert code == 0 and s["counts"]["skipped"] == 1 and s["complete"]
    assert not list((out / "manifest").glob("*.pending"))


def test_ray_runs_a_small_batch(lib, tmp_path):
    ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'preditor3d[ray]')")
    (lib / "no_weights").mkdir(exist_ok=True)
    learned = {"mesh": "remove/original.glb", "masks": "remove/masks", "source": "a cartoon character",
               "target": "a robot", "options": {**RES, "weights": "no_weights"}}  # a task of its own kind
    copy = recipe("remove", out="copy.ply", options={**RES, "merge": "copy"})
    jobs = write_jobs(lib / "ray.jsonl", [recipe("remove"), copy, recipe("remove"), learned])
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        code, s = run(jobs, tmp_path / "out", ray="auto")
    finally:
        ray.shutdown()
    assert code == EXIT_FAILED and s["engine"] == "ray"
    assert s["counts"]["done"] == 2 and s["counts"]["duplicates"] == 1 and s["counts"]["failed"] == 1
    assert s["failures"][0]["error"].startswith("missing model weights for ashawkey/mvdream-sd2.1-diffusers")
    for e in manifest(tmp_path / "out").values():
        if e["learned"]:
            assert e["status"] == "failed" and e["engine"] == "ray"
            continue
        assert e["engine"] == "ray" and e["pid"] != os.getpid()
        (rel, info), = e["outputs"].items()
        assert sha(tmp_path / "out" / rel) == info["sha256"]


def children(pid: int) -> list[int]:
    """Live child processes of ``pid`` (from /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _job_or_die(spec: dict) -> dict:
    """A worker's job for the engine test: the job "die" kills its own process (as the OOM killer would)."""
    if spec["id"] == "die":
        os.kill(os.getpid(), signal.SIGKILL)
    return {"id": spec["id"], "ok": True, "pid": os.getpid()}


def test_a_job_that_kills_its_worker_fails_alone():
    from preditor3d.batch.engines import DIED, LocalEngine

    engine = LocalEngine(2, fn=_job_or_die, warm=False)
    todo, results = [{"id": i} for i in ("a", "die", "b", "c")], {}
    try:
        deadline = time.time() + 60
        while (todo or engine.busy()) and time.time() < deadline:
            while todo and engine.free(learned=False):
                engine.submit(todo.pop(0), learned=False)
            for r in engine.wait(timeout=0.5):
                results[r["id"]] = r
    finally:
        engine.close()
    assert sorted(results) == ["a", "b", "c", "die"]
    assert results["die"]["ok"] is False and results["die"]["error"] == DIED
    assert all(results[k]["ok"] and results[k]["pid"] != os.getpid() for k in "abc")
