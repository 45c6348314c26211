"""A COLMAP model's images as the refiner sees them: loading, undistortion, downscaling, pyramids.

The model files themselves are read, checked and written by :mod:`posesplat.io` (its names are
importable from here too, as before).

Conventions (see docs/method.md): OpenCV camera axes, poses are world-to-camera ``T_cw``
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

Validation. :func:`~posesplat.io.colmap.load_model` checks the files itself before pycolmap reads
them (pycolmap reads a truncated binary file silently or crashes on it) and raises
:class:`~posesplat.errors.InputError` whose one-line message names the file. This module checks the
photos: their names, sizes and contents.

Over 500 lines: :class:`Scene` is one class (images, their cache, undistortion and pyramids) with
the photo checks it runs on load.
"""

from __future__ import annotations

import math
import os
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Sequence

import cv2
import numpy as np
import pycolmap
import torch

from .errors import InputError, clip_text, not_a_regular_file
from .io.camera_models import (
    PINHOLE_MODELS,
    SINGLE_FOCAL_MODELS,
    SUPPORTED_MODELS,
    UNDISTORTED_MODELS,
    dist_coeffs,
    pinhole_intrinsics,
    set_pinhole_intrinsics,
)
from .io.colmap import (
    all_observations,
    detect_format,
    image_observations,
    image_pose,
    load_model,
    set_image_pose,
    write_refined_model,
)
from .io.colmap_check import MODEL_FILE_EXT

__all__ = [
    "SUPPORTED_MODELS",
    "UNDISTORTED_MODELS",
    "PINHOLE_MODELS",
    "SINGLE_FOCAL_MODELS",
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


def _libc_malloc_trim():
    """glibc's ``malloc_trim`` (None elsewhere)."""
    try:
        import ctypes

        return ctypes.CDLL("libc.so.6").malloc_trim
    except (OSError, AttributeError):
        return None


_MALLOC_TRIM = _libc_malloc_trim()
#: bytes evicted between two trims of the heap
TRIM_EVERY = 32 << 20


class _LRUCache:
    """A thread-safe LRU cache bounded by the total size in bytes of its values.

    Every `TRIM_EVERY` bytes evicted, the heap's freed pages go back to the system (glibc's
    ``malloc_trim``): photos decoded and evicted in turn otherwise leave the process holding freed
    memory (300 photos of 640x480 and a cache of 1 GB: a peak of 2.2 GB, 1.9 GB with this; 1.6 GB
    with a fixed mmap threshold, which would cost every large tensor a fresh mapping)."""

    def __init__(self, max_bytes: int):
        self.max_bytes = int(max_bytes)
        self._data: OrderedDict = OrderedDict()
        self._sizes: dict = {}
        self.nbytes = 0
        self._evicted = 0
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
        evicted, v = [], None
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
                k, v = self._data.popitem(last=False)
                evicted.append(v)
                freed = self._sizes.pop(k)
                self.nbytes -= freed
                self._evicted += freed
            trim = self._evicted >= TRIM_EVERY
            if trim:
                self._evicted = 0
        evicted = v = None  # freed here (unless a caller still holds one), before the trim
        if trim and _MALLOC_TRIM is not None:
            _MALLOC_TRIM(0)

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
            dist = tuple(float(c) for c in dist_coeffs(cam.model_name, cam.params))
            self.cameras[cid] = CameraInfo(cid, cam.model_name, int(cam.width), int(cam.height),
                                           fx, fy, cx, cy, rw, rh, dist)

        self.images: list[ImageInfo] = []
        for iid in sorted(reconstruction.reg_image_ids()):
            img = reconstruction.image(iid)
            T = torch.from_numpy(image_pose(reconstruction, iid))
            why = _bad_image_name(img.name)
            if why is not None:
                raise InputError(self._file("images"), f"image {iid} has the name {clip_text(img.name)!r}, which {why}")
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
            dist = tuple(float(c) for c in dist_coeffs(cam.model_name, cam.params))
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
                raise InputError(f_img, f"image {info.image_id} ({clip_text(info.name)}): all {len(xyz)} 3D points "
                                 "it observes lie behind its camera (a broken pose, or broken points in "
                                 f"{f_pts.name})")
            seen += 1
        if not seen:
            raise InputError(f_pts, "no image observes any of its 3D points (the tracks are empty)")

    def _file(self, name: str) -> Path:
        base = self.model_path if self.model_path is not None else Path("<model>")
        return base / f"{name}{MODEL_FILE_EXT.get(self.model_format, '.bin')}"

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

