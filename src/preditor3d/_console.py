"""The console command's entry point: the signal handlers first, then the CLI imported under their guard.

``preditor3d.cli`` takes about 0.1 s to import. A Ctrl-C in that window used to escape from the console
script's import line as a traceback and exit status -2, before ``cli.main`` could catch it.
"""

from __future__ import annotations

import sys

from ._signals import install_signal_handlers

install_signal_handlers()


def main() -> int:
    """Import the CLI and run it; a signal during the import is one line and exit 130 (143 for SIGTERM)."""
    try:
        from .cli import main as run
    except BaseException:  # a KeyboardInterrupt, or an ImportError that a signal mid-import became
        from ._signals import exit_now, interrupted_by, interrupted_status

        if interrupted_by() is None:
            raise
        name, code = interrupted_status()
        print(f"preditor3d: {name}; nothing was written", file=sys.stderr)  # nothing could have been yet
        exit_now(code)
    return run()
