"""Small COLMAP models cut out of a bigger one, for the degenerate-model and fuzz tests.

`subset_text_model` keeps some images of a text model (and, optionally, some points): the tracks
lose their elements in the dropped images, points left with fewer than ``min_track`` elements go,
and the kept images' 2D points that referred to them are unset (POINT3D_ID -1), as COLMAP itself
writes an unset observation.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable, Optional


def _data(path: Path) -> list[str]:
    return [line for line in path.read_text().splitlines() if line.strip() and not line.startswith("#")]


def subset_text_model(src: Path, dst: Path, image_ids: Iterable[int], *, max_points: Optional[int] = None,
                      min_track: int = 2) -> Path:
    """Write a text model into ``dst`` holding the images ``image_ids`` of the text model ``src``."""
    keep = set(int(i) for i in image_ids)
    dst.mkdir(parents=True, exist_ok=True)
    (dst / "cameras.txt").write_text((src / "cameras.txt").read_text())
    (dst / "rigs.txt").write_text((src / "rigs.txt").read_text())
    points, kept_ids = [], set()
    for line in _data(src / "points3D.txt"):
        t = line.split()
        track = [(t[k], t[k + 1]) for k in range(8, len(t), 2) if int(t[k]) in keep]
        if len(track) < min_track or (max_points is not None and len(points) >= max_points):
            continue
        points.append(" ".join(t[:8] + [v for pair in track for v in pair]))
        kept_ids.add(int(t[0]))
    (dst / "points3D.txt").write_text("\n".join(points) + "\n")
    out = []
    # images.txt: a pose line, then the 2D points line (which _data keeps only when not empty)
    raw = [line for line in (src / "images.txt").read_text().splitlines() if not line.startswith("#")]
    for k in range(0, len(raw) - 1, 2):
        head, pts = raw[k], raw[k + 1]
        if int(head.split()[0]) not in keep:
            continue
        p = pts.split()
        for j in range(2, len(p), 3):
            if int(p[j]) not in kept_ids:
                p[j] = "-1"
        out += [head, " ".join(p)]
    (dst / "images.txt").write_text("\n".join(out) + "\n")
    frames = [line for line in _data(src / "frames.txt") if int(line.split()[-1]) in keep]
    (dst / "frames.txt").write_text("\n".join(frames) + "\n")
    return dst
