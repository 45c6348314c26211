"""Scenes with exactly known cameras, photographed and reconstructed as a user's would be.

A benchmark against a real SfM model measures agreement with another estimator. Here the truth is
exact: splats (trained on real photos, or a real point cloud) are rendered from chosen cameras into
JPEG photos, and pycolmap's own SfM pipeline (SIFT, exhaustive matching, incremental mapping, all
defaults) reconstructs them, so the input carries the errors real input carries: a principal point
held at the centre, a distortion guessed, points triangulated from the wrong cameras.

- :class:`TruthScene`: the splats, one shared pinhole camera (fx = fy, principal point off the
  centre) and the world-to-camera poses.
- :func:`fox_scene`, :func:`garden_scene`, :func:`tiny_scene`: the scenes of ``benchmarks/sfm_truth.py``.
- :func:`write_photos`: each photo rendered at ``supersample`` x the size and area-downsampled, then
  saved as JPEG, so the photos are not sampled as the refiner renders them.
- :func:`truth_model`: the true cameras as a COLMAP model (no points), for ``refine-cameras eval``.
- :func:`truth_start_model`: an SfM model with its cameras replaced by the true ones, to measure how
  far the photometric fit wanders from the truth when it starts there.
- :func:`run_sfm`: pycolmap's default SfM on a folder of photos.
"""

from __future__ import annotations

import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import pycolmap
import torch

from .gaussians import Splats, load_ply
from .io import image_pose
from .render import render

__all__ = ["TruthScene", "fox_scene", "garden_scene", "tiny_scene", "write_photos", "truth_model", "truth_start_model",
           "run_sfm"]


@dataclass
class TruthScene:
    """Splats photographed by one shared PINHOLE camera ``K`` = (fx, fy, cx, cy) in pixels of
    ``width`` x ``height`` from ``poses`` [N,4,4] float64 world-to-camera (OpenCV axes)."""

    name: str
    splats: Splats
    width: int
    height: int
    K: tuple[float, float, float, float]
    poses: np.ndarray
    background: tuple[float, float, float] = (0.5, 0.5, 0.5)

    def image_name(self, i: int) -> str:
        return f"{self.name}_{i:03d}.jpg"


def _roll(T: np.ndarray, deg: float) -> np.ndarray:
    """T with the camera turned by ``deg`` about its optical axis."""
    a = math.radians(deg)
    Rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    out = T.copy()
    out[:3, :] = Rz @ T[:3, :]
    return out


def fox_scene(splats_ply: str | os.PathLike, fox_model: str | os.PathLike, views: int = 36,
              width: int = 800, height: int = 600, focal: float = 800.0,
              pp_offset: tuple[float, float] = (8.5, -7.0)) -> TruthScene:
    """Splats trained on the fox photos, seen along the fox capture's own path: ``views`` of its
    images (by name, evenly spaced) with their poses, each turned 90 degrees about its optical
    axis so that the landscape frame lies inside the portrait photo's field of view."""
    rec = pycolmap.Reconstruction(str(fox_model))
    ids = sorted(rec.reg_image_ids(), key=lambda i: rec.image(i).name)
    pick = np.linspace(0, len(ids) - 1, views).round().astype(int)
    poses = np.stack([_roll(image_pose(rec, ids[k]), 90.0) for k in pick])
    K = (focal, focal, width / 2 + pp_offset[0], height / 2 + pp_offset[1])
    return TruthScene("fox", load_ply(splats_ply), width, height, K, poses)


def _look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z])
    T[:3, 3] = -T[:3, :3] @ eye
    return T


def garden_scene(npz: str | os.PathLike, views: int = 36, width: int = 800, height: int = 600,
                 focal: float = 600.0, pp_offset: tuple[float, float] = (-6.0, 9.0),
                 arc_deg: float = 120.0) -> TruthScene:
    """The garden's real COLMAP point cloud as splats (one per point, half its kNN size, nearly opaque),
    seen by a person walking an arc of ``arc_deg`` about the table through the three real cameras'
    centres (their circle, their height), looking at where the real cameras' axes meet."""
    d = np.load(npz)
    xyz = torch.from_numpy(d["means3d"].astype(np.float64))
    rgb = torch.from_numpy(d["colors"].astype(np.float64) / 255.0)
    splats = Splats.from_points(xyz, rgb, sh_degree=0, init_opacity=0.9, knn=3, init_scale=0.5)
    # isolated points (the largest 5 % of kNN sizes: floaters, the far background) would fog the views
    keep = splats.log_scales[:, 0] <= torch.quantile(splats.log_scales[:, 0], 0.95)
    splats = Splats(*(getattr(splats, k).detach()[keep] for k in
                      ("means", "log_scales", "quats", "opacity_logits", "sh0", "shN")))
    V = d["viewmats"].astype(np.float64)
    R, t = V[:, :3, :3], V[:, :3, 3]
    C = -np.einsum("nji,nj->ni", R, t)  # camera centres
    axes = R[:, 2, :]  # viewing directions in the world
    # the point nearest all three optical axes (least squares)
    A = sum(np.eye(3) - np.outer(a, a) for a in axes)
    b = sum((np.eye(3) - np.outer(a, a)) @ c for a, c in zip(axes, C))
    target = np.linalg.solve(A, b)
    # the circle through the three centres: its plane's normal is the orbit's axis
    normal = np.cross(C[1] - C[0], C[2] - C[0])
    normal /= np.linalg.norm(normal)
    up = -R[:, 1, :].mean(0)  # the cameras' -y: the world's up as they held it
    if normal @ up < 0:
        normal = -normal
    centre = target - ((target - C.mean(0)) @ normal) * normal  # the target, dropped into the cameras' plane
    radius = float(np.median(np.linalg.norm(C - centre, axis=1)))
    e1 = C[1] - centre
    e1 -= (e1 @ normal) * normal
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    poses = []
    for k, a in enumerate(np.radians(np.linspace(-arc_deg / 2, arc_deg / 2, views))):
        bob = 0.03 * radius * math.sin(3.0 * a)  # a walker's height is not constant
        eye = centre + radius * (math.cos(a) * e1 + math.sin(a) * e2) + bob * normal
        poses.append(_roll(_look_at(eye, target, normal), 4.0 * math.sin(2.0 * a)))
    K = (focal, focal, width / 2 + pp_offset[0], height / 2 + pp_offset[1])
    return TruthScene("garden", splats, width, height, K, np.stack(poses))


def tiny_scene(views: int = 10, width: int = 320, height: int = 240, seed: int = 0) -> TruthScene:
    """A small procedural scene for tests of the plumbing: a floor and two boxes painted with
    random colour blobs (texture that SIFT finds), seen from an arc of ``views`` cameras over 100
    degrees at two heights, principal point (6, -5) px off the centre."""
    rng = np.random.default_rng(seed)
    pts, cols = [], []

    def paint(p: np.ndarray, cell: float) -> np.ndarray:  # blobs: a random colour per cell, jittered
        key = np.floor(p / cell).astype(np.int64) @ np.array([73856093, 19349663, 83492791])
        palette = np.random.default_rng(int(seed) + 7).random((4096, 3))
        return np.clip(palette[key % 4096] + rng.normal(0, 0.04, (len(p), 3)), 0, 1)

    g = np.arange(-2.0, 2.0, 0.03)
    X, Z = np.meshgrid(g, g)
    floor = np.stack([X.ravel(), np.zeros(X.size), Z.ravel()], 1)
    pts.append(floor)
    cols.append(paint(floor, 0.11))
    s = np.arange(-0.35, 0.35, 0.025)
    U, V = (m.ravel() for m in np.meshgrid(s, s))
    for centre in ([0.3, -0.35, 0.2], [-0.8, -0.35, -0.6]):
        for axis in range(3):
            for sign in (-1, 1):
                q = np.zeros((U.size, 3))
                others = [k for k in range(3) if k != axis]
                q[:, axis], q[:, others[0]], q[:, others[1]] = 0.35 * sign, U, V
                pts.append(q + centre)
                cols.append(paint(q + centre, 0.07))
    xyz = torch.from_numpy(np.concatenate(pts))
    splats = Splats.from_points(xyz, torch.from_numpy(np.concatenate(cols)), sh_degree=0, init_opacity=0.95, knn=4)
    poses = []
    for i in range(views):
        a = math.radians(100.0 * i / max(1, views - 1))
        eye = np.array([3.2 * math.cos(a), -2.0 if i % 2 else -1.2, 3.2 * math.sin(a)])
        poses.append(_roll(_look_at(eye, np.array([0.0, -0.3, 0.0]), np.array([0.0, -1.0, 0.0])), 6.0 * (-1) ** i))
    f = 0.9 * width
    return TruthScene("tiny", splats, width, height, (f, f, width / 2 + 6.0, height / 2 - 5.0), np.stack(poses))


@torch.no_grad()
def write_photos(scene: TruthScene, folder: str | os.PathLike, supersample: int = 2, jpeg_quality: int = 95) -> Path:
    """Render every view at ``supersample`` x the size (the intrinsics scaled exactly: pixel
    centres at +0.5), area-downsample to ``width`` x ``height`` and write JPEGs into ``folder``
    (made afresh, atomically). Returns the folder."""
    folder = Path(folder)
    tmp = folder.with_name(folder.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    s = int(supersample)
    K = torch.tensor([v * s for v in scene.K], dtype=torch.float32)
    bg = torch.tensor(scene.background, dtype=torch.float32)
    args = scene.splats.render_args()
    for i, T in enumerate(scene.poses):
        img = render(*args, torch.from_numpy(T).float(), K, scene.width * s, scene.height * s, bg,
                     sh_degree=scene.splats.sh_degree).image
        big = img.clamp(0, 1).numpy()
        small = cv2.resize(big, (scene.width, scene.height), interpolation=cv2.INTER_AREA)
        rgb8 = (small * 255 + 0.5).astype(np.uint8)
        ok = cv2.imwrite(str(tmp / scene.image_name(i)), cv2.cvtColor(rgb8, cv2.COLOR_RGB2BGR),
                         [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        if not ok:
            raise OSError(f"could not write {tmp / scene.image_name(i)}")
    if folder.exists():
        shutil.rmtree(folder)
    os.replace(tmp, folder)
    return folder


def truth_model(scene: TruthScene) -> pycolmap.Reconstruction:
    """The true cameras as a COLMAP model (PINHOLE camera 1, image i + 1 named as its photo, no points)."""
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="PINHOLE", width=scene.width, height=scene.height, params=list(scene.K), camera_id=1)
    rec.add_camera_with_trivial_rig(cam)
    for i, T in enumerate(scene.poses):
        im = pycolmap.Image(name=scene.image_name(i), camera_id=1, image_id=i + 1)
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(T[:3, :3]), T[:3, 3]))
    return rec


def truth_start_model(sfm: pycolmap.Reconstruction, truth: pycolmap.Reconstruction) -> pycolmap.Reconstruction:
    """``sfm`` (its keypoints and tracks) with every image's pose and every camera's intrinsics
    replaced by ``truth``'s (matched by image name; one true PINHOLE camera), any distortion set to
    0 (the photos have none) and the points triangulated from the true cameras."""
    from .io import set_image_pose, set_pinhole_intrinsics
    from .tracks import retriangulated

    work = pycolmap.Reconstruction(sfm)
    by_name = {im.name: iid for iid, im in truth.images.items()}
    for iid in work.reg_image_ids():
        set_image_pose(work, iid, image_pose(truth, by_name[work.image(iid).name]))
    fx, fy, cx, cy = (float(v) for v in next(iter(truth.cameras.values())).params[:4])
    for cid in work.cameras:
        cam = work.camera(cid)
        set_pinhole_intrinsics(cam, fx, fy, cx, cy)
        params = cam.params.copy()
        for k in cam.extra_params_idxs():
            params[k] = 0.0
        cam.params = params
    return retriangulated(work)


def _recast_cameras(db_path: Path, camera_model: str) -> None:
    """Every camera of a feature database given ``camera_model``, with the focal length, size and
    prior flag it had (SfM's start; its other parameters at their defaults: the centre, no distortion)."""
    db = pycolmap.Database.open(str(db_path))
    try:
        for cam in db.read_all_cameras():
            new = pycolmap.Camera.create_from_model_name(cam.camera_id, camera_model, cam.mean_focal_length(), cam.width, cam.height)
            new.has_prior_focal_length = cam.has_prior_focal_length
            db.update_camera(new)
    finally:
        db.close()


def run_sfm(images: str | os.PathLike, work: str | os.PathLike, camera_model: str = "SIMPLE_RADIAL",
            threads: int = 0, database: str | os.PathLike | None = None,
            image_names: Sequence[str] | None = None) -> pycolmap.Reconstruction:
    """pycolmap's SfM with its defaults on every photo of ``images``: SIFT features with one shared
    camera of ``camera_model``, exhaustive matching, incremental mapping. ``work`` (made afresh)
    holds the database and the mapper's models. ``database``: a feature database of these photos
    made by this function with another model, whose features and verified matches are taken
    instead of computing them again (the same as computing them: the cameras start alike, the
    centre and no distortion), its cameras given ``camera_model``. ``image_names``: the mapper
    reconstructs these photos alone (all by default). Returns the model with the most registered
    images."""
    work = Path(work)
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    db = work / "database.db"
    if database is not None:
        shutil.copyfile(database, db)
        _recast_cameras(db, camera_model)
        return _map(db, images, work, threads, image_names)
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = threads or -1
    extraction.use_gpu = False
    pycolmap.extract_features(db, images, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = threads or -1
    matching.use_gpu = False
    pycolmap.match_exhaustive(db, matching_options=matching, device=pycolmap.Device.cpu)
    return _map(db, images, work, threads, image_names)


def _map(db: Path, images, work: Path, threads: int, image_names=None) -> pycolmap.Reconstruction:
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = threads or -1
    if image_names is not None:
        options.image_names = list(image_names)
    models = pycolmap.incremental_mapping(db, images, work / "sparse", options=options)
    if not models:
        raise RuntimeError(f"pycolmap's SfM registered no model from {images}")
    return max(models.values(), key=lambda r: r.num_reg_images())
