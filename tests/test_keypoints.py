"""posesplat.keypoints: photometric keypoint adjustment on a textured plane with exactly known cameras."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest
import torch

from posesplat.demo import _look_at  # world-to-camera, OpenCV axes, up = -y
from posesplat.keypoints import KeypointOptions, point_normals, refine_keypoints

W, H, F = 240, 180, 220.0
K = (F, F, 121.3, 88.6)


def _texture(p: np.ndarray, rng_seed: int = 3) -> np.ndarray:
    """Band-limited intensity in [0, 1] of plane points p [...,2] (world x, y)."""
    rng = np.random.default_rng(rng_seed)
    out = np.full(p.shape[:-1], 0.5)
    for _ in range(24):
        w = rng.normal(size=2)
        w *= rng.uniform(25.0, 70.0) / np.linalg.norm(w)  # wavelengths of 5-14 px in these photos
        out += 0.05 * np.sin(p @ w + rng.uniform(0, 2 * np.pi))
    return np.clip(out, 0, 1)


def _render(T: np.ndarray, flat: bool = False) -> np.ndarray:
    """The plane z = 0 seen by camera T (world to camera), uint8 grey, COLMAP pixel centres."""
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    d_cam = np.stack([(u - K[2]) / K[0], (v - K[3]) / K[1], np.ones_like(u)], -1)
    R, t = T[:3, :3], T[:3, 3]
    c = -R.T @ t
    d = d_cam @ R  # world directions (R^T d per pixel)
    s = -c[2] / d[..., 2]
    p = c[:2] + s[..., None] * d[..., :2]
    img = np.full((H, W), 0.5) if flat else _texture(p)
    return np.round(img * 255).astype(np.uint8)


def _project(T, X):
    Xc = X @ T[:3, :3].T + T[:3, 3]
    return np.stack([K[0] * Xc[:, 0] / Xc[:, 2] + K[2], K[1] * Xc[:, 1] / Xc[:, 2] + K[3]], 1)


def _scene(noise_px: float = 0.3, seed: int = 0):
    """Three cameras looking at the textured plane from different slants; 60 points on it seen by
    all three, keypoints at their true projections + N(0, noise_px)."""
    rng = np.random.default_rng(seed)
    poses = [_look_at(np.array(e), [0.0, 0.0, 0.0]) for e in ([0.0, 0.3, -4.0], [1.3, -0.2, -3.8], [-1.1, 0.6, -3.9])]
    g = np.linspace(-1.0, 1.0, 10)
    X = np.array([[x, y, 0.0] for x in g for y in g[::-1][:6]])
    X += np.concatenate([rng.uniform(-0.05, 0.05, (len(X), 2)), np.zeros((len(X), 1))], 1)
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=W, height=H, params=list(K), camera_id=1))
    true_uv = []
    for i, T in enumerate(poses):
        uv = _project(T, X)
        true_uv.append(uv)
        im = pycolmap.Image(name=f"im{i}.png", keypoints=uv + rng.normal(0, noise_px, uv.shape), camera_id=1, image_id=i + 1)
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(T[:3, :3]), T[:3, 3]))
    for k, x in enumerate(X):
        track = pycolmap.Track()
        for i in range(len(poses)):
            track.add_element(i + 1, k)
        rec.add_point3D(x, track, np.array([128, 128, 128], dtype=np.uint8))
    return rec, poses, X


def _keypoints(rec) -> dict[int, np.ndarray]:
    return {iid: np.array([p.xy for p in rec.image(iid).points2D]) for iid in sorted(rec.images)}


def _consistency_errors(rec, poses) -> np.ndarray:
    """Each non-reference keypoint's distance (px) from where its track's reference keypoint says
    it lies: the reference keypoint's ray meets the plane, that point projected. Reference: the
    keypoint whose error is the smallest of its track by this measure (it is 0 for itself)."""
    kps = _keypoints(rec)
    errs = []
    for pid in sorted(rec.points3D):
        elems = [(int(e.image_id), int(e.point2D_idx)) for e in rec.points3D[pid].track.elements]
        best = None
        for iid_r, k_r in elems:
            T = poses[iid_r - 1]
            u, v = kps[iid_r][k_r]
            d = T[:3, :3].T @ np.array([(u - K[2]) / K[0], (v - K[3]) / K[1], 1.0])
            c = -T[:3, :3].T @ T[:3, 3]
            Xr = c + (-c[2] / d[2]) * d
            e = [np.linalg.norm(kps[i][k] - _project(poses[i - 1], Xr[None])[0]) for i, k in elems if i != iid_r]
            if best is None or sum(e) < sum(best):
                best = e
        errs += best
    return np.array(errs)


def _reader(flat: bool = False):
    photos = {}

    def read(name: str) -> np.ndarray:
        i = int(name[2:-4])
        if i not in photos:
            photos[i] = _render(_SCENE[1][i], flat)
        return photos[i]
    return read


_SCENE = _scene()


def test_keypoints_move_to_where_the_photos_agree():
    rec, poses, _ = _SCENE
    before = _consistency_errors(rec, poses)
    out, report = refine_keypoints(rec, _reader())
    after = _consistency_errors(out, poses)
    # 0.3 px noise in each keypoint: ~0.35 px between two; the photos agree to a few hundredths
    assert np.median(before) > 0.25
    assert np.median(after) < 0.05, (np.median(before), np.median(after), report)
    assert report["moved"] >= 0.9 * (report["observations"] - report["tracks"])


def test_the_input_model_is_untouched_and_points_and_cameras_are_copied():
    rec, poses, _ = _SCENE
    kps0 = _keypoints(rec)
    xyz0 = {pid: np.array(p.xyz) for pid, p in rec.points3D.items()}
    out, _ = refine_keypoints(rec, _reader())
    for iid, k in _keypoints(rec).items():
        assert np.array_equal(k, kps0[iid])
    assert any(not np.array_equal(k, kps0[iid]) for iid, k in _keypoints(out).items())
    for pid, p in out.points3D.items():
        assert np.array_equal(np.array(p.xyz), xyz0[pid])
    assert [list(c.params) for c in out.cameras.values()] == [list(c.params) for c in rec.cameras.values()]


def test_a_flat_photo_leaves_every_keypoint_where_it_was():
    rec, _, _ = _SCENE
    out, report = refine_keypoints(rec, _reader(flat=True))
    assert report["moved"] == 0
    assert report["kept"]["flat_patch"] == report["observations"] - report["tracks"]
    kps0 = _keypoints(rec)
    for iid, k in _keypoints(out).items():
        assert np.array_equal(k, kps0[iid])


def test_max_shift_keeps_keypoints_that_would_move_far():
    rec, _, _ = _SCENE
    _, report = refine_keypoints(rec, _reader(), KeypointOptions(max_shift_px=0.05))
    assert report["kept"]["shift"] > 0.5 * (report["observations"] - report["tracks"])
    _, loose = refine_keypoints(rec, _reader())
    assert loose["kept"]["shift"] == 0


def test_same_bytes_whatever_the_thread_count():
    rec, _, _ = _SCENE
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        a, _ = refine_keypoints(rec, _reader())
        torch.set_num_threads(2)
        b, _ = refine_keypoints(rec, _reader())
    finally:
        torch.set_num_threads(old)
    ka, kb = _keypoints(a), _keypoints(b)
    assert all(ka[i].tobytes() == kb[i].tobytes() for i in ka)


@pytest.mark.parametrize("affine", [False, True])
def test_both_warps_recover_the_keypoints(affine):
    rec, poses, _ = _SCENE
    out, _ = refine_keypoints(rec, _reader(), KeypointOptions(affine=affine))
    assert np.median(_consistency_errors(out, poses)) < 0.05


def test_the_normals_of_points_on_a_plane_are_the_planes():
    _, _, X = _SCENE
    n = point_normals(X)
    assert np.abs(n[:, 2]).min() > 1 - 1e-12  # the points lie on z = 0, jittered within it


def test_the_points_plane_maps_a_slanted_patch_better_than_the_facing_one():
    """The cameras see the plane 15-20 degrees off its normal: a translation-only warp of a patch
    mapped through the plane the points lie on lands nearer the truth than through the plane facing
    the reference camera (measured: median 0.023 px against 0.034)."""
    rec, poses, _ = _SCENE
    err = {p: np.median(_consistency_errors(refine_keypoints(rec, _reader(), KeypointOptions(plane=p))[0], poses))
           for p in ("facing", "points")}
    assert err["points"] < 0.8 * err["facing"]


def test_an_unknown_plane_is_refused():
    with pytest.raises(ValueError, match="plane"):
        refine_keypoints(_SCENE[0], _reader(), KeypointOptions(plane="tilted"))


def _plane_refiner(tmp_path, flat: bool, sets: tuple[str, ...] = ()):
    import cv2

    from posesplat.config import apply_overrides, load_config
    from posesplat.refiner import Refiner
    from posesplat.scene import Scene

    rec, poses, _ = _SCENE
    (tmp_path / "images").mkdir()
    (tmp_path / "sparse").mkdir()
    for i, T in enumerate(poses):
        cv2.imwrite(str(tmp_path / "images" / f"im{i}.png"), _render(T, flat))
    rec.write_text(str(tmp_path / "sparse"))
    cfg = apply_overrides(load_config(None), ["optim.threads=1", "cameras.focal=false", "cameras.principal_point=false", *sets])
    return Refiner(Scene.load(tmp_path / "sparse", tmp_path / "images"), cfg)


@pytest.mark.parametrize("flat", [False, True])
def test_the_pipeline_adopts_the_aligned_keypoints_only_where_the_adjustment_fits_them_better(tmp_path, flat):
    """The refiner's first stage: textured photos align the keypoints, the adjustment then fits
    them better, and the scene works on them; flat photos move nothing and SfM's keypoints stay."""
    rec, poses, _ = _SCENE
    r = _plane_refiner(tmp_path, flat)
    ka = r.initial_ba_report["keypoints"]
    kps = _keypoints(r.scene.reconstruction)
    if flat:
        assert ka["moved"] == 0 and not ka["adopted"]
        assert all(np.array_equal(kps[i], k) for i, k in _keypoints(rec).items())
    else:
        assert ka["adopted"] and ka["reprojection_px_with"] < 0.5 * ka["reprojection_px_without"]
        assert np.median(_consistency_errors(r.scene.reconstruction, poses)) < 0.05


def test_the_configs_keypoint_plane_reaches_the_alignment(tmp_path):
    rec, _, _ = _SCENE
    r = _plane_refiner(tmp_path, False, ("cameras.keypoint_plane=points",))
    assert r.initial_ba_report["keypoints"]["options"]["plane"] == "points"
    want = {p: _keypoints(refine_keypoints(rec, _reader(), KeypointOptions(plane=p))[0]) for p in ("points", "facing")}
    got = _keypoints(r.scene.reconstruction)
    assert all(np.array_equal(got[i], want["points"][i]) for i in got)
    assert not all(np.array_equal(got[i], want["facing"][i]) for i in got)


@pytest.mark.slow
def test_the_cameras_only_config_writes_the_initial_and_final_adjustments_cameras(demo):
    """configs/cameras-only.yaml: the written cameras are those the keypoint stage, the initial
    adjustment and the final adjustment give (composed here by hand on a Refiner of the same
    config, no photometric step), not the input's."""
    from pathlib import Path

    import posesplat
    from posesplat.config import load_config
    from posesplat.io import image_pose, load_model, pinhole_intrinsics
    from posesplat.refiner import Refiner
    from posesplat.scene import Scene

    config = Path(__file__).resolve().parents[1] / "configs" / "cameras-only.yaml"
    res = posesplat.refine(demo / "sparse" / "0", demo / "images", config)
    r = Refiner(Scene.load(demo / "sparse" / "0", demo / "images"), load_config(config))  # the initial adjustment
    r.step = r.cfg.optim.steps
    r.warmup_eval = r.evaluate(refined=False)
    r.stage("final adjustment").run(r)
    by_hand = r.finish(0.0)
    inp, _ = load_model(demo / "sparse" / "0")
    assert res.report["iterations"] == 1 and res.report["final_ba"]["splat_steps"] == 0
    assert "skipped" not in res.report["final_ba"]
    for iid in inp.reg_image_ids():
        np.testing.assert_allclose(image_pose(res.model, iid), by_hand.viewmats[iid], atol=1e-9)
        assert np.abs(image_pose(res.model, iid) - image_pose(inp, iid)).max() > 1e-4
    for cid in inp.cameras:
        got = pinhole_intrinsics(res.model.camera(cid))
        np.testing.assert_allclose(got, by_hand.intrinsics[cid], atol=1e-9)
        assert abs(got[2] - pinhole_intrinsics(inp.camera(cid))[2]) > 0.5  # the principal point moved
