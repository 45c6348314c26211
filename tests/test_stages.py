"""posesplat.stages: the stages' order and interface, and the final adjustment's choice of keypoints."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest
import torch

from posesplat import stages
from posesplat.config import apply_overrides, load_config
from posesplat.ba import reprojection_errors, with_cameras
from posesplat.refiner import Refiner
from posesplat.scene import Scene

pytestmark = pytest.mark.slow  # builds refiners on the demo


def _refiner(demo, overrides) -> Refiner:
    cfg = apply_overrides(load_config(None), ["data.downscale=2", "optim.threads=1", "optim.steps=1",
                                              "cameras.warmup=0", "splats.restart_at=[]", "cameras.keypoints=none",
                                              "cameras.final_ba=all", "cameras.final_ba_splat_steps=0"] + overrides)
    return Refiner(Scene.load(demo / "sparse" / "0", demo / "images", downscale=2), cfg)


def test_the_stages_after_the_steps_in_order_each_named_once(demo):
    r = _refiner(demo, [])
    names = [st.name for st in r.stages]
    assert names == ["camera polish", "pose LM", "final adjustment", "splat re-fit"]
    assert r.stage("pose LM") is r.stages[1] and r.polish is r.stages[0]
    with pytest.raises(KeyError, match="no stage 'polish'"):
        r.stage("polish")


def _biased(rec: pycolmap.Reconstruction, shift_px: float) -> pycolmap.Reconstruction:
    """A copy of ``rec`` whose keypoints in every other image are moved ``shift_px`` along x: a
    bias of the kind a keypoint alignment can leave, which bends the poses fitted to them."""
    out = pycolmap.Reconstruction(rec)
    for k, iid in enumerate(sorted(out.reg_image_ids())):
        if k % 2:
            for p in out.image(iid).points2D:
                p.xy = np.asarray(p.xy) + np.array([shift_px, 0.0])
    return out


def _final(demo, keypoints: str):
    """A refiner whose model's keypoints are a biased copy of the input's, as if the keypoint
    stage had adopted them; its cameras after the final adjustment (viewmats, intrinsics) and the
    refiner."""
    r = _refiner(demo, [f"cameras.final_ba_keypoints={keypoints}"])
    r.scene.adopt(_biased(r.scene.reconstruction, 0.8))
    r.initial_ba_report = dict(r.initial_ba_report or {}, keypoints={"adopted": True})
    r.step = r.cfg.optim.steps
    final = r.stage("final adjustment")
    assert final.due(r)
    final.run(r)
    return r.cams.viewmats().detach().clone(), r.cams.camera_intrinsics().detach().clone(), r


def test_the_final_adjustment_on_the_input_keypoints_holds_the_aligned_intrinsics(demo):
    """``final_ba_keypoints: input``: the intrinsics are those the (here biased) adopted keypoints
    give, the poses are re-fitted to the input's own keypoints, so they fit those better than the
    poses fitted to the biased ones."""
    V_a, K_a, ra = _final(demo, "aligned")
    V_i, K_i, ri = _final(demo, "input")
    assert "input_keypoints" in ri.ba_report and "input_keypoints" not in ra.ba_report
    assert torch.equal(K_a, K_i), "an intrinsic moved in the second adjustment"
    assert not torch.equal(V_a, V_i)

    def on_input(r):  # mean reprojection of the input's keypoints under r's cameras, points re-fitted
        rec = with_cameras(r.scene.input_reconstruction, viewmats=r.cams.export_viewmats(),
                           intrinsics=r.cams.export_intrinsics())
        return reprojection_errors(stages.retriangulated(rec))["mean"]

    assert on_input(ri) < 0.9 * on_input(ra), (on_input(ri), on_input(ra))
    rep = ri.ba_report["input_keypoints"]["reprojection_px"]
    assert rep["after"] < rep["before"]


def test_without_adopted_keypoints_the_input_choice_changes_nothing(demo):
    """Where the model's keypoints are the input's (the keypoint stage off, or its keypoints not
    kept), there is no second adjustment: the same cameras, bit for bit."""
    runs = []
    for keypoints in ("aligned", "input"):
        r = _refiner(demo, [f"cameras.final_ba_keypoints={keypoints}"])
        r.step = r.cfg.optim.steps
        r.stage("final adjustment").run(r)
        runs.append((r.cams.viewmats().detach().clone(), r.cams.camera_intrinsics().detach().clone(), r.ba_report))
    assert torch.equal(runs[0][0], runs[1][0]) and torch.equal(runs[0][1], runs[1][1])
    assert "input_keypoints" not in runs[1][2]
