"""benchmarks/twin.py renders a run's splats with its cameras: on the demo's true splats and
cameras (given as a SIMPLE_RADIAL camera) it gives back the demo's own photos, and the keypoints
follow the distortion that the twin drops."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
import torch

from benchmark_scripts import load_benchmark
from posesplat.demo import TRUE_K, demo_splats, make_demo
from posesplat.gaussians import Splats, rgb_to_sh0, save_ply
from posesplat.scene import image_pose, load_model

K1 = 0.05  # radial distortion of the run's camera: the twin's photos are pinhole all the same


def _module():
    return load_benchmark("twin")


def _run_folder(demo: Path, run: Path) -> None:
    """A refine-cameras-like output: the demo's true model (camera as SIMPLE_RADIAL with k = K1) and
    its ground-truth splats as a degree-0 PLY."""
    rec, _ = load_model(demo / "reference" / "0")
    for cid, cam in list(rec.cameras.items()):
        fx, _, cx, cy = cam.params
        cam.model = pycolmap.CameraModelId.SIMPLE_RADIAL
        cam.params = np.array([fx, cx, cy, K1])
        rec.cameras[cid] = cam
    (run / "sparse" / "0").mkdir(parents=True)
    rec.write_binary(str(run / "sparse" / "0"))
    g = {k: torch.from_numpy(v) for k, v in demo_splats(0).items()}
    n = len(g["means"])
    save_ply(Splats(g["means"], g["scales"].log(), g["quats"], torch.logit(g["opacities"]),
                    rgb_to_sh0(g["colors"])[:, None], torch.zeros(n, 0, 3)), run / "splats.ply")


def test_twin_renders_the_demo_photos(tmp_path):
    demo = make_demo(tmp_path / "demo")
    _run_folder(demo, tmp_path / "run")
    twin = tmp_path / "twin"
    _module().main([str(tmp_path / "run"), str(twin), "--background", "0.55", "0.62", "0.7"])
    rec, _ = load_model(twin / "sparse" / "0")
    ref, _ = load_model(demo / "reference" / "0")
    (cam,) = rec.cameras.values()
    assert cam.model == pycolmap.CameraModelId.PINHOLE
    np.testing.assert_allclose(cam.params, TRUE_K, rtol=0, atol=1e-9)
    assert sorted(im.name for im in rec.images.values()) == sorted(im.name for im in ref.images.values())
    for iid, im in rec.images.items():
        np.testing.assert_allclose(image_pose(rec, iid), image_pose(ref, iid), atol=1e-12)
        got = cv2.imread(str(twin / "images" / im.name)).astype(int)
        want = cv2.imread(str(demo / "images" / im.name)).astype(int)
        assert got.shape == want.shape
        assert np.abs(got - want).max() <= 1, im.name  # 8-bit rounding of two float paths
    assert len(rec.points3D) == len(ref.points3D)
    run, _ = load_model(tmp_path / "run" / "sparse" / "0")
    (dist,) = run.cameras.values()
    fx, fy, cx, cy = TRUE_K
    moved = 0.0
    for iid, im in rec.images.items():
        xy = np.array([p.xy for p in im.points2D])
        back = dist.img_from_cam(np.stack([(xy[:, 0] - cx) / fx, (xy[:, 1] - cy) / fy, np.ones(len(xy))], 1))
        orig = np.array([p.xy for p in run.images[iid].points2D])
        np.testing.assert_allclose(back, orig, atol=1e-6)  # distorted again: the run's keypoints
        moved = max(moved, float(np.abs(xy - orig).max()))
    assert moved > 1.0  # k = 0.05 moves the corner keypoints by pixels: the test sees a no-op


def test_twin_refuses_an_existing_folder(tmp_path):
    (tmp_path / "twin").mkdir()
    with pytest.raises(SystemExit, match="exists"):
        _module().main([str(tmp_path / "run"), str(tmp_path / "twin")])
