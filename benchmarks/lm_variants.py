#!/usr/bin/env python3
"""Paired comparison of the final camera Levenberg-Marquardt variants; prints JSON.

One posesplat run of a ``benchmarks/sfm_truth.py`` scene (its cached SfM, SIMPLE_RADIAL) with the
final LM off; at the end of its steps (before the gauge is removed), its cameras are saved, and
each variant starts from that same state: no LM, the pose LM with exact Jacobians
(``render_jvp``), the pose LM with central differences, and the joint LM over poses and
intrinsics (``cameras.lm_intrinsics``) at 2 and 5 iterations. Each is scored against the truth
(medians, as sfm_truth). So the variants differ in nothing but the LM.

usage: python benchmarks/lm_variants.py --scene garden [--variants N] [--set key=value ...] [--json F]
(run sfm_truth.py on the scene first: it builds the cache)
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the checkout this script lies in, not another installed copy
sys.path.insert(0, str(ROOT / "benchmarks"))

VARIANTS = [("poses_exact_2", dict(lm_iterations=2, lm_jacobian="exact")),
            ("poses_fd_2", dict(lm_iterations=2, lm_jacobian="differences")),
            ("cameras_2", dict(lm_iterations=2, lm_intrinsics=True)),
            ("cameras_5", dict(lm_iterations=5, lm_intrinsics=True))]


def main(argv=None) -> int:
    import pycolmap
    import torch

    from posesplat.config import apply_overrides, load_config
    from posesplat.environment import describe, print_results
    from posesplat.refiner import Refiner
    from posesplat.scene import Scene, write_refined_model
    from sfm_truth import _scores

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", choices=("garden", "fox", "tiny"), required=True)
    ap.add_argument("--cache", type=Path, default=Path.home() / ".cache" / "posesplat" / "sfm_truth")
    ap.add_argument("--variants", type=int, default=len(VARIANTS), help="how many of the variants, in order")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    folder = a.cache / a.scene
    model, images = folder / "sfm-SIMPLE_RADIAL" / "sparse-input", folder / "images"
    if not model.is_dir():
        raise SystemExit(f"{model}: no cached SfM; run benchmarks/sfm_truth.py --scene {a.scene} first")
    truth = pycolmap.Reconstruction(str(folder / "truth"))
    cfg = apply_overrides(load_config(None), [f"optim.threads={a.threads}", "cameras.lm_iterations=0"] + a.sets)
    scene = Scene.load(model, images, downscale=cfg.data.downscale, min_long_side=cfg.data.min_long_side)
    cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, downscale=scene.downscale))
    r = Refiner(scene, cfg)
    doc = {"benchmark": "lm_variants", "scene": a.scene, "sets": a.sets, "variants": {}}

    def score(name: str, extra: dict) -> None:
        with torch.no_grad(), tempfile.TemporaryDirectory() as d:
            V, K = r.cams.viewmats(), r.cams.camera_intrinsics()
            vm = {im.image_id: V[k].numpy() for k, im in enumerate(scene.images)}
            ki = {cid: tuple(float(v) for v in K[k]) for k, cid in enumerate(sorted(scene.cameras))}
            write_refined_model(scene, vm, ki, Path(d) / "m", fmt=scene.model_format)
            s = _scores(pycolmap.Reconstruction(str(Path(d) / "m")), truth)
        doc["variants"][name] = dict(s, **extra)
        print(name, json.dumps(doc["variants"][name]), file=sys.stderr, flush=True)

    class Done(Exception):
        pass

    def variants(train_s: float):  # in place of Refiner.finish: the state at the end of the steps
        state = copy.deepcopy(r.cams.state_dict())
        score("no_lm", {"train_s": train_s})
        for name, changes in VARIANTS[:a.variants]:
            r.cams.load_state_dict(state)
            r.cfg = dataclasses.replace(cfg, cameras=dataclasses.replace(cfg.cameras, **changes))
            t0 = time.perf_counter()
            lm = r.stage("pose LM")
            (lm.cameras if changes.get("lm_intrinsics") else lm.poses)(r)
            score(name, {"lm_s": time.perf_counter() - t0})
        raise Done

    r.finish = variants
    try:
        r.run()
    except Done:
        pass
    doc["environment"] = describe(a.threads)
    print_results(doc, a.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
