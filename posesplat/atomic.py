"""Atomic outputs: a file or folder is written in full, then renamed into place, so a reader (or a
run killed half-way) never sees a partial one. The one home of that pattern in posesplat."""

from __future__ import annotations

import contextlib
import errno
import os
import secrets
import shutil
import tempfile
from pathlib import Path
from typing import BinaryIO, Iterator, Optional, Union

__all__ = ["temp_dir", "atomic_file", "write_atomic", "NO_SPACE", "free_bytes"]

NO_SPACE = (errno.ENOSPC, errno.EDQUOT)  # the errnos of a write that did not fit


def free_bytes(folder: Union[str, os.PathLike]) -> Optional[int]:
    """Free bytes on ``folder``'s file system (None where it cannot be asked): what a full-disk
    message says."""
    try:
        return shutil.disk_usage(folder).free
    except OSError:
        return None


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


@contextlib.contextmanager
def atomic_file(path: Union[str, os.PathLike], tmp: Optional[Union[str, os.PathLike]] = None) -> Iterator[BinaryIO]:
    """A binary file to write that appears at ``path`` only once complete.

    It is written to ``tmp`` (by default a new hidden sibling ``.<name>.<pid>.<random>.tmp``; a
    fixed name lets a later run find what a killed one left), flushed to disk, then renamed over
    ``path``. On any exception, the signals' KeyboardInterrupt included, the partial file is removed
    and ``path`` is left as it was.

    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "a.txt"
    >>> with atomic_file(p) as f:
    ...     _ = f.write(b"done")
    >>> p.read_bytes(), sorted(x.name for x in p.parent.iterdir())
    (b'done', ['a.txt'])
    """
    path = os.fspath(path)
    if tmp is None:
        folder, name = os.path.split(os.path.abspath(path))
        tmp = os.path.join(folder, f".{name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
        flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL
    else:
        tmp = os.fspath(tmp)
        flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC
    fd = os.open(tmp, flags, 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def write_atomic(path: Union[str, os.PathLike], data: Union[bytes, str], tmp: Optional[Union[str, os.PathLike]] = None) -> None:
    """Write ``data`` (str as UTF-8) to ``path`` through :func:`atomic_file`."""
    with atomic_file(path, tmp) as f:
        f.write(data.encode("utf-8") if isinstance(data, str) else data)
