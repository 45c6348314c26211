"""benchmarks/convergence.py scores a run's cameras as `refine-cameras eval` does."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from benchmark_scripts import load_benchmark
from posesplat.cameras import CameraParams
from posesplat.metrics import pose_errors
from posesplat.scene import Scene, load_model



def _module():
    return load_benchmark("convergence")


def test_scorer_agrees_with_eval(demo):
    """The demo's noisy SfM model against its true cameras: the in-run scorer (tensors, every
    image's own intrinsics) gives the medians `pose_errors` gives on the written models."""
    conv = _module()
    scene = Scene.load(demo / "sparse" / "0", demo / "images")
    score = conv.Scorer(scene, Scene.load(demo / "reference" / "0", demo / "images"))
    got = score(SimpleNamespace(cams=CameraParams.from_scene(scene)))
    want = pose_errors(load_model(demo / "sparse" / "0")[0], load_model(demo / "reference" / "0")[0])
    for k in ("rotation_deg", "translation_rel", "focal_pct", "pp_px"):
        assert want[k]["median"] > 0, k
        assert got[k] == pytest.approx(want[k]["median"], rel=1e-6, abs=1e-9), k
    assert [got["pp_dx_px"], got["pp_dy_px"]] == pytest.approx(want["pp_offset_px"], rel=1e-6, abs=1e-9)


def test_scorer_is_zero_on_the_reference_and_moves_with_a_camera(demo):
    conv = _module()
    ref = Scene.load(demo / "reference" / "0", demo / "images")
    score = conv.Scorer(ref, ref)
    cams = CameraParams.from_scene(ref)
    zero = score(SimpleNamespace(cams=cams))
    assert all(abs(v) < 1e-6 for v in zero.values()), zero
    with torch.no_grad():
        cams.log_focal_delta += 0.01  # +1 % focal on every camera
    moved = score(SimpleNamespace(cams=cams))
    assert moved["focal_pct"] == pytest.approx(100 * (torch.e ** 0.01 - 1), rel=1e-6)
    assert moved["pp_dx_px"] == pytest.approx(0.0, abs=1e-6)
    with torch.no_grad():  # the principal point 3 px left and 2 px down (units of W, H) on every camera
        cams.pp_delta += torch.tensor([-3.0, 2.0], dtype=torch.float64) / torch.tensor(
            [[c.width, c.height] for c in ref.cameras.values()], dtype=torch.float64) / cams.pp_unit
    moved = score(SimpleNamespace(cams=cams))
    assert (moved["pp_dx_px"], moved["pp_dy_px"]) == pytest.approx((-3.0, 2.0), abs=1e-6)
    assert moved["pp_px"] == pytest.approx(13 ** 0.5, abs=1e-6)
