"""Tracks from the splats: corners of each photo placed in 3D by the splats' depth, followed into
the other photos by projection, and aligned there on the photos.

SfM's tracks are the keypoints SIFT found and matched; the splats know the surface between them.
For each photo, the strongest corners (Shi-Tomasi, ``cv2.goodFeaturesToTrack``) where the splats
are opaque and their depth is smooth are back-projected to the splats' depth; each such point is
projected into every other photo where the splats' depth there agrees (visible, not behind
another surface). Those projections carry the current cameras' errors, so they are only starting
points: :func:`posesplat.keypoints.refine_keypoints` aligns each to its track's reference patch on
the photos, and the observations it could not align leave their tracks. What is left are
observations made by the photos, as the keypoint stage's are, for a bundle adjustment.

Depth maps are of the pinhole camera of the model's intrinsics (distortion removed); keypoints are
pixels of the photos as they are (distorted), COLMAP's convention (pixel centres at +0.5).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np
import pycolmap

from .io import image_pose, pinhole_intrinsics
from .keypoints import KeypointOptions, refine_keypoints

__all__ = ["SplatTrackOptions", "splat_tracks", "with_added_tracks"]

# (depth [H,W] camera z, alpha [H,W]) of an image id's pinhole view, at its camera's full size
DepthFn = Callable[[int], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class SplatTrackOptions:
    """``corners`` per photo (the strongest, at least ``min_distance_px`` apart, responses at least
    ``quality`` x the photo's strongest); a corner is used where the splats' opacity is at least
    ``min_alpha`` and their depth over its 5x5 neighbourhood varies by less than ``max_depth_range``
    (relative; depth edges give wrong points); it is seen by another photo where it projects at
    least ``border_px`` inside and that photo's depth there is within ``visibility`` (relative).
    The tracks are used only where the alignment kept at least ``min_kept`` of their observations:
    where it rejects more, what it keeps is the part that agrees with the current cameras, a
    sample biased towards them (fox through SfM kept 30 % and its principal point got worse).
    Every ``sample_every``-th track is aligned first, and the rest only where those pass (fox's
    real photos: 345,000 observations). The photos' depth maps are kept for the projections while
    they fit in ``map_budget_mb`` MiB, the others rendered again."""

    corners: int = 1000
    quality: float = 0.01
    min_distance_px: float = 6.0
    min_alpha: float = 0.98
    max_depth_range: float = 0.02
    visibility: float = 0.01
    border_px: float = 12.0
    min_kept: float = 0.7
    sample_every: int = 4
    map_budget_mb: float = 256.0


def _lookup(a: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """a at the pixels containing xy [M,2] (COLMAP pixel coordinates), clamped to the image."""
    x = np.clip(np.floor(xy[:, 0]).astype(np.int64), 0, a.shape[1] - 1)
    y = np.clip(np.floor(xy[:, 1]).astype(np.int64), 0, a.shape[0] - 1)
    return a[y, x]


def _grey(img: np.ndarray) -> np.ndarray:
    if img.ndim == 3:
        img = cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2GRAY)
    if img.dtype != np.uint8:
        scale = 255.0 / 65535.0 if img.dtype == np.uint16 else 255.0
        img = np.clip(img.astype(np.float64) * scale + 0.5, 0, 255).astype(np.uint8)
    return img


def _track_list(rec: pycolmap.Reconstruction) -> list[tuple[list[tuple[int, np.ndarray]], "pycolmap.Point3D"]]:
    """rec's tracks in the order of their point ids: each its (image id, keypoint xy [2]) and point."""
    return [([(int(e.image_id), np.array(rec.image(e.image_id).points2D[e.point2D_idx].xy)) for e in p.track.elements], p)
            for _, p in sorted(rec.points3D.items())]


def with_added_tracks(rec: pycolmap.Reconstruction, tracks: list[tuple[list[tuple[int, np.ndarray]], np.ndarray]]
                      ) -> pycolmap.Reconstruction:
    """A copy of ``rec`` (cameras, poses, its tracks' keypoints and points) with ``tracks`` added:
    each a list of (image id, keypoint xy [2]) and its 3D point [3], after ``rec``'s in the order of
    its point ids (the points numbered afresh). The images keep only their keypoints that belong to
    a track (COLMAP adds keypoints to an image only when it has none)."""
    old = [(obs, np.array(p.xyz), np.asarray(p.color, dtype=np.uint8)) for obs, p in _track_list(rec)]
    grey = np.array([128, 128, 128], dtype=np.uint8)
    everything = old + [(obs, np.asarray(X, dtype=np.float64), grey) for obs, X in tracks]
    out = pycolmap.Reconstruction(rec)
    out.delete_all_points2D_and_points3D()
    per = {int(iid): [] for iid in out.reg_image_ids()}
    elems = []
    for obs, X, col in everything:
        e = []
        for iid, xy in obs:
            e.append((iid, len(per[iid])))
            per[iid].append(pycolmap.Point2D(np.asarray(xy, dtype=np.float64)))
        elems.append((e, X, col))
    for iid, pts in per.items():
        out.image(iid).points2D = pycolmap.Point2DList(pts)
    for e, X, col in elems:
        track = pycolmap.Track()
        for iid, k in e:
            track.add_element(iid, k)
        out.add_point3D(X, track, col)
    return out


def splat_tracks(rec: pycolmap.Reconstruction, depth: DepthFn, read_image: Callable[[str], np.ndarray],
                 options: SplatTrackOptions = SplatTrackOptions(),
                 keypoint_options: KeypointOptions = KeypointOptions(),
                 check: Callable[[], None] = lambda: None) -> tuple[pycolmap.Reconstruction, dict]:
    """``rec`` with the splats' tracks added (module docstring), and a report: corners used, tracks
    and observations made, how many the alignment kept, whether they were ``used`` (else ``rec``
    comes back as it was). ``depth(image_id)`` gives the splats'
    depth and opacity under ``rec``'s camera of that image; ``read_image(name)`` its photo at full
    resolution (as :func:`refine_keypoints` takes it). ``check()`` is called after each depth map
    and before each alignment, the same number of times for the same input (a stop request may
    raise there)."""
    ids = sorted(int(i) for i in rec.reg_image_ids())
    V = {i: image_pose(rec, i) for i in ids}
    K = {i: np.asarray(pinhole_intrinsics(rec.camera(rec.image(i).camera_id)), dtype=np.float64) for i in ids}
    cam = {i: rec.camera(rec.image(i).camera_id) for i in ids}

    def seen_depth(d: np.ndarray, a: np.ndarray) -> np.ndarray:  # depth where opaque, NaN elsewhere
        return np.where(np.asarray(a) >= options.min_alpha, np.asarray(d, dtype=np.float32), np.float32(np.nan))

    # each photo's corners and their points; the depth maps kept while they fit the budget
    points, kept_maps, kept_bytes = [], {}, 0
    box = np.ones((5, 5), np.uint8)
    for i in ids:
        d, a = depth(i)
        check()
        d = np.asarray(d, dtype=np.float32)
        rng = cv2.dilate(d, box) - cv2.erode(d, box)
        if kept_bytes + d.nbytes <= options.map_budget_mb * 2**20:  # the masked map is d's size
            kept_maps[i], kept_bytes = seen_depth(d, a), kept_bytes + d.nbytes
        c = cv2.goodFeaturesToTrack(_grey(read_image(rec.image(i).name)), options.corners, options.quality,
                                    options.min_distance_px)
        if c is None:
            continue
        xy = c[:, 0, :].astype(np.float64) + 0.5  # OpenCV's pixel indices to COLMAP's centres
        ray = np.asarray(cam[i].cam_from_img(xy), dtype=np.float64).reshape(-1, 2)
        px = ray * K[i][:2] + K[i][2:]  # the same ray in the pinhole depth map
        z = _lookup(d, px).astype(np.float64)
        ok = (_lookup(np.asarray(a), px) >= options.min_alpha) & (z > 0) & (_lookup(rng, px) < options.max_depth_range * z)
        xy, ray, z = xy[ok], ray[ok], z[ok]
        R, t = V[i][:3, :3], V[i][:3, 3]
        X = (np.concatenate([ray, np.ones((len(ray), 1))], 1) * z[:, None] - t) @ R  # R^T (Xc - t)
        points.append((i, xy, X))
    corners_used = sum(len(xy) for _, xy, _ in points)
    # every point into every other photo where the splats show it; a map not kept is rendered again
    obs = {i: [[(i, xy[m])] for m in range(len(xy))] for i, xy, _ in points}
    for j in ids:
        if j not in kept_maps:
            vis = seen_depth(*depth(j))
            check()
        else:
            vis = kept_maps[j]
        b, w, h = options.border_px, cam[j].width, cam[j].height
        for i, _, X in points:
            if j == i or len(X) == 0:
                continue
            Xj = X @ V[j][:3, :3].T + V[j][:3, 3]
            zj = Xj[:, 2]
            pj = Xj[:, :2] / np.where(zj > 0, zj, 1.0)[:, None] * K[j][:2] + K[j][2:]
            seen = (zj > 0) & (pj[:, 0] > b) & (pj[:, 1] > b) & (pj[:, 0] < w - b) & (pj[:, 1] < h - b)
            seen &= np.abs(_lookup(vis, pj) - zj) < options.visibility * zj  # NaN (transparent): not seen
            m = np.nonzero(seen)[0]
            if len(m):
                pix = np.asarray(cam[j].img_from_cam(np.concatenate([Xj[m, :2] / zj[m, None], np.ones((len(m), 1))], 1)),
                                 dtype=np.float64).reshape(-1, 2)
                for q, p in zip(m, pix):
                    obs[i][q].append((j, p))
    made = [(o, X[q]) for i, _, X in points for q, o in enumerate(obs[i]) if len(o) >= 3]  # a reference and two to align
    report = {"corners": corners_used, "tracks": len(made), "observations": sum(len(o) for o, _ in made)}
    if not made:
        return pycolmap.Reconstruction(rec), dict(report, kept_tracks=0, kept_observations=0, used=False)
    # the new tracks alone through the alignment: the model's own keypoints are not moved again here
    alone = pycolmap.Reconstruction(rec)
    alone.delete_all_points2D_and_points3D()
    if options.sample_every > 1:
        check()
        sample = made[::options.sample_every]
        first, _ = refine_keypoints(with_added_tracks(alone, sample), read_image, keypoint_options, keep_unaligned=False)
        share = first.compute_num_observations() / max(1, sum(len(o) for o, _ in sample))
        report["sample"] = {"tracks": len(sample), "kept_share": share}
        if share < options.min_kept:
            return pycolmap.Reconstruction(rec), dict(report, used=False)
    check()
    aligned, ka = refine_keypoints(with_added_tracks(alone, made), read_image, keypoint_options, keep_unaligned=False)
    kept = [(obs, np.array(p.xyz)) for obs, p in _track_list(aligned)]
    report.update(kept_tracks=len(kept), kept_observations=sum(len(o) for o, _ in kept), alignment=ka)
    report["used"] = report["kept_observations"] >= options.min_kept * report["observations"]
    return (with_added_tracks(rec, kept) if report["used"] else pycolmap.Reconstruction(rec)), report
