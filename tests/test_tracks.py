"""posesplat/tracks.py: points triangulated from given cameras, and the cameras re-adjusted to the
model's tracks (the final bundle adjustment of the Refiner)."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest
import torch
from scenes import look_at

from posesplat.io import with_own_cameras
from posesplat.metrics import pose_errors
from posesplat.ba import reprojection_errors, with_cameras
from posesplat.perturbation import perturb
from posesplat.scene import load_model, pinhole_intrinsics, set_pinhole_intrinsics
from posesplat.tracks import (
    Tracks,
    adjust_to_tracks,
    principal_points,
    principal_points_from_tracks,
    retriangulated,
    triangulate,
)


def _synthetic():
    """Five cameras around 40 points, every point seen by every camera, exact rays."""
    g = torch.Generator().manual_seed(0)
    X = torch.rand(40, 3, generator=g, dtype=torch.float64) - 0.5
    V = torch.stack([look_at(torch.tensor([3.0 * np.sin(a), 0.3, -3.0 * np.cos(a)]), torch.zeros(3))
                     for a in np.linspace(-0.6, 0.6, 5)])
    rays = []
    for v in V:
        Xc = X @ v[:3, :3].T + v[:3, 3]
        rays.append(Xc[:, :2] / Xc[:, 2:])
    return X, V, Tracks(list(range(5)), np.arange(40, dtype=np.uint64), [torch.arange(40)] * 5, rays)


def test_triangulate_gives_the_points_back():
    X, V, tracks = _synthetic()
    torch.testing.assert_close(triangulate(tracks, V), X, rtol=0, atol=1e-9)
    moved = V.clone()
    moved[2, 0, 3] += 0.05  # one camera off: the points follow it, a little
    err = (triangulate(tracks, moved) - X).norm(dim=1)
    assert 1e-4 < float(err.mean()) < 0.05


def test_a_point_behind_a_camera_that_sees_it_gives_no_point():
    X, V, tracks = _synthetic()
    back = look_at(torch.tensor([0.0, 0.3, -6.0]), torch.tensor([0.0, 0.3, -12.0]))  # looks away from them
    Xc = X @ back[:3, :3].T + back[:3, 3]
    assert bool((Xc[:, 2] < 0).all())
    seen = torch.arange(5)  # it "sees" the first five points (their rays' lines pass through them)
    with_back = Tracks(list(range(6)), tracks.point_ids, tracks.point + [seen],
                       tracks.ray + [Xc[seen, :2] / Xc[seen, 2:]])
    P = triangulate(with_back, torch.cat([V, back[None]]))
    assert bool(torch.isnan(P[:5]).all())
    torch.testing.assert_close(P[5:], X[5:], rtol=0, atol=1e-9)


def test_parallel_rays_give_no_point():
    X, V, tracks = _synthetic()
    twice = Tracks([0, 1], tracks.point_ids, [tracks.point[0]] * 2, [tracks.ray[0]] * 2)  # one view twice
    assert bool(torch.isnan(triangulate(twice, V[:1].expand(2, 4, 4))).all())


def test_keypoints_of_a_distorted_camera_give_the_pinhole_rays(demo):
    """The demo's true model given as SIMPLE_RADIAL (k = 0.05), its keypoints distorted to match:
    the tracks' rays are the pinhole model's."""
    pinhole, _ = load_model(demo / "reference" / "0")
    radial = pycolmap.Reconstruction(pinhole)
    for cid, cam in list(radial.cameras.items()):
        fx, _, cx, cy = cam.params
        cam.model = pycolmap.CameraModelId.SIMPLE_RADIAL
        cam.params = np.array([fx, cx, cy, 0.05])
        radial.cameras[cid] = cam
    moved = 0.0
    for iid, im in radial.images.items():
        pin = pinhole.camera(im.camera_id)
        for p in im.points2D:
            before = p.xy.copy()
            p.xy = radial.camera(im.camera_id).img_from_cam(np.append(pin.cam_from_img(p.xy), 1.0))
            moved = max(moved, float(np.abs(p.xy - before).max()))
    assert moved > 1.0, "the distortion did not move the keypoints: the test sees nothing"
    a, b = Tracks.from_reconstruction(pinhole), Tracks.from_reconstruction(radial)
    assert np.array_equal(a.point_ids, b.point_ids)
    for pa, pb, ra, rb in zip(a.point, b.point, a.ray, b.ray):
        assert torch.equal(pa, pb)
        torch.testing.assert_close(ra, rb, rtol=0, atol=1e-9)


def test_retriangulated_points_come_from_the_cameras_not_the_model(demo):
    truth, _ = load_model(demo / "reference" / "0")
    scrambled = pycolmap.Reconstruction(truth)
    rng = np.random.default_rng(0)
    for pid in scrambled.points3D:
        scrambled.points3D[pid].xyz = scrambled.points3D[pid].xyz + rng.normal(0, 1.0, 3)
    assert reprojection_errors(scrambled)["mean"] > 20
    a, b = retriangulated(truth), retriangulated(scrambled)
    assert sorted(a.points3D) == sorted(b.points3D) and len(a.points3D) > 1000
    assert all(np.array_equal(a.points3D[p].xyz, b.points3D[p].xyz) for p in a.points3D)
    assert reprojection_errors(a)["mean"] < 0.6  # the demo's keypoints carry ~0.3 px of noise
    assert all(a.points3D[p].track.length() >= 2 for p in a.points3D)


def _with_true_pp(noisy, truth):
    """``noisy`` with every camera's principal point put back to the truth's."""
    K = {}
    for cid in noisy.cameras:
        fx, fy, _, _ = pinhole_intrinsics(noisy.camera(cid))
        K[cid] = (fx, fy) + pinhole_intrinsics(truth.camera(cid))[2:]
    return with_cameras(noisy, intrinsics=K)


def test_adjusting_to_the_tracks_recovers_poses_and_focal_given_the_principal_point(demo):
    truth, _ = load_model(demo / "reference" / "0")
    noisy = _with_true_pp(perturb(truth, rot_deg=1, trans=0.02, focal=0.03, pp=0, seed=3), truth)
    before = pose_errors(noisy, truth)
    out = adjust_to_tracks(noisy, focal=True)
    after = pose_errors(out, truth)
    assert before["rotation_deg"]["median"] > 0.5 and before["focal_pct"]["median"] > 2.9
    assert after["rotation_deg"]["median"] < 0.1 and after["focal_pct"]["median"] < 0.1
    assert after["translation_rel"]["median"] < 0.002
    assert after["pp_px"]["max"] < 1e-9  # held
    held = adjust_to_tracks(noisy, focal=False)
    assert pose_errors(held, truth)["focal_pct"]["median"] == pytest.approx(before["focal_pct"]["median"])


def test_constant_images_and_cameras_hold(demo):
    truth, _ = load_model(demo / "reference" / "0")
    noisy = perturb(truth, rot_deg=1, trans=0.02, focal=0.03, seed=4)
    first = sorted(noisy.reg_image_ids())[0]
    out = adjust_to_tracks(noisy, focal=True, constant_images=[first], constant_cameras=list(noisy.cameras))
    assert np.array_equal(out.image(first).cam_from_world().matrix(), noisy.image(first).cam_from_world().matrix())
    for cid in noisy.cameras:
        assert np.array_equal(out.camera(cid).params, noisy.camera(cid).params)
    other = sorted(noisy.reg_image_ids())[1]
    assert not np.array_equal(out.image(other).cam_from_world().matrix(), noisy.image(other).cam_from_world().matrix())


def test_the_tracks_give_back_a_lone_cameras_principal_point_where_they_pin_it(demo):
    """Three images of the demo's true model on cameras of their own, their principal points put
    (5, -4) px off: the tracks resect them back to within about a pixel; a camera whose deviation
    is over the limit, and every other camera, keep theirs."""
    truth, _ = load_model(demo / "reference" / "0")
    names = sorted(truth.image(i).name for i in truth.reg_image_ids())
    split, ids = with_own_cameras(truth, [names[0], names[5], names[10]])
    lone = list(ids.values())
    noisy = pycolmap.Reconstruction(split)
    for cid in lone:
        fx, fy, cx, cy = pinhole_intrinsics(noisy.cameras[cid])
        set_pinhole_intrinsics(noisy.cameras[cid], fx, fy, cx + 5, cy - 4)
    true_pp = principal_points(split, lone)
    out, std = principal_points_from_tracks(noisy, lone, 100.0)
    assert sorted(std) == lone and all(0 < v < 2 for v in std.values())
    err = (principal_points(out, lone) - true_pp).norm(dim=1)
    assert bool((err < 1.5).all()), err
    shared = [c for c in noisy.cameras if c not in lone]
    for cid in shared:
        assert np.array_equal(out.camera(cid).params, noisy.camera(cid).params)
    # a limit between the deviations frees only the cameras under it
    limit = float(np.median(list(std.values())))
    part, std2 = principal_points_from_tracks(noisy, lone, limit)
    assert std2 == std
    for cid in lone:
        moved = not np.array_equal(part.camera(cid).params, noisy.camera(cid).params)
        assert moved == (std[cid] <= limit), cid
    none, _ = principal_points_from_tracks(noisy, lone, 0.0)
    assert none is noisy


def test_adjust_everything_frees_the_principal_point_and_keeps_the_frame(demo):
    """The demo's SfM-like model holds its principal point at the centre, 6.5 px off the truth's,
    and its focal length 2 % long: with every intrinsic free the tracks find both, and the result
    stays on the input's camera centres."""
    from posesplat.metrics import camera_centers
    from posesplat.tracks import adjust_everything

    rec = pycolmap.Reconstruction(str(demo / "sparse" / "0"))
    ref = pycolmap.Reconstruction(str(demo / "reference" / "0"))
    out = adjust_everything(rec)
    before, after = pose_errors(rec, ref), pose_errors(out, ref)
    assert after["pp_px"]["median"] < 1.0 < 6.0 < before["pp_px"]["median"]
    assert after["focal_pct"]["median"] < 0.2 * before["focal_pct"]["median"]
    assert after["rotation_deg"]["median"] < 0.5 * before["rotation_deg"]["median"]
    ids = sorted(rec.reg_image_ids())
    shift = np.linalg.norm(camera_centers(out, ids) - camera_centers(rec, ids), axis=1)
    assert float(np.median(shift)) < 0.05 * float(np.median(np.linalg.norm(camera_centers(rec, ids), axis=1)))
    held = adjust_everything(rec, principal_point=False)
    assert pinhole_intrinsics(held.camera(1))[2:] == pinhole_intrinsics(rec.camera(1))[2:]


def _track_model():
    """_synthetic()'s points and cameras as a COLMAP model with exact keypoints: (X, V, K, model)."""
    from posesplat.truth import TruthScene, truth_model

    X, V, tracks = _synthetic()
    scene = TruthScene("s", None, 320, 240, (300.0, 300.0, 165.0, 118.0), V.numpy())
    rec = truth_model(scene)
    K = torch.tensor(scene.K, dtype=torch.float64)
    for i, v in enumerate(V):
        Xc = X @ v[:3, :3].T + v[:3, 3]
        uv = (Xc[:, :2] / Xc[:, 2:]) * K[:2] + K[2:]
        rec.image(i + 1).points2D = pycolmap.Point2DList([pycolmap.Point2D(p.numpy()) for p in uv])
    for j in range(len(X)):
        track = pycolmap.Track()
        for i in range(len(V)):
            track.add_element(i + 1, j)
        rec.add_point3D(X[j].numpy(), track, np.zeros(3, dtype=np.uint8))
    return X, V, K, rec


def test_track_term_is_zero_at_exact_cameras_and_its_gradient_is_right():
    """TrackTerm's cost vanishes where the keypoints are exact projections, grows when the
    principal point moves, and autograd's gradient in the principal point matches differences."""
    from posesplat.tracks import TrackTerm

    X, V, K, rec = _track_model()
    term = TrackTerm(rec, sorted(rec.reg_image_ids()))
    assert float(term.cost(2, V[2], K)) < 1e-12
    Kp = K.clone().requires_grad_(True)
    moved = Kp + torch.tensor([0.0, 0.0, 1.5, -0.5], dtype=torch.float64)
    c = term.cost(2, V[2], moved)
    c.backward()
    assert float(c.detach()) == pytest.approx(0.5 * (1.5**2 + 0.5**2), rel=1e-6)  # every keypoint 1.58 px off
    h = 1e-6
    for k in (2, 3):
        e = torch.zeros(4, dtype=torch.float64)
        e[k] = h
        fd = (term.cost(2, V[2], moved.detach() + e) - term.cost(2, V[2], moved.detach() - e)) / (2 * h)
        assert float(Kp.grad[k]) == pytest.approx(float(fd), rel=1e-5)


def test_track_term_leaves_out_a_point_behind_the_camera():
    """A track point behind a camera that sees it (as an adjustment from wrong cameras can leave
    one) carries no reprojection: the cost and its gradient are those of the other points."""
    from posesplat.tracks import TrackTerm

    X, V, K, rec = _track_model()
    term = TrackTerm(rec, sorted(rec.reg_image_ids()))
    moved = K + torch.tensor([3.0, 0.0, 1.5, -0.5], dtype=torch.float64)
    clean = float(term.cost(2, V[2], moved))
    # point 7 put behind camera 2, on its optical axis's far side
    c = -V[2][:3, :3].T @ V[2][:3, 3]
    term.X[7] = c - 1.5 * (term.X[7] - c)
    Kp = moved.clone().requires_grad_(True)
    cost = term.cost(2, V[2], Kp)
    cost.backward()
    assert torch.isfinite(Kp.grad).all() and float(Kp.grad.abs().max()) < 1e3
    # the mean over the 39 others: about the mean over all 40 before (their offsets are alike)
    assert float(cost.detach()) == pytest.approx(clean, rel=0.05)
