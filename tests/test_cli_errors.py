"""Bad input through the REAL command line (issue 5, reliability).

Every case is a copy of the demo model (binary, or a text copy written by pycolmap) or of its
images, damaged in one way, run through ``python -m posesplat.cli`` in a subprocess. Each must give:
exit status 2, exactly one line on stderr (``refine-cameras: error: <file>: <problem>``) naming the
file or folder and the problem, no traceback, nothing on stdout, every input file byte-identical
afterwards, and no output at all (no --out, no ``.<out>.*.partial`` staging folder, no checkpoint,
no parent folder created for --out).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import struct
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from cli_runner import run_cli
from colmap_text import edit_data_line
from posesplat.scene import image_pose, set_image_pose
from small_models import subset_text_model

pytestmark = pytest.mark.slow  # runs the refiner or subprocesses: pytest -m "not slow" leaves it out

# A run that finishes in a few seconds (used for the one case that needs a finished run).
TINY = ["--quiet", "--no-rerun", "--set", "optim.steps=20", "--set", "cameras.warmup=5",
        "--set", "data.downscale=4", "--set", "splats.densify_from=5", "--set", "splats.densify_until=15",
        "--set", "splats.densify_every=5", "--set", "optim.threads=1"]
PREFIX = "refine-cameras: error: "


# --------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------


def cli(*args: str, prefix: tuple = (), timeout: float = 120, cwd: str | os.PathLike = "/") -> subprocess.CompletedProcess:
    """``python -m posesplat.cli ARGS`` in a new process (tests/cli_runner.py: forked from a server
    that imported torch once; a plain subprocess under a ``prefix`` command)."""
    return run_cli(args, cwd=cwd, timeout=timeout, prefix=prefix)


def tree_hashes(*roots: Path) -> dict:
    """path -> sha256 of the bytes (and mode) of every file under the roots (or of a root file)."""
    out = {}
    for root in roots:
        root = Path(root)
        files = [root] if root.is_file() else sorted(p for p in root.rglob("*") if p.is_file())
        for p in files:
            out[str(p)] = (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mode)
    return out


def listing(folder: Path) -> list:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*")) if folder.is_dir() else []


def patch(path: Path, offset: int, fmt: str, *values) -> None:
    data = bytearray(path.read_bytes())
    struct.pack_into(fmt, data, offset, *values)
    path.write_bytes(bytes(data))


def truncate(path: Path, frac: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * frac)])


def cut_text_at_line(path: Path, k: int, keep_tokens: int) -> None:
    """Truncate a text file in the middle of its k-th data line (keeping that line's first tokens)."""
    lines = path.read_text().splitlines()
    data = [i for i, line in enumerate(lines) if line.strip() and not line.startswith("#")]
    i = data[k]
    head = "\n".join(lines[:i])
    path.write_text(head + "\n" + " ".join(lines[i].split()[:keep_tokens]))


def only_comments(path: Path) -> None:
    path.write_text("".join(line + "\n" for line in path.read_text().splitlines() if line.startswith("#")))


# Binary layouts (COLMAP): cameras.bin = u64 n, then per camera u32 id, i32 model, u64 w, u64 h, f64 params;
# images.bin = u64 n, then u32 id, 7 f64 (qw qx qy qz tx ty tz), u32 camera, name\0, u64 n2d, (f64 f64 u64)*;
# points3D.bin = u64 n, then u64 id, 3 f64 xyz, 3 u8 rgb, f64 error, u64 track length, (u32 u32)*;
# frames.bin = u64 n, then u32 id, u32 rig, 7 f64 pose, u32 n, (i32 u32 u64)*.
CAM_FX = 32
IMG_QW = 12
PT_X = 16
FRAME_TZ = 16 + 6 * 8


@dataclass
class Case:
    model: Path
    images: Path
    named: Path | None  # the file or folder the message must name (None: the message is not about a file)
    words: tuple  # lower-case fragments the message must contain (the problem)
    args: list = field(default_factory=list)
    out: Path | None = None  # default: <case>/runs/out (runs/ exists and is empty)
    prefix: tuple = ()
    out_arg: str | None = None  # what --out says, if not str(out) (e.g. "." with cwd=out)
    cwd: Path | None = None  # the command's working folder (default /)


def _bin(tmp: Path, demo: Path) -> Path:
    return Path(shutil.copytree(demo / "sparse" / "0", tmp / "model"))


def _txt(tmp: Path, text_model: Path) -> Path:
    return Path(shutil.copytree(text_model, tmp / "model"))


def _images(tmp: Path, demo: Path) -> Path:
    return Path(shutil.copytree(demo / "images", tmp / "images"))


# Each builder: (case folder, demo scene, text model) -> Case.
def _c_trunc_bin(name):
    def build(tmp, demo, txt):
        m = _bin(tmp, demo)
        truncate(m / f"{name}.bin")
        return Case(m, demo / "images", m / f"{name}.bin", ("truncated",))
    return build


def _c_trunc_txt(name, k, keep, words):
    def build(tmp, demo, txt):
        m = _txt(tmp, txt)
        cut_text_at_line(m / f"{name}.txt", k, keep)
        return Case(m, demo / "images", m / f"{name}.txt", words)
    return build


def c_corrupt_cameras_bin_model_id(tmp, demo, txt):
    m = _bin(tmp, demo)
    patch(m / "cameras.bin", 12, "<i", 999)
    return Case(m, demo / "images", m / "cameras.bin", ("unknown camera model id 999",))


def c_corrupt_images_bin_count(tmp, demo, txt):
    m = _bin(tmp, demo)
    patch(m / "images.bin", 0, "<Q", 10 ** 12)
    return Case(m, demo / "images", m / "images.bin", ("corrupt",))


def c_corrupt_points_bin_trailing(tmp, demo, txt):
    m = _bin(tmp, demo)
    with open(m / "points3D.bin", "ab") as f:
        f.write(b"\x01\x02\x03\x04\x05")
    return Case(m, demo / "images", m / "points3D.bin", ("corrupt", "5 unexpected bytes"))


def c_corrupt_images_txt_number(tmp, demo, txt):
    m = _txt(tmp, txt)
    edit_data_line(m / "images.txt", 2, lambda t: t[:1] + ["0.7x"] + t[2:])  # line 2 = image 2's pose line
    return Case(m, demo / "images", m / "images.txt", ("not a number",))


def c_corrupt_cameras_txt_binary(tmp, demo, txt):
    m = _txt(tmp, txt)
    (m / "cameras.txt").write_bytes(b"1 PINHOLE 240 180 \xff\xfe\x00\x81 1 2 3\n")
    return Case(m, demo / "images", m / "cameras.txt", ("utf-8",))


def c_missing_image(tmp, demo, txt):
    imgs = _images(tmp, demo)
    (imgs / "view_03.png").unlink()
    return Case(demo / "sparse" / "0", imgs, imgs / "view_03.png", ("missing",))


def c_image_wrong_size(tmp, demo, txt):
    imgs = _images(tmp, demo)
    cv2.imwrite(str(imgs / "view_05.png"), np.full((90, 120, 3), 128, np.uint8))
    return Case(demo / "sparse" / "0", imgs, imgs / "view_05.png", ("120x90", "240x180"))


def c_image_corrupt(tmp, demo, txt):
    imgs = _images(tmp, demo)
    (imgs / "view_07.png").write_bytes(b"this is not a png")
    return Case(demo / "sparse" / "0", imgs, imgs / "view_07.png", ("not an image",))


def c_image_truncated(tmp, demo, txt):
    imgs = _images(tmp, demo)  # the header (and size) is intact: only a look at the whole file tells
    data = (imgs / "view_09.png").read_bytes()
    (imgs / "view_09.png").write_bytes(data[: len(data) // 3])
    return Case(demo / "sparse" / "0", imgs, imgs / "view_09.png", ("truncated or corrupt",))


def c_images_folder_missing(tmp, demo, txt):
    return Case(demo / "sparse" / "0", tmp / "no-images", tmp / "no-images", ("does not exist",))


def c_model_file_missing(tmp, demo, txt):
    m = _bin(tmp, demo)
    (m / "points3D.bin").unlink()
    return Case(m, demo / "images", m / "points3D.bin", ("missing",))


def c_duplicate_names_bin(tmp, demo, txt):
    m = _bin(tmp, demo)
    p = m / "images.bin"
    data = p.read_bytes()
    assert data.count(b"view_01.png\0") == 1
    p.write_bytes(data.replace(b"view_01.png\0", b"view_00.png\0"))
    return Case(m, demo / "images", p, ("same name", "view_00.png"))


def c_duplicate_names_txt(tmp, demo, txt):
    m = _txt(tmp, txt)
    edit_data_line(m / "images.txt", 2, lambda t: t[:9] + ["view_00.png"])
    return Case(m, demo / "images", m / "images.txt", ("same name", "view_00.png"))


def c_nan_pose_images_bin(tmp, demo, txt):
    m = _bin(tmp, demo)
    patch(m / "images.bin", IMG_QW, "<d", float("nan"))
    return Case(m, demo / "images", m / "images.bin", ("nan or inf", "pose"))


def c_inf_pose_frames_bin(tmp, demo, txt):
    m = _bin(tmp, demo)
    patch(m / "frames.bin", FRAME_TZ, "<d", float("inf"))
    return Case(m, demo / "images", m / "frames.bin", ("nan or inf", "pose"))


def c_nan_point_bin(tmp, demo, txt):
    m = _bin(tmp, demo)
    patch(m / "points3D.bin", PT_X, "<d", float("nan"))
    return Case(m, demo / "images", m / "points3D.bin", ("nan or inf", "point"))


def c_inf_pose_images_txt(tmp, demo, txt):
    m = _txt(tmp, txt)
    edit_data_line(m / "images.txt", 0, lambda t: t[:5] + ["inf"] + t[6:])
    return Case(m, demo / "images", m / "images.txt", ("nan or inf", "pose"))


def c_nan_pose_frames_txt(tmp, demo, txt):
    m = _txt(tmp, txt)
    edit_data_line(m / "frames.txt", 1, lambda t: t[:3] + ["nan"] + t[4:])
    return Case(m, demo / "images", m / "frames.txt", ("nan or inf", "pose"))


def c_inf_point_txt(tmp, demo, txt):
    m = _txt(tmp, txt)
    edit_data_line(m / "points3D.txt", 0, lambda t: t[:2] + ["-inf"] + t[3:])
    return Case(m, demo / "images", m / "points3D.txt", ("nan or inf", "point"))


def c_zero_focal_bin(tmp, demo, txt):
    m = _bin(tmp, demo)
    patch(m / "cameras.bin", CAM_FX, "<d", 0.0)
    return Case(m, demo / "images", m / "cameras.bin", ("focal", "not positive"))


def c_negative_focal_txt(tmp, demo, txt):
    m = _txt(tmp, txt)
    edit_data_line(m / "cameras.txt", 0, lambda t: t[:5] + ["-216.24"] + t[6:])
    return Case(m, demo / "images", m / "cameras.txt", ("focal", "not positive"))


def c_empty_points_bin(tmp, demo, txt):
    m = _bin(tmp, demo)
    (m / "points3D.bin").write_bytes(struct.pack("<Q", 0))
    return Case(m, demo / "images", m / "points3D.bin", ("no 3d points",))


def c_empty_points_txt(tmp, demo, txt):
    m = _txt(tmp, txt)
    only_comments(m / "points3D.txt")
    return Case(m, demo / "images", m / "points3D.txt", ("no 3d points",))


def c_unknown_model_txt(tmp, demo, txt):
    m = _txt(tmp, txt)
    edit_data_line(m / "cameras.txt", 0, lambda t: t[:1] + ["BANANA_CAM"] + t[2:])
    return Case(m, demo / "images", m / "cameras.txt", ("unknown camera model", "banana_cam"))


def c_fisheye_txt(tmp, demo, txt):
    m = _txt(tmp, txt)  # FISHEYE is a pycolmap model (f, cx, cy... 4 params) that posesplat does not support
    edit_data_line(m / "cameras.txt", 0, lambda t: t[:1] + ["FISHEYE"] + t[2:])
    return Case(m, demo / "images", m / "cameras.txt", ("unsupported camera model fisheye",))


def c_opencv_fisheye_bin(tmp, demo, txt):
    m = _bin(tmp, demo)
    mid = int(pycolmap.CameraModelId.OPENCV_FISHEYE)
    params = [216.24, 216.24, 120.0, 90.0, 0.01, 0.0, 0.0, 0.0]
    (m / "cameras.bin").write_bytes(struct.pack("<QIiQQ8d", 1, 1, mid, 240, 180, *params))
    return Case(m, demo / "images", m / "cameras.bin", ("unsupported camera model opencv_fisheye",))


# --- output folders --------------------------------------------------------------------------


def c_out_under_file(tmp, demo, txt):
    (tmp / "a-file").write_text("I am a file\n")
    out = tmp / "a-file" / "out"
    return Case(demo / "sparse" / "0", demo / "images", out, ("cannot create",), out=out)


def c_out_is_file(tmp, demo, txt):
    (tmp / "runs").mkdir()
    out = tmp / "runs" / "out"
    out.write_text("not a folder\n")
    return Case(demo / "sparse" / "0", demo / "images", out, ("already exists",), out=out)


def c_out_not_writable(tmp, demo, txt):
    locked = tmp / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    out = locked / "out"
    return Case(demo / "sparse" / "0", demo / "images", out, ("cannot write", "permission denied"), out=out,
                prefix=_unprivileged_prefix(locked))


# --- configuration ---------------------------------------------------------------------------


def _config_case(text: str, words: tuple):
    def build(tmp, demo, txt):
        cfg = tmp / "bad.yaml"
        cfg.write_text(text)
        return Case(demo / "sparse" / "0", demo / "images", cfg, words, args=["--config", str(cfg)])
    return build


def _set_case(item: str, words: tuple):
    def build(tmp, demo, txt):
        # the message names the --set item (there is no file)
        return Case(demo / "sparse" / "0", demo / "images", Path(item), words, args=["--set", item])
    return build


def c_config_diverges(tmp, demo, txt):
    # valid values that make the optimisation blow up: it fails during training, after the staging
    # folder was made (which must go), with a one-line diagnosis naming the step and the image
    return Case(demo / "sparse" / "0", demo / "images", None, ("non-finite", "image view_"),
                args=["--set", "splats.lr_scales=1e6"])


def c_camera_thrown_behind(tmp, demo, txt):
    # pose steps of ~1000 px with no warm-up throw the cameras through the scene: each such step is
    # undone, and when they keep coming the run stops with a diagnosis naming the step and the image
    return Case(demo / "sparse" / "0", demo / "images", None, ("behind the scene", "at step", "image view_"),
                args=["--set", "cameras.lr_pose=1000", "--set", "cameras.warmup=0"])


# --- issue 23: hostile input ------------------------------------------------------------------


def _outside_image(tmp: Path, demo: Path) -> Path:
    """A real photo of the scene outside the images folder: a name that reaches it would train."""
    return Path(shutil.copy(demo / "images" / "view_02.png", tmp / "outside.png"))


def c_name_dotdot_txt(tmp, demo, txt):
    m, imgs = _txt(tmp, txt), _images(tmp, demo)
    _outside_image(tmp, demo)
    edit_data_line(m / "images.txt", 2, lambda t: t[:9] + ["../outside.png"])  # line 2 = image 2's pose line
    return Case(m, imgs, m / "images.txt", ("'../outside.png'", "out of the images folder"))


def c_name_absolute_bin(tmp, demo, txt):
    m, imgs = _bin(tmp, demo), _images(tmp, demo)
    target = _outside_image(tmp, demo)
    p = m / "images.bin"
    p.write_bytes(p.read_bytes().replace(b"view_01.png\0", str(target).encode() + b"\0"))
    return Case(m, imgs, p, ("absolute path",))


def c_name_control_char_bin(tmp, demo, txt):
    m = _bin(tmp, demo)
    p = m / "images.bin"
    p.write_bytes(p.read_bytes().replace(b"view_04.png\0", b"view\n04.png\0"))
    return Case(m, demo / "images", p, ("control character",))


ALIAS_BOMB = "a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
    f"{b}: &{b} [{', '.join(['*' + a] * 9)}]\n" for a, b in zip("abcdefgh", "bcdefghi"))


def c_config_alias_bomb(tmp, demo, txt):
    cfg = tmp / "bomb.yaml"
    cfg.write_text(ALIAS_BOMB)  # 9**9 = 387 million strings once expanded
    assert len(ALIAS_BOMB) < 600
    return Case(demo / "sparse" / "0", demo / "images", cfg, ("aliases",), args=["--config", str(cfg)])


def c_config_dev_zero(tmp, demo, txt):
    return Case(demo / "sparse" / "0", demo / "images", Path("/dev/zero"), ("character device", "not a regular file"),
                args=["--config", "/dev/zero"])


def c_config_fifo(tmp, demo, txt):
    fifo = tmp / "config.fifo"  # its open() would wait for a writer forever
    os.mkfifo(fifo)
    return Case(demo / "sparse" / "0", demo / "images", fifo, ("fifo",), args=["--config", str(fifo)])


def c_config_too_large(tmp, demo, txt):
    cfg = tmp / "huge.yaml"
    cfg.write_text("optim:\n  steps: 20\n" + "# padding\n" * 120_000)
    return Case(demo / "sparse" / "0", demo / "images", cfg, ("larger than 1 mib",), args=["--config", str(cfg)])


def c_config_deeply_nested(tmp, demo, txt):
    cfg = tmp / "deep.yaml"
    cfg.write_text("optim: " + "[" * 50_000 + "]" * 50_000 + "\n")
    return Case(demo / "sparse" / "0", demo / "images", cfg, ("nested more than",), args=["--config", str(cfg)])


def c_config_number_too_long(tmp, demo, txt):
    cfg = tmp / "digits.yaml"
    cfg.write_text("optim:\n  steps: " + "9" * 6000 + "\n")
    return Case(demo / "sparse" / "0", demo / "images", cfg, ("4300 digits",), args=["--config", str(cfg)])


def c_config_out_of_range(tmp, demo, txt):
    cfg = tmp / "range.yaml"
    cfg.write_text("splats:\n  max_gaussians: 1000000000000\n")
    return Case(demo / "sparse" / "0", demo / "images", cfg, ("splats.max_gaussians", "<= 10000000"),
                args=["--config", str(cfg)])


def c_seed_option_too_big(tmp, demo, txt):
    return Case(demo / "sparse" / "0", demo / "images", None, ("optim.seed", "<= 4294967295"),
                args=["--seed", str(2 ** 70)])


def c_threads_option_too_big(tmp, demo, txt):
    return Case(demo / "sparse" / "0", demo / "images", None, ("optim.threads", "<= 1024"),
                args=["--threads", str(10 ** 9)])


def c_one_image(tmp, demo, txt):
    m = subset_text_model(txt, tmp / "model", [3], min_track=1)
    return Case(m, demo / "images", m / "images.txt", ("1 registered image", "at least 2"))


def c_points_behind_cameras(tmp, demo, txt):
    rec = pycolmap.Reconstruction(str(demo / "sparse" / "0"))
    turn = np.diag([-1.0, 1.0, -1.0, 1.0])  # half a turn about each camera's y axis: the scene behind it
    for iid in rec.reg_image_ids():
        set_image_pose(rec, iid, turn @ image_pose(rec, iid))
    m = tmp / "model"
    m.mkdir()
    rec.write(str(m))
    return Case(m, demo / "images", m / "images.bin", ("lie behind its camera",))


def c_out_dot(tmp, demo, txt):
    runs = tmp / "runs"
    runs.mkdir()  # empty: `--out .` there
    return Case(demo / "sparse" / "0", demo / "images", Path("."), ("current folder",), out=runs, out_arg=".",
                cwd=runs)


def c_out_inside_model(tmp, demo, txt):
    m = _bin(tmp, demo)
    out = m / "refined"
    return Case(m, demo / "images", out, ("inside the input model folder",), out=out)


def c_out_inside_images(tmp, demo, txt):
    imgs = _images(tmp, demo)
    out = imgs / "deeper" / "refined"
    return Case(demo / "sparse" / "0", imgs, out, ("inside the input images folder",), out=out)


def c_model_file_fifo(tmp, demo, txt):
    m = _bin(tmp, demo)
    (m / "points3D.bin").unlink()
    os.mkfifo(m / "points3D.bin")
    return Case(m, demo / "images", m / "points3D.bin", ("fifo", "not a regular file"))


def c_image_is_a_folder(tmp, demo, txt):
    imgs = _images(tmp, demo)
    (imgs / "view_03.png").unlink()
    (imgs / "view_03.png").mkdir()
    return Case(demo / "sparse" / "0", imgs, imgs / "view_03.png", ("is a folder", "not an image file"))


def c_image_fifo(tmp, demo, txt):
    imgs = _images(tmp, demo)
    (imgs / "view_06.png").unlink()
    os.mkfifo(imgs / "view_06.png")
    return Case(demo / "sparse" / "0", imgs, imgs / "view_06.png", ("fifo", "not an image file"))


def c_images_downscaled(tmp, demo, txt):
    imgs = _images(tmp, demo)
    for p in sorted(imgs.iterdir()):
        img = cv2.imread(str(p))
        cv2.imwrite(str(p), cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2), interpolation=cv2.INTER_AREA))
    return Case(demo / "sparse" / "0", imgs, imgs / "view_00.png", ("120x90", "240x180", "2x smaller", "data.downscale"))


def c_checkpoint_fifo(tmp, demo, txt):
    (tmp / "runs").mkdir()
    os.mkfifo(tmp / "runs" / "out.checkpoint.pt")
    return Case(demo / "sparse" / "0", demo / "images", tmp / "runs" / "out.checkpoint.pt", ("fifo",),
                args=["--resume"])


CASES = {
    # truncated (binary: cut at half the size; text: cut inside a data line)
    "truncated-cameras.bin": _c_trunc_bin("cameras"),
    "truncated-images.bin": _c_trunc_bin("images"),
    "truncated-points3D.bin": _c_trunc_bin("points3D"),
    "truncated-frames.bin": _c_trunc_bin("frames"),
    "truncated-cameras.txt": _c_trunc_txt("cameras", 0, 3, ("line",)),
    "truncated-images.txt": _c_trunc_txt("images", 10, 4, ("line", "expected image_id")),
    "truncated-points3D.txt": _c_trunc_txt("points3D", 500, 3, ("line", "expected point3d_id")),
    # corrupt or missing model files
    "corrupt-cameras.bin-model-id": c_corrupt_cameras_bin_model_id,
    "corrupt-images.bin-count": c_corrupt_images_bin_count,
    "corrupt-points3D.bin-trailing": c_corrupt_points_bin_trailing,
    "corrupt-images.txt-number": c_corrupt_images_txt_number,
    "corrupt-cameras.txt-not-utf8": c_corrupt_cameras_txt_binary,
    "missing-points3D.bin": c_model_file_missing,
    # images
    "missing-image": c_missing_image,
    "image-wrong-size": c_image_wrong_size,
    "image-corrupt": c_image_corrupt,
    "image-truncated": c_image_truncated,
    "missing-images-folder": c_images_folder_missing,
    "duplicate-names-bin": c_duplicate_names_bin,
    "duplicate-names-txt": c_duplicate_names_txt,
    # NaN / inf
    "nan-pose-images.bin": c_nan_pose_images_bin,
    "inf-pose-frames.bin": c_inf_pose_frames_bin,
    "nan-point-bin": c_nan_point_bin,
    "inf-pose-images.txt": c_inf_pose_images_txt,
    "nan-pose-frames.txt": c_nan_pose_frames_txt,
    "inf-point-txt": c_inf_point_txt,
    # focal lengths, points, camera models
    "zero-focal-bin": c_zero_focal_bin,
    "negative-focal-txt": c_negative_focal_txt,
    "empty-points3D-bin": c_empty_points_bin,
    "empty-points3D-txt": c_empty_points_txt,
    "unknown-model-txt": c_unknown_model_txt,
    "fisheye-txt": c_fisheye_txt,
    "opencv-fisheye-bin": c_opencv_fisheye_bin,
    # --out
    "out-under-a-file": c_out_under_file,
    "out-is-a-file": c_out_is_file,
    "out-not-writable": c_out_not_writable,
    # configuration
    "config-unknown-key": _config_case("optim:\n  stepz: 5\n", ("unknown config key", "optim.stepz")),
    "config-wrong-type": _config_case("optim:\n  steps: lots\n", ("optim.steps", "expects int")),
    "set-unknown-key": _set_case("cameras.focall=false", ("unknown config key", "cameras.focall")),
    "set-wrong-type": _set_case("optim.steps=1.5", ("optim.steps", "expects int")),
    "config-diverges": c_config_diverges,
    "camera-thrown-behind-the-scene": c_camera_thrown_behind,
    # issue 23, class 1: image names that leave --images
    "name-dotdot-txt": c_name_dotdot_txt,
    "name-absolute-bin": c_name_absolute_bin,
    "name-control-character-bin": c_name_control_char_bin,
    # class 2: config files that explode
    "config-alias-bomb": c_config_alias_bomb,
    "config-dev-zero": c_config_dev_zero,
    "config-fifo": c_config_fifo,
    "config-too-large": c_config_too_large,
    "config-deeply-nested": c_config_deeply_nested,
    "config-number-too-long": c_config_number_too_long,
    # class 3: numbers out of range
    "set-seed-2**70": _set_case(f"optim.seed={2 ** 70}", ("optim.seed", "<= 4294967295")),
    "set-steps-10**20": _set_case(f"optim.steps={10 ** 20}", ("optim.steps", "<= 1000000")),
    "set-threads-10**9": _set_case(f"optim.threads={10 ** 9}", ("optim.threads", "<= 1024")),
    "set-downscale-1e300": _set_case("data.downscale=1e300", ("data.downscale", "<= 100")),
    "config-out-of-range": c_config_out_of_range,
    "seed-option-2**70": c_seed_option_too_big,
    "threads-option-10**9": c_threads_option_too_big,
    # class 4: degenerate models (2 images run: tests/test_hostile.py)
    "one-image": c_one_image,
    "points-behind-the-cameras": c_points_behind_cameras,
    # class 5: --out in odd places
    "out-dot": c_out_dot,
    "out-inside-the-model": c_out_inside_model,
    "out-inside-the-images": c_out_inside_images,
    # class 10: misleading messages
    "model-file-is-a-fifo": c_model_file_fifo,
    "image-is-a-folder": c_image_is_a_folder,
    "image-is-a-fifo": c_image_fifo,
    "images-downscaled-2x": c_images_downscaled,
    "checkpoint-is-a-fifo": c_checkpoint_fifo,
}


def _unprivileged_prefix(locked: Path) -> tuple:
    """How to run the command so that a 0o555 folder really stops it writing.

    As a normal user chmod is enough. Root ignores the mode (CAP_DAC_OVERRIDE), so there the
    command runs in a new user namespace (``unshare --user``): the process keeps its uid but has no
    capability over files of the (unmapped) root user, so the kernel really refuses the write. If
    that is not possible here, the case is skipped: there is no honest way to make a folder
    unwritable to root.
    """
    if os.geteuid() != 0:
        return ()
    unshare = shutil.which("unshare")
    if unshare is None:
        pytest.skip("running as root (chmod does not stop root) and no `unshare` to drop the capability")
    probe = subprocess.run([unshare, "--user", "sh", "-c", f"touch '{locked}/probe'"], capture_output=True)
    if (locked / "probe").exists() or probe.returncode == 0:
        (locked / "probe").unlink(missing_ok=True)
        pytest.skip("running as root and `unshare --user` cannot drop the write permission here")
    return (unshare, "--user")


# --------------------------------------------------------------------------------------------
# Running the cases (concurrently: each is a fresh interpreter importing torch, ~1.5 s of CPU)
# --------------------------------------------------------------------------------------------


@dataclass
class Outcome:
    case: Case
    out: Path
    returncode: int
    stdout: str
    stderr: str
    problems: list  # input changed / something left behind / existing --out modified


def _run_case(case: Case, tmp: Path, extra: tuple = ()) -> Outcome:
    out = case.out
    if out is None:
        out = tmp / "runs" / "out"
        out.parent.mkdir(exist_ok=True)
    inputs = [p for p in (case.model, case.images) if p.exists()]
    cfgs = [Path(a) for a in case.args if a.endswith(".yaml") and Path(a).exists()]
    before = tree_hashes(*inputs, *cfgs)
    out_before = tree_hashes(out) if out.exists() else None
    listing_before = listing(tmp)  # everything a case may create lies under its own tmp folder
    r = cli(str(case.model), "--images", str(case.images), "--out", case.out_arg or str(out), *TINY, *case.args,
            *extra, prefix=case.prefix, cwd=case.cwd or "/")
    problems = []
    after = tree_hashes(*inputs, *cfgs)
    if after != before:
        problems.append(f"input files changed: {sorted(k for k in before.keys() | after.keys() if before.get(k) != after.get(k))}")
    new = sorted(set(listing(tmp)) - set(listing_before))
    if new:  # an --out, a .<out>.*.partial staging folder, a checkpoint, created parent folders...
        problems.append(f"left behind: {new}")
    if out_before is not None and tree_hashes(out) != out_before:
        problems.append("the existing --out was modified")
    return Outcome(case, out, r.returncode, r.stdout, r.stderr, problems)


def _finished_run(demo: Path, tmp: Path) -> Path:
    out = tmp / "out"
    r = cli(str(demo / "sparse" / "0"), "--images", str(demo / "images"), "--out", str(out), *TINY)
    assert r.returncode == 0, r.stderr
    assert (out / "report.json").is_file() and (out / "sparse" / "0" / "images.bin").is_file()
    return out


def _special_tasks(demo: Path, txt: Path, mktemp) -> dict:
    def holds_a_run():
        tmp = mktemp("holds-a-run")
        out = _finished_run(demo, tmp)
        return _run_case(Case(demo / "sparse" / "0", demo / "images", out, ("already exists",), out=out), tmp)

    def nested_parent():
        tmp = mktemp("nested-parent")
        case = CASES["truncated-cameras.bin"](tmp, demo, txt)
        case.out = tmp / "new" / "deeper" / "out"
        return _run_case(case, tmp)

    def debug():
        tmp = mktemp("debug")
        return _run_case(CASES["truncated-images.bin"](tmp, demo, txt), tmp, extra=("--debug",))

    return {"out-holds-a-run": holds_a_run, "nested-parent": nested_parent, "debug": debug}


SPECIAL_TESTS = {"test_out_already_holds_a_run": "out-holds-a-run",
                 "test_bad_input_creates_no_parent_folders": "nested-parent",
                 "test_debug_shows_the_traceback": "debug"}


@pytest.fixture(scope="session")
def outcomes(request, demo, text_model, tmp_path_factory) -> dict:
    """name -> Outcome (or the reason the case is skipped) of every case the session selected."""
    from concurrent.futures import ThreadPoolExecutor

    wanted = []
    for item in request.session.items:
        if item.module.__name__ != __name__:
            continue
        if item.originalname == "test_bad_input_one_line_exit_2":
            wanted.append(item.callspec.params["name"])
        elif item.originalname in SPECIAL_TESTS:
            wanted.append(SPECIAL_TESTS[item.originalname])
    mktemp = lambda name: tmp_path_factory.mktemp(name.replace(".", "_"))
    special = _special_tasks(demo, text_model, mktemp)
    tasks, results = {}, {}
    for name in wanted:
        if name in special:
            tasks[name] = special[name]
            continue
        tmp = mktemp(name)
        try:
            case = CASES[name](tmp, demo, text_model)
        except pytest.skip.Exception as e:
            results[name] = str(e.msg)
            continue
        tasks[name] = lambda case=case, tmp=tmp: _run_case(case, tmp)
    workers = max(2, min(4, os.cpu_count() or 2))
    with ThreadPoolExecutor(workers) as pool:
        # the slow ones (they train) start first
        order = sorted(tasks, key=lambda n: n not in ("out-holds-a-run", "config-diverges", "camera-thrown-behind-the-scene"))
        futures = {name: pool.submit(tasks[name]) for name in order}
        for name, f in futures.items():
            try:
                results[name] = f.result()
            except Exception as e:  # reported by the test of that case
                results[name] = e
    return results


def _outcome(outcomes: dict, name: str) -> Outcome:
    o = outcomes[name]
    if isinstance(o, str):
        pytest.skip(o)
    if isinstance(o, Exception):
        raise o
    return o


def _check_one_line_error(o: Outcome) -> str:
    assert not o.problems, "; ".join(o.problems)
    assert o.returncode == 2, f"exit {o.returncode}, stderr:\n{o.stderr}"
    assert "Traceback" not in o.stderr, o.stderr
    lines = o.stderr.splitlines()
    assert len(lines) == 1, f"expected one line on stderr, got {len(lines)}:\n{o.stderr}"
    line = lines[0]
    assert line.startswith(PREFIX), line
    if o.case.named is not None:
        assert str(o.case.named) in line, f"the message does not name {o.case.named}: {line}"
    msg = line[len(PREFIX):].lower()
    for w in o.case.words:
        assert w in msg, f"the message does not say {w!r}: {line}"
    assert o.stdout == "", o.stdout
    return line


# --------------------------------------------------------------------------------------------
# The tests
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(CASES))
def test_bad_input_one_line_exit_2(name, outcomes):
    _check_one_line_error(_outcome(outcomes, name))


def test_out_already_holds_a_run(outcomes):
    o = _outcome(outcomes, "out-holds-a-run")
    _check_one_line_error(o)
    assert (o.out / "report.json").is_file()  # the run is still there, byte for byte (checked above)


def test_bad_input_creates_no_parent_folders(outcomes):
    """An --out whose parent folders do not exist yet: a run that fails on its input must not leave
    them behind (create them only once there is something to write)."""
    _check_one_line_error(_outcome(outcomes, "nested-parent"))


def test_debug_shows_the_traceback(outcomes):
    o = _outcome(outcomes, "debug")
    assert not o.problems, "; ".join(o.problems)
    assert o.returncode not in (0, 2), o.returncode
    assert "Traceback (most recent call last)" in o.stderr
    assert "InputError" in o.stderr and str(o.case.named) in o.stderr
