"""The model's feature tracks: points triangulated from given cameras, the cameras adjusted to the
tracks (:func:`adjust_everything` with every intrinsic free; :func:`adjust_to_tracks` with the
principal point held, but that of a camera one image alone sees where the tracks pin it:
:func:`principal_points_from_tracks`), and the tracks as a differentiable cost (:class:`TrackTerm`).

A track is one 3D point's 2D keypoints in the images that saw it. Nothing here uses the model's 3D
point positions: the points are triangulated from the cameras given (:func:`triangulate`), so the
only input drawn on is the keypoints, the SfM's measurements.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pycolmap
import torch

from .gauge import camera_similarity
from .io import all_observations, image_pose, pinhole_intrinsics, set_image_pose
from .ba import bundle_adjust, tracks_intrinsics


@dataclass(frozen=True)
class Tracks:
    """The observations of a model's tracks seen by two images or more, by image (``image_ids`` order).

    ``point_ids`` [P] uint64: the tracks' COLMAP point ids; ``point[i]`` [M_i] long: which track
    (0..P-1) each keypoint of image i belongs to; ``ray[i]`` [M_i,2] float64: the keypoints as
    undistorted normalised image coordinates (x/z, y/z) of their camera.
    """

    image_ids: list[int]
    point_ids: np.ndarray
    point: list[torch.Tensor]
    ray: list[torch.Tensor]

    @classmethod
    def from_reconstruction(cls, rec: pycolmap.Reconstruction) -> "Tracks":
        image_ids = sorted(rec.reg_image_ids())
        obs = all_observations(rec, image_ids)  # image id -> (xyz, uv, point ids)
        ids, counts = np.unique(np.concatenate([obs[iid][2] for iid in image_ids] + [np.zeros(0, np.uint64)]),
                                return_counts=True)
        kept = ids[counts >= 2]  # sorted
        points, rays = [], []
        for iid in image_ids:
            _, uv, pid = obs[iid]
            mask = np.isin(pid, kept)
            xy = np.ascontiguousarray(uv[mask], dtype=np.float64).reshape(-1, 2)
            ray = np.asarray(rec.camera(rec.image(iid).camera_id).cam_from_img(xy), dtype=np.float64).reshape(-1, 2)
            points.append(torch.from_numpy(np.searchsorted(kept, pid[mask]).astype(np.int64)))
            rays.append(torch.from_numpy(ray))
        return cls(image_ids, kept.astype(np.uint64), points, rays)


@torch.no_grad()
def triangulate(tracks: Tracks, viewmats: torch.Tensor) -> torch.Tensor:
    """[P,3] float64 world points nearest (least squares, perpendicular distance) to their
    keypoints' rays; viewmats [N,4,4] T_cw in ``tracks.image_ids`` order. A track whose rays are
    less than ~0.8 degrees apart, or whose point lands behind a camera that sees it, gets NaN."""
    P = len(tracks.point_ids)
    A = torch.zeros(P, 3, 3, dtype=torch.float64)
    b = torch.zeros(P, 3, dtype=torch.float64)
    eye = torch.eye(3, dtype=torch.float64)
    for i, (idx, ray) in enumerate(zip(tracks.point, tracks.ray)):
        if len(idx) == 0:
            continue
        R, t = viewmats[i, :3, :3].double(), viewmats[i, :3, 3].double()
        d = torch.nn.functional.normalize(torch.cat([ray, torch.ones(len(ray), 1, dtype=torch.float64)], 1) @ R, dim=1)
        proj = eye - d[:, :, None] * d[:, None, :]  # [M,3,3] projector off the ray
        A.index_add_(0, idx, proj)
        b.index_add_(0, idx, proj @ (-R.T @ t))
    # the smallest eigenvalue of A is ~(angle between the rays)^2 / 2: ~0 for parallel rays
    ok = torch.linalg.eigvalsh(A)[:, 0] > 1e-4
    X = torch.full((P, 3), float("nan"), dtype=torch.float64)
    X[ok] = torch.linalg.solve(A[ok], b[ok])
    # the least-squares point is on the rays' lines, which run behind the cameras too
    behind = torch.zeros(P, dtype=torch.bool)
    for i, idx in enumerate(tracks.point):
        if len(idx):
            z = X[idx] @ viewmats[i, 2, :3].double() + viewmats[i, 2, 3].double()
            behind[idx[z <= 0]] = True
    X[behind] = float("nan")
    return X


def retriangulated(rec: pycolmap.Reconstruction) -> pycolmap.Reconstruction:
    """A copy of ``rec`` whose points are triangulated from its cameras; points seen by fewer than
    two images, or by rays too close to parallel, are dropped."""
    work = pycolmap.Reconstruction(rec)
    tracks = Tracks.from_reconstruction(work)
    V = torch.stack([torch.from_numpy(image_pose(work, iid)) for iid in tracks.image_ids])
    X = triangulate(tracks, V).numpy()
    finite = np.isfinite(X).all(axis=1)
    for k, pid in enumerate(tracks.point_ids.tolist()):
        if finite[k]:
            work.points3D[pid].xyz = X[k]
    keep = {int(pid) for pid, ok in zip(tracks.point_ids.tolist(), finite) if ok}
    for pid in [pid for pid in work.points3D if pid not in keep]:
        work.delete_point3D(pid)
    return work


def with_observations_of(obs: pycolmap.Reconstruction, cams: pycolmap.Reconstruction) -> pycolmap.Reconstruction:
    """``obs``'s keypoints and tracks under ``cams``' poses and camera parameters (distortion
    included; the two share image and camera ids), the points triangulated from those cameras."""
    work = pycolmap.Reconstruction(obs)
    for cid, cam in cams.cameras.items():
        work.camera(cid).params = cam.params
    for iid in cams.reg_image_ids():
        set_image_pose(work, iid, image_pose(cams, iid))
    return retriangulated(work)


def adjust_to_tracks(rec: pycolmap.Reconstruction, *, poses: bool = True, focal: bool = True,
                     principal_point: bool = False, constant_images=(), constant_cameras=(),
                     triangulated: bool = False) -> pycolmap.Reconstruction:
    """A bundle adjustment of ``rec``'s poses (and focal lengths, and principal points if asked)
    on its tracks, the points triangulated from its cameras first (``triangulated``: ``rec`` is
    :func:`retriangulated` already); distortion held, and the poses of ``constant_images`` and the
    intrinsics of ``constant_cameras`` (ids)."""
    return bundle_adjust(rec if triangulated else retriangulated(rec), poses=poses, focal=focal,
                         principal_point=principal_point, constant_images=constant_images,
                         constant_cameras=constant_cameras)


def lone_camera_ids(rec: pycolmap.Reconstruction) -> list[int]:
    """Ids of the cameras that one registered image alone sees."""
    counts: dict[int, int] = {}
    for iid in rec.reg_image_ids():
        cid = int(rec.image(iid).camera_id)
        counts[cid] = counts.get(cid, 0) + 1
    return sorted(cid for cid, n in counts.items() if n == 1)


def adjust_everything(rec: pycolmap.Reconstruction, *, poses: bool = True, focal: bool = True,
                      principal_point: bool = True, constant_images=(), constant_cameras=()) -> pycolmap.Reconstruction:
    """A bundle adjustment of ``rec`` on its tracks with the points, the poses, the focal lengths,
    the principal points and the distortion free (each group as asked; the distortion always), its
    SfM points as the start; the poses of ``constant_images`` and the intrinsics of
    ``constant_cameras`` (ids) held. The result is moved by the similarity that maps its camera
    centres back onto ``rec``'s (points with them), so it stays in the input's frame and scale.

    This is what SfM leaves undone when it holds the principal point at the image centre, and it
    corrects a distortion SfM guessed before the photos are undistorted with it."""
    out = bundle_adjust(rec, poses=poses, focal=focal, principal_point=principal_point, distortion=True,
                        constant_images=constant_images, constant_cameras=constant_cameras)
    if poses and not constant_images:
        ids = sorted(rec.reg_image_ids())
        sim = camera_similarity(torch.stack([torch.from_numpy(image_pose(out, i)) for i in ids]),
                                torch.stack([torch.from_numpy(image_pose(rec, i)) for i in ids]))
        out.transform(pycolmap.Sim3d(float(sim.scale), pycolmap.Rotation3d(sim.rotation), sim.translation))
    return out


def principal_points_from_tracks(rec: pycolmap.Reconstruction, camera_ids, max_std_px: float, *, poses: bool = True,
                                 focal: bool = True, constant_images=()) -> tuple[pycolmap.Reconstruction, dict[int, float]]:
    """``rec`` re-adjusted on its tracks with the principal points of those ``camera_ids`` that the
    tracks pin free as well: pinned where a bundle adjustment with all of ``camera_ids``' intrinsics
    free (every other camera's held) gives cx and cy a 1-sigma deviation of at most ``max_std_px``
    (full-resolution pixels; :func:`posesplat.ba.tracks_intrinsics`). Meant for cameras that one
    image alone sees, whose principal point the photos cannot tell from a turn of that image while
    a few thousand well-spread tracks resect it. The adjustment frees the poses of the pinned
    cameras' images (but those of ``constant_images``) if ``poses``, their focal lengths if
    ``focal``, and the points; every other pose and camera is held. Returns the adjusted copy
    (``rec`` itself where none is pinned) and, per asked camera id, the larger of its two deviations
    (rounded to 1e-6 px; inf where pycolmap gave none)."""
    asked = [int(c) for c in camera_ids]
    others = [int(c) for c in rec.cameras if int(c) not in set(asked)]
    try:
        _, fits = tracks_intrinsics(rec, constant_cameras=others)
    except RuntimeError:  # no covariance (a degenerate adjustment): pin nothing
        return rec, {cid: math.inf for cid in asked}
    std = {}
    for cid in asked:
        f = fits[cid]
        var = np.diag(f.covariance)[[f.names.index("cx"), f.names.index("cy")]]
        # pycolmap's covariance differs in its last bits from call to call: rounded, so the choice does not
        std[cid] = round(float(np.sqrt(var).max()), 6) if bool(np.isfinite(var).all()) else math.inf
    pinned = {cid for cid in asked if std[cid] <= max_std_px}
    if not pinned:
        return rec, std
    held = [int(c) for c in rec.cameras if int(c) not in pinned]
    # the other images hold their poses: this resects the pinned cameras' images, it moves no other camera
    held_images = {int(i) for i in constant_images} | {int(i) for i in rec.reg_image_ids()
                                                        if int(rec.image(i).camera_id) not in pinned}
    return bundle_adjust(rec, poses=poses, focal=focal, principal_point=True, constant_images=sorted(held_images),
                         constant_cameras=held), std


def focal_lengths(rec: pycolmap.Reconstruction, camera_ids) -> torch.Tensor:
    """[C,2] float64 (fx, fy) at full resolution of ``camera_ids``."""
    return torch.tensor([pinhole_intrinsics(rec.camera(cid))[:2] for cid in camera_ids], dtype=torch.float64)


def principal_points(rec: pycolmap.Reconstruction, camera_ids) -> torch.Tensor:
    """[C,2] float64 (cx, cy) at full resolution of ``camera_ids``."""
    return torch.tensor([pinhole_intrinsics(rec.camera(cid))[2:] for cid in camera_ids], dtype=torch.float64)


class TrackTerm:
    """The model's keypoints as a differentiable cost on the cameras: each image's keypoints
    against its tracks' 3D points (held; :meth:`retriangulate` moves them), in the pixels of the
    undistorted photos the photometric fit sees.

    ``rec``: the model whose cameras undistort the photos (its distortion and intrinsics map the
    keypoints into the pinhole frame once); ``image_ids`` the images in the refiner's order.
    """

    def __init__(self, rec: pycolmap.Reconstruction, image_ids):
        tracks = Tracks.from_reconstruction(rec)
        if tracks.image_ids != list(image_ids):
            raise ValueError("TrackTerm: the model's registered images must be the refiner's, in its order")
        self.tracks = tracks
        self.X = torch.tensor(np.array([rec.points3D[int(p)].xyz for p in tracks.point_ids]).reshape(-1, 3),
                              dtype=torch.float64)
        self.uv = []  # per image [M_i,2]: the keypoints in the undistorted photo's pixels
        for iid, ray in zip(tracks.image_ids, tracks.ray):
            fx, fy, cx, cy = pinhole_intrinsics(rec.camera(rec.image(iid).camera_id))
            self.uv.append(torch.stack([fx * ray[:, 0] + cx, fy * ray[:, 1] + cy], 1))

    def retriangulate(self, viewmats: torch.Tensor) -> None:
        """The points triangulated afresh from ``viewmats`` [N,4,4] (a point that fails keeps its place)."""
        X = triangulate(self.tracks, viewmats)
        ok = torch.isfinite(X).all(1)
        self.X[ok] = X[ok]

    def cost(self, index: int, viewmat: torch.Tensor, K: torch.Tensor, delta_px: float = 2.0) -> torch.Tensor:
        """Mean Huber cost (pixels, ``delta_px``) of image ``index``'s reprojection residuals under
        ``viewmat`` [4,4] and full-resolution ``K`` (fx, fy, cx, cy), over the points in front of
        the camera; 0 for an image without any."""
        idx = self.tracks.point[index]
        if len(idx) == 0:
            return viewmat.new_zeros(())
        pc = self.X[idx] @ viewmat[:3, :3].T + viewmat[:3, 3]
        # a point behind the camera (or nearly at it: 20x nearer than the image's median point) has
        # no reprojection; left in, its 1/z gradient would drag the camera (fox seed 1: one point
        # behind two cameras after the initial adjustment turned the focal length 3 % in 300 steps)
        with torch.no_grad():
            front = pc[:, 2] > 0.05 * pc[:, 2].median().clamp_min(1e-12)
        if not bool(front.any()):
            return viewmat.new_zeros(())
        pc = pc[front]
        z = pc[:, 2]
        u = torch.stack([K[0] * pc[:, 0] / z + K[2], K[1] * pc[:, 1] / z + K[3]], 1)
        r = torch.linalg.norm(u - self.uv[index][front], dim=1)
        return torch.where(r <= delta_px, 0.5 * r**2, delta_px * (r - 0.5 * delta_px)).mean()
