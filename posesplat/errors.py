"""User-facing errors.

`InputError` is raised for a problem with what the user gave us (a COLMAP model, an image, an output
folder): the command line prints its message and exits with status 2. The message is always ONE line
and starts with the file or folder it is about, e.g. ``sparse/0/images.bin: truncated at byte 1024``.
"""

from __future__ import annotations

import os
import stat

__all__ = ["InputError", "DiskFullError", "file_kind", "not_a_regular_file", "megabytes", "clip_text"]


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


class InputError(Exception):
    """A problem with the user's input; the message is one line naming the file.

    Use ``InputError(path, problem)`` (preferred: the message becomes ``"<path>: <problem>"``) or
    ``InputError(message)`` with a message that already names the file. ``.path`` holds the path
    (or None) and ``.problem`` the problem text.
    """

    def __init__(self, path_or_message: str | os.PathLike, problem: str | None = None):
        if problem is None:
            self.path = None
            self.problem = _one_line(str(path_or_message))
            message = self.problem
        else:
            self.path = os.fspath(path_or_message)
            self.problem = _one_line(problem)
            message = f"{self.path}: {self.problem}"
        super().__init__(_one_line(message))

    def __str__(self) -> str:  # always one line, whatever was passed
        return _one_line(super().__str__())


def file_kind(mode: int) -> str:
    """What a file of ``st_mode`` ``mode`` is, in words (for one that is not a regular file)."""
    for test, what in ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return what
    return "not a regular file"


def not_a_regular_file(path: str | os.PathLike) -> str | None:
    """None for a regular file (or a symlink to one); else why not, in words: ``"does not exist"``,
    ``"is a FIFO (named pipe), not a regular file"``, ``"cannot be read (...)"``. Never opens it,
    so a FIFO or a device is told apart without waiting on it or reading it."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return "does not exist"
    except OSError as e:
        return f"cannot be read ({e.strerror or e})"
    if stat.S_ISREG(st.st_mode):
        return None
    return f"is {file_kind(st.st_mode)}, not a regular file"


def megabytes(nbytes: float) -> str:
    """``"3.2 MB"`` (decimal megabytes, as df -H and file managers count them)."""
    return f"{nbytes / 1e6:.3g} MB" if nbytes >= 1e5 else f"{nbytes / 1e3:.3g} kB"


class DiskFullError(InputError):
    """The disk (or the quota) ran out while writing: the message says how much was needed and how
    much is free where it was written. ``.needed`` and ``.free`` are in bytes (or None)."""

    def __init__(self, path: str | os.PathLike, what: str, needed: int | None, free: int | None):
        self.needed, self.free = needed, free
        amount = f"about {megabytes(needed)} needed" if needed is not None else "more space needed"
        if free is not None:
            amount += f", {megabytes(free)} free"
        super().__init__(path, f"the disk is full (no space left writing {what}: {amount}); "
                               "free some space or choose another place")


def clip_text(text: str, n: int = 60) -> str:
    """``text`` cut to ``n`` characters with "..." (a name quoted in a one-line message)."""
    return text if len(text) <= n else text[: n - 3] + "..."
