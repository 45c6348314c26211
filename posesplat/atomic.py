"""Temporary folders for atomic outputs: written in full, then renamed into place."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def temp_dir(parent: Path, prefix: str, suffix: str = "") -> Path:
    """A new empty folder in ``parent`` with the mode an ordinary ``mkdir`` would give it.

    ``tempfile.mkdtemp`` makes it 0o700; once renamed into place it is the user's output, so it
    follows the umask like any folder they make.
    """
    path = Path(tempfile.mkdtemp(prefix=prefix, suffix=suffix, dir=parent))
    mask = os.umask(0)
    os.umask(mask)
    path.chmod(0o777 & ~mask)
    return path
