#!/usr/bin/env python3
"""Are a camera's photometric errors held by splats that saw it? A cross-fit on sfm_truth's scenes.

The default's initial adjustment (keypoints aligned, then the tracks' bundle adjustment) places the
cameras of the scene's SfM model. Splats are then grown on the images of even rank (by name) with
every camera held, and each image of odd rank, which those splats never saw, gets its pose fitted
against them by the pose LM stage (exact Jacobians, the splats held). If the odd images' errors
against the truth fall, the photos outvote each camera's own error once the splats are not fitted
to it; if they stay, the error is one the neighbouring images share (docs/accuracy.md, 2026-12-22).

The scene and its SfM come from benchmarks/sfm_truth.py's cache (built there if missing). Prints
one JSON object: median rotation (deg) and translation (x scene size) errors of each half before
and after, the splat count and the time.

usage: python benchmarks/cross_fit.py --scene fox [--steps 3000] [--lm-iterations 5] [--threads 2]
           [--set key=value ...] [--json out.json]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the checkout this script lies in, not another installed copy
sys.path.insert(0, str(Path(__file__).resolve().parent))  # sfm_truth's scene cache

import pycolmap  # noqa: E402
import torch  # noqa: E402
from sfm_truth import build_scene, sfm_model  # noqa: E402

from posesplat.ba import with_cameras  # noqa: E402
from posesplat.config import apply_overrides, load_config  # noqa: E402
from posesplat.environment import describe, print_results  # noqa: E402
from posesplat.metrics import pose_errors  # noqa: E402
from posesplat.refiner import Refiner  # noqa: E402
from posesplat.scene import Scene  # noqa: E402
from posesplat.stages import CameraLM  # noqa: E402

# the splats grow with every camera held (the warm-up past the end), never restarted, no tracks
HELD = ["splats.restart_at=[]", "cameras.final_ba=none", "cameras.track_weight=0", "cameras.warmup=1000000",
        "rerun.enabled=false", "run.checkpoint_every=0"]


def _halves_errors(rec: pycolmap.Reconstruction, truth: pycolmap.Reconstruction, names: list[str],
                   halves: dict[str, list[int]]) -> dict:
    """Median errors of each half, each aligned to the truth on its own images (so that the held-out
    half's moves cannot shift the trained half's figures)."""
    out = {}
    for half, idx in halves.items():
        keep = {names[i] for i in idx}
        ref = pycolmap.Reconstruction(truth)
        for image_id in list(ref.reg_image_ids()):
            if ref.image(image_id).name not in keep:
                ref.deregister_frame(ref.image(image_id).frame_id)
        e = pose_errors(rec, ref)
        out[half] = {k: e[k]["median"] for k in ("rotation_deg", "translation_rel")}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default="fox", choices=("fox", "garden", "tiny"))
    ap.add_argument("--cache", type=Path, default=Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
                    / "posesplat" / "sfm_truth")
    ap.add_argument("--variant", default="SIMPLE_RADIAL")
    ap.add_argument("--steps", type=int, default=3000, help="splat steps on the even half")
    ap.add_argument("--lm-iterations", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--set", action="append", default=[], dest="sets", metavar="KEY=VALUE")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    t_start = time.perf_counter()
    _, folder = build_scene(a.scene, a.cache)
    model = sfm_model(folder, a.variant)
    truth = pycolmap.Reconstruction(str(folder / "truth"))
    densify_until = max(1, int(0.83 * a.steps))  # the default's 2500 of 3000
    cfg = apply_overrides(load_config(None), HELD + [f"optim.steps={a.steps}", f"optim.threads={a.threads}",
                                                     f"cameras.lm_iterations={a.lm_iterations}",
                                                     f"splats.densify_from={min(200, densify_until)}",
                                                     f"splats.densify_until={densify_until}"] + a.sets)
    scene = Scene.load(model, folder / "images", downscale=cfg.data.downscale, min_long_side=cfg.data.min_long_side)
    r = Refiner(scene, cfg)  # runs the initial adjustment: the cameras start at the tracks'
    names = [im.name for im in scene.images]
    order = sorted(range(len(names)), key=lambda i: names[i])
    halves = {"trained": order[0::2], "held_out": order[1::2]}

    def model_now():
        return with_cameras(scene.reconstruction, viewmats=r.cams.export_viewmats(),
                            intrinsics=r.cams.export_intrinsics())

    before = _halves_errors(model_now(), truth, names, halves)
    gen = torch.Generator().manual_seed(cfg.optim.seed)
    queue: list[int] = []
    for step in range(a.steps):
        if not queue:
            queue = [halves["trained"][k] for k in torch.randperm(len(halves["trained"]), generator=gen).tolist()]
        r.step = step
        r.train_step(step, queue.pop())
    t_fit = time.perf_counter()
    r.cams.set_fixed_images(halves["trained"])  # the pose LM stage then fits the held-out half alone
    CameraLM().poses(r)
    after = _halves_errors(model_now(), truth, names, halves)
    doc = {"benchmark": "cross_fit", "scene": a.scene, "variant": a.variant, "steps": a.steps,
           "lm_iterations": a.lm_iterations, "sets": a.sets, "images": len(names),
           "before": before, "after": after, "gaussians": len(r.splats),
           "lm_s": time.perf_counter() - t_fit, "total_s": time.perf_counter() - t_start,
           "environment": describe(a.threads)}
    print_results(doc, a.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
