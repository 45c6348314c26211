"""posesplat's messages go through the ``logging`` module, under the logger ``"posesplat"``.

A library user sees warnings and errors on stderr as they are (Python's last-resort handler) and
can route them as they route any library's. The command line calls :func:`configure`, which
prints ``posesplat``'s messages on stderr, bare, at the level its flags choose: ``--quiet`` shows
warnings and errors only, the default adds progress notes (``INFO``), ``-v`` adds what each stage
did (``DEBUG``). Results (tables, listings) are the commands' output on stdout, not log messages.
"""

from __future__ import annotations

import logging
import sys

__all__ = ["logger", "configure"]

logger = logging.getLogger("posesplat")


class _Stderr(logging.Handler):
    """Writes to whatever ``sys.stderr`` is at the time (a test's capture, a notebook's stream)."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            sys.stderr.write(self.format(record) + "\n")
        except Exception:  # a closed stream must not turn a message into a crash
            self.handleError(record)


def configure(quiet: bool = False, verbose: int = 0) -> None:
    """Print ``posesplat``'s messages on stderr at the level of the CLI's ``--quiet`` / ``-v``
    (idempotent: one handler, its level reset on every call)."""
    level = logging.WARNING if quiet else logging.DEBUG if verbose > 0 else logging.INFO
    handler = next((h for h in logger.handlers if isinstance(h, _Stderr)), None)
    if handler is None:
        handler = _Stderr()
        handler.setFormatter(logging.Formatter("%(message)s"))
        logger.addHandler(handler)
    logger.setLevel(level)
    logger.propagate = False  # the CLI is the application: its messages are printed once
