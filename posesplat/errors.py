"""User-facing errors.

`InputError` is raised for a problem with what the user gave us (a COLMAP model, an image, an output
folder): the command line prints its message and exits with status 2. The message is always ONE line
and starts with the file or folder it is about, e.g. ``sparse/0/images.bin: truncated at byte 1024``.
"""

from __future__ import annotations

import os

__all__ = ["InputError"]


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
