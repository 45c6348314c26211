"""COLMAP in and out, undistortion, image loading and pyramids.

Conventions (see docs and DESIGN.md): OpenCV camera axes, poses are world-to-camera ``T_cw``
(``x_c = R x_w + t``) exactly as COLMAP stores them, intrinsics ``fx, fy, cx, cy`` in pixels with
COLMAP's pixel convention (pixel ``(u, v)`` covers ``[u, u+1) x [v, v+1)``, its centre is at
``(u + 0.5, v + 0.5)``).

Downscaling. A scene is rendered at ``downscale`` s: an image of ``W x H`` pixels becomes
``w x h = round(W / s) x round(H / s)`` (at least 1), resized with ``cv2.INTER_AREA``. The
intrinsics are scaled by the exact per-axis ratio of the sizes, ``sx = w / W``, ``sy = h / H``:
``fx' = fx sx, cx' = cx sx, fy' = fy sy, cy' = cy sy``. That is the map the resize applies to
continuous pixel coordinates (with the +0.5 centre convention, ``u' = u sx``), so a point projects to
the same image content at every scale. When ``W / s`` is an integer, ``sx = 1 / s`` exactly; when the
size is rounded, ``sx`` differs from ``1 / s`` by the rounding and so do all four intrinsics (cx
included: it is *not* ``cx / s``). Use :func:`downscaled_size` and :func:`scale_intrinsics` (and
the same rule for pyramid levels, whose sizes kornia floors) rather than dividing by s yourself.

Undistortion. Cameras of model PINHOLE and SIMPLE_PINHOLE are used as they are. SIMPLE_RADIAL,
RADIAL, OPENCV and FULL_OPENCV images are undistorted with OpenCV to a PINHOLE camera of the same
size whose ``fx, fy, cx, cy`` equal the original model's (the remap maps are cached per camera),
or others set with :meth:`Scene.undistort_with` (the distortion is then taken about those, as a
COLMAP model with those intrinsics and that distortion defines the photo).
Pixels of the undistorted image whose source lies outside the photo are black;
:meth:`Scene.valid_mask` says which they are. Refined pinhole intrinsics are written back into the
original model's focal and principal-point parameters, the distortion coefficients kept.

Validation. :func:`load_model` checks the files itself before pycolmap reads them (pycolmap reads a
truncated binary file silently or crashes on it) and raises :class:`~posesplat.errors.InputError`
whose one-line message names the file.
"""

from __future__ import annotations

import math
import os
import shutil
import struct
import tempfile
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Mapping, Sequence

import cv2
import numpy as np
import pycolmap
import torch

from .atomic import temp_dir
from .errors import InputError, not_a_regular_file

__all__ = [
    "SUPPORTED_MODELS",
    "UNDISTORTED_MODELS",
    "CameraInfo",
    "ImageInfo",
    "Scene",
    "detect_format",
    "load_model",
    "auto_downscale",
    "downscaled_size",
    "scale_intrinsics",
    "pinhole_intrinsics",
    "set_pinhole_intrinsics",
    "set_image_pose",
    "image_pose",
    "image_observations",
    "all_observations",
    "points3d",
    "write_refined_model",
]

# Models used as they are, and models whose images are undistorted to a pinhole camera.
PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")
UNDISTORTED_MODELS = ("SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")
SUPPORTED_MODELS = PINHOLE_MODELS + UNDISTORTED_MODELS
# Models with a single focal length f (fx = fy = f).
SINGLE_FOCAL_MODELS = ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL")

_MODEL_FILES = ("cameras", "images", "points3D")
_RIG_FILES = ("rigs", "frames")
_EXT = {"bin": ".bin", "txt": ".txt"}


# --------------------------------------------------------------------------------------------
# Camera models
# --------------------------------------------------------------------------------------------


def _model_tables() -> tuple[dict[int, str], dict[str, int]]:
    """Model id -> name and model name -> number of parameters, from pycolmap itself."""
    id_to_name: dict[int, str] = {}
    num_params: dict[str, int] = {}
    for name, member in pycolmap.CameraModelId.__members__.items():
        if name == "INVALID":
            continue
        try:
            cam = pycolmap.Camera.create_from_model_id(1, member, 1.0, 2, 2)
        except Exception:  # pragma: no cover - a model pycolmap cannot instantiate
            continue
        id_to_name[int(member)] = name
        num_params[name] = len(cam.params)
    return id_to_name, num_params


_MODEL_ID_TO_NAME, _MODEL_NUM_PARAMS = _model_tables()


def _dist_coeffs(model: str, params: np.ndarray) -> np.ndarray:
    """OpenCV distortion coefficients of a supported COLMAP model (empty for pinhole models)."""
    p = np.asarray(params, dtype=np.float64)
    if model in PINHOLE_MODELS:
        return np.zeros(0)
    if model == "SIMPLE_RADIAL":  # f, cx, cy, k
        return np.array([p[3], 0.0, 0.0, 0.0])
    if model == "RADIAL":  # f, cx, cy, k1, k2
        return np.array([p[3], p[4], 0.0, 0.0])
    if model == "OPENCV":  # fx, fy, cx, cy, k1, k2, p1, p2
        return p[4:8].copy()
    if model == "FULL_OPENCV":  # fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6 (OpenCV's rational order)
        return p[4:12].copy()
    raise ValueError(f"unsupported camera model {model}")


def pinhole_intrinsics(camera: pycolmap.Camera) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) of a camera of a supported model, at its full resolution."""
    params = np.asarray(camera.params, dtype=np.float64)
    fi = list(camera.focal_length_idxs())
    pi = list(camera.principal_point_idxs())
    fx = float(params[fi[0]])
    fy = float(params[fi[1]]) if len(fi) > 1 else fx
    return fx, fy, float(params[pi[0]]), float(params[pi[1]])


def set_pinhole_intrinsics(camera: pycolmap.Camera, fx: float, fy: float, cx: float, cy: float) -> None:
    """Write pinhole intrinsics into a camera's own model parameters, keeping its distortion.

    Single-focal models (SIMPLE_PINHOLE, SIMPLE_RADIAL, RADIAL) get ``f = (fx + fy) / 2``.
    """
    params = np.array(camera.params, dtype=np.float64)
    fi = list(camera.focal_length_idxs())
    pi = list(camera.principal_point_idxs())
    if len(fi) == 1:
        params[fi[0]] = 0.5 * (float(fx) + float(fy))
    else:
        params[fi[0]], params[fi[1]] = float(fx), float(fy)
    params[pi[0]], params[pi[1]] = float(cx), float(cy)
    camera.params = params


def auto_downscale(sizes: Iterable[tuple[int, int]], min_long_side: int) -> float:
    """The largest power of two (at most 64) that leaves the largest of the ``(width, height)``
    sizes at least ``min_long_side`` px on its long side; 1 where it is smaller already.

    >>> auto_downscale([(1920, 1080)], 400), auto_downscale([(800, 600)], 400), auto_downscale([(240, 180)], 400)
    (4.0, 2.0, 1.0)
    """
    long_side = max((max(int(w), int(h)) for w, h in sizes), default=0)
    s = 1
    while s < 64 and long_side / (2 * s) >= min_long_side:
        s *= 2
    return float(s)


def downscaled_size(width: int, height: int, downscale: float) -> tuple[int, int]:
    """Render size of a ``width x height`` image at ``downscale``: each side rounded, at least 1."""
    if not (downscale > 0 and math.isfinite(downscale)):
        raise ValueError(f"downscale must be a positive number, got {downscale}")
    return max(1, int(round(width / downscale))), max(1, int(round(height / downscale)))


def scale_intrinsics(intrinsics, from_size: Sequence[int], to_size: Sequence[int]):
    """Scale (fx, fy, cx, cy) from an image of ``from_size`` (w, h) to one of ``to_size`` (w, h).

    Uses the exact per-axis ratio of the sizes (see the module docstring). Works on tuples, numpy
    arrays and torch tensors (last dimension 4, autograd-friendly).
    """
    sx = to_size[0] / from_size[0]
    sy = to_size[1] / from_size[1]
    if isinstance(intrinsics, torch.Tensor):
        s = torch.tensor([sx, sy, sx, sy], dtype=intrinsics.dtype, device=intrinsics.device)
        return intrinsics * s
    if isinstance(intrinsics, np.ndarray):
        return intrinsics * np.array([sx, sy, sx, sy], dtype=intrinsics.dtype if intrinsics.dtype.kind == "f" else None)
    fx, fy, cx, cy = intrinsics
    return (fx * sx, fy * sy, cx * sx, cy * sy)


# --------------------------------------------------------------------------------------------
# Model validation (before pycolmap reads the files)
# --------------------------------------------------------------------------------------------


@dataclass
class _RawModel:
    """What the pre-check extracted from the files, for cross-checks."""

    cameras: dict = field(default_factory=dict)  # id -> (model name, w, h, params)
    images: dict = field(default_factory=dict)  # id -> (camera id, name, pose 7, num points2D, point3D ids)
    point_ids: np.ndarray | None = None
    point_xyz: np.ndarray | None = None
    track_images: np.ndarray | None = None
    track_idx: np.ndarray | None = None
    track_owner: np.ndarray | None = None  # point id of each track element
    rigs: dict = field(default_factory=dict)  # id -> list of sensor ids (type, id)
    frames: dict = field(default_factory=dict)  # id -> (rig id, pose 7, [(type, sensor id, data id)])


class _BinReader:
    def __init__(self, path: Path):
        self.path = path
        try:
            self.data = path.read_bytes()
        except OSError as e:
            raise InputError(path, f"cannot be read ({e.strerror or e})") from None
        self.pos = 0
        self.what = "the header"

    def take(self, n: int) -> int:
        if n < 0 or self.pos + n > len(self.data):
            raise InputError(
                self.path,
                f"truncated or corrupt: needs {n} more bytes at byte {self.pos} while reading {self.what}, "
                f"but the file has {len(self.data)} bytes",
            )
        p = self.pos
        self.pos += n
        return p

    def unpack(self, fmt: str):
        p = self.take(struct.calcsize(fmt))
        return struct.unpack_from(fmt, self.data, p)

    def count(self, record_min_bytes: int, what: str) -> int:
        (n,) = self.unpack("<Q")
        if n * record_min_bytes > len(self.data) - self.pos:
            raise InputError(
                self.path,
                f"truncated or corrupt: claims {n} {what} but has only {len(self.data) - self.pos} bytes left",
            )
        return n

    def end(self, what: str) -> None:
        if self.pos != len(self.data):
            raise InputError(
                self.path, f"corrupt: {len(self.data) - self.pos} unexpected bytes after the last {what}"
            )


def _check_finite(path, values, what: str, line: int | None = None) -> None:
    if not np.all(np.isfinite(np.asarray(values, dtype=np.float64))):
        raise InputError(path, (f"line {line}: " if line is not None else "") + f"NaN or inf in {what}")


def _read_cameras_bin(path: Path, raw: _RawModel) -> None:
    r = _BinReader(path)
    n = r.count(24, "cameras")
    for i in range(n):
        r.what = f"camera {i + 1} of {n}"
        cid, mid, w, h = r.unpack("<IiQQ")
        name = _MODEL_ID_TO_NAME.get(mid)
        if name is None:
            raise InputError(path, f"camera {cid} has an unknown camera model id {mid} (corrupt file?)")
        params = np.array(r.unpack(f"<{_MODEL_NUM_PARAMS[name]}d"))
        _add_camera(path, raw, cid, name, w, h, params)
    r.end("camera")


def _add_camera(path, raw: _RawModel, cid, name, w, h, params) -> None:
    if cid in raw.cameras:
        raise InputError(path, f"camera id {cid} appears twice")
    raw.cameras[cid] = (name, int(w), int(h), params)


def _read_images_bin(path: Path, raw: _RawModel) -> None:
    r = _BinReader(path)
    n = r.count(4 + 56 + 4 + 1 + 8, "images")
    pt_dtype = np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<u8")])
    for i in range(n):
        r.what = f"image {i + 1} of {n}"
        rec = r.unpack("<I7dI")
        iid, pose, cam_id = rec[0], np.array(rec[1:8]), rec[8]
        end = r.data.find(b"\0", r.pos)
        if end < 0:
            r.take(len(r.data) - r.pos + 1)  # raises "truncated"
        try:
            name = r.data[r.pos:end].decode("utf-8")
        except UnicodeDecodeError:
            raise InputError(path, f"image {iid} has a name that is not valid UTF-8 (corrupt file?)") from None
        r.pos = end + 1
        (npts,) = r.unpack("<Q")
        p = r.take(npts * 24)
        pts = np.frombuffer(r.data, dtype=pt_dtype, count=npts, offset=p)
        _add_image(path, raw, iid, cam_id, name, pose, npts, pts["id"].astype(np.uint64))
        if npts and not (np.all(np.isfinite(pts["x"])) and np.all(np.isfinite(pts["y"]))):
            raise InputError(path, f"image {iid} ({name}) has a 2D point with NaN or inf coordinates")
    r.end("image")


def _add_image(path, raw: _RawModel, iid, cam_id, name, pose, npts, pids) -> None:
    if iid in raw.images:
        raise InputError(path, f"image id {iid} appears twice")
    raw.images[iid] = (int(cam_id), name, np.asarray(pose, dtype=np.float64), int(npts), pids)


def _read_points_bin(path: Path, raw: _RawModel) -> None:
    r = _BinReader(path)
    n = r.count(8 + 24 + 3 + 8 + 8, "points")
    ids = np.empty(n, dtype=np.uint64)
    xyz = np.empty((n, 3), dtype=np.float64)
    offsets, lengths = [], []
    for i in range(n):
        r.what = f"point {i + 1} of {n}"
        rec = r.unpack("<Q3d3BdQ")
        ids[i] = rec[0]
        xyz[i] = rec[1:4]
        tl = rec[8]
        offsets.append(r.take(tl * 8))
        lengths.append(tl)
    r.end("point")
    lengths_a = np.asarray(lengths, dtype=np.int64)
    total = int(lengths_a.sum()) if n else 0
    track = np.empty((total, 2), dtype=np.uint32)
    k = 0
    for off, tl in zip(offsets, lengths):
        track[k:k + tl] = np.frombuffer(r.data, dtype="<u4", count=2 * tl, offset=off).reshape(tl, 2)
        k += tl
    raw.point_ids, raw.point_xyz = ids, xyz
    raw.track_images, raw.track_idx = track[:, 0].astype(np.int64), track[:, 1].astype(np.int64)
    raw.track_owner = np.repeat(ids, lengths_a) if n else np.empty(0, dtype=np.uint64)


def _read_rigs_bin(path: Path, raw: _RawModel) -> None:
    r = _BinReader(path)
    n = r.count(8, "rigs")
    for i in range(n):
        r.what = f"rig {i + 1} of {n}"
        rid, ns = r.unpack("<II")
        sensors = []
        if ns > 0:
            sensors.append(r.unpack("<iI"))
        for _ in range(max(0, ns - 1)):
            st, sid, has_pose = r.unpack("<iIB")
            sensors.append((st, sid))
            if has_pose:
                pose = r.unpack("<7d")
                _check_finite(path, pose, f"the sensor_from_rig pose of sensor {sid} in rig {rid}")
        if rid in raw.rigs:
            raise InputError(path, f"rig id {rid} appears twice")
        raw.rigs[rid] = sensors
    r.end("rig")


def _read_frames_bin(path: Path, raw: _RawModel) -> None:
    r = _BinReader(path)
    n = r.count(4 + 4 + 56 + 4, "frames")
    for i in range(n):
        r.what = f"frame {i + 1} of {n}"
        rec = r.unpack("<II7dI")
        fid, rid, pose, nd = rec[0], rec[1], np.array(rec[2:9]), rec[9]
        data_ids = [r.unpack("<iIQ") for _ in range(nd)]
        if fid in raw.frames:
            raise InputError(path, f"frame id {fid} appears twice")
        raw.frames[fid] = (rid, pose, data_ids)
    r.end("frame")


def _text_lines(path: Path):
    """(line number, stripped line) of the data lines of a COLMAP text file."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise InputError(path, f"cannot be read ({e.strerror or e})") from None
    except UnicodeDecodeError:
        raise InputError(path, "is not a text file (not valid UTF-8)") from None
    return [(i + 1, line.strip()) for i, line in enumerate(text.splitlines())]


def _floats(path, lineno, tokens, what) -> np.ndarray:
    try:
        return np.array([float(t) for t in tokens], dtype=np.float64)
    except ValueError:
        raise InputError(path, f"line {lineno}: {what} is not a number") from None


U32, U64 = 2**32 - 1, 2**64 - 1  # the largest COLMAP id of 32 and 64 bits (ids are unsigned)
#: the largest camera width or height taken, in pixels
MAX_IMAGE_SIDE = 1_000_000


def _int(path, lineno, token, what, lo: int | None = 0, hi: int | None = U32) -> int:
    """An integer token in ``[lo, hi]`` (default: a 32-bit COLMAP id)."""
    try:
        v = int(token)
    except ValueError:
        shown = token if len(token) <= 30 else token[:27] + "..."
        raise InputError(path, f"line {lineno}: {what} {shown!r} is not an integer") from None
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        shown = str(v) if len(token) <= 30 else token[:27] + "..."
        raise InputError(path, f"line {lineno}: {what} {shown} is out of range [{lo}, {hi}]")
    return v


def _read_cameras_txt(path: Path, raw: _RawModel) -> None:
    for lineno, line in _text_lines(path):
        if not line or line.startswith("#"):
            continue
        tok = line.split()
        if len(tok) < 4:
            raise InputError(path, f"line {lineno}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]")
        cid = _int(path, lineno, tok[0], "camera id")
        name = tok[1]
        if name not in _MODEL_NUM_PARAMS:
            raise InputError(path, f"line {lineno}: camera {cid} has an unknown camera model {name!r}")
        w = _int(path, lineno, tok[2], "width", hi=None)
        h = _int(path, lineno, tok[3], "height", hi=None)
        need = _MODEL_NUM_PARAMS[name]
        if len(tok) - 4 != need:
            raise InputError(
                path, f"line {lineno}: camera {cid} of model {name} needs {need} parameters, has {len(tok) - 4}"
            )
        params = _floats(path, lineno, tok[4:], "a camera parameter")
        _add_camera(path, raw, cid, name, w, h, params)


def _read_images_txt(path: Path, raw: _RawModel) -> None:
    lines = _text_lines(path)
    i = 0
    while i < len(lines):
        lineno, line = lines[i]
        i += 1
        if not line or line.startswith("#"):
            continue
        tok = line.split()
        if len(tok) < 10:
            raise InputError(path, f"line {lineno}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME")
        iid = _int(path, lineno, tok[0], "image id")
        pose = _floats(path, lineno, tok[1:8], "a pose value")
        cam_id = _int(path, lineno, tok[8], "camera id")
        name = " ".join(tok[9:])
        # the next line holds the 2D points (COLMAP reads it whatever it is, even when empty)
        if i < len(lines):
            plineno, pline = lines[i]
            i += 1
        else:
            plineno, pline = lineno + 1, ""
        ptok = pline.split()
        if len(ptok) % 3:
            raise InputError(path, f"line {plineno}: the 2D points of image {iid} are not X Y POINT3D_ID triples")
        vals = ptok[2::3]
        try:
            pids = np.array([int(v) for v in vals], dtype=np.int64)  # -1: no point
            if len(pids) and int(pids.min()) < -1:
                raise ValueError
        except (ValueError, OverflowError):
            raise InputError(path, f"line {plineno}: a POINT3D_ID of image {iid} is not an integer id (or -1)") from None
        xy = _floats(path, plineno, ptok[0::3] + ptok[1::3], "a 2D point coordinate")
        _check_finite(path, xy, f"the 2D points of image {iid}", line=plineno)
        pids_u = np.where(pids < 0, np.iinfo(np.uint64).max, pids).astype(np.uint64) if len(pids) else pids.astype(np.uint64)
        _add_image(path, raw, iid, cam_id, name, pose, len(pids), pids_u)
        # COLMAP's text writer writes finite numbers; NaN would make pycolmap's reader fail
        _check_finite(path, pose, f"the pose of image {iid} ({name})", line=lineno)


def _read_points_txt(path: Path, raw: _RawModel) -> None:
    ids, xyzs, t_img, t_idx, t_owner = [], [], [], [], []
    for lineno, line in _text_lines(path):
        if not line or line.startswith("#"):
            continue
        tok = line.split()
        if len(tok) < 8 or (len(tok) - 8) % 2:
            raise InputError(
                path, f"line {lineno}: expected POINT3D_ID X Y Z R G B ERROR TRACK[] as (IMAGE_ID, POINT2D_IDX)"
            )
        pid = _int(path, lineno, tok[0], "point id", hi=U64 - 1)
        xyz = _floats(path, lineno, tok[1:4], "a point coordinate")
        _check_finite(path, xyz, f"the position of point {pid}", line=lineno)
        for t in tok[4:7]:
            c = _int(path, lineno, t, "a colour value", lo=None, hi=None)
            if not 0 <= c <= 255:
                raise InputError(path, f"line {lineno}: colour value {c} of point {pid} is not in 0..255")
        _floats(path, lineno, tok[7:8], "the error")
        track = [_int(path, lineno, t, "a track entry") for t in tok[8:]]
        ids.append(pid)
        xyzs.append(xyz)
        t_img.extend(track[0::2])
        t_idx.extend(track[1::2])
        t_owner.extend([pid] * (len(track) // 2))
    if any(p < 0 for p in ids):
        raise InputError(path, "a point id is negative")
    raw.point_ids = np.array(ids, dtype=np.uint64)
    raw.point_xyz = np.array(xyzs, dtype=np.float64).reshape(-1, 3)
    raw.track_images = np.array(t_img, dtype=np.int64)
    raw.track_idx = np.array(t_idx, dtype=np.int64)
    raw.track_owner = np.array(t_owner, dtype=np.uint64)


def _read_rigs_txt(path: Path, raw: _RawModel) -> None:
    for lineno, line in _text_lines(path):
        if not line or line.startswith("#"):
            continue
        tok = line.split()
        if len(tok) < 2:
            raise InputError(path, f"line {lineno}: expected RIG_ID NUM_SENSORS ...")
        rid = _int(path, lineno, tok[0], "rig id")
        ns = _int(path, lineno, tok[1], "sensor count", hi=1000)
        k, sensors = 2, []
        try:
            if ns > 0:
                sensors.append((tok[k], int(tok[k + 1])))
                k += 2
            for _ in range(max(0, ns - 1)):
                st, sid, has_pose = tok[k], int(tok[k + 1]), int(tok[k + 2])
                k += 3
                sensors.append((st, sid))
                if has_pose:
                    pose = _floats(path, lineno, tok[k:k + 7], "a sensor pose value")
                    if len(pose) != 7:
                        raise IndexError
                    _check_finite(path, pose, f"the pose of sensor {sid} in rig {rid}", line=lineno)
                    k += 7
        except (IndexError, ValueError):
            raise InputError(path, f"line {lineno}: rig {rid} is incomplete or malformed") from None
        if k != len(tok):
            raise InputError(path, f"line {lineno}: rig {rid} has unexpected extra values")
        if rid in raw.rigs:
            raise InputError(path, f"rig id {rid} appears twice")
        raw.rigs[rid] = sensors


def _read_frames_txt(path: Path, raw: _RawModel) -> None:
    for lineno, line in _text_lines(path):
        if not line or line.startswith("#"):
            continue
        tok = line.split()
        if len(tok) < 10:
            raise InputError(path, f"line {lineno}: expected FRAME_ID RIG_ID QW QX QY QZ TX TY TZ NUM_DATA_IDS ...")
        fid = _int(path, lineno, tok[0], "frame id")
        rid = _int(path, lineno, tok[1], "rig id")
        pose = _floats(path, lineno, tok[2:9], "a pose value")
        _check_finite(path, pose, f"the pose of frame {fid}", line=lineno)
        nd = _int(path, lineno, tok[9], "data id count", hi=len(tok))
        rest = tok[10:]
        if len(rest) != 3 * nd:
            raise InputError(path, f"line {lineno}: frame {fid} should list {nd} (SENSOR_TYPE, SENSOR_ID, DATA_ID)")
        data_ids = [(rest[3 * j], _int(path, lineno, rest[3 * j + 1], "sensor id"),
                     _int(path, lineno, rest[3 * j + 2], "data id", hi=U64)) for j in range(nd)]
        if fid in raw.frames:
            raise InputError(path, f"frame id {fid} appears twice")
        raw.frames[fid] = (rid, pose, data_ids)


_READERS = {
    ("bin", "cameras"): _read_cameras_bin,
    ("bin", "images"): _read_images_bin,
    ("bin", "points3D"): _read_points_bin,
    ("bin", "rigs"): _read_rigs_bin,
    ("bin", "frames"): _read_frames_bin,
    ("txt", "cameras"): _read_cameras_txt,
    ("txt", "images"): _read_images_txt,
    ("txt", "points3D"): _read_points_txt,
    ("txt", "rigs"): _read_rigs_txt,
    ("txt", "frames"): _read_frames_txt,
}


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
        for n in _MODEL_FILES + _RIG_FILES:  # a FIFO or a folder is no model file (and is never opened)
            f = path / f"{n}{_EXT[fmt]}"
            why = not_a_regular_file(f) if os.path.lexists(f) else None
            if why is not None:
                raise InputError(f, why)
    for fmt in ("bin", "txt"):
        if all((path / f"{n}{_EXT[fmt]}").is_file() for n in _MODEL_FILES):
            return fmt
    for fmt in ("bin", "txt"):
        present = [n for n in _MODEL_FILES if (path / f"{n}{_EXT[fmt]}").is_file()]
        if present:
            missing = [n for n in _MODEL_FILES if n not in present][0]
            raise InputError(path / f"{missing}{_EXT[fmt]}", "is missing (the model folder has "
                             + ", ".join(f"{n}{_EXT[fmt]}" for n in present) + ")")
    raise InputError(path, "holds no COLMAP model (no cameras/images/points3D .bin or .txt files)")


def _model_file(path: Path, fmt: str, name: str) -> Path:
    return path / f"{name}{_EXT[fmt]}"


#: the largest coordinate (points, camera translations) and camera parameter taken
MAX_COORD = 1e9


def _check_pose(path, pose, what: str) -> None:
    """A stored pose (qw qx qy qz tx ty tz): a unit quaternion (COLMAP writes them so; 1e-3 off
    is taken as it is) and a translation within `MAX_COORD`."""
    norm = float(np.linalg.norm(pose[:4]))
    if norm < 1e-12:
        raise InputError(path, f"{what} has a zero rotation quaternion")
    if abs(norm - 1.0) > 1e-3:
        raise InputError(path, f"{what} has a rotation quaternion of length {norm:.6g}, not 1 (corrupt file?)")
    if np.any(np.abs(pose[4:]) > MAX_COORD):
        raise InputError(path, f"{what} has a translation beyond {MAX_COORD:g} (corrupt file?)")


def _precheck(path: Path, fmt: str, need_points: bool = True) -> _RawModel:
    raw = _RawModel()
    rig_present = [n for n in _RIG_FILES if _model_file(path, fmt, n).is_file()]
    if len(rig_present) == 1:
        other = [n for n in _RIG_FILES if n not in rig_present][0]
        raise InputError(_model_file(path, fmt, other), f"is missing (but {rig_present[0]}{_EXT[fmt]} is present)")
    order = (["rigs"] if rig_present else []) + ["cameras"] + (["frames"] if rig_present else []) + ["images", "points3D"]
    for name in order:
        _READERS[(fmt, name)](_model_file(path, fmt, name), raw)

    f_cam = _model_file(path, fmt, "cameras")
    f_img = _model_file(path, fmt, "images")
    f_pts = _model_file(path, fmt, "points3D")
    f_frm = _model_file(path, fmt, "frames")
    f_rig = _model_file(path, fmt, "rigs")

    # cameras
    if not raw.cameras:
        raise InputError(f_cam, "defines no camera")
    for cid, (model, w, h, params) in raw.cameras.items():
        if model not in SUPPORTED_MODELS:
            raise InputError(f_cam, f"camera {cid} uses the unsupported camera model {model} "
                             f"(supported: {', '.join(SUPPORTED_MODELS)})")
        if not (0 < w <= MAX_IMAGE_SIDE and 0 < h <= MAX_IMAGE_SIDE):
            raise InputError(f_cam, f"camera {cid} has an invalid size {_clip(str(w), 24)}x{_clip(str(h), 24)} "
                             f"(each side must be 1..{MAX_IMAGE_SIDE} pixels)")
        _check_finite(f_cam, params, f"the parameters of camera {cid}")
        if np.any(np.abs(params) > MAX_COORD):
            raise InputError(f_cam, f"camera {cid} has a parameter beyond {MAX_COORD:g} (corrupt file?)")
        cam = pycolmap.Camera.create_from_model_name(cid, model, 1.0, 2, 2)
        for k in cam.focal_length_idxs():
            if not params[k] > 0:
                raise InputError(f_cam, f"camera {cid} has a focal length {params[k]} that is not positive")

    # images
    if not raw.images:
        raise InputError(f_img, "defines no image")
    names: dict[str, int] = {}
    for iid, (cam_id, name, pose, npts, _) in raw.images.items():
        if cam_id not in raw.cameras:
            raise InputError(f_img, f"image {iid} ({name}) refers to camera {cam_id}, which {f_cam.name} does not define")
        if not name:
            raise InputError(f_img, f"image {iid} has an empty name")
        if name in names:
            raise InputError(f_img, f"images {names[name]} and {iid} have the same name {name!r}")
        names[name] = iid
        _check_finite(f_img, pose, f"the pose of image {iid} ({name})")
        if not rig_present:
            _check_pose(f_img, pose, f"image {iid} ({_clip(name)})")

    # rigs and frames (pycolmap 4.x): poses live on the frames
    if rig_present:
        image_frame: dict[int, int] = {}
        for fid, (rid, pose, data_ids) in raw.frames.items():
            if rid not in raw.rigs:
                raise InputError(f_frm, f"frame {fid} refers to rig {rid}, which {f_rig.name} does not define")
            _check_finite(f_frm, pose, f"the pose of frame {fid}")
            _check_pose(f_frm, pose, f"frame {fid}")
            for st, sid, did in data_ids:
                if str(st).upper() in ("0", "CAMERA"):
                    image_frame[int(did)] = fid
        for iid, (cam_id, name, *_rest) in raw.images.items():
            if iid not in image_frame:
                raise InputError(f_img, f"image {iid} ({name}) belongs to no frame of {f_frm.name}")

    # points
    if raw.point_ids is None or len(raw.point_ids) == 0:
        if need_points:
            raise InputError(f_pts, "has no 3D points (the splats are initialised from them)")
        raw.point_ids, raw.point_xyz = np.zeros(0, np.int64), np.zeros((0, 3))
    uniq, counts = np.unique(raw.point_ids, return_counts=True)
    if np.any(counts > 1):
        raise InputError(f_pts, f"point id {int(uniq[counts > 1][0])} appears twice")
    bad = ~np.all(np.isfinite(raw.point_xyz), axis=1)
    if np.any(bad):
        raise InputError(f_pts, f"NaN or inf in the position of point {int(raw.point_ids[np.argmax(bad)])}")
    bad = np.any(np.abs(raw.point_xyz) > MAX_COORD, axis=1)
    if np.any(bad):
        raise InputError(f_pts, f"point {int(raw.point_ids[np.argmax(bad)])} lies farther than {MAX_COORD:g} "
                         "from the origin (corrupt file?)")
    if len(raw.track_images):
        img_ids = np.array(sorted(raw.images), dtype=np.int64)
        npts = np.array([raw.images[i][3] for i in sorted(raw.images)], dtype=np.int64)
        pos = np.searchsorted(img_ids, raw.track_images)
        pos_c = np.minimum(pos, len(img_ids) - 1)
        bad = img_ids[pos_c] != raw.track_images
        if np.any(bad):
            k = int(np.argmax(bad))
            raise InputError(f_pts, f"point {int(raw.track_owner[k])} is observed in image {int(raw.track_images[k])}, "
                             f"which {f_img.name} does not define")
        bad = (raw.track_idx < 0) | (raw.track_idx >= npts[pos_c])
        if np.any(bad):
            k = int(np.argmax(bad))
            raise InputError(f_pts, f"point {int(raw.track_owner[k])} refers to 2D point {int(raw.track_idx[k])} of "
                             f"image {int(raw.track_images[k])}, which has only {int(npts[pos_c[k]])} 2D points")
    invalid = np.iinfo(np.uint64).max
    for iid, (cam_id, name, pose, npts, pids) in raw.images.items():
        pids = pids[pids != invalid]
        if len(pids):
            found = np.isin(pids, uniq)
            if not np.all(found):
                raise InputError(f_img, f"image {iid} ({name}) refers to 3D point {int(pids[~found][0])}, "
                                 f"which {f_pts.name} does not define")
    return raw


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
    _precheck(path, fmt, need_points)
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
    pose_file = _model_file(path, fmt, "frames" if _model_file(path, fmt, "frames").is_file() else "images")
    if rec.num_reg_images() == 0:
        raise InputError(_model_file(path, fmt, "images"), "has no registered image (no image has a pose)")
    for iid in rec.reg_image_ids():
        img = rec.image(iid)
        m = img.cam_from_world().matrix()
        _check_finite(pose_file, m, f"the pose of image {iid} ({img.name})")


# --------------------------------------------------------------------------------------------
# Poses and observations
# --------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------
# Scene
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CameraInfo:
    """One COLMAP camera, seen as the pinhole camera of its (undistorted) images.

    ``fx, fy, cx, cy`` are at full resolution (``width x height``); ``render_width x render_height``
    is the size at the scene's downscale. ``dist_coeffs`` are OpenCV's coefficients (empty for
    pinhole models).
    """

    camera_id: int
    model: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    render_width: int
    render_height: int
    dist_coeffs: tuple = ()

    @property
    def distorted(self) -> bool:
        return any(c != 0.0 for c in self.dist_coeffs)

    @property
    def full_intrinsics(self) -> tuple[float, float, float, float]:
        return (self.fx, self.fy, self.cx, self.cy)

    @property
    def single_focal(self) -> bool:
        return self.model in SINGLE_FOCAL_MODELS

    def intrinsics(self, size: Sequence[int] | None = None) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) at the render size (or at ``size`` (w, h))."""
        size = (self.render_width, self.render_height) if size is None else size
        return scale_intrinsics(self.full_intrinsics, (self.width, self.height), size)


@dataclass
class ImageInfo:
    """One registered image. ``viewmat`` is T_cw, 4x4 float64."""

    index: int
    image_id: int
    name: str
    camera_id: int
    viewmat: torch.Tensor
    path: Path


class _LRUCache:
    """A thread-safe LRU cache bounded by the total size in bytes of its values."""

    def __init__(self, max_bytes: int):
        self.max_bytes = int(max_bytes)
        self._data: OrderedDict = OrderedDict()
        self._sizes: dict = {}
        self.nbytes = 0
        self._lock = threading.Lock()

    @staticmethod
    def _size(value) -> int:
        if isinstance(value, torch.Tensor):
            return value.element_size() * value.nelement()
        if isinstance(value, np.ndarray):
            return value.nbytes
        if isinstance(value, (list, tuple)):
            return sum(_LRUCache._size(v) for v in value)
        return 0

    def get(self, key):
        with self._lock:
            if key not in self._data:
                return None
            self._data.move_to_end(key)
            return self._data[key]

    def put(self, key, value) -> None:
        size = self._size(value)
        with self._lock:
            if key in self._data:
                self.nbytes -= self._sizes.pop(key)
                del self._data[key]
            if size > self.max_bytes:
                return
            self._data[key] = value
            self._sizes[key] = size
            self.nbytes += size
            while self.nbytes > self.max_bytes:
                k, _ = self._data.popitem(last=False)
                self.nbytes -= self._sizes.pop(k)

    def __len__(self) -> int:
        return len(self._data)

    def discard(self, predicate: Callable[[object], bool]) -> None:
        """Drop every entry whose key satisfies ``predicate``."""
        with self._lock:
            for k in [k for k in self._data if predicate(k)]:
                self.nbytes -= self._sizes.pop(k)
                del self._data[k]

    def clear(self) -> None:
        with self._lock:
            self._data.clear()
            self._sizes.clear()
            self.nbytes = 0


#: the longest image name taken (bytes of UTF-8), and the longest part of it between slashes
MAX_IMAGE_NAME_BYTES, MAX_NAME_PART_BYTES = 1024, 255


def _clip(text: str, n: int = 60) -> str:
    return text if len(text) <= n else text[: n - 3] + "..."


def _bad_image_name(name: str) -> str | None:
    """Why an image name is refused (None if it is fine): it must be a relative path that stays
    inside the images folder (no ``..`` part, not absolute), without control characters, at most
    `MAX_IMAGE_NAME_BYTES` bytes. Symlinks inside the images folder are followed wherever they
    point: the name is checked, not the file it leads to."""
    if any(ord(ch) < 32 or ord(ch) == 127 for ch in name):
        return "holds a control character"
    size = len(name.encode("utf-8", "surrogateescape"))
    if size > MAX_IMAGE_NAME_BYTES:
        return f"is longer than {MAX_IMAGE_NAME_BYTES} bytes ({size})"
    if name.startswith("/") or os.path.isabs(name):
        return "is an absolute path (names must be relative to the images folder)"
    parts = name.replace("\\", "/").split("/")
    if ".." in parts:
        return "leads out of the images folder ('..'); names must stay inside it"
    if any(len(p.encode("utf-8", "surrogateescape")) > MAX_NAME_PART_BYTES for p in parts):
        return f"has a part longer than {MAX_NAME_PART_BYTES} bytes"
    return None


def _size_mismatch(size: tuple[int, int], cam: "CameraInfo", downscale: float) -> str:
    """The message for a photo whose size is not its camera's; it says so when the two differ by
    one factor on both sides (photos downscaled, or a model made on downscaled photos)."""
    (w, h), (W, H) = size, (cam.width, cam.height)
    msg = f"is {w}x{h} pixels but its camera {cam.camera_id} in the model is {W}x{H}"
    smaller = W > w  # the photos smaller than the camera
    (bw, bh), (sw, sh) = ((W, H), (w, h)) if smaller else ((w, h), (W, H))
    if min(sw, sh) <= 0 or bw <= sw:
        return msg
    k = bw / sw
    if k < 1.2 or abs(bh / k - sh) >= 1:  # no factor, or not one factor on both sides
        return msg
    kr = round(k)
    factor = str(kr) if abs(bw / kr - sw) < 1 and abs(bh / kr - sh) < 1 else f"{k:.3g}"
    if smaller:
        return (msg + f": the photos are {factor}x smaller than the model's camera (downscaled photos?); give the "
                f"photos at the model's size, posesplat downscales them itself (data.downscale, now {downscale:g})")
    return (msg + f": the photos are {factor}x larger than the model's camera (a model made on downscaled "
            "photos?); give the photos the model was made on, or a model of these photos")


def _read_image_file(path: Path) -> np.ndarray:
    """BGR(A) image as read by OpenCV, EXIF orientation ignored (as COLMAP does)."""
    try:
        buf = np.fromfile(str(path), dtype=np.uint8)
    except (OSError, ValueError) as e:
        raise InputError(path, f"cannot be read ({getattr(e, 'strerror', None) or e})") from None
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR | cv2.IMREAD_ANYDEPTH | cv2.IMREAD_IGNORE_ORIENTATION) if buf.size else None
    if img is None:
        raise InputError(path, "is not an image OpenCV can read (corrupt or unsupported format)")
    return img


def _image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file, as OpenCV would decode it (EXIF orientation ignored).

    Pillow reads only the header (and, for a PNG, checks that every chunk is complete and intact:
    libpng would print its own complaint on stderr, beside our one-line error). A file Pillow does
    not know (or no Pillow) is decoded with OpenCV. Raises InputError naming the file when it is
    not a readable image.
    """
    try:
        import warnings

        from PIL import Image
    except ImportError:
        Image = None
    try:
        with open(path, "rb") as f:
            is_png = f.read(8) == b"\x89PNG\r\n\x1a\n"
    except OSError as e:
        raise InputError(path, f"cannot be read ({e.strerror or e})") from None
    if Image is not None:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # e.g. DecompressionBombWarning for huge photos
                with Image.open(path) as im:
                    w, h = im.size
                    if is_png:
                        im.verify()
            if w > 0 and h > 0:
                return int(w), int(h)
        except Exception as e:  # not an image Pillow knows (or too big for it): OpenCV decides
            if is_png:
                detail = ("no complete header" if type(e).__name__ == "UnidentifiedImageError"
                          else " ".join(str(e).split()) or type(e).__name__)
                raise InputError(path, f"is a truncated or corrupt PNG file ({detail})") from None
    img = _read_image_file(path)
    return int(img.shape[1]), int(img.shape[0])


class Scene:
    """A COLMAP reconstruction, its images and the cameras, at a chosen downscale.

    ``images`` is the list of registered images sorted by image id (``images[i].index == i``; this
    index is the one :class:`posesplat.cameras.CameraParams` uses); ``cameras`` maps camera id to
    :class:`CameraInfo`. Images are loaded lazily, undistorted, downscaled and kept in an LRU cache
    bounded by ``cache_bytes``; the tensors returned are the cached ones: do not modify them in place.
    Images are read with OpenCV ignoring any EXIF orientation tag, as COLMAP reads them.
    """

    def __init__(
        self,
        reconstruction: pycolmap.Reconstruction,
        images_dir: str | os.PathLike,
        downscale: float = 1.0,
        model_format: str = "bin",
        model_path: str | os.PathLike | None = None,
        cache_bytes: int = 2 << 30,
        check_images: bool = True,
    ):
        self.reconstruction = reconstruction
        self.input_reconstruction = reconstruction  # the model as loaded (:meth:`adopt` replaces the other)
        self.images_dir = Path(images_dir)
        self.downscale = float(downscale)
        self.model_format = model_format
        self.model_path = Path(model_path) if model_path is not None else None
        if not (self.downscale > 0 and math.isfinite(self.downscale)):
            raise ValueError(f"downscale must be a positive number, got {downscale}")
        if not self.images_dir.is_dir():
            raise InputError(self.images_dir, "images folder does not exist" if not self.images_dir.exists()
                             else "is not a folder (expected the images folder)")

        self.cameras: dict[int, CameraInfo] = {}
        for cid in sorted(reconstruction.cameras):
            cam = reconstruction.camera(cid)
            if cam.model_name not in SUPPORTED_MODELS:
                raise InputError(self._file("cameras"), f"camera {cid} uses the unsupported camera model "
                                 f"{cam.model_name} (supported: {', '.join(SUPPORTED_MODELS)})")
            fx, fy, cx, cy = pinhole_intrinsics(cam)
            rw, rh = downscaled_size(cam.width, cam.height, self.downscale)
            dist = tuple(float(c) for c in _dist_coeffs(cam.model_name, cam.params))
            self.cameras[cid] = CameraInfo(cid, cam.model_name, int(cam.width), int(cam.height),
                                           fx, fy, cx, cy, rw, rh, dist)

        self.images: list[ImageInfo] = []
        for iid in sorted(reconstruction.reg_image_ids()):
            img = reconstruction.image(iid)
            T = torch.from_numpy(image_pose(reconstruction, iid))
            why = _bad_image_name(img.name)
            if why is not None:
                raise InputError(self._file("images"), f"image {iid} has the name {_clip(img.name)!r}, which {why}")
            path = self.images_dir / img.name
            why = not_a_regular_file(path) if check_images else None
            if why == "does not exist":
                raise InputError(path, f"image {iid} of the model is missing from the images folder")
            if why is not None:
                raise InputError(path, f"image {iid} of the model {why.replace('a regular file', 'an image file')}")
            self.images.append(ImageInfo(len(self.images), iid, img.name, img.camera_id, T, path))
        self._index_of = {im.image_id: im.index for im in self.images}
        self._id_of_name = {im.name: im.image_id for im in self.images}
        self._cache = _LRUCache(cache_bytes)
        self._maps = _LRUCache(max(cache_bytes // 4, 64 << 20))
        self._undistort_K: dict[int, tuple[float, float, float, float]] = {}  # where not the model's

    def adopt(self, reconstruction: pycolmap.Reconstruction) -> None:
        """Take the cameras (intrinsics, distortion), poses and points of ``reconstruction``, a
        re-adjusted copy of this scene's model with the same images and cameras. The model as it
        was loaded stays in ``input_reconstruction``; every cached image, pyramid, mask and map is
        dropped, since the photos now undistort with the new distortion."""
        if sorted(reconstruction.reg_image_ids()) != [im.image_id for im in self.images] or \
                sorted(reconstruction.cameras) != sorted(self.cameras):
            raise ValueError("adopt: the reconstruction must have this scene's images and cameras")
        for cid in sorted(reconstruction.cameras):
            cam = reconstruction.camera(cid)
            old = self.cameras[cid]
            fx, fy, cx, cy = pinhole_intrinsics(cam)
            dist = tuple(float(c) for c in _dist_coeffs(cam.model_name, cam.params))
            self.cameras[cid] = CameraInfo(cid, old.model, old.width, old.height, fx, fy, cx, cy,
                                           old.render_width, old.render_height, dist)
        for im in self.images:
            im.viewmat = torch.from_numpy(image_pose(reconstruction, im.image_id))
        self.reconstruction = reconstruction
        self._undistort_K.clear()
        self._maps.clear()
        self._cache.clear()

    # --- construction ---------------------------------------------------------------------
    @classmethod
    def load(cls, model_path: str | os.PathLike, images_dir: str | os.PathLike, downscale: float = 1.0,
             cache_bytes: int = 2 << 30, check_images: bool = True, min_long_side: int = 400) -> "Scene":
        """Load and validate a COLMAP model folder and its images folder; ``downscale`` 0 is
        :func:`auto_downscale` of the model's cameras with ``min_long_side``.

        With ``check_images`` every image file must exist, be readable as an image and have its
        camera's size: a bad photo is reported now, naming it, rather than at the step that first
        loads it (sizes come from the file headers, so this reads little of each file).
        """
        rec, fmt = load_model(model_path)
        if downscale == 0:
            downscale = auto_downscale([(c.width, c.height) for c in rec.cameras.values()], min_long_side)
        scene = cls(rec, images_dir, downscale=downscale, model_format=fmt, model_path=model_path,
                    cache_bytes=cache_bytes, check_images=check_images)
        if check_images:
            scene._check_image_files()
        return scene

    def _check_image_files(self) -> None:
        """Raise InputError naming the first image that cannot be read or whose size is not its
        camera's (the same messages as :meth:`load_full`)."""
        for info in self.images:
            cam = self.cameras[info.camera_id]
            w, h = _image_size(info.path)
            if (w, h) != (cam.width, cam.height):
                raise InputError(info.path, _size_mismatch((w, h), cam, self.downscale))

    def check_refinable(self) -> None:
        """Raise InputError (naming the model file) for a model a refinement cannot run on: fewer
        than 2 registered images (one photo cannot tell the cameras from the splats), an image
        whose observed 3D points all lie behind its camera (a broken pose or broken points), or no
        image observing a point in front of it (nothing fixes the step sizes of the cameras)."""
        f_img, f_pts = self._file("images"), self._file("points3D")
        if len(self.images) < 2:
            raise InputError(f_img, f"has {len(self.images)} registered image(s): a refinement needs at least 2")
        obs = all_observations(self.reconstruction, [im.image_id for im in self.images])
        seen = 0
        for info in self.images:
            xyz = obs[info.image_id][0]
            if not len(xyz):
                continue
            T = info.viewmat.numpy()
            z = xyz @ T[2, :3] + T[2, 3]
            if not np.any(z > 0):
                raise InputError(f_img, f"image {info.image_id} ({_clip(info.name)}): all {len(xyz)} 3D points "
                                 "it observes lie behind its camera (a broken pose, or broken points in "
                                 f"{f_pts.name})")
            seen += 1
        if not seen:
            raise InputError(f_pts, "no image observes any of its 3D points (the tracks are empty)")

    def _file(self, name: str) -> Path:
        base = self.model_path if self.model_path is not None else Path("<model>")
        return base / f"{name}{_EXT.get(self.model_format, '.bin')}"

    # --- lookup ---------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.images)

    def image_index(self, image_id: int) -> int:
        return self._index_of[image_id]

    def camera_of(self, index: int) -> CameraInfo:
        return self.cameras[self.images[index].camera_id]

    def viewmats(self) -> torch.Tensor:
        """[N,4,4] float64 T_cw of all images, in index order."""
        return torch.stack([im.viewmat for im in self.images])

    def intrinsics(self, index: int, size: Sequence[int] | None = None) -> torch.Tensor:
        """[4] float64 (fx, fy, cx, cy) of image ``index`` at the render size (or ``size`` (w, h))."""
        return torch.tensor(self.camera_of(index).intrinsics(size), dtype=torch.float64)

    def render_size(self, index: int) -> tuple[int, int]:
        cam = self.camera_of(index)
        return cam.render_width, cam.render_height

    # --- undistortion ---------------------------------------------------------------------
    def undistortion_intrinsics(self, camera_id: int) -> tuple[float, float, float, float]:
        """Full-resolution (fx, fy, cx, cy) of the pinhole camera that ``camera_id``'s photos are
        undistorted to: the model's, unless :meth:`undistort_with` set others."""
        return self._undistort_K.get(camera_id, self.cameras[camera_id].full_intrinsics)

    def undistort_with(self, camera_id: int, intrinsics: Sequence[float]) -> bool:
        """From now on undistort ``camera_id``'s photos to the pinhole camera ``intrinsics``
        (full-resolution fx, fy, cx, cy) with the model's distortion taken about it, as COLMAP's
        model with those intrinsics and that distortion defines the photos. Its cached images,
        pyramids, mask and maps are dropped. Returns whether anything changed (never for a camera
        without distortion)."""
        cam = self.cameras[camera_id]
        K = tuple(float(v) for v in intrinsics)
        if len(K) != 4 or not all(math.isfinite(v) for v in K) or K[0] <= 0 or K[1] <= 0:
            raise ValueError(f"camera {camera_id}: undistortion intrinsics must be 4 finite numbers with "
                             f"positive focal lengths, got {K}")
        if not cam.distorted or K == self.undistortion_intrinsics(camera_id):
            return False
        if K == cam.full_intrinsics:
            self._undistort_K.pop(camera_id, None)
        else:
            self._undistort_K[camera_id] = K
        self._maps.discard(lambda key: key == camera_id)
        mine = {im.index for im in self.images if im.camera_id == camera_id}
        self._cache.discard(lambda key: key == ("mask", camera_id) or (key[0] in ("img", "pyr") and key[1] in mine))
        return True

    def undistort_maps(self, camera_id: int) -> tuple[np.ndarray, np.ndarray] | None:
        """OpenCV remap maps (float32, full resolution) from the undistorted pinhole image to the
        photo, or None for a camera without distortion. Cached per camera."""
        cam = self.cameras[camera_id]
        if not cam.distorted:
            return None
        maps = self._maps.get(camera_id)
        if maps is None:
            maps = _undistort_maps(cam, self.undistortion_intrinsics(camera_id))
            self._maps.put(camera_id, maps)
        return maps

    def valid_mask(self, camera_id: int) -> torch.Tensor:
        """[h,w] float32 in [0,1] at the render size: the fraction of each undistorted pixel that
        comes from inside the photo (all ones for a pinhole camera)."""
        cam = self.cameras[camera_id]
        key = ("mask", camera_id)
        mask = self._cache.get(key)
        if mask is None:
            ones = np.ones((cam.height, cam.width), dtype=np.float32)
            maps = self.undistort_maps(camera_id)
            if maps is not None:
                ones = cv2.remap(ones, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            ones = self._resize(ones, cam)
            mask = torch.from_numpy(np.ascontiguousarray(ones))
            self._cache.put(key, mask)
        return mask

    def _resize(self, img: np.ndarray, cam: CameraInfo) -> np.ndarray:
        if (cam.render_width, cam.render_height) == (cam.width, cam.height):
            return img
        return cv2.resize(img, (cam.render_width, cam.render_height), interpolation=cv2.INTER_AREA)

    # --- images ---------------------------------------------------------------------------
    def read_photo(self, name: str) -> np.ndarray:
        """The photo of the image named ``name`` as it is on disk: OpenCV's BGR(A) or grey array,
        its dtype (uint8, uint16, float), at its camera's full resolution, not undistorted, not
        cached. Raises InputError naming the file if it is missing, unreadable or of another size."""
        info = self.images[self._index_of[self._id_of_name[name]]]
        cam = self.cameras[info.camera_id]
        img = _read_image_file(info.path)
        h, w = img.shape[:2]
        if (w, h) != (cam.width, cam.height):
            raise InputError(info.path, _size_mismatch((w, h), cam, self.downscale))
        return img

    def load_full(self, index: int) -> np.ndarray:
        """The undistorted image at FULL resolution, float32 [H,W,3] RGB in [0,1] (not cached)."""
        info = self.images[index]
        cam = self.cameras[info.camera_id]
        img = _read_image_file(info.path)
        h, w = img.shape[:2]
        if (w, h) != (cam.width, cam.height):
            raise InputError(info.path, _size_mismatch((w, h), cam, self.downscale))
        scale = 65535.0 if img.dtype == np.uint16 else 255.0 if img.dtype == np.uint8 else 1.0
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        elif img.shape[2] == 4:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB).astype(np.float32) * np.float32(1.0 / scale)
        maps = self.undistort_maps(cam.camera_id)
        if maps is not None:
            img = cv2.remap(img, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return np.clip(img, 0.0, 1.0, out=img)

    def image(self, index: int) -> torch.Tensor:
        """Image ``index`` undistorted and at the render size: float32 [h,w,3] RGB in [0,1].

        Raises InputError naming the file when it is missing, unreadable or of the wrong size.
        """
        key = ("img", index)
        out = self._cache.get(key)
        if out is None:
            img = self._resize(self.load_full(index), self.camera_of(index))
            out = torch.from_numpy(np.ascontiguousarray(img))
            self._cache.put(key, out)
        return out

    def pyramid(self, index: int, levels: int) -> list[torch.Tensor]:
        """Gaussian pyramid of image ``index`` (kornia ``build_pyramid``), FINEST FIRST.

        Element ``l`` (``0 <= l < levels``) is the render-size image pyrdown'ed ``l`` times, float32
        [h_l, w_l, 3]; kornia floors odd sides, so use ``scale_intrinsics(K, render size, (w_l, h_l))``
        (or ``Scene.intrinsics(index, size=(w_l, h_l))``) for its intrinsics. Iterate it reversed
        for coarse-to-fine.
        """
        from kornia.geometry.transform import build_pyramid

        levels = max(1, int(levels))
        key = ("pyr", index, levels)
        out = self._cache.get(key)
        if out is None:
            base = self.image(index)
            pyr = build_pyramid(base.permute(2, 0, 1)[None], levels)
            out = [p[0].permute(1, 2, 0).contiguous() for p in pyr]
            self._cache.put(key, out)
        return list(out)


def _undistort_maps(cam: CameraInfo, intrinsics: Sequence[float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Maps for ``cv2.remap``: for every pixel of the pinhole image (``intrinsics``, full-resolution
    fx, fy, cx, cy; default the camera's own; same size), where to sample the photo of the camera
    with those intrinsics and ``cam``'s distortion. OpenCV puts pixel centres at integers, COLMAP at
    +0.5, so both principal points are shifted by -0.5 for OpenCV; the maps come out in OpenCV's
    pixel coords."""
    fx, fy, cx, cy = cam.full_intrinsics if intrinsics is None else intrinsics
    K = np.array([[fx, 0.0, cx - 0.5], [0.0, fy, cy - 0.5], [0.0, 0.0, 1.0]])
    dist = np.asarray(cam.dist_coeffs, dtype=np.float64)
    m1, m2 = cv2.initUndistortRectifyMap(K, dist, None, K, (cam.width, cam.height), cv2.CV_32FC1)
    return m1, m2


def points3d(scene: "Scene | pycolmap.Reconstruction") -> tuple[torch.Tensor, torch.Tensor]:
    """The model's 3D points for splat init: (xyz [P,3] float32, rgb [P,3] float32 in [0,1]),
    in increasing point id order."""
    rec = scene.reconstruction if isinstance(scene, Scene) else scene
    ids = sorted(rec.points3D)
    pts = rec.points3D
    xyz = np.array([pts[i].xyz for i in ids], dtype=np.float64).reshape(-1, 3)
    rgb = np.array([pts[i].color for i in ids], dtype=np.float32).reshape(-1, 3) / 255.0
    return torch.from_numpy(xyz.astype(np.float32)), torch.from_numpy(rgb)


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------

_MODEL_FILE_NAMES = {f"{n}{e}" for n in _MODEL_FILES + _RIG_FILES for e in _EXT.values()}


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
    scene: Scene,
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
    if fmt not in _EXT:
        raise ValueError(f"unknown model format {fmt!r}")
    out_abs = out_dir.resolve()
    if scene.model_path is not None:
        in_abs = scene.model_path.resolve()
        if out_abs == in_abs or out_abs in in_abs.parents:
            raise InputError(out_dir, "is (or contains) the input model folder; choose another output folder")
    if out_dir.exists():
        if not out_dir.is_dir():
            raise InputError(out_dir, "exists and is not a folder")
        extra = [p.name for p in out_dir.iterdir() if p.name not in _MODEL_FILE_NAMES or not p.is_file()]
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
