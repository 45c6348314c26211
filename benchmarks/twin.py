#!/usr/bin/env python3
"""A synthetic twin of a refined scene: photos rendered from its splats, so its cameras are exact.

Against a real SfM reference, a camera-recovery benchmark cannot tell the method's error from the
reference's. The twin removes the second: it takes a ``refine-cameras`` output (``sparse/0`` and
``splats.ply``), renders every image from those splats with those cameras at full resolution, and
writes them beside a copy of the model whose cameras are PINHOLE (the output's fx, fy, cx, cy; no
distortion), its keypoints undistorted to match, its points3D and tracks unchanged. Perturb the
twin's model, refine it, and score it against the twin's model: the errors are then the method's
alone.

usage: python benchmarks/twin.py RUN_OUTPUT OUT [--background R G B]
e.g.   refine-cameras ../shared/data/fox/sparse/0 --images ../shared/data/fox/images --out /tmp/fox-run
       python benchmarks/twin.py /tmp/fox-run /tmp/fox-twin
       refine-cameras perturb /tmp/fox-twin/sparse/0 --out /tmp/twin-p0 --rot-deg 1 --trans 0.01 \
           --focal 0.03 --pp 10 --seed 0
       refine-cameras /tmp/twin-p0 --images /tmp/fox-twin/images --out /tmp/twin-r0
       refine-cameras eval /tmp/twin-r0/sparse/0 /tmp/fox-twin/sparse/0
Renders are 8-bit PNG, written at the model's image size (1080x1920 for fox: ~3 s an image here).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import torch

from posesplat.gaussians import load_ply
from posesplat.render import render, set_num_threads
from posesplat.scene import image_pose, load_model, pinhole_intrinsics


def pinhole_copy(rec: pycolmap.Reconstruction) -> None:
    """Replace every camera of ``rec`` in place by the PINHOLE camera with its fx, fy, cx, cy; the
    keypoints move with it (undistorted), so the tracks fit the twin's cameras as they fit the input's."""
    for cid, cam in list(rec.cameras.items()):
        fx, fy, cx, cy = pinhole_intrinsics(cam)
        for im in rec.images.values():
            if im.camera_id != cid or len(im.points2D) == 0:
                continue
            ray = cam.cam_from_img(np.array([p.xy for p in im.points2D], dtype=np.float64))
            for p, (x, y) in zip(im.points2D, ray):
                p.xy = np.array([fx * x + cx, fy * y + cy])
        cam.model = pycolmap.CameraModelId.PINHOLE
        cam.params = np.array([fx, fy, cx, cy], dtype=np.float64)
        rec.cameras[cid] = cam


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="a refine-cameras output folder (sparse/0, splats.ply)")
    ap.add_argument("out", help="the twin's folder (images/, sparse/0); must not exist")
    ap.add_argument("--background", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("R", "G", "B"))
    ap.add_argument("--threads", type=int, default=0)
    a = ap.parse_args(argv)
    run, out = Path(a.run), Path(a.out)
    if out.exists():
        sys.exit(f"twin: {out} exists; give a new folder")
    rec, _ = load_model(run / "sparse" / "0")
    pinhole_copy(rec)
    splats = load_ply(run / "splats.ply")
    set_num_threads(a.threads or torch.get_num_threads())
    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "images").mkdir(parents=True)
    (tmp / "sparse" / "0").mkdir(parents=True)
    bg = torch.tensor(a.background, dtype=torch.float32)
    t0 = time.perf_counter()
    with torch.no_grad():
        for iid in sorted(rec.images):
            im = rec.images[iid]
            cam = rec.cameras[im.camera_id]
            T = torch.from_numpy(image_pose(rec, iid)).float()
            K = torch.tensor(cam.params[:4], dtype=torch.float32)
            img = render(*splats.render_args(), T, K, cam.width, cam.height, bg,
                         sh_degree=splats.sh_degree).image
            rgb8 = (img.clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)
            path = tmp / "images" / im.name
            path.parent.mkdir(parents=True, exist_ok=True)
            if not cv2.imwrite(str(path.with_suffix(".png")), cv2.cvtColor(rgb8, cv2.COLOR_RGB2BGR)):
                sys.exit(f"twin: could not write {path.with_suffix('.png')}")
            im.name = str(Path(im.name).with_suffix(".png"))
    rec.write_binary(str(tmp / "sparse" / "0"))
    shutil.move(str(tmp), str(out))
    print(json.dumps({"images": len(rec.images), "gaussians": len(splats), "render_s": round(time.perf_counter() - t0, 1),
                      "out": str(out)}))


if __name__ == "__main__":
    main()
