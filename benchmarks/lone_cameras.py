#!/usr/bin/env python3
"""Cameras that one image alone sees, in a model where the other images share theirs; prints JSON.

``make`` gives K images of a model with one shared camera (e.g. ``refine-cameras perturb`` of fox)
cameras of their own, each put afresh ``--focal`` (fraction, sign drawn) and ``--pp`` pixels (in a
drawn direction) off the REF model's shared camera, and writes OUT/input (to refine) and
OUT/reference (REF with the same split, its camera copied unchanged) as binary models, and
OUT/lone.txt (the K image names). ``score`` compares a refined model with OUT/reference (as
``refine-cameras eval``) and gives the medians over the lone images and over the others apart, and
each lone image's errors: a principal point that one photo alone sees can hardly be told from a
turn of that photo.

usage: python benchmarks/lone_cameras.py make NOISY REF OUT [--images 5] [--focal 0.03] [--pp 10] [--seed 0]
       python benchmarks/lone_cameras.py score PRED OUT
e.g.   python benchmarks/lone_cameras.py make /tmp/fox-p0 ../shared/data/fox/sparse/0 /tmp/lone0
       refine-cameras /tmp/lone0/input --images ../shared/data/fox/images --out /tmp/lone0-run
       python benchmarks/lone_cameras.py score /tmp/lone0-run/sparse/0 /tmp/lone0
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pycolmap

from posesplat.io import with_own_cameras
from posesplat.metrics import pose_errors
from posesplat.scene import load_model, pinhole_intrinsics, set_pinhole_intrinsics


def split_cameras(rec: pycolmap.Reconstruction, names: list[str]) -> tuple[pycolmap.Reconstruction, dict[str, int]]:
    """``posesplat.io.with_own_cameras``, as this benchmark's one-line error where the model has
    more than one camera."""
    try:
        return with_own_cameras(rec, names)
    except ValueError as e:
        raise SystemExit(f"lone_cameras: {e}") from None


def make(noisy: str, ref: str, out: Path, k: int, focal: float, pp: float, seed: int) -> dict:
    """Write OUT/input, OUT/reference and OUT/lone.txt (module docstring); returns what was put in."""
    rng = np.random.default_rng(seed)
    pert, _ = load_model(noisy)
    truth, _ = load_model(ref)
    names = sorted(pert.image(i).name for i in pert.reg_image_ids())
    if not 0 < k < len(names):
        raise SystemExit(f"lone_cameras: --images must be in 1..{len(names) - 1}, got {k}")
    lone = names[:: len(names) // k][:k]
    pert, ids = split_cameras(pert, lone)
    truth, _ = split_cameras(truth, lone)
    fx, fy, cx, cy = pinhole_intrinsics(next(iter(truth.cameras.values())))
    put = {}
    for name, cid in ids.items():
        s = 1.0 + focal * float(rng.choice([-1.0, 1.0]))
        a = float(rng.uniform(0.0, 2.0 * math.pi))
        set_pinhole_intrinsics(pert.cameras[cid], fx * s, fy * s, cx + pp * math.cos(a), cy + pp * math.sin(a))
        put[name] = {"camera_id": cid, "focal_pct": round(100 * (s - 1), 6),
                     "pp_offset_px": [round(pp * math.cos(a), 4), round(pp * math.sin(a), 4)]}
    for sub, rec in (("input", pert), ("reference", truth)):
        (out / sub).mkdir(parents=True, exist_ok=True)
        rec.write(str(out / sub))
    (out / "lone.txt").write_text("\n".join(lone) + "\n")
    return {"out": str(out), "lone": put}


def score(pred: str, out: Path) -> dict:
    """Errors of PRED against OUT/reference, the lone images' apart from the others'."""
    lone = set((out / "lone.txt").read_text().split())
    per = pose_errors(load_model(pred, need_points=False)[0],
                      load_model(out / "reference", need_points=False)[0])["per_image"]
    keys = ("rotation_deg", "translation_rel", "focal_pct", "pp_px")

    def medians(names):
        return {k: round(float(np.median([per[n][k] for n in names])), 6) for k in keys}

    return {"lone": medians(sorted(lone & set(per))), "shared": medians(sorted(set(per) - lone)),
            "per_lone_image": {n: {k: (round(v, 4) if isinstance(v, float) else [round(x, 3) for x in v])
                                   for k, v in per[n].items()} for n in sorted(lone & set(per))}}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    m = sub.add_parser("make", help="write OUT/input, OUT/reference and OUT/lone.txt")
    m.add_argument("noisy", help="the model to refine (one shared camera)")
    m.add_argument("ref", help="its reference model (the same images and camera)")
    m.add_argument("out", type=Path)
    m.add_argument("--images", type=int, default=5, help="how many images get a camera of their own")
    m.add_argument("--focal", type=float, default=0.03, help="their focal lengths' offset (fraction)")
    m.add_argument("--pp", type=float, default=10.0, help="their principal points' offset (pixels)")
    m.add_argument("--seed", type=int, default=0)
    s = sub.add_parser("score", help="the lone images' errors and the others'")
    s.add_argument("pred", help="the refined model")
    s.add_argument("out", type=Path, help="the folder `make` wrote")
    a = ap.parse_args(argv)
    if a.cmd == "make":
        print(json.dumps(make(a.noisy, a.ref, a.out, a.images, a.focal, a.pp, a.seed)))
    else:
        print(json.dumps(score(a.pred, a.out)))


if __name__ == "__main__":
    main()
