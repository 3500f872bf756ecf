"""The batch's memory across runs: one small JSON file per job in ``OUT/manifest/``, renamed into place.

``<id>.json`` says a job is done (with the sha256 of every output file, its timings and where it ran) or
failed (with its one-line error). It is written only after the outputs are in place, so a crash in between
leaves outputs without an entry: the job simply runs again. Before a job's outputs move, ``<id>.pending``
names them: the runner may replace a file that a pending or finished entry of this folder claims (its
own output from an interrupted run, or of an older version of a recipe), and no other file without
``--force``. A done entry counts only while every output it names is on disk with the same bytes, so a
half-written, deleted or edited output is made again. Every file is written to a temporary name, synced
and renamed (and the folder synced), so an entry is either there whole or not at all; a lock file keeps
two runners off one folder.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
from pathlib import Path
from typing import Any

from .recipe import sha256_file

MANIFEST_FORMAT = "preditor3d-batch-manifest-v1"
DIR_NAME = "manifest"


class BatchFolderError(ValueError):
    """The ``--out`` folder cannot be used (another runner holds it, not writable), one line."""


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``path`` whole: a temporary file beside it, fsync, rename, fsync of the folder."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_dir(path.parent)


def fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


class Manifest:
    """The manifest of one ``--out`` folder; use as a context manager (holds the folder's lock)."""

    def __init__(self, out_dir: Path) -> None:
        self.out = Path(out_dir)
        self.dir = self.out / DIR_NAME
        self._lock = None

    # -- life cycle ---------------------------------------------------------------------------------
    def __enter__(self) -> "Manifest":
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise BatchFolderError(f"cannot write under {self.out} (--out): {exc.strerror or exc}") from None
        lock = open(self.dir / ".lock", "a+")
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            lock.seek(0)
            holder = lock.read().strip() or "?"
            lock.close()
            if exc.errno in (errno.EAGAIN, errno.EACCES):
                raise BatchFolderError(f"another preditor3d batch (pid {holder}) is writing {self.out}; wait for it "
                                       "to finish or choose another --out") from None
            raise
        lock.seek(0)
        lock.truncate()
        lock.write(str(os.getpid()))
        lock.flush()
        self._lock = lock
        for tmp in self.dir.glob(".*.tmp"):  # from a runner that was killed while writing an entry
            tmp.unlink(missing_ok=True)
        return self

    def __exit__(self, *exc) -> None:
        if self._lock is not None:
            fcntl.flock(self._lock, fcntl.LOCK_UN)
            self._lock.close()
            self._lock = None

    # -- reading ------------------------------------------------------------------------------------
    def _read(self, pattern: str) -> dict[str, dict[str, Any]]:
        out = {}
        for p in sorted(self.dir.glob(pattern)):
            try:
                entry = json.loads(p.read_text(encoding="utf-8"))
            except (OSError, UnicodeDecodeError, json.JSONDecodeError):
                continue  # cannot be a whole entry (they are renamed into place); the job runs again
            if isinstance(entry, dict) and entry.get("format") == MANIFEST_FORMAT and "id" in entry:
                out[entry["id"]] = entry
        return out

    def entries(self) -> dict[str, dict[str, Any]]:
        """Finished jobs (done or failed) by id."""
        return self._read("*.json")

    def pending(self) -> dict[str, dict[str, Any]]:
        return self._read("*.pending")

    def claims(self) -> dict[str, set[str]]:
        """``{output path relative to --out: ids}`` for every output a manifest file names."""
        claimed: dict[str, set[str]] = {}
        for entries in (self.entries(), self.pending()):
            for job_id, e in entries.items():
                for rel in e.get("outputs", {}):
                    claimed.setdefault(rel, set()).add(job_id)
        return claimed

    def verify(self, entry: dict[str, Any]) -> str | None:
        """None when every output of a done entry is on disk with its recorded bytes, else why not."""
        for rel, info in entry.get("outputs", {}).items():
            p = self.out / rel
            if not p.is_file():
                return f"{rel} is missing"
            if p.stat().st_size != info.get("bytes") or sha256_file(p) != info.get("sha256"):
                return f"{rel} changed since it was written"
        return None if entry.get("outputs") else "no outputs recorded"

    # -- writing ------------------------------------------------------------------------------------
    def _write(self, name: str, entry: dict[str, Any]) -> None:
        entry = {"format": MANIFEST_FORMAT, **entry}
        write_atomic(self.dir / name, json.dumps(entry, indent=1, allow_nan=False).encode())

    def write_pending(self, job_id: str, outputs: list[str]) -> None:
        self._write(f"{job_id}.pending", {"id": job_id, "status": "pending", "outputs": {r: {} for r in outputs}})

    def record(self, entry: dict[str, Any]) -> None:
        """Write a job's finished entry (done or failed) and drop its pending note."""
        self._write(f"{entry['id']}.json", entry)
        self.drop_pending(entry["id"])

    def drop_pending(self, job_id: str) -> None:
        """Drop a job's pending note (its finished entry is written and checked)."""
        (self.dir / f"{job_id}.pending").unlink(missing_ok=True)

    def forget(self, job_id: str) -> None:
        """Drop an entry whose outputs another job has replaced (an older version of a recipe)."""
        (self.dir / f"{job_id}.json").unlink(missing_ok=True)
        (self.dir / f"{job_id}.pending").unlink(missing_ok=True)
