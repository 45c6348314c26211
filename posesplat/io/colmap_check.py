"""A byte-walker over a COLMAP model's files (bin and txt) that checks them before pycolmap reads them.

Why our own parser: pycolmap reads a truncated cameras.bin silently, with garbage intrinsics, and
fails on a truncated images.bin with a random rig id. :func:`precheck` instead raises
:class:`~posesplat.errors.InputError` whose one-line message names the file and what is wrong in
it (truncation, duplicate ids or names, NaN/inf, non-positive focal lengths, unsupported models,
dangling references). Over 500 lines because it is one parser per file kind and format; it holds
nothing else.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap

from ..errors import InputError, clip_text
from .camera_models import MODEL_ID_TO_NAME as _MODEL_ID_TO_NAME
from .camera_models import MODEL_NUM_PARAMS as _MODEL_NUM_PARAMS
from .camera_models import SUPPORTED_MODELS

MODEL_FILES = ("cameras", "images", "points3D")
RIG_FILES = ("rigs", "frames")
MODEL_FILE_EXT = {"bin": ".bin", "txt": ".txt"}  #: model format -> file extension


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


def check_finite(path, values, what: str, line: int | None = None) -> None:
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
                check_finite(path, pose, f"the sensor_from_rig pose of sensor {sid} in rig {rid}")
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


def _records(path: Path):
    """(line number, tokens) of the non-empty, non-comment lines of a COLMAP text file (not for
    images.txt, whose keypoint lines may be empty)."""
    for lineno, line in _text_lines(path):
        if line and not line.startswith("#"):
            yield lineno, line.split()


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
    for lineno, tok in _records(path):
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
        check_finite(path, xy, f"the 2D points of image {iid}", line=plineno)
        pids_u = np.where(pids < 0, np.iinfo(np.uint64).max, pids).astype(np.uint64) if len(pids) else pids.astype(np.uint64)
        _add_image(path, raw, iid, cam_id, name, pose, len(pids), pids_u)
        # COLMAP's text writer writes finite numbers; NaN would make pycolmap's reader fail
        check_finite(path, pose, f"the pose of image {iid} ({name})", line=lineno)


def _read_points_txt(path: Path, raw: _RawModel) -> None:
    ids, xyzs, t_img, t_idx, t_owner = [], [], [], [], []
    for lineno, tok in _records(path):
        if len(tok) < 8 or (len(tok) - 8) % 2:
            raise InputError(
                path, f"line {lineno}: expected POINT3D_ID X Y Z R G B ERROR TRACK[] as (IMAGE_ID, POINT2D_IDX)"
            )
        pid = _int(path, lineno, tok[0], "point id", hi=U64 - 1)
        xyz = _floats(path, lineno, tok[1:4], "a point coordinate")
        check_finite(path, xyz, f"the position of point {pid}", line=lineno)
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
    for lineno, tok in _records(path):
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
                    check_finite(path, pose, f"the pose of sensor {sid} in rig {rid}", line=lineno)
                    k += 7
        except (IndexError, ValueError):
            raise InputError(path, f"line {lineno}: rig {rid} is incomplete or malformed") from None
        if k != len(tok):
            raise InputError(path, f"line {lineno}: rig {rid} has unexpected extra values")
        if rid in raw.rigs:
            raise InputError(path, f"rig id {rid} appears twice")
        raw.rigs[rid] = sensors


def _read_frames_txt(path: Path, raw: _RawModel) -> None:
    for lineno, tok in _records(path):
        if len(tok) < 10:
            raise InputError(path, f"line {lineno}: expected FRAME_ID RIG_ID QW QX QY QZ TX TY TZ NUM_DATA_IDS ...")
        fid = _int(path, lineno, tok[0], "frame id")
        rid = _int(path, lineno, tok[1], "rig id")
        pose = _floats(path, lineno, tok[2:9], "a pose value")
        check_finite(path, pose, f"the pose of frame {fid}", line=lineno)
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



def model_file(path: Path, fmt: str, name: str) -> Path:
    return path / f"{name}{MODEL_FILE_EXT[fmt]}"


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


def precheck(path: Path, fmt: str, need_points: bool = True) -> _RawModel:
    raw = _RawModel()
    rig_present = [n for n in RIG_FILES if model_file(path, fmt, n).is_file()]
    if len(rig_present) == 1:
        other = [n for n in RIG_FILES if n not in rig_present][0]
        raise InputError(model_file(path, fmt, other), f"is missing (but {rig_present[0]}{MODEL_FILE_EXT[fmt]} is present)")
    order = (["rigs"] if rig_present else []) + ["cameras"] + (["frames"] if rig_present else []) + ["images", "points3D"]
    for name in order:
        _READERS[(fmt, name)](model_file(path, fmt, name), raw)

    f_cam = model_file(path, fmt, "cameras")
    f_img = model_file(path, fmt, "images")
    f_pts = model_file(path, fmt, "points3D")
    f_frm = model_file(path, fmt, "frames")
    f_rig = model_file(path, fmt, "rigs")

    # cameras
    if not raw.cameras:
        raise InputError(f_cam, "defines no camera")
    for cid, (model, w, h, params) in raw.cameras.items():
        if model not in SUPPORTED_MODELS:
            raise InputError(f_cam, f"camera {cid} uses the unsupported camera model {model} "
                             f"(supported: {', '.join(SUPPORTED_MODELS)})")
        if not (0 < w <= MAX_IMAGE_SIDE and 0 < h <= MAX_IMAGE_SIDE):
            raise InputError(f_cam, f"camera {cid} has an invalid size {clip_text(str(w), 24)}x{clip_text(str(h), 24)} "
                             f"(each side must be 1..{MAX_IMAGE_SIDE} pixels)")
        check_finite(f_cam, params, f"the parameters of camera {cid}")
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
        check_finite(f_img, pose, f"the pose of image {iid} ({name})")
        if not rig_present:
            _check_pose(f_img, pose, f"image {iid} ({clip_text(name)})")

    # rigs and frames (pycolmap 4.x): poses live on the frames
    if rig_present:
        image_frame: dict[int, int] = {}
        for fid, (rid, pose, data_ids) in raw.frames.items():
            if rid not in raw.rigs:
                raise InputError(f_frm, f"frame {fid} refers to rig {rid}, which {f_rig.name} does not define")
            check_finite(f_frm, pose, f"the pose of frame {fid}")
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
