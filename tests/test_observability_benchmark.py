"""benchmarks/observability.py's tracks-only baseline: a bundle adjustment of a perturbed model on
its own tracks recovers the cameras where the tracks pin them, and not the principal point it holds."""

from __future__ import annotations

import pytest

from benchmark_scripts import load_benchmark
from posesplat.demo import make_demo
from posesplat.metrics import perturb
from posesplat.scene import load_model


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    return load_model(make_demo(tmp_path_factory.mktemp("obs") / "demo") / "reference" / "0")[0]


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
