"""The model's feature tracks: points triangulated from given cameras, and the poses and focal
lengths re-adjusted to the tracks with the principal point held.

A track is one 3D point's 2D keypoints in the images that saw it. Nothing here uses the model's 3D
point positions: the points are triangulated from the cameras given (:func:`triangulate`), so the
only input drawn on is the keypoints, the SfM's measurements.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pycolmap
import torch

from .metrics import bundle_adjust
from .scene import all_observations, image_pose, pinhole_intrinsics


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


def adjust_to_tracks(rec: pycolmap.Reconstruction, *, poses: bool = True, focal: bool = True,
                     constant_images=(), constant_cameras=(), triangulated: bool = False) -> pycolmap.Reconstruction:
    """A bundle adjustment of ``rec``'s poses (and focal lengths) on its tracks, the points
    triangulated from its cameras first (``triangulated``: ``rec`` is :func:`retriangulated`
    already); principal points and distortion held, and the poses of ``constant_images`` and the
    intrinsics of ``constant_cameras`` (ids)."""
    return bundle_adjust(rec if triangulated else retriangulated(rec), poses=poses, focal=focal,
                         constant_images=constant_images, constant_cameras=constant_cameras)


def focal_lengths(rec: pycolmap.Reconstruction, camera_ids) -> torch.Tensor:
    """[C,2] float64 (fx, fy) at full resolution of ``camera_ids``."""
    return torch.tensor([pinhole_intrinsics(rec.camera(cid))[:2] for cid in camera_ids], dtype=torch.float64)
