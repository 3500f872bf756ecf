"""The user's files are sacred: how every command writes, and how it stops.

Every output is first written into a hidden staging folder (``.preditor3d-<pid>-<token>.partial``) next to
where it goes; only when the whole output is there is it moved into place, file by file with
``os.replace`` (or, for a new folder, by one rename of the staging folder). Before anything moves, each
destination is checked: an existing file is replaced only with ``force``, and an input of this run
never. An error, Ctrl-C or SIGTERM before that removes the staging folder, so nothing partial is left;
the moves themselves run with those signals held back. A staging folder left by a killed process
(SIGKILL, power cut) is removed by the next run that writes beside it.

Ctrl-C is never swallowed (:mod:`preditor3d._signals`): :func:`check_interrupted` runs between stages
and before every commit.
"""

from __future__ import annotations

import os
import shutil
import signal
import secrets
import threading
from pathlib import Path
from typing import Iterable, Iterator

from ._signals import SIGNALS as _SIGNALS
from ._signals import check_interrupted, install_signal_handlers, interrupted_by  # noqa: F401 - re-exported

STAGE_PREFIX = ".preditor3d-"
STAGE_SUFFIX = ".partial"


class OutputError(ValueError):
    """An output that cannot be written where asked, with a one-line reason."""


_written: list[Path] = []


def written_outputs() -> list[Path]:
    """Outputs this process has moved into place in full (what an interrupt after them must not deny)."""
    return list(_written)


# ---------------------------------------------------------------------------------------------- helpers
def same_file(a: Path, b: Path) -> bool:
    """Whether two paths name the same file (following links; also for files that do not exist yet)."""
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    except OSError:
        pass
    return a.resolve() == b.resolve()


def _nearest_existing(path: Path) -> Path:
    p = path.absolute()
    while not p.exists():
        p = p.parent
    return p


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def sweep_stale(folder: Path) -> None:
    """Remove staging folders in ``folder`` whose process is gone (killed while writing)."""
    try:
        entries = list(folder.glob(f"{STAGE_PREFIX}*{STAGE_SUFFIX}"))
    except OSError:
        return
    for e in entries:
        try:
            pid = int(e.name[len(STAGE_PREFIX):].split("-", 1)[0])
        except ValueError:
            continue
        if pid != os.getpid() and not _pid_alive(pid):
            shutil.rmtree(e, ignore_errors=True)


# ---------------------------------------------------------------------------------------------- staging
class StagedOutput:
    """A staging folder that mirrors ``dest`` (a folder); files written under :attr:`dir` appear under
    ``dest`` on :meth:`commit`, all together, or not at all.

    ``inputs``: files this run reads; they are never replaced, even with ``force``. ``option``: the
    option that named the output, for messages.
    """

    def __init__(self, dest: Path, *, force: bool = False, inputs: Iterable[Path] = (), option: str = "--out"):
        self.dest = Path(dest)
        self.force = force
        self.inputs = [Path(p) for p in inputs]
        self.option = option
        self.dir: Path | None = None
        self._committed = False
        self.label = self.dest  # what the user named, for "already written" messages

    # -- checks ---------------------------------------------------------------------------------------
    def check(self, target: Path) -> None:
        """Refuse a destination file that is an input, a folder, or (without force) an existing file."""
        for inp in self.inputs:
            if same_file(target, inp):
                raise OutputError(f"{self.option} would overwrite the input {inp}; choose another "
                                  "output (an input is never overwritten, not even with --force)")
        if target.is_dir():
            raise OutputError(f"{target} is a folder, where {self.option} needs to write a file")
        if (target.exists() or target.is_symlink()) and not self.force:  # a dangling link is a file too
            raise OutputError(f"{target} already exists; pass --force to replace it (preditor3d "
                              "never overwrites a file it did not create in this run)")

    def check_folder(self) -> None:
        """The destination folder can exist or be made, and be written to."""
        if self.dest.exists() and not self.dest.is_dir():
            raise OutputError(f"cannot write under {self.dest} ({self.option}): it is a file, not a folder")
        anc = _nearest_existing(self.dest)
        if not anc.is_dir():
            raise OutputError(f"cannot write under {anc}: it is a file, not a folder")
        if not os.access(anc, os.W_OK | os.X_OK):
            raise OutputError(f"cannot write to {anc}: permission denied")

    # -- life cycle -----------------------------------------------------------------------------------
    def __enter__(self) -> "StagedOutput":
        self.check_folder()
        home = self.dest if self.dest.is_dir() else _nearest_existing(self.dest)
        sweep_stale(home)
        name = f"{STAGE_PREFIX}{os.getpid()}-{secrets.token_hex(4)}{STAGE_SUFFIX}"
        try:
            (home / name).mkdir()
        except OSError as exc:
            raise OutputError(f"cannot create files in {home} ({self.option}): "
                              f"{exc.strerror or exc}") from None
        self.dir = home / name
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is None:
                self.commit()
        finally:
            if self.dir is not None and self.dir.exists():
                shutil.rmtree(self.dir, ignore_errors=True)

    def path(self, rel: str | Path) -> Path:
        """Where to write the output file ``dest/rel`` for now (its folder is made)."""
        assert self.dir is not None, "use StagedOutput as a context manager"
        p = self.dir / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def files(self) -> list[Path]:
        """Staged files, relative to the staging folder."""
        assert self.dir is not None
        return sorted(p.relative_to(self.dir) for p in self.dir.rglob("*") if p.is_file() or p.is_symlink())

    def commit(self) -> list[Path]:
        """Move every staged file into place (checked first, all of them); returns the final paths."""
        if self._committed:
            return []
        check_interrupted()
        assert self.dir is not None
        rels = self.files()
        finals = [self.dest / r for r in rels]
        for f in finals:
            self.check(f)
        # Held back during the moves: Python runs signal handlers in the main thread only, so while they
        # just note the signal, nothing can interrupt the moves there (whichever thread the OS delivered it
        # to); a signal that came meanwhile is raised again once every file is in place.
        held: list[int] = []
        swap = threading.current_thread() is threading.main_thread()
        previous = {s: signal.signal(s, lambda signum, frame: held.append(signum)) for s in _SIGNALS} if swap else {}
        try:
            if not self.dest.exists():
                self.dest.parent.mkdir(parents=True, exist_ok=True)
                os.replace(self.dir, self.dest)  # a new folder appears whole, in one rename
                self.dir = None
            else:
                for r, f in zip(rels, finals):
                    f.parent.mkdir(parents=True, exist_ok=True)
                    os.replace(self.dir / r, f)
            self._committed = True
            _written.append(self.label)
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)
        for s in dict.fromkeys(held):
            signal.raise_signal(s)
        return finals


def staged_file(out: Path, *, force: bool = False, inputs: Iterable[Path] = (), option: str = "--out"
                ) -> StagedOutput:
    """Staging for a single output file ``out`` (and companions named after its stem beside it); the
    name itself is checked at once, so a bad ``--out`` fails before any work."""
    out = Path(out)
    st = StagedOutput(out.parent if str(out.parent) else Path("."), force=force, inputs=inputs, option=option)
    st.label = out
    if out.is_dir():
        raise OutputError(f"{option} {out} is a folder; give a file name, e.g. {out / 'edited.glb'}")
    st.check(out)
    st.check_folder()
    return st


def staged_folder(out: Path, *, force: bool = False, inputs: Iterable[Path] = (), option: str = "--out",
                  names: Iterable[str] = ()) -> StagedOutput:
    """Staging for an output folder; ``names`` (relative paths the command will write) are checked at
    once, the rest at commit."""
    st = StagedOutput(Path(out), force=force, inputs=inputs, option=option)
    st.check_folder()
    for n in names:
        st.check(Path(out) / n)
    return st


def iter_files(folder: Path) -> Iterator[Path]:
    """Files under ``folder`` (for the set of a run's inputs); nothing if it does not exist."""
    folder = Path(folder)
    if folder.is_file():
        yield folder
    elif folder.is_dir():
        yield from (p for p in folder.rglob("*") if p.is_file())
