"""The web app's files: its work folder, checked uploads and the guard on what the server may serve.

Everything the app writes lives under one work folder: ``cache/`` (Gradio's uploads and the copies it
serves) and ``sessions/<random id>/`` (one per browser session). :class:`ServeGuard` refuses every
request for a file outside those two, every path with a ``..`` segment and every remote URL, before
Gradio sees it, so a bug or a crafted request cannot make the server hand out anything else.
"""

from __future__ import annotations

import shutil
import zipfile
from pathlib import Path, PurePosixPath
from urllib.parse import unquote

from ..asset import SUPPORTED_SUFFIXES
from ..meshfiles import companions

#: A file in a work folder that says preditor3d made it (an existing folder without it is refused).
MARKER = ".preditor3d-app"
#: Mesh uploads the app accepts; a .zip holds an OBJ with its MTL and textures (or a glTF with its files).
UPLOAD_SUFFIXES = (".glb", ".gltf", ".obj", ".ply", ".zip")
MAX_ZIP_MEMBERS = 256


class UploadError(ValueError):
    """An upload that cannot be used, with a one-line reason."""


class WorkFolderError(ValueError):
    """A ``--work`` folder that cannot be used (one line)."""


def prepare_work_folder(work: Path) -> Path:
    """Make (or reuse) the app's work folder and return it resolved. An existing folder must be empty
    or one the app made before: whatever lies in it is served, so a folder of other files is refused."""
    work = Path(work).expanduser()
    if work.exists() and not work.is_dir():
        raise WorkFolderError(f"--work {work} is a file, not a folder")
    if work.is_dir() and any(work.iterdir()) and not (work / MARKER).is_file():
        raise WorkFolderError(f"--work {work} already holds files the app did not make; give an empty or new "
                              "folder (everything in it may be served to the browser)")
    try:
        (work / "cache").mkdir(parents=True, exist_ok=True)
        (work / "sessions").mkdir(exist_ok=True)
        (work / MARKER).write_text("work folder of `preditor3d serve`; safe to delete when it is not running\n")
    except OSError as exc:
        raise WorkFolderError(f"cannot use --work {work}: {exc.strerror or exc}") from None
    return work.resolve()


def inside(path: str | Path, root: str | Path) -> bool:
    """True when ``path`` (symlinks resolved) is ``root`` or lies under it."""
    try:
        Path(path).resolve().relative_to(Path(root).resolve())
        return True
    except (ValueError, OSError, RuntimeError):
        return False


def check_size(path: Path, max_bytes: int, what: str = "upload") -> None:
    size = path.stat().st_size
    if size > max_bytes:
        raise UploadError(f"the {what} {path.name} is {size / 2**20:.1f} MB; the limit is "
                          f"{max_bytes / 2**20:.0f} MB (`preditor3d serve --max-upload-mb`)")


def _zip_members(zf: zipfile.ZipFile, max_bytes: int) -> list[zipfile.ZipInfo]:
    """The zip's files, refusing absolute names, ``..``, links, too many members and a total uncompressed
    size over the upload limit (a zip bomb)."""
    infos = [i for i in zf.infolist() if not i.is_dir()]
    if len(infos) > MAX_ZIP_MEMBERS:
        raise UploadError(f"the zip holds {len(infos)} files; at most {MAX_ZIP_MEMBERS} are accepted")
    total = 0
    for info in infos:
        name = PurePosixPath(info.filename.replace("\\", "/"))
        if name.is_absolute() or ".." in name.parts or ":" in info.filename:
            raise UploadError(f"the zip member {info.filename!r} points outside the zip's folder; refused")
        if (info.external_attr >> 16) & 0o170000 == 0o120000:
            raise UploadError(f"the zip member {info.filename!r} is a symbolic link; refused")
        total += info.file_size
    if total > max_bytes:
        raise UploadError(f"the zip unpacks to {total / 2**20:.1f} MB; the limit is {max_bytes / 2**20:.0f} MB")
    return infos


def unpack_upload(upload: Path, dest: Path, max_bytes: int) -> Path:
    """Copy an uploaded mesh (or unpack a zip of one) into ``dest``; return the mesh file to load.

    Checks: size, suffix, zip safety, exactly one mesh in a zip, and that every file the mesh refers to
    (an OBJ's MTL and textures, a glTF's buffers and images) lies inside ``dest`` — never a file elsewhere
    on the server."""
    upload = Path(upload)
    suffix = upload.suffix.lower()
    if suffix not in UPLOAD_SUFFIXES:
        raise UploadError(f"{upload.name}: upload a mesh ({', '.join(UPLOAD_SUFFIXES[:-1])}) or a .zip of one "
                          "with the files it refers to (an OBJ's MTL and textures, a glTF's buffers and images)")
    check_size(upload, max_bytes)
    dest.mkdir(parents=True, exist_ok=True)
    if suffix == ".zip":
        try:
            with zipfile.ZipFile(upload) as zf:
                infos = _zip_members(zf, max_bytes)
                for info in infos:
                    target = dest / PurePosixPath(info.filename.replace("\\", "/"))
                    target.parent.mkdir(parents=True, exist_ok=True)
                    with zf.open(info) as src, open(target, "wb") as out:
                        shutil.copyfileobj(src, out)
        except zipfile.BadZipFile:
            raise UploadError(f"{upload.name} is not a valid zip file") from None
        meshes = sorted(p for p in dest.rglob("*") if p.is_file() and p.suffix.lower() in SUPPORTED_SUFFIXES
                        and not any(part.startswith(("__MACOSX", ".")) for part in p.relative_to(dest).parts))
        if len(meshes) != 1:
            found = ", ".join(str(m.relative_to(dest)) for m in meshes) or "none"
            raise UploadError(f"the zip must hold exactly one mesh file ({', '.join(UPLOAD_SUFFIXES[:-1])}); "
                              f"found {found}")
        mesh = meshes[0]
    else:
        mesh = dest / _safe_name(upload.name)
        shutil.copyfile(upload, mesh)
    for ref in companions(mesh):
        if not inside(ref, dest):
            raise UploadError(f"{mesh.name} refers to {ref.name!r} outside its own folder; refused")
    return mesh


def _safe_name(name: str) -> str:
    """A plain file name (no folders, no leading dots) for a copied upload."""
    base = PurePosixPath(name.replace("\\", "/")).name.lstrip(".") or "mesh"
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in base)


def copy_mesh_files(mesh: Path, dest: Path) -> Path:
    """Copy a mesh file and the files it refers to (same relative layout) into ``dest``; return the copy."""
    dest.mkdir(parents=True, exist_ok=True)
    out = dest / mesh.name
    shutil.copyfile(mesh, out)
    for ref in companions(mesh):
        if ref.is_file():
            rel = ref.relative_to(mesh.parent) if inside(ref, mesh.parent) else Path(ref.name)
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(ref, dest / rel)
    return out


# ----------------------------------------------------------------------------------------- the guard
_FILE_MARKERS = ("/file=", "/proxy=")


def refused_reason(path: str, roots: tuple[Path, ...]) -> str | None:
    """Why a request for URL path ``path`` (percent-decoded) must be refused, or None to let it through.

    Refused: any ``..`` segment; remote URLs and proxies; a ``/file=`` path outside ``roots``."""
    text = unquote(path)  # decode twice-encoded dots as well (%252e%252e)
    if any(seg == ".." for seg in text.replace("\\", "/").split("/")):
        return "path traversal refused"
    if "/proxy=" in text:
        return "proxying other servers is disabled"
    if "/file=" in text:
        target = text.split("/file=", 1)[1]
        if "://" in target or target.startswith(("http:", "https:", "//")):
            return "remote files are not served"
        if not any(inside(target, r) for r in roots):
            return "only files of the app's own work folder are served"
    return None


class ServeGuard:
    """ASGI middleware: answers 403 for requests :func:`refused_reason` refuses; the rest pass."""

    def __init__(self, app, roots: tuple[Path, ...]) -> None:
        self.app = app
        self.roots = tuple(Path(r).resolve() for r in roots)

    async def __call__(self, scope, receive, send) -> None:
        if scope.get("type") == "http":
            raw = scope.get("raw_path")
            path = raw.decode("latin-1") if isinstance(raw, (bytes, bytearray)) else scope.get("path", "")
            reason = refused_reason(path, self.roots) or refused_reason(scope.get("path", ""), self.roots)
            if reason:
                body = f"403 forbidden: {reason}".encode()
                await send({"type": "http.response.start", "status": 403,
                            "headers": [(b"content-type", b"text/plain; charset=utf-8"),
                                        (b"content-length", str(len(body)).encode())]})
                await send({"type": "http.response.body", "body": body})
                return
        await self.app(scope, receive, send)
