#!/usr/bin/env python3
"""Where the photometric objective puts the intrinsics when the splats and poses are the truth.

The scenes of ``benchmarks/sfm_truth.py`` are photographed from known splats, so the objective can
be probed without any fit: the true splats, the true poses, the photos at the working size
(area-downsampled, as ``Scene`` does), the refiner's loss (``0.8 L1 + 0.2 (1 - SSIM)``, or L2),
its gradient with respect to (fx, fy, cx, cy) at the true intrinsics and one Newton step from a
central-difference Hessian of that gradient. A renderer that forms images as the photos were formed
gives a step of 0; the step (full-resolution pixels) is the bias the renderer itself puts into the
intrinsics. Prints JSON.

usage: python benchmarks/photometric_bias.py [--scene garden|tiny] [--downscale 1 2 4] [--views 12]
           [--loss l1ssim l2] [--modes classic antialiased] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the checkout this script lies in, not another installed copy

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from posesplat.environment import describe, print_results  # noqa: E402
from posesplat.render import render  # noqa: E402
from posesplat.ssim import ssim_map  # noqa: E402
from posesplat.truth import garden_scene, tiny_scene, write_photos  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
STEP = (0.5, 0.5, 0.25, 0.25)  # central-difference steps of fx, fy, cx, cy (px)


def newton_step(scene, photos: dict, ds: int, loss: str, antialiased: bool) -> dict:
    W, H = scene.width // ds, scene.height // ds
    args = [a.detach() for a in scene.splats.render_args()]
    bg = torch.tensor(scene.background, dtype=torch.float32)

    def grad(K_full: torch.Tensor):
        K = K_full.clone().requires_grad_(True)
        total = 0.0
        for i, target in photos.items():
            img = render(*args, torch.from_numpy(scene.poses[i]).float(), (K / ds).float(), W, H, bg,
                         sh_degree=scene.splats.sh_degree, antialiased=antialiased).image
            if loss == "l1ssim":
                value = 0.8 * (img - target).abs().mean() + 0.2 * (1 - ssim_map(img, target).mean())
            else:
                value = ((img - target) ** 2).mean()
            value.backward()
            total += float(value.detach())
        return K.grad / len(photos), total / len(photos)

    K0 = torch.tensor(scene.K, dtype=torch.float64)
    g0, loss0 = grad(K0)
    Hm = torch.zeros(4, 4, dtype=torch.float64)
    for j, h in enumerate(STEP):
        e = torch.zeros(4, dtype=torch.float64)
        e[j] = h
        Hm[:, j] = (grad(K0 + e)[0] - grad(K0 - e)[0]) / (2 * h)
    Hm = 0.5 * (Hm + Hm.T)
    step = -torch.linalg.solve(Hm, g0)
    return {"downscale": ds, "size": [W, H], "loss": loss, "antialiased": antialiased, "loss_at_truth": loss0,
            "newton_step_px": dict(zip(("fx", "fy", "cx", "cy"), (round(float(v), 4) for v in step))),
            "hessian_eigenvalues": [float(v) for v in torch.linalg.eigvalsh(Hm)]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="garden", choices=("garden", "tiny"))
    ap.add_argument("--cache", type=Path, default=Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
                    / "posesplat" / "sfm_truth")
    ap.add_argument("--downscale", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--loss", nargs="+", default=["l1ssim", "l2"], choices=("l1ssim", "l2"))
    ap.add_argument("--modes", nargs="+", default=["classic", "antialiased"], choices=("classic", "antialiased"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    import posesplat

    posesplat.set_num_threads(a.threads)
    torch.set_num_threads(a.threads)
    scene = garden_scene(DATA / "garden" / "test_garden.npz") if a.scene == "garden" else tiny_scene()
    folder = a.cache / a.scene / "images"
    if not folder.is_dir():  # the photos of benchmarks/sfm_truth.py (the same function makes them)
        write_photos(scene, folder)
    views = np.linspace(0, len(scene.poses) - 1, a.views).round().astype(int)
    rows = []
    t0 = time.perf_counter()
    for ds in a.downscale:
        photos = {}
        for i in views:
            im = cv2.cvtColor(cv2.imread(str(folder / scene.image_name(i))), cv2.COLOR_BGR2RGB).astype(np.float32) / 255
            if ds > 1:
                im = cv2.resize(im, (scene.width // ds, scene.height // ds), interpolation=cv2.INTER_AREA)
            photos[int(i)] = torch.from_numpy(np.ascontiguousarray(im))
        for mode in a.modes:
            for loss in a.loss:
                rows.append(newton_step(scene, photos, ds, loss, mode == "antialiased"))
                print(json.dumps(rows[-1]), file=sys.stderr)
    doc = {"benchmark": "photometric_bias", "scene": a.scene, "views": [int(v) for v in views],
           "true_camera": list(scene.K), "results": rows, "environment": describe(a.threads),
           "total_s": time.perf_counter() - t0}
    print_results(doc, a.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
