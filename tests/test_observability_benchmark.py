"""benchmarks/observability.py's tracks-only baseline: a bundle adjustment of a perturbed model on
its own tracks recovers the cameras where the tracks pin them, and not the principal point it holds."""

from __future__ import annotations

import pytest

from benchmark_scripts import load_benchmark
from posesplat.perturbation import perturb
from posesplat.scene import load_model


@pytest.fixture(scope="module")
def reference(demo):
    return load_model(demo / "reference" / "0")[0]


def test_tracks_only_recovers_poses_and_focal(reference):
    out = load_benchmark("observability").tracks_only(
        perturb(reference, rot_deg=1, trans=0.01, focal=0.03, seed=0), reference)
    held = out["pp_held"]  # the principal point is exact here: the tracks pin the rest
    assert held["rotation_deg"] < 0.1 and held["focal_pct"] < 0.1 and held["translation_rel"] < 0.002
    assert held["pp_px"] == pytest.approx(0.0, abs=1e-9)
    assert held["reprojection_px"] < 0.5  # the demo's keypoints carry ~0.3 px of noise


def test_held_principal_point_drags_the_rotations(reference):
    out = load_benchmark("observability").tracks_only(
        perturb(reference, rot_deg=1, trans=0.01, focal=0.03, pp=8, seed=0), reference)
    assert out["pp_held"]["pp_px"] == pytest.approx(8.0, abs=1e-6)
    assert out["pp_held"]["rotation_deg"] > 0.5  # every camera turns to make up for it
    # freed, the demo's two rings of views pin the principal point and the rotations follow
    assert out["pp_free"]["pp_px"] < 1.0 and out["pp_free"]["rotation_deg"] < 0.2


def test_pp_signal_is_what_a_turn_does_beyond_a_shift_and_nothing_without_distortion(reference):
    """The turn field against a real turn of the demo's camera by pp / fx about its y axis: the
    part of the map that no pinhole change absorbs is the same to first order; undistorting a camera
    without distortion about other intrinsics leaves nothing."""
    import numpy as np

    bench = load_benchmark("observability")
    cam = reference.camera(1)
    out = bench.pp_signal(cam, pp=2.0)
    fx, fy, cx, cy = cam.params[:4]
    xs, ys = np.meshgrid(np.linspace(0.02, 0.98, 28) * cam.width, np.linspace(0.02, 0.98, 48) * cam.height)
    p = np.c_[xs.ravel(), ys.ravel()]
    rays = np.c_[(p[:, 0] - cx) / fx, (p[:, 1] - cy) / fy, np.ones(len(p))]
    e = 2.0 / fx
    R = np.array([[np.cos(e), 0, np.sin(e)], [0, 1, 0], [-np.sin(e), 0, np.cos(e)]])
    q = rays @ R.T
    turned = np.c_[fx * q[:, 0] / q[:, 2] + cx, fy * q[:, 1] / q[:, 2] + cy]
    real = bench._beyond_pinhole(p, turned)
    assert real["rms_px"] > 0.05, "the demo's field of view is too narrow for the test to see anything"
    assert out["turn_for_pp_2px"]["rms_px"] == pytest.approx(real["rms_px"], rel=0.05)
    assert bench.pp_signal(cam, pp=4.0)["turn_for_pp_4px"]["rms_px"] == pytest.approx(
        2 * out["turn_for_pp_2px"]["rms_px"], rel=1e-3)
    for key in ("undistorted_about_pp_10px_off_x", "undistorted_about_focal_3pct_off"):
        assert out[key]["max_px"] < 1e-6, key
    import pycolmap

    radial = pycolmap.Camera(model="OPENCV", width=cam.width, height=cam.height,
                             params=[fx, fy, cx, cy, 0.05, 0.0, 0.0, 0.0], camera_id=1)
    assert bench.pp_signal(radial)["undistorted_about_focal_3pct_off"]["rms_px"] > 0.01
