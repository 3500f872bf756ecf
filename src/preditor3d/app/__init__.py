"""``preditor3d serve``: the local web app (Gradio) — upload a mesh, brush masks on its 4 views, give the
2D edit, run, compare before and after in 3D, edit again, undo, download the mesh and a recipe.

This module holds only the command's options and entry point; Gradio is imported when the server
starts (``pip install 'preditor3d[app]'``), so the command line stays fast and works without it.
Layout: :mod:`.session` (one user's steps and files, no web code), :mod:`.files` (work folder, checked
uploads, the guard on served paths), :mod:`.ui` (the page), :mod:`.server` (launching it safely).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 7860
DEFAULT_MAX_UPLOAD_MB = 200
APP_EXTRA_HINT = "the web app needs Gradio: pip install 'preditor3d[app]'"


class ServeError(ValueError):
    """``serve`` cannot start (one line; the command exits 2)."""


def _port(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, got {text!r}") from None
    if not 1 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port from 1 to 65535, got {v}")
    return v


def _megabytes(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number of megabytes, got {text!r}") from None
    if not 1 <= v <= 100_000:
        raise argparse.ArgumentTypeError(f"expected a whole number of megabytes from 1 to 100000, got {v}")
    return v


def add_serve_parser(subparsers, parents: tuple = ()) -> argparse.ArgumentParser:
    """Add ``serve`` to the CLI's subcommands (``parents``: the CLI's shared option parsers, e.g. --debug)."""
    s = subparsers.add_parser(
        "serve", parents=list(parents), help="start the local web app: brush masks, edit, compare in 3D",
        description="Serve the editing app on http://HOST:PORT (a local Gradio page). Everything it writes "
                    "stays in its work folder, and only files from there are served.")
    s.add_argument("--host", default=DEFAULT_HOST, help="address to listen on (default: 127.0.0.1, this machine "
                   "only; any other address warns: the app has no login)")
    s.add_argument("--port", type=_port, default=DEFAULT_PORT, help=f"port (default: {DEFAULT_PORT})")
    s.add_argument("--work", metavar="DIR", help="work folder for uploads, sessions and results (empty or made "
                   "by the app before; default: a new temporary folder, deleted when the server stops)")
    s.add_argument("--max-upload-mb", type=_megabytes, default=DEFAULT_MAX_UPLOAD_MB, metavar="MB",
                   help=f"largest upload (and unpacked zip) accepted, in megabytes (default: {DEFAULT_MAX_UPLOAD_MB})")
    s.add_argument("--weights", help="folder with the MVDream weights (default: $PREDITOR3D_WEIGHTS, then the "
                   "Hugging Face cache)")
    s.add_argument("--base-weights", metavar="PATH", help="with the original MVDream .pt checkpoint: folder of "
                   "stabilityai/stable-diffusion-2-1-base")
    s.add_argument("--weights-dino", metavar="PATH", help="folder with Grounding DINO weights (automatic masks, "
                   "grounded regions)")
    s.add_argument("--weights-sam", metavar="PATH", help="folder with SAM 2 weights in transformers format")
    s.add_argument("--device", default="cpu", help="torch device for learned stages: cpu, cuda, cuda:N or mps")
    return s


def settings_from_args(args):
    from .server import ServeSettings
    from .session import WeightsSettings

    weights = WeightsSettings(weights=args.weights, base_weights=args.base_weights, weights_dino=args.weights_dino,
                              weights_sam=args.weights_sam, device=args.device)
    return ServeSettings(host=args.host, port=args.port, work=Path(args.work) if args.work else None,
                         max_upload_mb=args.max_upload_mb, weights=weights)


def _require_gradio() -> None:
    try:
        import gradio  # noqa: F401
    except ImportError:
        raise ServeError(APP_EXTRA_HINT) from None


def run_serve(args) -> int:
    """Handler of ``preditor3d serve``: check, warn, serve until Ctrl-C; returns the exit code."""
    from ..devices import check_device
    from .files import prepare_work_folder
    from .server import bind_warning, launch

    _require_gradio()
    args.device = check_device(args.device)
    settings = settings_from_args(args)
    temporary = settings.work is None
    work = prepare_work_folder(Path(tempfile.mkdtemp(prefix="preditor3d-app-")) if temporary else settings.work)
    warning = bind_warning(settings.host)
    if warning:
        print(warning, file=sys.stderr)
    try:
        print(f"preditor3d: serving on http://{settings.host}:{settings.port} (work folder {work}); Ctrl-C stops",
              file=sys.stderr)
        launch(settings, work, block=True)
    except OSError as exc:
        raise ServeError(f"cannot listen on {settings.host}:{settings.port}: {exc.strerror or exc}") from None
    finally:
        if temporary:
            shutil.rmtree(work, ignore_errors=True)
    return 0
