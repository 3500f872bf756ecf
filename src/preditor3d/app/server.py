"""Starting the web server: Gradio configured so that it only ever serves the app's own work folder.

Gradio keeps uploads and the files it serves in ``GRADIO_TEMP_DIR``: that is set to the work folder's
``cache/`` before anything is uploaded; ``allowed_paths`` is the work folder's ``sessions/``; the
:class:`~preditor3d.app.files.ServeGuard` middleware refuses every other file request; uploads are
limited by Gradio's ``max_file_size`` (HTTP 413) and again by the session when it unpacks them.
Telemetry, the update check, server-side rendering and the MCP server are off: nothing leaves the
machine.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from .session import WeightsSettings

LOOPBACK = ("127.0.0.1", "localhost", "::1")


@dataclass(frozen=True)
class ServeSettings:
    host: str = "127.0.0.1"
    port: int = 7860
    work: Path | None = None
    max_upload_mb: int = 200
    weights: WeightsSettings = field(default_factory=WeightsSettings)

    @property
    def max_upload_bytes(self) -> int:
        return int(self.max_upload_mb) * 2**20


def bind_warning(host: str) -> str | None:
    """The warning printed when the app is asked to listen beyond this machine (None on loopback)."""
    if host in LOOPBACK or host.startswith("127."):
        return None
    return (f"preditor3d: warning: serving on {host} makes the app reachable from other machines; it has no "
            "login, so anyone who reaches it can upload files and run edits (the default, 127.0.0.1, is local)")


def quiet_gradio_environment(work: Path) -> None:
    """Environment Gradio reads: its files in ``work/cache``, no telemetry or network checks."""
    os.environ["GRADIO_TEMP_DIR"] = str(work / "cache")
    os.environ["GRADIO_ANALYTICS_ENABLED"] = "False"
    os.environ.setdefault("HF_HUB_OFFLINE", "1")


def launch(settings: ServeSettings, work: Path, block: bool = True):
    """Build the page and start serving it; ``block=False`` returns (blocks, url) with the server running
    in a thread (tests), else serves until Ctrl-C."""
    quiet_gradio_environment(work)
    from starlette.middleware import Middleware

    from .files import ServeGuard
    from .ui import AppSettings, build_blocks

    blocks = build_blocks(AppSettings(work=work, max_upload_bytes=settings.max_upload_bytes,
                                      weights=settings.weights))
    blocks.queue(max_size=64, default_concurrency_limit=1)
    roots = (work / "cache", work / "sessions")
    _, url, _ = blocks.launch(
        server_name=settings.host, server_port=settings.port, prevent_thread_lock=not block, quiet=True,
        share=False, inbrowser=False, show_error=False, max_file_size=settings.max_upload_bytes,
        allowed_paths=[str(work / "sessions")], ssr_mode=False, mcp_server=False, enable_monitoring=False,
        app_kwargs={"middleware": [Middleware(ServeGuard, roots=roots)]}, footer_links=[])
    return blocks, url
