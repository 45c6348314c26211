#!/usr/bin/env python3
"""How the camera errors evolve during one refinement run, scored against a reference model.

``refine-cameras eval`` scores the end of a run; this scores it every ``--every`` steps (median
rotation error in degrees, median translation error in scene sizes, focal error in %, principal-point
error in full-resolution pixels and its signed per-axis offset ``pp_dx_px``, ``pp_dy_px``, after a
Sim(3) alignment of the camera centres, as ``eval``), beside the mean training PSNR of those steps
and the number of Gaussians. It tells a run that stalls from a
run that is still converging when its steps run out. Prints one JSON object per line.

usage: python benchmarks/convergence.py PERTURBED IMAGES REFERENCE [--every 100] [--set key=value ...]
e.g.   refine-cameras perturb ../shared/data/fox/sparse/0 --out /tmp/fox-p0 --rot-deg 1 --trans 0.01 \
           --focal 0.03 --pp 10 --seed 0
       python benchmarks/convergence.py /tmp/fox-p0 ../shared/data/fox/images ../shared/data/fox/sparse/0
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from posesplat.config import apply_overrides, load_config
from posesplat.metrics import pose_errors
from posesplat.ba import with_cameras
from posesplat.refiner import Refiner
from posesplat.scene import Scene


class Scorer:
    """Errors of a Refiner's current cameras against a reference scene (images matched by name),
    by ``metrics.pose_errors`` on the input model carrying those cameras (as ``eval`` scores)."""

    def __init__(self, scene: Scene, reference: Scene):
        names = {im.name for im in reference.images}
        missing = [im.name for im in scene.images if im.name not in names]
        if missing:
            raise SystemExit(f"convergence: image {missing[0]!r} is not in the reference model")
        self.model, self.reference = scene.reconstruction, reference.reconstruction

    def __call__(self, refiner: Refiner) -> dict:
        cams = refiner.cams
        pred = with_cameras(self.model, viewmats=cams.export_viewmats(), intrinsics=cams.export_intrinsics())
        errors = pose_errors(pred, self.reference)
        row = {k: errors[k]["median"] for k in ("rotation_deg", "translation_rel", "focal_pct", "pp_px")}
        row["pp_dx_px"], row["pp_dy_px"] = errors["pp_offset_px"]  # signed: which way the pp is off
        return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", help="the COLMAP model to refine (e.g. a perturbed one)")
    ap.add_argument("images")
    ap.add_argument("reference", help="the COLMAP model to score against")
    ap.add_argument("--config", default=None)
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--every", type=int, default=100)
    a = ap.parse_args()
    cfg = apply_overrides(load_config(a.config), a.overrides)
    scene = Scene.load(a.model, a.images, downscale=cfg.data.downscale, min_long_side=cfg.data.min_long_side)
    score = Scorer(scene, Scene.load(a.reference, a.images, downscale=scene.downscale))  # auto resolved once
    t0, psnrs = time.perf_counter(), []

    def on_step(refiner: Refiner, info: dict) -> None:
        psnrs.append(info.get("psnr", math.nan))
        step = info["step"] + 1
        if step == 1 or step % a.every == 0 or step == cfg.optim.steps:
            row = {"step": step, "time_s": round(time.perf_counter() - t0, 1),
                   "train_psnr": round(float(np.nanmean(psnrs[-a.every:])), 3), "gaussians": info["gaussians"]}
            row.update({k: round(v, 5) for k, v in score(refiner).items()})
            print(json.dumps(row), flush=True)

    refiner = Refiner(scene, cfg, on_step=on_step)
    refiner.run()  # a final camera polish (cameras.polish_every) happens after the last step
    row = {"step": "final", "time_s": round(time.perf_counter() - t0, 1)}
    row.update({k: round(v, 5) for k, v in score(refiner).items()})
    print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
