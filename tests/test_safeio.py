"""Staged outputs: whole or nothing, never over an existing file without force, never over an input."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from preditor3d.safeio import (STAGE_PREFIX, STAGE_SUFFIX, OutputError, StagedOutput, staged_file, staged_folder,
                               sweep_stale)


def listing(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


def test_new_folder_appears_whole(tmp_path):
    dest = tmp_path / "a" / "b" / "views"
    with staged_folder(dest) as st:
        st.path("view_0.png").write_bytes(b"0")
        st.path("sub/x.txt").write_bytes(b"x")
        assert not dest.exists()  # nothing is visible before the commit
    assert listing(dest) == ["sub", "sub/x.txt", "view_0.png"]
    assert listing(tmp_path / "a" / "b") == ["views", "views/sub", "views/sub/x.txt", "views/view_0.png"]


def test_error_leaves_nothing(tmp_path):
    dest = tmp_path / "out"
    with pytest.raises(RuntimeError):
        with staged_folder(dest) as st:
            st.path("half.bin").write_bytes(b"partial")
            raise RuntimeError("disk full")
    assert listing(tmp_path) == []


def test_interrupt_leaves_nothing(tmp_path):
    out = tmp_path / "edited.glb"
    with pytest.raises(KeyboardInterrupt):
        with staged_file(out) as st:
            (st.dir / out.name).write_bytes(b"partial")
            raise KeyboardInterrupt
    assert listing(tmp_path) == []


def test_existing_file_needs_force_and_others_are_untouched(tmp_path):
    (tmp_path / "edited.glb").write_bytes(b"old")
    (tmp_path / "mine.txt").write_bytes(b"user's")
    with pytest.raises(OutputError, match="already exists; pass --force"):
        staged_file(tmp_path / "edited.glb")
    with staged_file(tmp_path / "edited.glb", force=True) as st:
        (st.dir / "edited.glb").write_bytes(b"new")
    assert (tmp_path / "edited.glb").read_bytes() == b"new"
    assert (tmp_path / "mine.txt").read_bytes() == b"user's"
    assert listing(tmp_path) == ["edited.glb", "mine.txt"]


def test_companion_clash_is_found_at_commit(tmp_path):
    """A file the command makes besides the named output (an OBJ's MTL) must not exist either."""
    (tmp_path / "x.mtl").write_bytes(b"user's material")
    with pytest.raises(OutputError, match="x.mtl already exists"):
        with staged_file(tmp_path / "x.obj") as st:
            (st.dir / "x.obj").write_bytes(b"obj")
            (st.dir / "x.mtl").write_bytes(b"mtl")
    assert listing(tmp_path) == ["x.mtl"] and (tmp_path / "x.mtl").read_bytes() == b"user's material"


def test_an_input_is_never_replaced(tmp_path):
    mesh = tmp_path / "cow.obj"
    mesh.write_bytes(b"input")
    with pytest.raises(OutputError, match="would overwrite the input"):
        staged_file(mesh, force=True, inputs=[mesh])
    link = tmp_path / "link.obj"
    link.symlink_to(mesh)
    with pytest.raises(OutputError, match="would overwrite the input"):
        staged_file(link, force=True, inputs=[mesh])
    with pytest.raises(OutputError, match="would overwrite the input"):
        with staged_folder(tmp_path, force=True, inputs=[mesh]) as st:
            st.path("cow.obj").write_bytes(b"output")
    assert mesh.read_bytes() == b"input" and listing(tmp_path) == ["cow.obj", "link.obj"]


def test_bad_destinations(tmp_path):
    (tmp_path / "file").write_bytes(b"")
    (tmp_path / "dir").mkdir()
    with pytest.raises(OutputError, match="is a folder; give a file name"):
        staged_file(tmp_path / "dir")
    with pytest.raises(OutputError, match="it is a file, not a folder"):
        staged_file(tmp_path / "file" / "x.glb")
    with pytest.raises(OutputError, match="it is a file, not a folder"):
        staged_folder(tmp_path / "file")


def test_stale_stage_of_a_dead_process_is_swept(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    stale = tmp_path / f"{STAGE_PREFIX}{dead}-abcd{STAGE_SUFFIX}"
    stale.mkdir()
    (stale / "edited.glb").write_bytes(b"")
    mine = tmp_path / f"{STAGE_PREFIX}{os.getpid()}-beef{STAGE_SUFFIX}"  # a live process's: kept
    mine.mkdir()
    sweep_stale(tmp_path)
    assert not stale.exists() and mine.exists()
    mine.rmdir()
    with staged_file(tmp_path / "x.glb") as st:
        (st.dir / "x.glb").write_bytes(b"x")
    assert listing(tmp_path) == ["x.glb"]


def test_commit_twice_is_harmless(tmp_path):
    st = StagedOutput(tmp_path / "o")
    with st:
        st.path("a").write_bytes(b"a")
        assert [p.name for p in st.commit()] == ["a"]
    assert listing(tmp_path) == ["o", "o/a"]



def test_a_ctrl_c_python_cannot_raise_is_remembered_quietly(monkeypatch):
    """A signal landing in a callback (as in an import lock's during start-up) cannot propagate: Python
    hands it to ``sys.unraisablehook``. Ours drops our remembered Ctrl-C (the next check raises it) and
    passes everything else to the hook it replaced."""
    import signal
    import types

    from preditor3d import _signals

    passed = []
    monkeypatch.setattr(_signals, "_previous_unraisable", passed.append)
    monkeypatch.setattr(_signals, "_received", [])
    other = types.SimpleNamespace(exc_value=ValueError("not ours"))
    _signals._unraisable(other)
    stray = types.SimpleNamespace(exc_value=KeyboardInterrupt())
    _signals._unraisable(stray)  # no signal of ours yet: someone else's, reported
    assert passed == [other, stray]
    _signals._received.append(signal.SIGINT)
    _signals._unraisable(stray)
    assert passed == [other, stray]
    with pytest.raises(KeyboardInterrupt):
        _signals.check_interrupted()
