#!/usr/bin/env python3
"""How the camera errors evolve during one refinement run, scored against a reference model.

``refine-cameras eval`` scores the end of a run; this scores it every ``--every`` steps (median
rotation error in degrees, median translation error in scene sizes, focal error in %, principal-point
error in full-resolution pixels, after a Sim(3) alignment of the camera centres, as ``eval``), beside
the mean training PSNR of those steps and the number of Gaussians. It tells a run that stalls from a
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
import torch

from posesplat.cameras import rotation_angle_deg
from posesplat.config import apply_overrides, load_config
from posesplat.metrics import scene_scale, umeyama
from posesplat.refine import Refiner
from posesplat.scene import Scene


def centres(V: torch.Tensor) -> np.ndarray:
    """[N,3] camera centres of world-to-camera matrices [N,4,4]."""
    V = V.detach().double()
    return (-(V[:, :3, :3].transpose(1, 2) @ V[:, :3, 3:])[..., 0]).numpy()


class Scorer:
    """Errors of a Refiner's current cameras against a reference scene (images matched by name)."""

    def __init__(self, scene: Scene, reference: Scene):
        row = {im.name: k for k, im in enumerate(reference.images)}
        missing = [im.name for im in scene.images if im.name not in row]
        if missing:
            raise SystemExit(f"convergence: image {missing[0]!r} is not in the reference model")
        order = [row[im.name] for im in scene.images]
        self.V = reference.viewmats().double()[order]
        self.c = centres(self.V)
        self.size = scene_scale(self.c)
        cams = [reference.images[k].camera_id for k in order]
        self.K = torch.tensor([reference.cameras[c].full_intrinsics for c in cams], dtype=torch.float64)

    def __call__(self, refiner: Refiner) -> dict:
        cams = refiner.cams
        V = cams.viewmats().detach()
        c = centres(V)
        sim = umeyama(c, self.c)
        R = V[:, :3, :3].numpy() @ sim.rotation.T  # predicted rotations carried into the reference frame
        rot = rotation_angle_deg(self.V[:, :3, :3].numpy() @ np.transpose(R, (0, 2, 1)))
        trans = np.linalg.norm(sim.scale * c @ sim.rotation.T + sim.translation - self.c, axis=1) / self.size
        K = torch.stack([cams.intrinsics(k) for k in range(cams.num_images)]).detach()
        focal = 100 * torch.maximum((K[:, 0] / self.K[:, 0] - 1).abs(), (K[:, 1] / self.K[:, 1] - 1).abs())
        pp = torch.hypot(K[:, 2] - self.K[:, 2], K[:, 3] - self.K[:, 3])
        return {"rotation_deg": float(np.median(rot)), "translation_rel": float(np.median(trans)),
                "focal_pct": float(focal.median()), "pp_px": float(pp.median())}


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
    scene = Scene.load(a.model, a.images, downscale=cfg.data.downscale)
    score = Scorer(scene, Scene.load(a.reference, a.images, downscale=cfg.data.downscale))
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
