"""report.json as a typed record: what a run did, measured and took.

:class:`Report` is built in two places, each owning its own fields: the refiner (what the
refinement measured: per-image corrections, losses, reprojection errors, the adjustments) and the
application (the inputs, the reference's scores, the total time, the machine, the peak memory).
``to_dict()`` gives report.json's layout, in this order; ``from_dict()`` reads it back and refuses
unknown keys or another schema version. Read access by key (``report["time_s"]``) works as on the
dict it replaces.

>>> r = Report.from_dict({"schema_version": SCHEMA_VERSION, "iterations": 10})
>>> r.iterations, r["iterations"], "images" in r
(10, 10, True)
>>> Report.from_dict({"iteration": 10})
Traceback (most recent call last):
ValueError: report: unknown key 'iteration' (did you mean 'iterations'?)
"""

from __future__ import annotations

import dataclasses
import difflib
import json
from collections.abc import Mapping
from typing import Any, Iterator, Optional

__all__ = ["Report", "SCHEMA_VERSION"]

SCHEMA_VERSION = 1  # of report.json's layout (and of Result.to_json())


@dataclasses.dataclass
class Report(Mapping):
    """One run's report (report.json). Units: degrees, pixels at full resolution, seconds, MB;
    translations in the model's units (``translation_rel``: over the scene's size)."""

    schema_version: int = SCHEMA_VERSION
    #: per image: image_id, name, rotation_deg and translation (refined against input, after the
    #: gauge is removed), translation_rel, psnr_before, psnr_after
    images: list = dataclasses.field(default_factory=list)
    #: per camera: camera_id, model, and {fx, fy, cx, cy} "before" (the input), "start" (where the
    #: photometric fit began) and "after"
    cameras: list = dataclasses.field(default_factory=list)
    #: loss and PSNR "before" (input cameras, splats after the warm-up), "after", and the input
    #: cameras under the final splats
    photometric: dict = dataclasses.field(default_factory=dict)
    #: mean / median reprojection errors of the feature tracks, before and after, also with the
    #: points re-triangulated under each set of cameras (the cameras judged alone)
    reprojection_px: dict = dataclasses.field(default_factory=dict)
    #: the similarity removed at the end (scale, rotation_deg, translation)
    gauge: dict = dataclasses.field(default_factory=dict)
    iterations: int = 0
    mostly_lone_cameras: bool = False
    splat_restarts: list = dataclasses.field(default_factory=list)
    initial_ba: Optional[dict] = None
    final_ba: Optional[dict] = None
    #: steps rejected (non-finite loss, a camera thrown behind the scene): step, image, why
    skipped_steps: list = dataclasses.field(default_factory=list)
    gaussians: int = 0
    background: list = dataclasses.field(default_factory=list)
    conditioning_px_per_unit: dict = dataclasses.field(default_factory=dict)
    #: seconds per phase (keypoints, initial_ba, train, camera_polish, camera_lm, final_ba,
    #: splat_tracks, final_ba_splats, communication, logging, total)
    time_s: dict = dataclasses.field(default_factory=dict)
    #: the final pose Levenberg-Marquardt: iterations, images moved, mean loss before and after
    pose_lm: dict = dataclasses.field(default_factory=dict)
    # --- the application's: the run around the refinement
    input: Optional[dict] = None
    #: with a reference model only: median errors against it before and after
    against_reference: Optional[dict] = None
    environment: Optional[dict] = None
    workers: int = 1
    peak_memory_mb: Optional[float] = None

    # keys left out of report.json while None (the others are written as null)
    _OMITTED_WHEN_NONE = ("against_reference",)

    def to_dict(self) -> dict:
        """report.json's content (plain containers, in field order)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if not (f.name in self._OMITTED_WHEN_NONE and getattr(self, f.name) is None)}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1, default=float)

    @classmethod
    def from_dict(cls, d: Mapping) -> "Report":
        """A report from report.json's content; an unknown key or another schema version is refused."""
        names = [f.name for f in dataclasses.fields(cls)]
        for key in d:
            if key not in names:
                near = difflib.get_close_matches(str(key), names, n=1)
                raise ValueError(f"report: unknown key {key!r}" + (f" (did you mean {near[0]!r}?)" if near else ""))
        version = d.get("schema_version", SCHEMA_VERSION)
        if version != SCHEMA_VERSION:
            raise ValueError(f"report: schema version {version}, this posesplat reads {SCHEMA_VERSION}")
        return cls(**dict(d))

    # --- read access by key, as the dict it replaces
    def __getitem__(self, key: str) -> Any:
        if key.startswith("_") or key not in self._keys():
            raise KeyError(key)
        return getattr(self, key)

    def __iter__(self) -> Iterator[str]:
        return iter(self._keys())

    def __len__(self) -> int:
        return len(self._keys())

    def _keys(self) -> list:
        return list(self.to_dict())
