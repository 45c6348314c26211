"""COLMAP models in and out: read and validate one (:func:`load_model`), the poses and observations
of its images, and write a refined copy atomically (:func:`write_refined_model`).

Poses are world-to-camera ``T_cw`` (``x_c = R x_w + t``), 4x4 float64, as COLMAP stores them.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np
import pycolmap
import torch

from ..atomic import temp_dir
from ..errors import InputError, not_a_regular_file
from .camera_models import set_pinhole_intrinsics
from .colmap_check import (
    MODEL_FILE_EXT,
    MODEL_FILES,
    RIG_FILES,
    check_finite,
    model_file,
    precheck,
)


def detect_format(path: str | os.PathLike) -> str:
    """``"bin"`` or ``"txt"``: the format of the COLMAP model in folder ``path``.

    A complete binary set (cameras.bin, images.bin, points3D.bin) wins over a text one, as in
    COLMAP. Raises InputError naming what is missing.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(path, "model folder does not exist")
    if not path.is_dir():
        raise InputError(path, "is not a folder (expected a COLMAP model folder such as sparse/0)")
    for fmt in ("bin", "txt"):
        for n in MODEL_FILES + RIG_FILES:  # a FIFO or a folder is no model file (and is never opened)
            f = path / f"{n}{MODEL_FILE_EXT[fmt]}"
            why = not_a_regular_file(f) if os.path.lexists(f) else None
            if why is not None:
                raise InputError(f, why)
    for fmt in ("bin", "txt"):
        if all((path / f"{n}{MODEL_FILE_EXT[fmt]}").is_file() for n in MODEL_FILES):
            return fmt
    for fmt in ("bin", "txt"):
        present = [n for n in MODEL_FILES if (path / f"{n}{MODEL_FILE_EXT[fmt]}").is_file()]
        if present:
            missing = [n for n in MODEL_FILES if n not in present][0]
            raise InputError(path / f"{missing}{MODEL_FILE_EXT[fmt]}", "is missing (the model folder has "
                             + ", ".join(f"{n}{MODEL_FILE_EXT[fmt]}" for n in present) + ")")
    raise InputError(path, "holds no COLMAP model (no cameras/images/points3D .bin or .txt files)")



def load_model(path: str | os.PathLike, need_points: bool = True) -> tuple[pycolmap.Reconstruction, str]:
    """Read and validate the COLMAP model in folder ``path``.

    Returns ``(reconstruction, fmt)`` with ``fmt`` ``"bin"`` or ``"txt"`` (write the output in the
    same one). Raises :class:`InputError` naming the file for: a missing, truncated or corrupt file;
    duplicate ids or image names; NaN/inf in a camera, pose or point; a zero or negative focal
    length; an unsupported camera model; no images; no 3D points (unless ``need_points`` is
    false: a model of cameras only, e.g. a reference to score against); dangling references.
    """
    path = Path(path)
    fmt = detect_format(path)
    precheck(path, fmt, need_points)
    rec = pycolmap.Reconstruction()
    try:
        if fmt == "bin":
            rec.read_binary(str(path))
        else:
            rec.read_text(str(path))
    except Exception as e:  # pycolmap raises ValueError/IndexError/MemoryError...
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise InputError(path, f"pycolmap could not read the model: {msg}") from None
    _postcheck(path, fmt, rec)
    return rec, fmt


def _postcheck(path: Path, fmt: str, rec: pycolmap.Reconstruction) -> None:
    pose_file = model_file(path, fmt, "frames" if model_file(path, fmt, "frames").is_file() else "images")
    if rec.num_reg_images() == 0:
        raise InputError(model_file(path, fmt, "images"), "has no registered image (no image has a pose)")
    for iid in rec.reg_image_ids():
        img = rec.image(iid)
        m = img.cam_from_world().matrix()
        check_finite(pose_file, m, f"the pose of image {iid} ({img.name})")



def image_pose(rec: pycolmap.Reconstruction, image_id: int) -> np.ndarray:
    """T_cw (4x4 float64) of an image."""
    m = np.eye(4)
    m[:3, :4] = rec.image(image_id).cam_from_world().matrix()
    return m


def _to_numpy(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().to(torch.float64).numpy()
    return np.asarray(x, dtype=np.float64)


def _project_so3(R: np.ndarray, what: str) -> np.ndarray:
    if np.abs(R @ R.T - np.eye(3)).max() < 1e-12 and np.linalg.det(R) > 0:
        return R  # already a rotation (to rounding): keep it as it is
    u, _, vt = np.linalg.svd(R)
    Rp = u @ vt
    if np.linalg.det(Rp) < 0:
        raise ValueError(f"{what}: the rotation is a reflection (det < 0)")
    if np.abs(Rp - R).max() > 1e-4:
        raise ValueError(f"{what}: the rotation part is not a rotation matrix")
    return Rp


def set_image_pose(rec: pycolmap.Reconstruction, image_id: int, T_cw) -> None:
    """Set an image's world-to-camera pose (4x4 or 3x4) through its frame (keeps rigs consistent).

    The pose is stored on the image's frame (``Frame.set_cam_from_world``); for a frame holding
    several images (a multi-camera rig) this moves the whole rig, so the other images follow rigidly.
    """
    T = _to_numpy(T_cw)
    R = _project_so3(T[:3, :3], f"image {image_id}")
    img = rec.image(image_id)
    rigid = pycolmap.Rigid3d(pycolmap.Rotation3d(R), T[:3, 3].copy())
    rec.frame(img.frame_id).set_cam_from_world(img.camera_id, rigid)


def _point_table(rec: pycolmap.Reconstruction) -> tuple[np.ndarray, np.ndarray]:
    """(sorted point ids [P] uint64, xyz [P,3] float64)."""
    items = sorted(rec.points3D.items())
    ids = np.array([k for k, _ in items], dtype=np.uint64)
    xyz = np.array([p.xyz for _, p in items], dtype=np.float64).reshape(-1, 3)
    return ids, xyz


def _observations(rec: pycolmap.Reconstruction, image_id: int, table) -> tuple[np.ndarray, np.ndarray]:
    ids, xyz = table
    pts = [(p.point3D_id, p.xy) for p in rec.image(image_id).points2D if p.has_point3D()]
    if not pts:
        return np.zeros((0, 3)), np.zeros((0, 2)), np.zeros(0, dtype=np.uint64)
    pid = np.array([q[0] for q in pts], dtype=np.uint64)
    uv = np.array([q[1] for q in pts], dtype=np.float64).reshape(-1, 2)
    pos = np.minimum(np.searchsorted(ids, pid), max(len(ids) - 1, 0))
    ok = (ids[pos] == pid) if len(ids) else np.zeros(len(pid), dtype=bool)
    return xyz[pos[ok]], uv[ok], pid[ok]


def image_observations(rec: pycolmap.Reconstruction, image_id: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The image's observations of the model's 3D points: (xyz [M,3] world, uv [M,2] pixels,
    point3D ids [M] uint64).

    ``uv`` are the stored keypoints, in pixels of the original (distorted) photo, COLMAP convention.
    For many images use :func:`all_observations` (it builds the point table once).
    """
    return _observations(rec, image_id, _point_table(rec))


def all_observations(rec: pycolmap.Reconstruction, image_ids: Iterable[int] | None = None) -> dict:
    """image id -> (xyz [M,3], uv [M,2], point ids [M]) as :func:`image_observations`, for all
    registered images (or ``image_ids``)."""
    table = _point_table(rec)
    ids = sorted(rec.reg_image_ids()) if image_ids is None else list(image_ids)
    return {iid: _observations(rec, iid, table) for iid in ids}




#: the file names a COLMAP model folder may hold
MODEL_FILE_NAMES = {f"{n}{e}" for n in MODEL_FILES + RIG_FILES for e in MODEL_FILE_EXT.values()}


def _check_model_finite(rec: pycolmap.Reconstruction, out_dir: Path) -> None:
    for cid, cam in rec.cameras.items():
        if not np.all(np.isfinite(cam.params)):
            raise InputError(out_dir, f"refusing to write a model containing NaN/inf: camera {cid}")
        for k in cam.focal_length_idxs():
            if not cam.params[k] > 0:
                raise InputError(out_dir, f"refusing to write a model with a non-positive focal length: camera {cid}")
    for iid in rec.reg_image_ids():
        if not np.all(np.isfinite(rec.image(iid).cam_from_world().matrix())):
            raise InputError(out_dir, f"refusing to write a model containing NaN/inf: pose of image {iid}")
    for pid, p in rec.points3D.items():
        if not np.all(np.isfinite(p.xyz)):
            raise InputError(out_dir, f"refusing to write a model containing NaN/inf: point {pid}")


def write_refined_model(
    scene,  # a posesplat.scene.Scene: its reconstruction, model_path and model_format (io does not import it)
    viewmats: Mapping[int, object],
    intrinsics: Mapping[int, Sequence[float]],
    out_dir: str | os.PathLike,
    fmt: str | None = None,
) -> Path:
    """Write a copy of the scene's reconstruction with refined poses and intrinsics.

    ``viewmats``: image id -> T_cw (4x4 or 3x4, torch or numpy); images not listed keep their pose.
    ``intrinsics``: camera id -> (fx, fy, cx, cy) at FULL resolution; they go into the ORIGINAL
    camera model's parameters, distortion kept (single-focal models get the mean of fx and fy).
    Points3D, ids and names are carried over. Written in the input's format (or ``fmt``) into a
    temporary sibling folder, then renamed into place; an existing ``out_dir`` is replaced only if
    it holds nothing but COLMAP model files. Never writes into the input model folder. Raises
    InputError (naming ``out_dir``) for NaN/inf values or an unsafe ``out_dir``.
    Returns the output folder.
    """
    out_dir = Path(out_dir)
    fmt = fmt or scene.model_format
    if fmt not in MODEL_FILE_EXT:
        raise ValueError(f"unknown model format {fmt!r}")
    out_abs = out_dir.resolve()
    if scene.model_path is not None:
        in_abs = scene.model_path.resolve()
        if out_abs == in_abs or out_abs in in_abs.parents:
            raise InputError(out_dir, "is (or contains) the input model folder; choose another output folder")
    if out_dir.exists():
        if not out_dir.is_dir():
            raise InputError(out_dir, "exists and is not a folder")
        extra = [p.name for p in out_dir.iterdir() if p.name not in MODEL_FILE_NAMES or not p.is_file()]
        if extra:
            raise InputError(out_dir, f"exists and holds other files than a COLMAP model (e.g. {extra[0]}); "
                             "refusing to replace it")

    viewmats = {int(k): v for k, v in viewmats.items()}
    rec = pycolmap.Reconstruction(scene.reconstruction)  # deep copy
    # poses: one call per frame (a frame of several images is a rig: set it from its reference image)
    by_frame: dict[int, list[int]] = {}
    for iid, T in viewmats.items():
        if not rec.exists_image(iid):
            raise KeyError(f"image id {iid} is not in the reconstruction")
        if not np.all(np.isfinite(_to_numpy(T))):
            raise InputError(out_dir, f"refusing to write a model containing NaN/inf: pose of image {iid}")
        by_frame.setdefault(rec.image(iid).frame_id, []).append(iid)
    for fid, iids in by_frame.items():
        chosen = iids[0]
        if len(iids) > 1:
            ref = rec.frame(fid).rig.ref_sensor_id.id
            chosen = next((i for i in iids if rec.image(i).camera_id == ref), iids[0])
        try:
            set_image_pose(rec, chosen, viewmats[chosen])
        except ValueError as e:
            raise InputError(out_dir, f"refusing to write an invalid pose: {e}") from None
    for cid, K in intrinsics.items():
        cid = int(cid)
        K = _to_numpy(K).reshape(-1)
        if K.shape != (4,):
            raise ValueError(f"intrinsics of camera {cid} must be (fx, fy, cx, cy)")
        if not np.all(np.isfinite(K)):
            raise InputError(out_dir, f"refusing to write a model containing NaN/inf: camera {cid}")
        set_pinhole_intrinsics(rec.camera(cid), *K)
    _check_model_finite(rec, out_dir)

    parent = out_abs.parent
    parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_dir(parent, f".{out_abs.name}.tmp-")
    try:
        if fmt == "bin":
            rec.write(str(tmp))
        else:
            rec.write_text(str(tmp))
        if out_abs.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out_abs.name}.old-", dir=parent))
            os.rmdir(old)
            os.replace(out_abs, old)
            try:
                os.replace(tmp, out_abs)
            except BaseException:
                os.replace(old, out_abs)
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out_abs)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return out_dir


def _data_lines(path: Path) -> tuple[list[str], list[int]]:
    """A text model file's lines and the indices of those that are not comments (empty ones kept:
    images.txt gives an image without points an empty points line)."""
    lines = path.read_text().splitlines()
    return lines, [i for i, line in enumerate(lines) if not line.startswith("#")]


def with_own_cameras(rec: pycolmap.Reconstruction, names: Sequence[str]) -> tuple[pycolmap.Reconstruction, dict[str, int]]:
    """A copy of ``rec`` (one shared camera) whose images ``names`` each get a copy of that camera
    (a model where those images were taken with cameras of their own); returns the copy and
    name -> new camera id.

    Goes through COLMAP's text format without rigs.txt and frames.txt (as COLMAP wrote models before
    rigs), so that pycolmap gives every camera its trivial rig."""
    if rec.num_cameras() != 1:
        raise ValueError(f"with_own_cameras: the model has {rec.num_cameras()} cameras; it needs one shared camera")
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        rec.write_text(str(d))
        for name in ("rigs.txt", "frames.txt"):
            (d / name).unlink(missing_ok=True)
        lines, data = _data_lines(d / "cameras.txt")
        tok = lines[data[0]].split()
        ids = {name: int(tok[0]) + 1 + k for k, name in enumerate(names)}
        lines += [" ".join([str(cid)] + tok[1:]) for cid in ids.values()]
        (d / "cameras.txt").write_text("\n".join(lines) + "\n")
        lines, data = _data_lines(d / "images.txt")
        for i in data[::2]:  # an image's pose line; the next data line holds its points
            t = lines[i].split()
            if t[9] in ids:
                t[8] = str(ids[t[9]])
                lines[i] = " ".join(t)
        (d / "images.txt").write_text("\n".join(lines) + "\n")
        return pycolmap.Reconstruction(str(d)), ids
