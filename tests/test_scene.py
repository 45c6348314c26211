"""posesplat.scene: COLMAP I/O and validation, undistortion, image loading, writing."""

from __future__ import annotations

import math
import shutil
import struct
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from shared_data import FOX, SACRE, needs
import torch

from posesplat.errors import InputError
from posesplat.scene import (
    Scene,
    all_observations,
    detect_format,
    downscaled_size,
    image_observations,
    image_pose,
    load_model,
    pinhole_intrinsics,
    points3d,
    scale_intrinsics,
    write_refined_model,
)

pytestmark = needs(FOX / "sparse" / "0", SACRE / "sparse" / "0")


@pytest.fixture(scope="module")
def fox():
    return Scene.load(FOX / "sparse" / "0", FOX / "images")


@pytest.fixture(scope="module")
def sacre():
    return Scene.load(SACRE / "sparse" / "0", SACRE / "images")


def copy_model(src: Path, dst: Path) -> Path:
    dst.mkdir(parents=True)
    for f in src.iterdir():
        shutil.copyfile(f, dst / f.name)
    return dst


# ---------------------------------------------------------------------------------------------
# loading


def test_load_binary_fox():
    rec, fmt = load_model(FOX / "sparse" / "0")
    assert fmt == "bin"
    assert rec.num_reg_images() == 50 and rec.num_points3D() == 13822 and rec.num_cameras() == 1
    assert rec.camera(1).model_name == "OPENCV"


def test_load_text_sacre_coeur():
    rec, fmt = load_model(SACRE / "sparse" / "0")
    assert fmt == "txt"
    assert rec.num_reg_images() == 10 and rec.num_points3D() == 1484 and rec.num_cameras() == 10
    assert {c.model_name for c in rec.cameras.values()} == {"SIMPLE_RADIAL"}


def test_detect_format_prefers_binary(tmp_path):
    d = copy_model(SACRE / "sparse" / "0", tmp_path / "m")
    assert detect_format(d) == "txt"
    rec = pycolmap.Reconstruction(str(d))
    rec.write(str(d))
    assert detect_format(d) == "bin"


def test_scene_fields(fox):
    assert len(fox) == 50
    assert [im.image_id for im in fox.images] == sorted(fox.reconstruction.reg_image_ids())
    for im in fox.images[:5]:
        assert im.viewmat.dtype == torch.float64 and im.viewmat.shape == (4, 4)
        expected = fox.reconstruction.image(im.image_id).cam_from_world().matrix()
        assert np.array_equal(im.viewmat[:3].numpy(), expected)
        assert torch.equal(im.viewmat[3], torch.tensor([0, 0, 0, 1.0], dtype=torch.float64))
        assert im.name == fox.reconstruction.image(im.image_id).name
        assert fox.image_index(im.image_id) == im.index
    cam = fox.cameras[1]
    params = fox.reconstruction.camera(1).params
    assert cam.full_intrinsics == tuple(params[:4]) and cam.distorted
    assert cam.dist_coeffs == tuple(params[4:8])


def test_downscale_intrinsics_exact_and_rounded():
    rec, fmt = load_model(FOX / "sparse" / "0")
    s4 = Scene(rec, FOX / "images", downscale=4)
    cam = s4.cameras[1]
    assert (cam.render_width, cam.render_height) == (270, 480)
    fx, fy, cx, cy = cam.full_intrinsics
    assert cam.intrinsics() == (fx / 4, fy / 4, cx / 4, cy / 4)  # sizes divide exactly: 1/s exactly

    rec, _ = load_model(SACRE / "sparse" / "0")
    s3 = Scene(rec, SACRE / "images", downscale=3)
    for c in s3.cameras.values():
        assert (c.render_width, c.render_height) == (round(c.width / 3), round(c.height / 3))
        sx, sy = c.render_width / c.width, c.render_height / c.height
        assert c.intrinsics() == pytest.approx((c.fx * sx, c.fy * sy, c.cx * sx, c.cy * sy), rel=1e-15)
    c = s3.cameras[1]  # 780 x 1063 -> 260 x 354: y is rounded, so cy' != cy / 3
    assert (c.render_width, c.render_height) == (260, 354)
    assert c.intrinsics()[3] == pytest.approx(531.5 * 354 / 1063) and c.intrinsics()[3] != pytest.approx(531.5 / 3)
    assert downscaled_size(5, 3, 10) == (1, 1)
    assert scale_intrinsics((10.0, 20.0, 5.0, 6.0), (10, 20), (5, 5)) == (5.0, 5.0, 2.5, 1.5)


# ---------------------------------------------------------------------------------------------
# undistortion


@pytest.mark.parametrize("which", ["fox", "sacre"])
def test_undistort_maps_match_pycolmap_model(which, fox, sacre):
    """Every map entry (sampled grid) equals pycolmap's distortion of the pinhole ray of that pixel."""
    scene = fox if which == "fox" else sacre
    for cid in list(scene.cameras)[:4]:
        cam = scene.cameras[cid]
        m1, m2 = scene.undistort_maps(cid)
        assert m1.shape == (cam.height, cam.width) and m2.shape == (cam.height, cam.width)
        v, u = np.mgrid[0:cam.height:23, 0:cam.width:29]
        rays = np.stack([(u + 0.5 - cam.cx) / cam.fx, (v + 0.5 - cam.cy) / cam.fy, np.ones(u.shape)], -1).reshape(-1, 3)
        proj = scene.reconstruction.camera(cid).img_from_cam(rays)  # COLMAP pixel coords (+0.5 centres)
        np.testing.assert_allclose(m1[v, u].reshape(-1) + 0.5, proj[:, 0], atol=2e-3)
        np.testing.assert_allclose(m2[v, u].reshape(-1) + 0.5, proj[:, 1], atol=2e-3)


def test_undistort_known_point(fox):
    """A model point projected with the OPENCV model on the photo lands, after undistortion, where
    the pinhole camera projects it (the undistortion map at u_pinhole points to u_distorted)."""
    rec = fox.reconstruction
    info = fox.images[7]
    cam = fox.cameras[info.camera_id]
    xyz, uv, _ = image_observations(rec, info.image_id)
    T = info.viewmat.numpy()
    pc = xyz @ T[:3, :3].T + T[:3, 3]
    # pick a point far from the centre, where distortion is large
    dist_px = np.hypot(*(pc[:, :2] / pc[:, 2:] * [cam.fx, cam.fy]).T)
    k = int(np.argmax(np.where((uv[:, 0] > 40) & (uv[:, 0] < cam.width - 40) & (uv[:, 1] > 40) & (uv[:, 1] < cam.height - 40), dist_px, -1)))
    u_d = rec.camera(cam.camera_id).img_from_cam(pc[k])
    u_p = np.array([cam.fx * pc[k, 0] / pc[k, 2] + cam.cx, cam.fy * pc[k, 1] / pc[k, 2] + cam.cy])
    assert np.linalg.norm(u_d - u_p) > 2  # the distortion matters here
    assert np.linalg.norm(u_d - uv[k]) < 5  # and the model's keypoint agrees with the model
    m1, m2 = fox.undistort_maps(cam.camera_id)
    sample = cv2.remap(np.stack([m1, m2], -1), np.float32([[u_p[0] - 0.5]]), np.float32([[u_p[1] - 0.5]]), cv2.INTER_LINEAR)
    np.testing.assert_allclose(sample[0, 0] + 0.5, u_d, atol=0.03)  # bilinear interpolation of the map


def test_undistorting_with_wrong_intrinsics_still_gives_the_true_pinhole_camera(fox):
    """Refinement fits a pinhole camera to photos undistorted with the input's (wrong) fx, fy, cx, cy
    and writes it back with the distortion kept: that pinhole camera must be the true one. Fox's
    OPENCV camera as the truth, the input 3 % long and (-5.5, 8.4) px off; the best pinhole fit of
    the undistorted pixels' true rays is within 0.05 % and 0.2 px of the truth (measured: 0.01 %,
    0.07 px; 0.16 px RMS left over)."""
    import dataclasses

    from posesplat.scene import _undistort_maps

    true = fox.cameras[1]
    wrong = dataclasses.replace(true, fx=true.fx * 1.03, fy=true.fy * 1.03, cx=true.cx - 5.45, cy=true.cy + 8.38)
    m1, m2 = _undistort_maps(wrong)
    v, u = np.mgrid[0:true.height:17, 0:true.width:13]
    photo = np.stack([m1[v, u].ravel() + 0.5, m2[v, u].ravel() + 0.5], 1)  # COLMAP pixel coords
    inside = (photo[:, 0] > 0) & (photo[:, 0] < true.width) & (photo[:, 1] > 0) & (photo[:, 1] < true.height)
    rays = np.asarray(fox.reconstruction.camera(1).cam_from_img(photo[inside]))[:, :2]
    pix = np.stack([u.ravel() + 0.5, v.ravel() + 0.5], 1)[inside]
    fx, cx = np.linalg.lstsq(np.stack([rays[:, 0], np.ones(len(rays))], 1), pix[:, 0], rcond=None)[0]
    fy, cy = np.linalg.lstsq(np.stack([rays[:, 1], np.ones(len(rays))], 1), pix[:, 1], rcond=None)[0]
    assert abs(fx / true.fx - 1) < 5e-4 and abs(fy / true.fy - 1) < 5e-4
    assert abs(cx - true.cx) < 0.2 and abs(cy - true.cy) < 0.2
    # and the wrong camera would be far off: the check can fail
    assert abs(wrong.fx / fx - 1) > 0.02


def test_undistorted_image_content(tmp_path, fox):
    rec = fox.reconstruction
    info = fox.images[3]
    cam = fox.cameras[info.camera_id]
    # a 3D point in the camera frame near the top-left corner region
    pc = np.array([-0.28, -0.5, 1.0])
    u_d = rec.camera(cam.camera_id).img_from_cam(pc)
    u_p = np.array([cam.fx * pc[0] + cam.cx, cam.fy * pc[1] + cam.cy])
    assert np.linalg.norm(u_d - u_p) > 10
    yy, xx = np.mgrid[0:cam.height, 0:cam.width]
    blob = np.exp(-((xx + 0.5 - u_d[0]) ** 2 + (yy + 0.5 - u_d[1]) ** 2) / (2 * 2.0**2))
    img = np.repeat((blob * 65535).astype(np.uint16)[..., None], 3, axis=2)
    imgs = tmp_path / "images"
    imgs.mkdir()
    cv2.imwrite(str(imgs / info.name), img)
    scene = Scene(rec, imgs, model_format="bin", check_images=False)
    out = scene.image(info.index)[..., 0].numpy().astype(np.float64)
    assert out.shape == (cam.height, cam.width)
    w = np.where(out > 0.05, out, 0)
    centroid = np.array([(w * (xx + 0.5)).sum(), (w * (yy + 0.5)).sum()]) / w.sum()
    np.testing.assert_allclose(centroid, u_p, atol=0.15)
    mask = scene.valid_mask(cam.camera_id)
    assert mask.shape == (cam.height, cam.width) and float(mask.max()) == 1.0


# ---------------------------------------------------------------------------------------------
# images


def test_image_loading_and_cache():
    rec, _ = load_model(FOX / "sparse" / "0")
    scene = Scene(rec, FOX / "images", downscale=8, cache_bytes=3 * 240 * 135 * 3 * 4)
    a = scene.image(0)
    assert a.shape == (240, 135, 3) and a.dtype == torch.float32
    assert float(a.min()) >= 0.0 and float(a.max()) <= 1.0 and float(a.mean()) > 0.05
    assert scene.image(0) is a  # cached
    for i in range(1, 5):
        scene.image(i)
    assert scene._cache.nbytes <= scene._cache.max_bytes and len(scene._cache) == 3
    assert scene.image(0) is not a  # evicted (LRU), reloaded identically
    assert torch.equal(scene.image(0), a)


def test_image_is_rgb_area_downscaled(tmp_path):
    """A pinhole (undistorted) camera: the loaded image is the photo, RGB, INTER_AREA-resized."""
    rec, _ = load_model(SACRE / "sparse" / "0")
    cam = rec.camera(2)
    cam.params = np.array([cam.params[0], cam.params[1], cam.params[2], 0.0])  # k = 0: no distortion
    scene = Scene(rec, SACRE / "images", downscale=2)
    idx = next(im.index for im in scene.images if im.camera_id == 2)
    assert not scene.cameras[2].distorted
    bgr = cv2.imread(str(scene.images[idx].path), cv2.IMREAD_COLOR)
    exp = cv2.resize(bgr[..., ::-1].astype(np.float32) / 255, (540, 348), interpolation=cv2.INTER_AREA)
    np.testing.assert_allclose(scene.image(idx).numpy(), exp, atol=1e-5)


def test_pyramid(fox):
    levels = fox.pyramid(0, 4)
    assert [tuple(p.shape) for p in levels] == [(1920, 1080, 3), (960, 540, 3), (480, 270, 3), (240, 135, 3)]
    assert torch.equal(levels[0], fox.image(0))
    assert abs(float(levels[3].mean()) - float(levels[0].mean())) < 0.02
    K = fox.intrinsics(0, size=(135, 240))
    assert torch.allclose(K, fox.intrinsics(0) / 8)


def test_points3d(fox):
    xyz, rgb = points3d(fox)
    assert xyz.shape == (13822, 3) and rgb.shape == (13822, 3)
    assert xyz.dtype == torch.float32 and rgb.dtype == torch.float32
    assert 0 <= float(rgb.min()) and float(rgb.max()) <= 1
    pid = sorted(fox.reconstruction.points3D)[10]
    p = fox.reconstruction.points3D[pid]
    np.testing.assert_allclose(xyz[10].numpy(), p.xyz, rtol=1e-6)
    np.testing.assert_allclose(rgb[10].numpy(), p.color / 255.0, rtol=1e-6)


def test_observations(fox):
    obs = all_observations(fox.reconstruction)
    assert sum(len(v[0]) for v in obs.values()) == fox.reconstruction.compute_num_observations()
    iid = fox.images[0].image_id
    a = image_observations(fox.reconstruction, iid)
    for x, y in zip(a, obs[iid]):
        np.testing.assert_array_equal(x, y)


# ---------------------------------------------------------------------------------------------
# writing


def _poses(rec):
    return {i: image_pose(rec, i) for i in rec.reg_image_ids()}


def _assert_same_model(a: pycolmap.Reconstruction, b: pycolmap.Reconstruction, atol=0.0):
    assert sorted(a.reg_image_ids()) == sorted(b.reg_image_ids())
    for i in a.reg_image_ids():
        assert a.image(i).name == b.image(i).name and a.image(i).camera_id == b.image(i).camera_id
        np.testing.assert_allclose(image_pose(a, i), image_pose(b, i), atol=atol, rtol=0)
        assert a.image(i).num_points2D() == b.image(i).num_points2D()
    assert sorted(a.cameras) == sorted(b.cameras)
    for c in a.cameras:
        assert a.camera(c).model_name == b.camera(c).model_name
        np.testing.assert_array_equal(a.camera(c).params, b.camera(c).params)
    assert sorted(a.points3D) == sorted(b.points3D)
    for p in list(a.points3D)[::97]:
        np.testing.assert_array_equal(a.points3D[p].xyz, b.points3D[p].xyz)
        assert a.points3D[p].track.length() == b.points3D[p].track.length()


@pytest.mark.parametrize("which", ["fox", "sacre"])
def test_round_trip(which, tmp_path, fox, sacre):
    scene = fox if which == "fox" else sacre
    vm = {im.image_id: im.viewmat for im in scene.images}
    K = {cid: c.full_intrinsics for cid, c in scene.cameras.items()}
    out = write_refined_model(scene, vm, K, tmp_path / "out" / "sparse" / "0")
    assert detect_format(out) == scene.model_format
    back, fmt = load_model(out)
    assert fmt == scene.model_format
    _assert_same_model(scene.reconstruction, back, atol=1e-14)
    assert [p.name for p in (tmp_path / "out" / "sparse").iterdir()] == ["0"]  # no temporary left


def test_refined_values_land_in_model(tmp_path, fox):
    rec = fox.reconstruction
    before = np.array(rec.camera(1).params)
    iid = fox.images[5].image_id
    T = fox.images[5].viewmat.clone()
    c, s = math.cos(0.01), math.sin(0.01)
    T = torch.tensor([[c, -s, 0, 0.1], [s, c, 0, -0.2], [0, 0, 1, 0.3], [0, 0, 0, 1]], dtype=torch.float64) @ T
    newK = (1400.0, 1390.0, 548.5, 955.25)
    out = write_refined_model(fox, {iid: T}, {1: newK}, tmp_path / "m")
    back, _ = load_model(out)
    np.testing.assert_allclose(image_pose(back, iid), T.numpy(), atol=1e-12)
    other = fox.images[6].image_id
    np.testing.assert_array_equal(image_pose(back, other), image_pose(rec, other))
    p = np.array(back.camera(1).params)
    assert back.camera(1).model_name == "OPENCV"
    np.testing.assert_array_equal(p[:4], newK)
    np.testing.assert_array_equal(p[4:], before[4:])  # k1, k2, p1, p2 unchanged
    np.testing.assert_array_equal(np.array(rec.camera(1).params), before)  # input untouched
    assert pinhole_intrinsics(back.camera(1)) == newK
    assert back.num_points3D() == rec.num_points3D()


def test_single_focal_writeback(tmp_path, sacre):
    out = write_refined_model(sacre, {}, {3: (880.0, 870.0, 530.0, 350.0)}, tmp_path / "m")
    back, fmt = load_model(out)
    assert fmt == "txt"
    p = back.camera(3).params
    np.testing.assert_allclose(p, [875.0, 530.0, 350.0, sacre.reconstruction.camera(3).params[3]])


def test_write_replaces_model_folder_only(tmp_path, sacre):
    vm = {im.image_id: im.viewmat for im in sacre.images}
    out = tmp_path / "out"
    write_refined_model(sacre, vm, {}, out)
    write_refined_model(sacre, vm, {}, out)  # replacing an existing model folder is fine
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    (out / "notes.md").write_text("mine")
    with pytest.raises(InputError, match="out"):
        write_refined_model(sacre, vm, {}, out)
    assert (out / "notes.md").read_text() == "mine"


def test_write_refuses_input_folder_and_nan(tmp_path):
    model = copy_model(SACRE / "sparse" / "0", tmp_path / "in")
    scene = Scene.load(model, SACRE / "images")
    before = {f.name: f.read_bytes() for f in model.iterdir()}
    with pytest.raises(InputError, match="input model"):
        write_refined_model(scene, {}, {}, model)
    with pytest.raises(InputError, match="input model"):
        write_refined_model(scene, {}, {}, tmp_path)
    assert {f.name: f.read_bytes() for f in model.iterdir()} == before
    T = scene.images[0].viewmat.clone()
    T[0, 3] = float("nan")
    with pytest.raises(InputError, match="NaN") as e:
        write_refined_model(scene, {scene.images[0].image_id: T}, {}, tmp_path / "o")
    assert "o" in str(e.value) and not (tmp_path / "o").exists()
    with pytest.raises(InputError, match="NaN"):
        write_refined_model(scene, {}, {1: (float("nan"), 1.0, 1.0, 1.0)}, tmp_path / "o")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in"]


# ---------------------------------------------------------------------------------------------
# bad input: every case is an InputError whose one-line message names the file


def _edit_lines(path: Path, fn):
    lines = path.read_text().split("\n")
    data = [i for i, l in enumerate(lines) if l.strip() and not l.startswith("#")]
    fn(lines, data)
    path.write_text("\n".join(lines))


def _set_token(lines, i, k, value):
    t = lines[i].split()
    t[k] = value
    lines[i] = " ".join(t)


def _bin_truncate(name, size):
    def f(d: Path):
        b = (d / name).read_bytes()
        (d / name).write_bytes(b[:size])
    return f


def _bin_append(name):
    def f(d: Path):
        with open(d / name, "ab") as fh:
            fh.write(b"\0\0\0")
    return f


def _bin_nan_pose(d: Path):
    b = bytearray((d / "images.bin").read_bytes())
    b[8 + 4:8 + 12] = struct.pack("<d", float("nan"))  # qw of the first image
    (d / "images.bin").write_bytes(bytes(b))


def _bin_nan_point(d: Path):
    b = bytearray((d / "points3D.bin").read_bytes())
    b[8 + 8:8 + 16] = struct.pack("<d", float("inf"))  # x of the first point
    (d / "points3D.bin").write_bytes(bytes(b))


def _txt(name, fn):
    return lambda d: _edit_lines(d / name, fn)


BIN_CASES = {
    "truncated cameras": (_bin_truncate("cameras.bin", 50), "cameras.bin"),
    "truncated images": (_bin_truncate("images.bin", 100000), "images.bin"),
    "truncated points": (_bin_truncate("points3D.bin", 100000), "points3D.bin"),
    "empty images": (_bin_truncate("images.bin", 0), "images.bin"),
    "trailing bytes": (_bin_append("cameras.bin"), "cameras.bin"),
    "missing points": (lambda d: (d / "points3D.bin").unlink(), "points3D.bin"),
    "nan pose": (_bin_nan_pose, "images.bin"),
    "inf point": (_bin_nan_point, "points3D.bin"),
}

TXT_CASES = {
    "garbage camera": (_txt("cameras.txt", lambda L, d: L.__setitem__(d[0], "1 SIMPLE_RADIAL abc")), "cameras.txt"),
    "unknown model": (_txt("cameras.txt", lambda L, d: _set_token(L, d[0], 1, "FOO")), "cameras.txt"),
    "unsupported model": (_txt("cameras.txt", lambda L, d: _set_token(L, d[0], 1, "SIMPLE_RADIAL_FISHEYE")), "cameras.txt"),
    "zero focal": (_txt("cameras.txt", lambda L, d: _set_token(L, d[0], 4, "0")), "cameras.txt"),
    "negative focal": (_txt("cameras.txt", lambda L, d: _set_token(L, d[1], 4, "-800")), "cameras.txt"),
    "nan focal": (_txt("cameras.txt", lambda L, d: _set_token(L, d[1], 4, "nan")), "cameras.txt"),
    "truncated images": (lambda d: (d / "images.txt").write_text((d / "images.txt").read_text()[:50000]), "images.txt"),
    "duplicate names": (_txt("images.txt", lambda L, d: _set_token(L, d[2], 9, L[d[0]].split()[9])), "images.txt"),
    "nan pose": (_txt("images.txt", lambda L, d: _set_token(L, d[0], 5, "nan")), "images.txt"),
    "unknown camera": (_txt("images.txt", lambda L, d: _set_token(L, d[0], 8, "99")), "images.txt"),
    "nan point": (_txt("points3D.txt", lambda L, d: _set_token(L, d[3], 2, "nan")), "points3D.txt"),
    "truncated points": (lambda d: (d / "points3D.txt").write_text((d / "points3D.txt").read_text()[:50000]), "points3D.txt"),
    "empty points": (_txt("points3D.txt", lambda L, d: [L.__setitem__(i, "") for i in d]), "points3D.txt"),
    "bad track image": (_txt("points3D.txt", lambda L, d: _set_token(L, d[0], 8, "77")), "points3D.txt"),
    "bad track index": (_txt("points3D.txt", lambda L, d: _set_token(L, d[0], 9, "99999")), "points3D.txt"),
    "missing cameras": (lambda d: (d / "cameras.txt").unlink(), "cameras.txt"),
}


def _check_error(excinfo, name):
    msg = str(excinfo.value)
    assert name in msg, msg
    assert "\n" not in msg


@pytest.mark.parametrize("case", list(BIN_CASES))
def test_bad_binary_model(case, tmp_path):
    edit, name = BIN_CASES[case]
    d = copy_model(FOX / "sparse" / "0", tmp_path / "m")
    edit(d)
    with pytest.raises(InputError) as e:
        load_model(d)
    _check_error(e, name)


@pytest.mark.parametrize("case", list(TXT_CASES))
def test_bad_text_model(case, tmp_path):
    edit, name = TXT_CASES[case]
    d = copy_model(SACRE / "sparse" / "0", tmp_path / "m")
    edit(d)
    with pytest.raises(InputError) as e:
        load_model(d)
    _check_error(e, name)


def test_bad_rig_files(tmp_path, fox):
    out = write_refined_model(fox, {}, {}, tmp_path / "m")  # pycolmap 4.x writes rigs.bin and frames.bin
    assert (out / "frames.bin").is_file() and (out / "rigs.bin").is_file()
    load_model(out)
    b = (out / "frames.bin").read_bytes()
    (out / "frames.bin").write_bytes(b[:-10])
    with pytest.raises(InputError) as e:
        load_model(out)
    _check_error(e, "frames.bin")
    (out / "frames.bin").unlink()
    with pytest.raises(InputError) as e:
        load_model(out)
    _check_error(e, "frames.bin")


def test_bad_paths(tmp_path):
    with pytest.raises(InputError) as e:
        load_model(tmp_path / "nowhere")
    _check_error(e, "nowhere")
    with pytest.raises(InputError) as e:
        load_model(tmp_path)
    _check_error(e, str(tmp_path))
    with pytest.raises(InputError) as e:
        Scene.load(SACRE / "sparse" / "0", tmp_path / "no_images")
    _check_error(e, "no_images")


def test_bad_images(tmp_path):
    rec, _ = load_model(SACRE / "sparse" / "0")
    imgs = tmp_path / "images"
    imgs.mkdir()
    names = [rec.image(i).name for i in sorted(rec.reg_image_ids())]
    for n in names[1:]:
        shutil.copyfile(SACRE / "images" / n, imgs / n)
    with pytest.raises(InputError) as e:  # missing
        Scene(rec, imgs)
    _check_error(e, names[0])
    (imgs / names[0]).write_bytes(b"not a jpeg at all")
    scene = Scene(rec, imgs)
    with pytest.raises(InputError) as e:  # unreadable
        scene.image(0)
    _check_error(e, names[0])
    cam = scene.camera_of(1)
    cv2.imwrite(str(imgs / names[1]), np.zeros((cam.height + 1, cam.width, 3), np.uint8))
    with pytest.raises(InputError) as e:  # wrong size
        scene.image(1)
    _check_error(e, names[1])
    assert "pixels" in str(e.value)


def test_input_error_is_one_line():
    e = InputError("a/b.txt", "line one\nline two")
    assert str(e) == "a/b.txt: line one line two" and e.path == "a/b.txt"
    assert str(InputError("x\ny")) == "x y"


def test_auto_downscale_leaves_at_least_min_long_side_pixels(tmp_path, demo):
    from posesplat.scene import Scene, auto_downscale

    assert auto_downscale([(1920, 1080)], 400) == 4.0  # 480 px; 8 would leave 240
    assert auto_downscale([(800, 600)], 400) == 2.0 and auto_downscale([(800, 600)], 401) == 1.0
    assert auto_downscale([(640, 480), (4000, 3000)], 400) == 8.0  # the largest camera
    assert auto_downscale([(100, 80)], 400) == 1.0 and auto_downscale([(10**6, 10)], 1) == 64.0
    # the demo's 240x180 camera: kept whole at 400 px, halved at 100
    assert Scene.load(demo / "sparse" / "0", demo / "images", downscale=0).downscale == 1.0
    scene = Scene.load(demo / "sparse" / "0", demo / "images", downscale=0, min_long_side=100)
    assert scene.downscale == 2.0 and scene.cameras[1].render_width == 120
