"""posesplat.metrics: Sim(3) alignment, pose errors, PSNR, perturbations, reprojection error."""

from __future__ import annotations

import json
import math

import numpy as np
import pycolmap
import pytest
import torch
from shared_data import FOX, SACRE, needs

from posesplat.ba import mean_reprojection_error, reprojection_errors
from posesplat.geometry import umeyama
from posesplat.metrics import align_sim3, camera_centers, pose_errors, psnr, scene_scale
from posesplat.perturbation import perturb
from posesplat.scene import image_pose, load_model, pinhole_intrinsics

needs_data = needs(FOX / "sparse" / "0", FOX / "reference_ngp")


@pytest.fixture(scope="module")
def fox():
    return load_model(FOX / "sparse" / "0")[0]


def random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return pycolmap.Rotation3d(q).matrix()


# ---------------------------------------------------------------------------------------------
# alignment


def test_umeyama_recovers_known_similarity():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(20, 3)) * [3, 1, 2]
    R, s, t = random_rotation(rng), 2.7, np.array([1.0, -4.0, 0.5])
    tgt = s * src @ R.T + t
    for fit in (umeyama(src, tgt), align_sim3(src, tgt)):
        assert fit.scale == pytest.approx(s, rel=1e-12)
        np.testing.assert_allclose(fit.rotation, R, atol=1e-12)
        np.testing.assert_allclose(fit.translation, t, atol=1e-11)
        np.testing.assert_allclose(fit.apply(src), tgt, atol=1e-11)


def test_pycolmap_sim3_agrees_with_numpy_umeyama():
    rng = np.random.default_rng(1)
    for trial in range(5):
        src = rng.normal(size=(30, 3))
        tgt = 0.3 * src @ random_rotation(rng).T + rng.normal(size=3) + 0.05 * rng.normal(size=(30, 3))
        a, b = align_sim3(src, tgt), umeyama(src, tgt)
        assert a.scale == pytest.approx(b.scale, rel=1e-9)
        np.testing.assert_allclose(a.rotation, b.rotation, atol=1e-9)
        np.testing.assert_allclose(a.translation, b.translation, atol=1e-9)
    with pytest.raises(ValueError):
        align_sim3(src[:2], tgt[:2])


def test_scene_scale():
    c = np.array([[1.0, 0, 0], [-1, 0, 0], [0, 3, 0], [0, -3, 0], [0, 0, 0]])
    assert scene_scale(c) == pytest.approx(1.0)  # distances 1, 1, 3, 3, 0: median 1


# ---------------------------------------------------------------------------------------------
# pose errors


@needs_data
def test_pose_errors_zero_and_similarity_invariant(fox):
    e = pose_errors(fox, fox)
    assert e["num_images"] == 50 and e["unmatched"] == []
    assert e["rotation_deg"]["max"] < 1e-6 and e["translation_rel"]["max"] < 1e-9
    assert e["focal_pct"]["max"] == 0 and e["pp_px"]["max"] == 0
    assert e["rotation_deg"]["frac_below_0.1deg"] == 1.0
    moved = pycolmap.Reconstruction(fox)
    moved.transform(pycolmap.Sim3d(0.37, pycolmap.Rotation3d(np.array([0.3, -1.0, 0.4])), np.array([5.0, 1.0, -2.0])))
    e = pose_errors(moved, fox)
    assert e["rotation_deg"]["max"] < 1e-6 and e["translation_rel"]["max"] < 1e-9
    assert e["sim3"]["scale"] == pytest.approx(1 / 0.37)
    json.dumps(e)  # plain, JSON-serialisable


@needs_data
def test_pose_errors_fox_vs_instant_ngp(fox):
    """The data README: aligned on camera centres the two agree to a median 0.0046 (cameras are
    about 3.0 units from their centroid) and rotations to a median 0.67 degrees."""
    ref = pycolmap.Reconstruction(str(FOX / "reference_ngp"))
    e = pose_errors(fox, ref)
    assert e["num_images"] == 50
    assert e["rotation_deg"]["median"] == pytest.approx(0.67, abs=0.02)
    assert e["scene_size"] == pytest.approx(3.0, rel=0.05)  # in the reference (instant-ngp) frame
    assert e["translation_rel"]["median"] * e["scene_size"] == pytest.approx(0.0046, rel=0.05)
    e2 = pose_errors(ref, fox)  # the other way round: the same relative errors
    assert e2["translation_rel"]["median"] == pytest.approx(e["translation_rel"]["median"], rel=0.01)
    assert e2["rotation_deg"]["median"] == pytest.approx(e["rotation_deg"]["median"], rel=1e-6)
    # principal point (540, 960) vs (554.558, 965.268); focal 1375.49/1374.90 vs 1375.52/1374.49
    assert e["pp_px"]["median"] == pytest.approx(math.hypot(14.558, 5.268), abs=0.01)
    np.testing.assert_allclose(e["pp_offset_px"], [540.0 - 554.558, 960.0 - 965.268], atol=0.01)  # signed: pred - ref
    np.testing.assert_allclose(e2["pp_offset_px"], [554.558 - 540.0, 965.268 - 960.0], atol=0.01)
    assert e["focal_pct"]["max"] == pytest.approx(100 * (1374.9044682053996 / 1374.49 - 1), rel=1e-3)


@needs_data
def test_perturb_then_pose_errors_has_requested_size(fox):
    sig_r, sig_t = 0.5, 0.01
    runs = [pose_errors(perturb(fox, rot_deg=sig_r, trans=sig_t, focal=0.03, pp=4.0, seed=s), fox) for s in range(4)]
    # |N(0, s)| has mean s sqrt(2/pi); a 3D N(0, s^2 I) offset has mean norm s sqrt(8/pi)
    # (200 samples: the means are within a few % of these; the alignment absorbs a little)
    rot = np.mean([e["rotation_deg"]["mean"] for e in runs])
    trans = np.mean([e["translation_rel"]["mean"] for e in runs])
    assert rot == pytest.approx(sig_r * math.sqrt(2 / math.pi), rel=0.2)
    assert trans == pytest.approx(sig_t * math.sqrt(8 / math.pi), rel=0.2)
    e = runs[0]
    assert e["focal_pct"]["max"] == pytest.approx(3.0, rel=1e-9)
    assert e["focal_pct"]["mean"] == pytest.approx(3.0, rel=1e-9)
    assert e["pp_px"]["max"] == pytest.approx(4.0, rel=1e-9)
    # larger noise gives proportionally larger errors
    e10 = pose_errors(perturb(fox, rot_deg=10 * sig_r, trans=10 * sig_t, seed=0), fox)
    assert e10["rotation_deg"]["mean"] == pytest.approx(10 * e["rotation_deg"]["mean"], rel=0.1)
    assert e10["translation_rel"]["mean"] == pytest.approx(10 * e["translation_rel"]["mean"], rel=0.1)
    assert e10["focal_pct"]["max"] == 0


@needs_data
def test_perturb_is_deterministic_and_leaves_input(fox):
    before = {i: image_pose(fox, i) for i in fox.reg_image_ids()}
    params = np.array(fox.camera(1).params)
    a = perturb(fox, 1.0, 0.02, 0.03, 5.0, seed=3)
    b = perturb(fox, 1.0, 0.02, 0.03, 5.0, seed=3)
    c = perturb(fox, 1.0, 0.02, 0.03, 5.0, seed=4)
    for i in fox.reg_image_ids():
        np.testing.assert_array_equal(image_pose(a, i), image_pose(b, i))
        np.testing.assert_array_equal(image_pose(fox, i), before[i])
    assert any(not np.allclose(image_pose(a, i), image_pose(c, i)) for i in fox.reg_image_ids())
    np.testing.assert_array_equal(fox.camera(1).params, params)
    pa = np.array(a.camera(1).params)
    np.testing.assert_allclose(pa[:2], params[:2] * 1.03)
    assert math.hypot(*(pa[2:4] - params[2:4])) == pytest.approx(5.0)
    np.testing.assert_array_equal(pa[4:], params[4:])  # distortion kept
    assert a.num_points3D() == fox.num_points3D()
    z = perturb(fox, 0, 0, 0, 0, seed=1)
    for i in fox.reg_image_ids():
        np.testing.assert_allclose(image_pose(z, i), before[i], atol=1e-12)


def _turned(rec: pycolmap.Reconstruction, Q: np.ndarray) -> pycolmap.Reconstruction:
    """A copy of ``rec`` with every camera turned by ``Q`` in its own frame (centres kept)."""
    from posesplat.scene import set_image_pose

    out = pycolmap.Reconstruction(rec)
    for iid in out.reg_image_ids():
        T = image_pose(rec, iid)
        c = -T[:3, :3].T @ T[:3, 3]
        R = Q @ T[:3, :3]
        T2 = np.eye(4)
        T2[:3, :3], T2[:3, 3] = R, -R @ c
        set_image_pose(out, iid, T2)
    return out


@needs_data
def test_the_common_turn_is_found_and_told_as_the_principal_point_shift_it_mimics(fox):
    q = np.array([0.002, -0.004, 0.001, 1.0])  # x, y, z, w: a turn of ~0.5 deg
    turned = _turned(fox, pycolmap.Rotation3d(q / np.linalg.norm(q)).matrix())
    e = pose_errors(turned, fox)
    c = e["common_rotation"]
    assert c["rotation_deg_without_common"]["max"] < 1e-6
    assert math.hypot(*c["deg"]) == pytest.approx(e["rotation_deg"]["median"], rel=1e-6)
    # with its principal point moved by as_pp_px, a turned camera sees the input optical axis where
    # the input camera sees it: the turn makes up for that offset (to first order in the turn)
    fx, fy, cx, cy = pinhole_intrinsics(fox.camera(1))
    iid = sorted(fox.reg_image_ids())[0]
    T0, T1 = image_pose(fox, iid), image_pose(turned, iid)
    p_world = T0[:3, :3].T @ (np.array([0.0, 0.0, 3.0]) - T0[:3, 3])
    p = T1[:3, :3] @ p_world + T1[:3, 3]
    seen = np.array([fx * p[0] / p[2] + cx, fy * p[1] / p[2] + cy])
    np.testing.assert_allclose(seen + np.array(c["as_pp_px"]), np.array([cx, cy]), atol=0.05)
    assert abs(c["as_pp_px"][0]) > 5 and abs(c["as_pp_px"][1]) > 3  # a real shift, not ~0


@needs_data
def test_fox_and_instant_ngp_differ_by_the_turn_their_principal_points_trade_with(fox):
    """The two references of the fox capture differ by 0.67 deg median rotation; all but 0.04 deg of
    it is one turn every camera shares, the one that mimics their 15.5 px principal-point offset."""
    ref = pycolmap.Reconstruction(str(FOX / "reference_ngp"))
    c = pose_errors(ref, fox)["common_rotation"]
    assert c["rotation_deg_without_common"]["median"] < 0.05
    np.testing.assert_allclose(c["as_pp_px"], [554.558 - 540.0, 965.268 - 960.0], atol=1.0)


def test_perturb_rotation_about_camera_centre():
    rec = load_model(SACRE / "sparse" / "0")[0] if (SACRE / "sparse" / "0").is_dir() else pytest.skip("no data")
    p = perturb(rec, rot_deg=2.0, trans=0.0, seed=0)
    np.testing.assert_allclose(camera_centers(p), camera_centers(rec), atol=1e-9)


# ---------------------------------------------------------------------------------------------
# PSNR and reprojection


def test_psnr():
    a = torch.zeros(4, 5, 3)
    assert psnr(a, a) == math.inf
    b = a + 0.1
    assert psnr(a, b) == pytest.approx(20.0)
    assert psnr(a.numpy(), b.numpy(), max_val=255.0) == pytest.approx(20 * math.log10(2550))
    c = b.clone()
    c[:2] = 0
    mask = torch.zeros(4, 5, 1)
    mask[2:] = 1
    assert psnr(a, c, mask=mask) == pytest.approx(20.0)
    with pytest.raises(ValueError):
        psnr(a, torch.zeros(3))


@needs_data
def test_reprojection_error(fox):
    r = reprojection_errors(fox)
    assert r["num_observations"] == fox.compute_num_observations() and r["num_behind"] == 0
    assert r["mean_per_point"] == pytest.approx(fox.compute_mean_reprojection_error(), abs=1e-3)
    assert 0.5 < r["mean"] < 2.0
    K = {1: pinhole_intrinsics(fox.camera(1))}
    assert mean_reprojection_error(fox, intrinsics=K) == pytest.approx(r["mean"], rel=1e-12)
    p = perturb(fox, 0.2, 0.002, 0.01, 3.0, seed=2)
    rp = reprojection_errors(p)
    assert rp["mean"] > 3 * r["mean"]
    vm = {i: torch.from_numpy(image_pose(p, i)) for i in p.reg_image_ids()}
    same = reprojection_errors(fox, vm, {1: pinhole_intrinsics(p.camera(1))})
    assert same["mean"] == pytest.approx(rp["mean"], rel=1e-9)


@needs_data
def test_retriangulated_reprojection_error_judges_the_cameras(fox):
    """With the points re-fitted to the cameras, the SfM's own (bundle-adjusted) cameras score their
    error; perturbed cameras score more, whatever points they came with; the model is not touched."""
    from posesplat.ba import retriangulated_reprojection_errors

    plain = reprojection_errors(fox)
    before = [fox.points3D[i].xyz.copy() for i in sorted(fox.points3D)[:50]]
    own = retriangulated_reprojection_errors(fox)
    assert own["mean"] <= plain["mean"] + 1e-6 and own["mean"] > 0.9 * plain["mean"]  # already optimal points
    assert all(np.array_equal(fox.points3D[i].xyz, b) for i, b in zip(sorted(fox.points3D)[:50], before))
    p = perturb(fox, 0.5, 0.005, 0.02, 5.0, seed=4)
    moved = retriangulated_reprojection_errors(p)
    assert 3 * own["mean"] < moved["mean"] < reprojection_errors(p)["mean"]
    # the same cameras given as overrides score the same
    vm = {i: image_pose(p, i) for i in p.reg_image_ids()}
    same = retriangulated_reprojection_errors(fox, vm, {1: pinhole_intrinsics(p.camera(1))})
    assert same["mean"] == pytest.approx(moved["mean"], rel=1e-6)


@pytest.mark.slow
def test_tracks_intrinsics_covariance_matches_the_spread_of_its_estimates(tmp_path):
    """The demo's true model, its keypoints re-drawn 12 times as exact projections plus 0.5 px noise:
    the fitted principal points scatter around the truth as the covariance says (its variance is
    scaled by the fit's residuals: unscaled it would be 4x too small)."""
    from posesplat.ba import tracks_intrinsics
    from posesplat.demo import make_demo

    ref, _ = load_model(make_demo(tmp_path / "demo") / "reference" / "0")
    truth = np.asarray(ref.camera(1).params)[2:]
    rng = np.random.default_rng(0)
    est, sd = [], []
    for _ in range(12):
        _, fits = tracks_intrinsics(_renoised(ref, rng, 0.5))
        assert fits[1].names == ["fx", "fy", "cx", "cy"] and fits[1].covariance.shape == (4, 4)
        est.append(fits[1].values[2:])
        sd.append(np.sqrt(np.diag(fits[1].covariance))[2:])
    est, sd = np.array(est), np.array(sd).mean(axis=0)
    ratio = est.std(axis=0, ddof=1) / sd
    assert np.all((ratio > 0.6) & (ratio < 1.6)), ratio
    assert np.all(np.abs(est.mean(axis=0) - truth) < 4 * sd / np.sqrt(len(est)))
    # the keypoints' noise doubled, the deviations double
    _, twice = tracks_intrinsics(_renoised(ref, rng, 1.0))
    assert np.sqrt(np.diag(twice[1].covariance))[2:] == pytest.approx(2 * sd, rel=0.25)


def _renoised(ref: pycolmap.Reconstruction, rng, sigma: float) -> pycolmap.Reconstruction:
    rec = pycolmap.Reconstruction(ref)
    for im in rec.images.values():
        cam = rec.camera(im.camera_id)
        for p in im.points2D:
            if p.has_point3D():
                p.xy = cam.img_from_cam(im.cam_from_world() * rec.points3D[p.point3D_id].xyz) + rng.normal(0, sigma, 2)
    return rec


def _orbit_model(fold: bool = False, jitter: float = 0.0):
    """A ring of 12 cameras looking at the origin; ``fold``: the second half of the ring mirrored
    onto the first (a reconstruction folded in two), ``jitter``: centres moved by that much."""
    from posesplat.truth import TruthScene, _look_at, truth_model

    rng = np.random.default_rng(3)
    poses = []
    for i in range(12):
        a = 2 * math.pi * i / 12
        if fold and i >= 6:
            a = -a  # half the orbit laid onto the other half
        eye = np.array([4 * math.cos(a), -1.0, 4 * math.sin(a)]) + rng.normal(0, jitter, 3)
        poses.append(_look_at(eye, np.zeros(3), np.array([0.0, -1.0, 0.0])))
    return truth_model(TruthScene("ring", None, 320, 240, (300.0, 300.0, 160.0, 120.0), np.stack(poses)))


def test_pose_errors_report_a_poor_alignment_of_a_folded_model():
    ref = _orbit_model()
    good = pose_errors(_orbit_model(jitter=0.02), ref)["alignment"]
    folded = pose_errors(_orbit_model(fold=True), ref)["alignment"]
    assert not good["poor"] and good["residual_rel"] < 0.02
    assert folded["poor"] and folded["residual_rel"] > 0.3


def test_eval_warns_on_a_poor_alignment(tmp_path, capsys):
    from posesplat import cli

    ref, pred = tmp_path / "ref", tmp_path / "pred"
    for path, rec in ((ref, _orbit_model()), (pred, _orbit_model(fold=True))):
        path.mkdir()
        rec.write_text(str(path))
    assert cli.main(["eval", str(pred), str(ref)]) == 0
    err = capsys.readouterr().err
    assert "warning" in err and "similarity" in err
    assert cli.main(["eval", str(ref), str(ref)]) == 0
    assert "warning" not in capsys.readouterr().err
