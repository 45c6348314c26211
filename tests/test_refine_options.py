"""Refiner options that change what moves when."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import demo_scene_dir

from posesplat.config import apply_overrides, load_config
from posesplat.io import with_own_cameras
from posesplat.refiner import Refiner
from posesplat.scene import Scene
from posesplat.stages import camera_jacobian

pytestmark = pytest.mark.slow  # runs the refiner or subprocesses: pytest -m "not slow" leaves it out


_demo_dir = demo_scene_dir  # the session's shared demo folder (tests/conftest.py)


def test_hold_means_until_keeps_the_splat_centres_then_lets_them_go(tmp_path_factory):
    demo = _demo_dir(tmp_path_factory)
    cfg = apply_overrides(load_config(None), ["splats.hold_means_until=4", "splats.densify_from=1000",
                                              "splats.densify_until=1000", "cameras.warmup=0", "data.downscale=4",
                                              "optim.threads=1"])
    r = Refiner(Scene.load(demo / "sparse" / "0", demo / "images", downscale=4), cfg)
    start = r.splats.means.detach().clone()
    colours = r.splats.sh0.detach().clone()
    for step in range(4):
        r.train_step(step, step)
    assert torch.equal(r.splats.means.detach(), start), "the centres moved while held"
    assert not torch.equal(r.splats.sh0.detach(), colours), "nothing else trained either"
    r.train_step(4, 4)
    r.train_step(5, 5)
    assert not torch.equal(r.splats.means.detach(), start), "the centres stayed held after the step"


def test_init_scale_seeds_and_restarts_the_splats_that_much_smaller(tmp_path_factory):
    demo = _demo_dir(tmp_path_factory)
    scene = Scene.load(demo / "sparse" / "0", demo / "images", downscale=4)
    over = ["data.downscale=4", "optim.threads=1"]
    base = Refiner(scene, apply_overrides(load_config(None), over))
    small = Refiner(scene, apply_overrides(load_config(None), over + ["splats.init_scale=0.25"]))
    want = base.splats.scales.detach() * 0.25
    assert torch.allclose(small.splats.scales.detach(), want, rtol=1e-6)
    small.restart_splats()
    assert torch.allclose(small.splats.scales.detach(), want, rtol=1e-6), "a restart seeds at the kNN size again"


def _demo_refiner(tmp_path_factory, overrides):
    demo = _demo_dir(tmp_path_factory)
    cfg = apply_overrides(load_config(None), ["data.downscale=2", "optim.threads=1", "splats.densify_from=1000",
                                              "splats.densify_until=1000", "optim.coarse_to_fine=[1]"] + overrides)
    return Refiner(Scene.load(demo / "sparse" / "0", demo / "images", downscale=2), cfg)


def test_camera_polish_moves_only_the_cameras_and_lowers_the_loss(tmp_path_factory):
    r = _demo_refiner(tmp_path_factory, ["cameras.warmup=0", "cameras.polish_epochs=2"])
    for step in range(40):
        r.train_step(step, step % len(r.scene))
    splats = {k: v.detach().clone() for k, v in r.splats.params().items()}
    background = r.background.detach().clone()
    cams = [p.detach().clone() for p in r.cams.parameters()]
    before = r.evaluate()["loss"]
    r.polish.run_at(r, 40)
    assert all(torch.equal(v, splats[k]) for k, v in r.splats.params().items()), "the splats moved"
    assert torch.equal(r.background.detach(), background)
    assert all(not torch.equal(p, q) for p, q in zip(r.cams.parameters(), cams)), "a camera group stayed"
    assert all(p.requires_grad for p in r.splats.parameters()), "the splats stayed frozen"
    after = r.evaluate()["loss"]
    assert after < before, (before, after)


def test_camera_polish_runs_every_n_steps_after_the_warmup_and_at_the_end(tmp_path_factory, monkeypatch):
    r = _demo_refiner(tmp_path_factory, ["cameras.warmup=5", "cameras.polish_every=4", "optim.steps=15",
                                         "cameras.polish_epochs=1", "rerun.enabled=false"])
    calls = []
    monkeypatch.setattr(r.polish, "run_at", lambda r_, step: calls.append(step))
    r.run()
    assert calls == [9, 13, 15]


def test_camera_polish_of_poses_only_holds_the_intrinsics(tmp_path_factory):
    r = _demo_refiner(tmp_path_factory, ["cameras.warmup=0", "cameras.polish_epochs=1",
                                         "cameras.polish_intrinsics=false"])
    for step in range(10):
        r.train_step(step, step % len(r.scene))
    K = r.cams.camera_intrinsics().detach().clone()
    V = r.cams.viewmats().detach().clone()
    r.polish.run_at(r, 10)
    assert torch.equal(r.cams.camera_intrinsics().detach(), K)
    assert not torch.equal(r.cams.viewmats().detach(), V)


def _resumed_ends_as_whole(tmp_path_factory, over, stop_after, make=None):
    """Run ``over`` whole; run it again stopped after step ``stop_after`` and resumed from the
    checkpoint's state; assert both end with the same bits. Returns the whole run's result.
    ``make(tmp_path_factory, overrides)`` builds each Refiner (default: on the demo)."""
    from posesplat.refiner import Interrupted

    make = make or _demo_refiner
    whole = make(tmp_path_factory, over).run()
    first = make(tmp_path_factory, over)
    saved = {}

    def stop(r, info):
        if info["step"] + 1 == stop_after:
            r.request_stop()

    first.on_step = stop
    with pytest.raises(Interrupted):
        first.run(checkpoint=lambda r: saved.update(state=r.state_dict()))
    assert saved["state"]["step"] == stop_after
    second = make(tmp_path_factory, over)
    second.load_state_dict(saved["state"])
    resumed = second.run()
    assert all(np.array_equal(whole.viewmats[k], resumed.viewmats[k]) for k in whole.viewmats)
    assert whole.intrinsics == resumed.intrinsics
    assert torch.equal(whole.splats.means, resumed.splats.means)
    return whole


@pytest.mark.parametrize("stop_after", [14, 17])
def test_a_resumed_run_with_camera_polish_ends_bit_for_bit_as_an_uninterrupted_one(tmp_path_factory, stop_after):
    """Polishes at steps 11, 17, 23, 29 and the end (then the pose LM); stopped after step 14, or
    right before the polish of step 17, then resumed from the checkpoint's state."""
    over = ["cameras.warmup=5", "cameras.polish_every=6", "cameras.polish_epochs=1", "optim.steps=30",
            "rerun.enabled=false", "cameras.final_ba=none"]
    whole = _resumed_ends_as_whole(tmp_path_factory, over, stop_after)
    assert whole.report["time_s"]["camera_polish"] > 0 and whole.report["time_s"]["camera_lm"] > 0


@pytest.mark.parametrize("jacobian", ["exact", "differences"])
def test_pose_lm_moves_only_the_free_poses_and_brings_a_knocked_pose_back(tmp_path_factory, monkeypatch, jacobian):
    """Image 0's target is rendered from the trained splats at its trained pose, so that pose is
    the exact optimum; knocked off it by ~2 px of motion, LM must come back to it."""
    r = _demo_refiner(tmp_path_factory, ["cameras.warmup=0", "cameras.lm_iterations=4",
                                         f"cameras.lm_jacobian={jacobian}"])
    for step in range(60):
        r.train_step(step, step % len(r.scene))
    r.cams.set_fixed_images([1])
    trained = r.cams.pose_delta.detach().clone()
    with torch.no_grad():
        exact = r.render_view(0, 1)[2].detach().clone()
    real_target = r.target_image
    monkeypatch.setattr(r, "target_image", lambda i, f: exact if (i, f) == (0, 1) else real_target(i, f))
    knock = torch.tensor([1.0, -1.0, 0.5, 1.0, 1.0, -0.5], dtype=torch.float64)  # units: ~px of motion
    with torch.no_grad():
        r.cams.pose_delta[0] += knock
    splats = {k: v.detach().clone() for k, v in r.splats.params().items()}
    K = r.cams.camera_intrinsics().detach().clone()
    V1 = r.cams.viewmats()[1].detach().clone()
    r.stage("pose LM").poses(r)
    assert all(torch.equal(v, splats[k]) for k, v in r.splats.params().items()), "the splats moved"
    assert torch.equal(r.cams.camera_intrinsics().detach(), K), "the intrinsics moved"
    assert torch.equal(r.cams.viewmats()[1].detach(), V1), "a fixed image moved"
    assert len(r.lm_costs) == len(r.scene) - 1
    assert all(after <= before for before, after in r.lm_costs)
    back = float(torch.linalg.norm(r.cams.pose_delta[0].detach() - trained[0]))
    assert back < 0.05 * float(torch.linalg.norm(knock)), back
    assert r.lm_costs[0][1] < 0.01 * r.lm_costs[0][0], r.lm_costs[0]


def test_camera_lm_brings_knocked_intrinsics_and_poses_back(tmp_path_factory, monkeypatch):
    """Every target rendered from the trained splats at the trained cameras, so those are the
    exact optimum; the joint LM (cameras.lm_intrinsics) must undo a knock of the focal length,
    the principal point and every pose, and leave the splats alone."""
    r = _demo_refiner(tmp_path_factory, ["cameras.warmup=0", "cameras.lm_iterations=6", "cameras.lm_intrinsics=true"])
    for step in range(60):
        r.train_step(step, step % len(r.scene))
    with torch.no_grad():
        exact = [r.render_view(i, 1)[2].detach().clone() for i in range(len(r.scene))]
    monkeypatch.setattr(r, "target_image", lambda i, f: exact[i] if f == 1 else None)
    poses, K = r.cams.pose_delta.detach().clone(), r.cams.camera_intrinsics().detach().clone()
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        r.cams.pose_delta += 0.5 * torch.randn(r.cams.pose_delta.shape, generator=g, dtype=torch.float64)
        r.cams.log_focal_delta += 0.004 / r.cams.focal_unit  # +0.4 %
        r.cams.pp_delta += torch.tensor([1.5, -1.0], dtype=torch.float64) / r.cams.sizes[0] / r.cams.pp_unit
    knocked = r.cams.camera_intrinsics().detach().clone()
    splats = {k: v.detach().clone() for k, v in r.splats.params().items()}
    r.stage("pose LM").cameras(r)
    assert all(torch.equal(v, splats[k]) for k, v in r.splats.params().items()), "the splats moved"
    got = r.cams.camera_intrinsics().detach()
    assert float((got - K).abs().max()) < 0.1 * float((knocked - K).abs().max()), (K, knocked, got)
    assert float((r.cams.pose_delta.detach() - poses).abs().max()) < 0.05
    before, after = r.lm_costs[0]
    assert after < 0.01 * before


def test_pose_lm_exact_jacobian_agrees_with_the_lm_central_differences(tmp_path_factory):
    """The LM's exact Jacobian (render_jvp through the pose parametrisation and the exposure)
    against the central differences it replaces (half a conditioned pixel). They are not the same
    thing: a Gaussian ends at alpha 1/255, and a finite step sees that edge move, which the
    derivative of the smooth part does not; on the demo the two differ by 10-20 % per column
    (0.5-0.8 with a step of 0.01, where the edges dominate). An exposure gain of 0.6 that the
    Jacobian forgot would put every gradient ratio near 1.7."""
    r = _demo_refiner(tmp_path_factory, ["cameras.warmup=0", "optim.exposure=true"])
    for step in range(30):
        r.train_step(step, step % len(r.scene))
    index = 2
    with torch.no_grad():
        r.exposure[index, :, :3] -= 0.4 * torch.eye(3)
        target = r.target_image(index, 1)
        weights = r.loss_weights(index, 1, target)
        J = camera_jacobian(r, index, target, weights).double()
        x0 = r.cams.pose_delta[index].detach().clone()

        def residual(x):
            r.cams.pose_delta[index] = x
            img = r.render_view(index, 1)[2]
            return ((img - target) if weights is None else (img - target) * weights[0]).reshape(-1).double()

        r0 = residual(x0)
        for k in range(6):
            e = torch.zeros(6, dtype=torch.float64)
            e[k] = 0.5
            fd = (residual(x0 + e) - residual(x0 - e)) / 1.0
            rel = float(torch.linalg.norm(fd - J[:, k]) / torch.linalg.norm(fd))
            ratio = float(fd @ r0) / float(J[:, k] @ r0)
            assert rel < 0.3, f"column {k}: relative difference {rel:.3g}"
            assert 0.8 < ratio < 1.3, f"column {k}: gradient ratio {ratio:.3g}"
        r.cams.pose_delta[index] = x0


def test_pose_lm_runs_once_after_the_loop_and_lands_in_the_report(tmp_path_factory, monkeypatch):
    r = _demo_refiner(tmp_path_factory, ["cameras.warmup=2", "optim.steps=6", "cameras.lm_iterations=1",
                                         "rerun.enabled=false", "cameras.final_ba=none"])
    calls = []
    lm = r.stage("pose LM")
    real = lm.poses
    monkeypatch.setattr(lm, "poses", lambda r_: (calls.append(r.step), real(r_)))
    report = r.run().report
    assert calls == [6]
    assert report["pose_lm"]["images"] == len(r.scene) and report["time_s"]["camera_lm"] > 0
    assert report["pose_lm"]["loss_after"] <= report["pose_lm"]["loss_before"]
    off = _demo_refiner(tmp_path_factory, ["cameras.warmup=2", "optim.steps=6", "cameras.lm_iterations=0",
                                           "rerun.enabled=false"])
    monkeypatch.setattr(off.stage("pose LM"), "poses", lambda r_: calls.append("off"))
    assert off.run().report["pose_lm"]["images"] == 0 and calls == [6]


def test_final_ba_adjusts_the_cameras_to_the_tracks_then_fits_the_splats_to_them(tmp_path_factory, monkeypatch):
    over = ["cameras.warmup=2", "optim.steps=8", "cameras.final_ba_splat_steps=5", "rerun.enabled=false",
            "cameras.lm_iterations=1", "cameras.final_ba=poses+focal"]
    r = _demo_refiner(tmp_path_factory, over)
    calls, seen = [], {}
    monkeypatch.setattr(r.stage("pose LM"), "poses", lambda r_: calls.append("lm"))
    final, refit = r.stage("final adjustment"), r.stage("splat re-fit")
    adjust, fit = final.adjust, refit.fit

    def watched_adjust(r_, **kw):
        seen["before"] = (r.cams.viewmats().detach().clone(), r.cams.camera_intrinsics().detach().clone())
        adjust(r_, **kw)
        seen["after"] = (r.cams.viewmats().detach().clone(), r.cams.camera_intrinsics().detach().clone(),
                         r.splats.means.detach().clone())

    def watched_fit(r_, steps):
        fit(r_, steps)
        seen["fitted"] = (r.cams.viewmats().detach().clone(), r.cams.camera_intrinsics().detach().clone(),
                          r.splats.means.detach().clone())

    monkeypatch.setattr(final, "adjust", watched_adjust)
    monkeypatch.setattr(refit, "fit", watched_fit)
    report = r.run().report
    assert calls == [], "the pose LM ran though the adjustment overwrites the poses"
    (V0, K0), (V1, K1, m1), (V2, K2, m2) = seen["before"], seen["after"], seen["fitted"]
    assert not torch.equal(V0, V1) and not torch.equal(K0[:, :2], K1[:, :2]), "the adjustment moved nothing"
    assert torch.equal(K0[:, 2:], K1[:, 2:]), "the principal point moved"
    assert torch.equal(V1, V2) and torch.equal(K1, K2), "the splat-only steps moved a camera"
    assert not torch.equal(m1, m2), "the splats did not train after the adjustment"
    ba = report["final_ba"]
    assert ba["poses"] and ba["focal"] and ba["splat_steps"] == 5
    assert ba["reprojection_px"]["after"] < ba["reprojection_px"]["before"]
    # the similarity gauge stays: the adjusted centres sit on the ones before, in the least-squares sense
    c0, c1 = (-(V[:, :3, :3].transpose(1, 2) @ V[:, :3, 3:])[..., 0] for V in (V0, V1))
    assert float((c1 - c0).mean(0).norm()) < 1e-9 * float(c0.norm(dim=1).max())


def test_final_ba_off_or_poses_only(tmp_path_factory):
    base = ["cameras.warmup=2", "optim.steps=6", "rerun.enabled=false", "cameras.lm_iterations=0"]
    assert _demo_refiner(tmp_path_factory, base + ["cameras.final_ba=none"]).run().report["final_ba"] is None
    r = _demo_refiner(tmp_path_factory, base + ["cameras.final_ba=poses", "cameras.final_ba_splat_steps=0"])
    final = r.stage("final adjustment")
    seen, adjust = [], final.adjust

    def watched(r_, **kw):
        seen.append(r.cams.camera_intrinsics().detach().clone())
        adjust(r_, **kw)

    final.adjust = watched
    ba = r.run().report["final_ba"]
    assert ba["poses"] and not ba["focal"] and len(seen) == 1
    assert torch.equal(seen[0], r.cams.camera_intrinsics().detach()), "poses only, but an intrinsic moved"


def _watch_adjust(r, snapshot) -> list:
    """Wrap the final adjustment's ``adjust`` so that ``snapshot()`` is taken just before and just
    after it; returns the list the snapshots go into."""
    final = r.stage("final adjustment")
    seen, adjust = [], final.adjust

    def watched(r_, **kw):
        seen.append(snapshot())
        adjust(r_, **kw)
        seen.append(snapshot())

    final.adjust = watched
    return seen


def _demo_with_lone_cameras(tmp_path_factory, count: int = 1):
    """The demo model with its first ``count`` images moved onto cameras of their own (ids 2, 3, ...)."""
    import pycolmap

    demo = _demo_dir(tmp_path_factory)
    rec = pycolmap.Reconstruction(str(demo / "sparse" / "0"))
    first = [rec.image(i).name for i in sorted(rec.reg_image_ids())[:count]]
    split, _ = with_own_cameras(rec, first)
    out = tmp_path_factory.mktemp("lone") / "sparse"
    out.mkdir()
    split.write(str(out))
    return Scene.load(out, demo / "images", downscale=2)


def test_a_camera_seen_by_one_image_keeps_its_intrinsics_until_the_lone_warmup(tmp_path_factory):
    scene = _demo_with_lone_cameras(tmp_path_factory)
    assert sorted(scene.cameras) == [1, 2] and scene.images[0].camera_id == 2
    cfg = apply_overrides(load_config(None), ["data.downscale=2", "optim.threads=1", "splats.densify_from=1000",
                                              "splats.densify_until=1000", "optim.coarse_to_fine=[1]",
                                              "cameras.warmup=0", "cameras.lone_camera_warmup=6"])
    r = Refiner(scene, cfg)
    lone, shared = r.cams.camera_ids.index(2), r.cams.camera_ids.index(1)
    assert r.lone_cameras.tolist() == [k == lone for k in range(2)]
    K0 = r.cams.camera_intrinsics().detach().clone()
    pose0 = r.cams.pose_delta[0].detach().clone()
    for step in range(6):  # image 0 (the lone camera's) is visited: its gradient is not zero
        r.train_step(step, step % 2 * 5)
    K = r.cams.camera_intrinsics().detach()
    assert torch.equal(K[lone], K0[lone]), "the lone camera's intrinsics moved during its warm-up"
    assert not torch.equal(K[shared], K0[shared]), "the shared camera's intrinsics stayed"
    assert not torch.equal(r.cams.pose_delta[0].detach(), pose0), "the lone camera's image did not move"
    for step in range(6, 8):
        r.train_step(step, 0)
    assert not torch.equal(r.cams.camera_intrinsics().detach()[lone], K0[lone]), "held after its warm-up"


def test_intrinsics_from_holds_every_cameras_intrinsics_not_the_poses(tmp_path_factory):
    r = _demo_refiner(tmp_path_factory, ["cameras.warmup=0", "cameras.intrinsics_from=4", "cameras.initial_ba=none"])
    K0 = r.cams.camera_intrinsics().detach().clone()
    pose0 = r.cams.pose_delta.detach().clone()
    for step in range(4):
        r.train_step(step, step)
    assert torch.equal(r.cams.camera_intrinsics().detach(), K0), "the intrinsics moved before intrinsics_from"
    assert not torch.equal(r.cams.pose_delta.detach(), pose0), "the poses were held too"
    r.train_step(4, 4)
    K = r.cams.camera_intrinsics().detach()
    assert not torch.equal(K[:, :2], K0[:, :2]) and not torch.equal(K[:, 2:], K0[:, 2:]), "still held from intrinsics_from on"


def test_a_lone_camera_holds_again_after_a_splat_restart(tmp_path_factory):
    """Fresh splats hold a one-image camera's intrinsics no better than the first seeds: they wait
    ``lone_camera_warmup`` steps again, though Adam's momentum from before would move them."""
    scene = _demo_with_lone_cameras(tmp_path_factory)
    cfg = apply_overrides(load_config(None), ["data.downscale=2", "optim.threads=1", "splats.densify_from=1000",
                                              "splats.densify_until=1000", "optim.coarse_to_fine=[1]",
                                              "cameras.warmup=0", "cameras.lone_camera_warmup=3",
                                              "splats.restart_at=[6]"])
    r = Refiner(scene, cfg)
    assert r.restart_steps == [6]  # one image in 16 has a camera of its own
    lone = r.cams.camera_ids.index(2)
    for step in range(6):
        r.train_step(step, 0)
    r.restart_splats()
    K0 = r.cams.camera_intrinsics().detach().clone()
    for step in range(6, 9):
        r.train_step(step, step % 2 * 5)
    assert torch.equal(r.cams.camera_intrinsics().detach()[lone], K0[lone]), "moved while the fresh splats warmed up"
    r.train_step(9, 0)
    assert not torch.equal(r.cams.camera_intrinsics().detach()[lone], K0[lone]), "held past its warm-up"


@pytest.mark.parametrize("limit", [100.0, 0.0])
def test_the_final_ba_takes_a_lone_cameras_principal_point_from_the_tracks(tmp_path_factory, limit):
    """The photos cannot tell a one-image camera's principal point from a turn of that image; the
    final adjustment takes it from the tracks where they pin it (``cameras.lone_pp_from_tracks``
    px), never the shared camera's; 0 turns that off."""
    scene = _demo_with_lone_cameras(tmp_path_factory)
    cfg = apply_overrides(load_config(None), [
        "data.downscale=2", "optim.threads=1", "splats.densify_from=1000", "splats.densify_until=1000",
        "optim.coarse_to_fine=[1]", "cameras.warmup=2", "cameras.lone_camera_warmup=2", "optim.steps=8",
        "cameras.lm_iterations=0", "cameras.final_ba_splat_steps=0", "rerun.enabled=false",
        "cameras.final_ba=poses+focal", f"cameras.lone_pp_from_tracks={limit}"])
    r = Refiner(scene, cfg)
    lone, shared = r.cams.camera_ids.index(2), r.cams.camera_ids.index(1)
    seen = _watch_adjust(r, lambda: r.cams.camera_intrinsics().detach().clone())
    ba = r.run().report["final_ba"]
    (K0, K1) = seen
    assert torch.equal(K0[shared, 2:], K1[shared, 2:]), "the shared camera's principal point moved"
    if limit == 0:
        assert "lone_principal_points" not in ba
        assert torch.equal(K0[lone, 2:], K1[lone, 2:])
        return
    got = ba["lone_principal_points"]["2"]
    assert got["from_tracks"] and 0 < got["std_px"] < limit
    assert got["moved_px"] == pytest.approx(float((K1[lone, 2:] - K0[lone, 2:]).norm()), abs=1e-9)
    assert got["moved_px"] > 1e-3, "the lone camera's principal point did not move"


def test_no_restarts_nor_final_ba_where_most_images_have_a_camera_of_their_own(tmp_path_factory):
    cfg = apply_overrides(load_config(None), ["data.downscale=2", "splats.restart_at=[6]", "optim.steps=12", "cameras.warmup=2",
                                              "cameras.final_ba=poses+focal"])
    half = Refiner(_demo_with_lone_cameras(tmp_path_factory, count=8), cfg)  # 8 of 16
    most = Refiner(_demo_with_lone_cameras(tmp_path_factory, count=9), cfg)
    assert half.restart_steps == [6] and most.restart_steps == []
    half.step = most.step = cfg.optim.steps
    assert half.final_ba_moves() == (True, True) and most.final_ba_moves() == (False, False)


def test_restart_at_seeds_the_splats_afresh_and_keeps_the_cameras(tmp_path_factory):
    over = ["cameras.warmup=0", "splats.restart_at=[6]", "optim.steps=9", "rerun.enabled=false",
            "cameras.lm_iterations=0", "cameras.final_ba=none"]
    r = _demo_refiner(tmp_path_factory, over)
    seed = {k: v.detach().clone() for k, v in r.splats.params().items()}
    snap = lambda: ({k: v.detach().clone() for k, v in r.splats.params().items()},
                    [p.detach().clone() for p in r.cams.parameters()], r.background.detach().clone())
    calls = []
    restart = r.restart_splats

    def watched():
        before = snap()
        restart()
        calls.append((r.step, before, snap()))

    r.restart_splats = watched
    r.run()
    assert [step for step, *_ in calls] == [6], "one restart, at the start of step 6"
    (splats0, cams0, bg0), (splats1, cams1, bg1) = calls[0][1], calls[0][2]
    assert not torch.equal(splats0["means"], seed["means"]), "nothing trained before the restart"
    assert all(torch.equal(splats1[k], seed[k]) for k in seed), "the restart did not give the seeds"
    assert all(torch.equal(a, b) for a, b in zip(cams0, cams1)), "the restart moved a camera"
    assert torch.equal(bg0, bg1), "the restart reset the background"
    assert not torch.equal(bg0, torch.zeros(3)), "the background had not trained: the test sees nothing"
    assert r.opt.state[r.splats.means]["step"] == 3, "the splat optimiser was not fresh"
    assert all(not torch.equal(p.detach(), q) for p, q in zip(r.cams.parameters(), cams1)), \
        "the cameras did not go on after the restart"


def test_restart_hold_holds_every_camera_for_that_many_steps_after_a_restart(tmp_path_factory):
    r = _demo_refiner(tmp_path_factory, ["cameras.warmup=0", "splats.restart_at=[4]", "cameras.restart_hold=2",
                                         "optim.steps=12"])
    moved = []
    for step in range(8):
        before = [p.detach().clone() for p in r.cams.parameters()]
        r.train_step(step, step % len(r.scene))
        moved.append(any(not torch.equal(a, p.detach()) for a, p in zip(before, r.cams.parameters())))
    assert moved == [True] * 4 + [False] * 2 + [True] * 2


def test_restart_points_splats_seeds_from_the_model_and_the_opaque_splats(tmp_path_factory):
    r = _demo_refiner(tmp_path_factory, ["cameras.warmup=0", "splats.restart_points=splats",
                                         "splats.restart_splat_points=500", "splats.init_opacity=0.6"])
    xyz, rgb = r.seed_points
    for step in range(30):
        r.train_step(step, step % len(r.scene))
    opaque = r.splats.opacities.detach() > 0.5
    assert int(opaque.sum()) > 500, "too few opaque splats: the test would not see the cap"
    pts, cols = r._restart_points()
    assert torch.equal(pts[:len(xyz)], xyz) and torch.equal(cols[:len(rgb)], rgb), "the model's points come first"
    extra = pts[len(xyz):]
    assert len(extra) == 500, "not restart_splat_points centres"
    centres = r.splats.means.detach()[opaque]
    assert bool((torch.cdist(extra.double(), centres.double()).min(1).values == 0).all()), \
        "a seed that is no opaque splat's centre"
    assert len(torch.unique(extra, dim=0)) == 500, "a splat chosen twice"
    assert float(cols[len(xyz):].min()) >= 0 and float(cols[len(xyz):].max()) <= 1
    again, _ = r._restart_points()
    assert torch.equal(again, pts), "the same step chose other splats"
    r.restart_splats()
    assert len(r.splats) == len(xyz) + 500


@pytest.mark.parametrize("stop_after", [5, 6])
def test_a_resumed_run_across_a_restart_ends_bit_for_bit_as_an_uninterrupted_one(tmp_path_factory, stop_after):
    """Restart at step 6; stopped before it (after step 5: the checkpoint's step is the restart's)
    or after it, then resumed from the checkpoint's state."""
    over = ["cameras.warmup=2", "splats.restart_at=[6]", "optim.steps=12", "rerun.enabled=false",
            "cameras.lm_iterations=0"]
    _resumed_ends_as_whole(tmp_path_factory, over, stop_after)


def test_final_ba_without_tracks_leaves_the_cameras_and_says_so(tmp_path_factory, monkeypatch):
    import pycolmap

    import posesplat.stages as stages_module

    r = _demo_refiner(tmp_path_factory, ["cameras.warmup=2", "optim.steps=6", "rerun.enabled=false",
                                         "cameras.lm_iterations=0", "cameras.final_ba=poses+focal"])
    monkeypatch.setattr(stages_module, "retriangulated", lambda rec: pycolmap.Reconstruction())
    fits = []
    monkeypatch.setattr(r.stage("splat re-fit"), "fit", lambda r_, steps: fits.append(steps))
    seen = _watch_adjust(r, lambda: r.cams.viewmats().detach().clone())
    ba = r.run().report["final_ba"]
    assert ba["skipped"] == "no tracks" and not ba["poses"] and fits == []
    assert torch.equal(seen[0], seen[1])


def _distorted_demo(tmp_path_factory):
    """The demo with its camera made OPENCV (k1 = 0.08): undistorting its photos leaves margins
    filled from outside them."""
    import pycolmap

    demo = _demo_dir(tmp_path_factory)
    out = tmp_path_factory.getbasetemp() / "posesplat-demo-distorted"
    if not (out / "sparse" / "0").is_dir():
        rec = pycolmap.Reconstruction(str(demo / "sparse" / "0"))
        for cid, cam in rec.cameras.items():
            fx, fy, cx, cy = cam.params[:4]
            rec.cameras[cid] = pycolmap.Camera(model="OPENCV", width=cam.width, height=cam.height,
                                               params=[fx, fy, cx, cy, 0.08, 0.0, 0.0, 0.0], camera_id=cid)
        (out / "sparse" / "0").mkdir(parents=True)
        rec.write(str(out / "sparse" / "0"))
    return out, demo / "images"


@pytest.mark.parametrize("factor", [1, 2])
def test_mask_invalid_leaves_the_undistortion_margin_out_of_the_loss(tmp_path_factory, factor):
    model, images = _distorted_demo(tmp_path_factory)
    scene = Scene.load(model / "sparse" / "0", images, downscale=2)
    overrides = ["data.downscale=2", "optim.threads=1"]
    masked = Refiner(scene, apply_overrides(load_config(None), overrides + ["optim.mask_invalid=true"]))
    plain = Refiner(scene, apply_overrides(load_config(None), overrides))
    _, target, img = masked.render_view(0, factor)
    img = img.detach()
    weights = masked.loss_weights(0, factor, target)
    assert plain.loss_weights(0, factor, target) is None
    l1, ss = weights
    assert 0.5 < float(l1.mean()) < 0.999 and float(ss.mean()) < float(l1.mean())  # a margin, SSIM's wider
    if factor == 1:
        assert torch.equal(l1[..., 0] == 0, scene.valid_mask(scene.images[0].camera_id) <= 0.999)
    # whatever the photo holds in the margin, the masked loss is the same; the plain one is not
    changed = torch.where(l1 == 0, 1.0 - target, target)
    a, b = masked.loss(img, target, weights), masked.loss(img, changed, weights)
    assert torch.allclose(a, b, rtol=0, atol=1e-7), (float(a), float(b))
    assert abs(float(plain.loss(img, target)) - float(plain.loss(img, changed))) > 1e-4
    # and inside the photo it still counts
    inner = torch.where(ss > 0, 1.0 - target, target)
    assert abs(float(masked.loss(img, inner, weights)) - float(a)) > 1e-3


def test_mask_invalid_changes_nothing_for_pinhole_cameras(tmp_path_factory):
    r = _demo_refiner(tmp_path_factory, ["optim.mask_invalid=true"])
    _, target, img = r.render_view(0)
    assert r.loss_weights(0, 1, target) is None


def test_undistort_with_gives_the_photos_a_model_with_those_intrinsics_gives(tmp_path_factory):
    """Undistorting to other intrinsics gives, bit for bit, the images and mask of a model whose
    camera has those intrinsics and the same distortion; back to the model's, the first images."""
    import pycolmap

    model, images = _distorted_demo(tmp_path_factory)
    scene = Scene.load(model / "sparse" / "0", images, downscale=2)
    cid = scene.images[0].camera_id
    K = scene.cameras[cid].full_intrinsics
    first, mask = scene.image(0).clone(), scene.valid_mask(cid).clone()
    scene.pyramid(0, 2)
    moved = (K[0] * 1.02, K[1] * 1.02, K[2] + 3.0, K[3] - 2.0)
    assert scene.undistort_with(cid, moved) and not scene.undistort_with(cid, moved)
    assert scene.undistortion_intrinsics(cid) == moved
    rec = pycolmap.Reconstruction(str(model / "sparse" / "0"))
    cam = rec.cameras[cid]
    rec.cameras[cid] = pycolmap.Camera(model="OPENCV", width=cam.width, height=cam.height,
                                       params=list(moved) + list(cam.params[4:]), camera_id=cid)
    other_dir = tmp_path_factory.mktemp("moved") / "0"
    other_dir.mkdir()
    rec.write(str(other_dir))
    other = Scene.load(other_dir, images, downscale=2)
    assert not torch.equal(scene.image(0), first), "the images did not change"
    assert torch.equal(scene.image(0), other.image(0))
    assert torch.equal(scene.pyramid(0, 2)[1], other.pyramid(0, 2)[1])
    assert torch.equal(scene.valid_mask(cid), other.valid_mask(cid))
    assert scene.undistort_with(cid, K) and torch.equal(scene.image(0), first)
    assert torch.equal(scene.valid_mask(cid), mask)
    with pytest.raises(ValueError, match="positive focal"):
        scene.undistort_with(cid, (0.0, K[1], K[2], K[3]))
    pinhole = Scene.load(_demo_dir(tmp_path_factory) / "sparse" / "0", images, downscale=2)
    assert not pinhole.undistort_with(cid, moved), "a camera without distortion has nothing to re-make"


def _distorted_refiner(tmp_path_factory, overrides):
    model, images = _distorted_demo(tmp_path_factory)
    cfg = apply_overrides(load_config(None), ["data.downscale=2", "optim.threads=1", "splats.densify_from=1000",
                                              "splats.densify_until=1000", "optim.coarse_to_fine=[1]",
                                              "rerun.enabled=false", "cameras.lm_iterations=0"] + overrides)
    return Refiner(Scene.load(model / "sparse" / "0", images, downscale=2), cfg)


def test_reundistort_remakes_the_photos_about_the_intrinsics_at_each_restart_and_after_the_adjustment(
        tmp_path_factory, monkeypatch):
    over = ["cameras.warmup=2", "splats.restart_at=[6]", "optim.steps=10", "data.reundistort=true",
            "cameras.final_ba=poses+focal"]
    r = _distorted_refiner(tmp_path_factory, over)
    cid = r.scene.images[0].camera_id
    model_K = r.scene.cameras[cid].full_intrinsics
    seen = []
    refit = r.stage("splat re-fit")
    restart, fit = r.restart_splats, refit.fit
    monkeypatch.setattr(r, "restart_splats", lambda: (seen.append(("restart", r.scene.undistortion_intrinsics(cid),
                                                                   tuple(r.cams.camera_intrinsics()[0].tolist()))),
                                                      restart()))
    monkeypatch.setattr(refit, "fit", lambda r_, steps: (seen.append(("fit", r.scene.undistortion_intrinsics(cid),
                                                                      tuple(r.cams.camera_intrinsics()[0].tolist()))),
                                                         fit(r_, steps)))
    result = r.run()
    assert [w for w, *_ in seen] == ["restart", "fit"]
    for what, used, current in seen:
        assert used == current and used != model_K, what
    assert r.scene.undistortion_intrinsics(cid) == model_K, "the input cameras were scored on other photos"
    plain = _distorted_refiner(tmp_path_factory, over[:-1]).run()
    assert plain.intrinsics != result.intrinsics, "re-making the photos changed nothing: the test sees nothing"


@pytest.mark.parametrize("stop_after", [5, 7])
def test_a_resumed_run_with_reundistort_ends_bit_for_bit_as_an_uninterrupted_one(tmp_path_factory, stop_after):
    """The distorted demo, photos re-made at the restart of step 6; stopped before it or after it."""
    over = ["cameras.warmup=2", "splats.restart_at=[6]", "optim.steps=10", "data.reundistort=true",
            "cameras.final_ba=none"]
    _resumed_ends_as_whole(tmp_path_factory, over, stop_after, make=_distorted_refiner)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_a_step_with_a_non_finite_gradient_changes_nothing_and_is_reported(tmp_path_factory, bad):
    """The loss is finite but one gradient element is not: the step is skipped (no splat, camera or
    optimiser state moves) and recorded, whichever kind of non-finite number it is."""
    demo = _demo_dir(tmp_path_factory)
    cfg = apply_overrides(load_config(None), ["cameras.warmup=0", "data.downscale=4", "optim.threads=1",
                                              "splats.densify_from=1000", "splats.densify_until=1000"])
    r = Refiner(Scene.load(demo / "sparse" / "0", demo / "images", downscale=4), cfg)
    r.train_step(0, 0)
    before = {k: v.detach().clone() for k, v in r.splats.params().items()}
    cams = r.cams.viewmats().detach().clone()
    intr = r.cams.camera_intrinsics().detach().clone()

    def poison(g):
        g = g.clone()
        g.view(-1)[g.numel() // 2] = bad  # one element, mid-tensor
        return g

    handle = r.splats.sh0.register_hook(poison)
    info = r.train_step(1, 1)
    handle.remove()
    assert info.get("skipped") and r.skipped[-1]["why"] == "non-finite loss or gradient"
    assert all(torch.equal(before[k], v.detach()) for k, v in r.splats.params().items())
    assert torch.equal(cams, r.cams.viewmats().detach()) and torch.equal(intr, r.cams.camera_intrinsics().detach())
    assert not r.train_step(2, 2).get("skipped"), "the next step trains again"


@pytest.mark.parametrize("bad_round", [0, 1])
def test_the_initial_adjustment_keeps_the_better_of_its_two_rounds(tmp_path_factory, monkeypatch, bad_round):
    """The adjustment runs again from points triangulated under its cameras; the round with the
    lower reprojection error is adopted (here one round is spoiled: its principal point 6 px off)."""
    import posesplat.stages as refine_module
    from posesplat.scene import pinhole_intrinsics, set_pinhole_intrinsics

    real, calls = refine_module.adjust_everything, []

    def spoiled(rec, **kw):
        out = real(rec, **kw)
        if len(calls) == bad_round:
            cam = out.camera(1)
            fx, fy, cx, cy = pinhole_intrinsics(cam)
            set_pinhole_intrinsics(cam, fx, fy, cx + 6.0, cy)
        calls.append(pinhole_intrinsics(out.camera(1)))
        return out

    monkeypatch.setattr(refine_module, "adjust_everything", spoiled)
    r = _demo_refiner(tmp_path_factory, ["cameras.keypoints=none"])  # two rounds only: SfM's keypoints
    rounds = r.initial_ba_report["reprojection_px"]["rounds"]
    assert len(calls) == 2 and len(rounds) == 2
    assert rounds[bad_round] > rounds[1 - bad_round] + 0.5  # 6 px off shows in the reprojection
    adopted = pinhole_intrinsics(r.scene.reconstruction.camera(1))
    assert adopted == pytest.approx(calls[1 - bad_round], abs=1e-9)
    assert r.initial_ba_report["reprojection_px"]["after"] == pytest.approx(min(rounds))
