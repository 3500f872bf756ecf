"""Ctrl-C and SIGTERM, remembered: the one thing the command installs before importing anything else.

The handler records the signal before raising ``KeyboardInterrupt``, so code that catches the exception
(trimesh's optional imports catch everything) cannot hide it; :func:`check_interrupted` raises it again
between stages and before every commit. Only ``signal`` is imported here, so the window at start-up in
which Python's default handler still runs is as short as it can be.
"""

from __future__ import annotations

import signal
import sys

SIGNALS = (signal.SIGINT, signal.SIGTERM)
_received: list[int] = []
_previous_unraisable = sys.unraisablehook


def _on_signal(signum, frame) -> None:  # noqa: ARG001 - signal handler signature
    _received.append(signum)
    if len(_received) == 1:  # a second Ctrl-C must not cut short the clean-up the first one started
        raise KeyboardInterrupt


def _unraisable(info) -> None:
    """Python's report of an exception it could not raise, quiet for our own Ctrl-C: a signal that lands
    in a callback (a weakref's, an import lock's, during start-up) cannot propagate from there, but it is
    remembered and :func:`check_interrupted` raises it at the next check; a traceback there would only
    break the one-line message."""
    if isinstance(info.exc_value, KeyboardInterrupt) and _received:
        return
    _previous_unraisable(info)


def install_signal_handlers() -> None:
    """Ctrl-C and SIGTERM raise ``KeyboardInterrupt`` and are remembered even if something swallows it
    (or Python cannot raise it where it lands)."""
    global _previous_unraisable
    for s in SIGNALS:
        signal.signal(s, _on_signal)
    if sys.unraisablehook is not _unraisable:
        _previous_unraisable, sys.unraisablehook = sys.unraisablehook, _unraisable


def interrupted_by() -> int | None:
    """The first signal received in this process, or None."""
    return _received[0] if _received else None


def check_interrupted() -> None:
    """Raise ``KeyboardInterrupt`` if a signal arrived earlier, even if its exception was swallowed."""
    if _received:
        raise KeyboardInterrupt


def interrupted_status() -> tuple[str, int]:
    """The word and exit status for the first signal received: terminated and 143 for SIGTERM, else
    interrupted and 130."""
    return ("terminated", 143) if interrupted_by() == signal.SIGTERM else ("interrupted", 130)


def exit_now(code: int) -> None:
    """End the console command here with ``code``, once its one line is printed: further signals are
    ignored and nothing half-finished is torn down (interpreter shutdown after an interrupt in the middle
    of a stage could free extension objects, Embree scenes, in an order that crashes, and a further Ctrl-C
    during it would print a traceback)."""
    import os

    for s in SIGNALS:
        signal.signal(s, signal.SIG_IGN)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
