"""Edits of COLMAP text models for the tests (shared by several test files)."""

from __future__ import annotations

from pathlib import Path
from typing import Callable


def edit_data_line(path: Path, k: int, fn: Callable[[list], list]) -> None:
    """Rewrite the k-th data (non-comment) line of a COLMAP text file: tokens -> tokens."""
    lines = path.read_text().splitlines()
    data = [i for i, line in enumerate(lines) if line.strip() and not line.startswith("#")]
    i = data[k]
    lines[i] = " ".join(fn(lines[i].split()))
    path.write_text("\n".join(lines) + "\n")
