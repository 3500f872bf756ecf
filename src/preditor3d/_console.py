"""The console command's entry point: the signal handlers first, then the CLI imported under their guard.

``preditor3d.cli`` takes about 0.1 s to import. A Ctrl-C in that window used to escape from the console
script's import line as a traceback and exit status -2, before ``cli.main`` could catch it.
"""

from __future__ import annotations

from ._signals import install_signal_handlers

install_signal_handlers()


def main() -> int:
    """Import the CLI and run it; a signal during the import is one line and exit 130 (143 for SIGTERM)."""
    try:
        from .cli import main as run
    except BaseException:  # a KeyboardInterrupt, or an ImportError that a signal mid-import became
        from ._signals import interrupted_by

        if interrupted_by() is None:
            raise
        _exit_interrupted()
    return run()


def _exit_interrupted() -> None:
    """End the process as ``cli`` does after a signal, with nothing written yet (nothing could have been)."""
    import os
    import signal
    import sys

    from ._signals import interrupted_by

    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.SIG_IGN)
    term = interrupted_by() == signal.SIGTERM
    print(f"preditor3d: {'terminated' if term else 'interrupted'}; nothing was written", file=sys.stderr)
    sys.stderr.flush()
    os._exit(143 if term else 130)
